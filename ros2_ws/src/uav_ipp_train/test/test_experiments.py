"""The ADR experiment runner end to end at a tiny scale: encoders fitted, runs trained, figure, table."""
import json

import pytest

from uav_ipp_train.learning import experiments_cli as experiments


@pytest.mark.slow
def test_experiments_train_plot_evaluate_and_skip_finished_runs(tmp_path):
    out = tmp_path / 'exp'
    common = ['--preset', 'smoke', '--cycles', '2', '--scenarios', 'strip', '--encoders', 'none', 'pca',
              '--collect-missions', '40', '--threads', '1', '--smooth', '1', '--out', str(out), '--no-progress']
    assert experiments.main(common + ['--no-evaluation']) == 0
    for encoder in ('none', 'pca'):
        run = out / 'runs' / f'strip_{encoder}_s0'
        config = json.loads((run / 'config.json').read_text())['train']
        assert (config['cycles'], config['encoder'], config['scenarios']) == (2, encoder, ['strip'])
        assert config['eps_anneal_cycles'] == 2          # smoke anneals over 50 of 40 cycles: the same share
        assert (run / 'policy.pt').is_file()
    assert (out / 'encoders' / 'pca_strip.npz').is_file()
    assert (out / 'fig_strip.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert not (out / 'experiments.md').exists()

    checkpoint = out / 'runs' / 'strip_pca_s0' / 'checkpoint.pt'
    before = checkpoint.stat().st_mtime_ns
    assert experiments.main(common + ['--eval-missions', '2']) == 0
    assert checkpoint.stat().st_mtime_ns == before         # finished runs are reused, not retrained
    report = (out / 'experiments.md').read_text()
    for policy in ('coma-none', 'coma-pca', 'random', 'lawnmower', 'greedy'):
        assert f'| strip | {policy} | 2 |' in report
    assert '| strip | coma-pca | lawnmower |' in report    # the paired table
    evaluation = json.loads((out / 'evaluation.json').read_text())
    assert {r['policy'] for r in evaluation['paired']} == {'coma-none', 'coma-pca'}
    assert evaluation['preset']['cycles'] == 2


def test_experiments_refuse_bad_input(tmp_path, capsys):
    assert experiments.main(['--out', str(tmp_path), '--mission', str(tmp_path / 'missing.yaml')]) == 2
    assert 'experiments: error' in capsys.readouterr().err
