"""The ADR experiment runner end to end at a tiny scale: encoders fitted, runs trained, figure, table."""
import json
import math

import pytest

from uav_ipp_train.learning import experiments_cli as experiments


@pytest.mark.slow
def test_experiments_train_plot_evaluate_and_skip_finished_runs(tmp_path, monkeypatch):
    out = tmp_path / 'exp'
    common = ['--preset', 'smoke', '--cycles', '2', '--scenarios', 'strip', '--encoders', 'none', 'pca',
              '--collect-missions', '40', '--threads', '1', '--smooth', '1', '--out', str(out), '--no-progress']
    assert experiments.main(common + ['--no-evaluation']) == 0
    for encoder in ('none', 'pca'):
        run = out / 'runs' / f'strip_{encoder}_s0'
        record = json.loads((run / 'config.json').read_text())
        config = record['train']
        assert (config['cycles'], config['encoder'], config['scenarios']) == (2, encoder, ['strip'])
        assert config['eps_anneal_cycles'] == 2          # smoke anneals over 50 of 40 cycles: the same share
        assert len(record['versions']['source']['commit']) == 40 and record['versions']['cpu']   # provenance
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
    assert evaluation['versions']['source'] == record['versions']['source']   # the code that evaluated
    assert '## Per run' in report and '| strip | pca | 0 | 2 |' in report
    assert evaluation['runs']['strip/pca/seed0']['cycles'] == 2
    assert evaluation['runs']['strip/pca/seed0']['takeoff_cycle'] is None      # 2 cycles: shorter than the window

    from uav_ipp_train.learning import experiments as study
    flown = []
    real = study.evaluate_policies
    monkeypatch.setattr(experiments, 'evaluate_policies', lambda *a, **k: flown.append(1) or real(*a, **k))
    assert experiments.main(common + ['--eval-missions', '2', '--reuse-evaluation']) == 0
    assert not flown                                       # the same policies on as many missions: reused
    assert json.loads((out / 'evaluation.json').read_text())['rows'] == evaluation['rows']
    assert experiments.main(common + ['--eval-missions', '3', '--reuse-evaluation']) == 0
    assert flown                                           # other mission count: flown again
    assert {r['missions'] for r in json.loads((out / 'evaluation.json').read_text())['rows']} == {3}
    assert json.loads((out / 'evaluation.json').read_text())['evaluation_keys']['strip']['missions'] == 3

    # a larger --cycles extends the finished runs, which keep their own exploration schedule
    history = (out / 'runs' / 'strip_pca_s0' / 'history.csv').read_text().splitlines()
    longer = list(common)
    longer[common.index('--cycles') + 1] = '3'
    assert experiments.main(longer + ['--no-evaluation']) == 0
    for encoder in ('none', 'pca'):
        run = out / 'runs' / f'strip_{encoder}_s0'
        config = json.loads((run / 'config.json').read_text())['train']
        assert (config['cycles'], config['eps_anneal_cycles']) == (3, 2)
        rows = (run / 'history.csv').read_text().splitlines()
        assert len(rows) == 1 + 3
    assert rows[:3] == history[:3]                         # the first cycles are kept, not retrained


def test_reused_evaluation_is_per_scenario_and_keyed_by_the_policy_bytes(tmp_path):
    from uav_ipp_agent.mission import load_mission
    base = load_mission()
    policies = {}
    for scenario in ('strip', 'corner'):
        run = tmp_path / scenario
        run.mkdir()
        (run / 'policy.pt').write_bytes(b'weights of ' + scenario.encode())
        (run / 'policy.encoder.npz').write_bytes(b'encoder of ' + scenario.encode())
        policies[scenario] = {'pca': run / 'policy.pt'}
    keys = experiments.evaluation_keys(base, ['strip', 'corner'], policies, 4)
    assert keys['strip']['mission_sha256'] != keys['corner']['mission_sha256']
    assert len(keys['strip']['policies']['pca']) == 2            # the policy and its encoder
    report = tmp_path / 'evaluation.json'
    rows = [{'scenario': s, 'policy': p} for s in ('strip', 'corner') for p in ('coma-pca', 'greedy')]
    paired = [{'scenario': s, 'policy': 'coma-pca', 'baseline': 'greedy'} for s in ('strip', 'corner')]
    report.write_text(json.dumps({'rows': rows, 'paired': paired, 'evaluation_keys': keys}))

    assert experiments.previous_evaluation(report, keys) == (rows, paired)
    (tmp_path / 'corner' / 'policy.encoder.npz').write_bytes(b'refitted')   # corner's run changed
    changed = experiments.evaluation_keys(base, ['strip', 'corner'], policies, 4)
    kept, kept_paired = experiments.previous_evaluation(report, changed)
    assert {r['scenario'] for r in kept} == {'strip'} and {r['scenario'] for r in kept_paired} == {'strip'}
    assert experiments.previous_evaluation(report, experiments.evaluation_keys(
        base, ['strip', 'corner'], policies, 5)) == ([], [])     # other mission count: nothing reused
    report.write_text(json.dumps({'rows': rows, 'paired': paired}))   # an old report without keys
    assert experiments.previous_evaluation(report, keys) == ([], [])
    report.write_text('{not json')
    assert experiments.previous_evaluation(report, keys) == ([], [])


def test_experiments_refuse_bad_input(tmp_path, capsys):
    assert experiments.main(['--out', str(tmp_path), '--mission', str(tmp_path / 'missing.yaml')]) == 2
    assert 'experiments: error' in capsys.readouterr().err


def test_across_seeds_and_against_none_give_t_intervals_over_the_seeds_runs():
    from scipy import stats

    from uav_ipp_train.learning.experiments import across_seeds, against_reference, markdown_seed_table
    samples = {('strip', 'none'): {0: {'f1': 0.5}, 1: {'f1': 0.6}, 2: {'f1': 0.7}},
               ('strip', 'pca'): {0: {'f1': 0.6}, 1: {'f1': 0.8}, 2: {'f1': 0.7}},
               ('corner', 'ae'): {0: {'f1': 0.4}}}
    rows = {(r['scenario'], r['encoder']): r for r in across_seeds(samples)}
    half = stats.t.ppf(0.975, 2) * 0.1 / 3 ** 0.5           # std 0.1 over three seeds
    assert rows[('strip', 'none')]['f1'] == pytest.approx(0.6)
    assert rows[('strip', 'none')]['f1_ci95'] == pytest.approx(half)
    assert rows[('strip', 'none')]['seeds'] == [0, 1, 2]
    assert rows[('corner', 'ae')]['f1'] == 0.4 and math.isnan(rows[('corner', 'ae')]['f1_ci95'])
    diff, = against_reference(samples)                       # corner has no `none`: no row
    assert (diff['scenario'], diff['encoder'], diff['reference']) == ('strip', 'pca', 'none')
    assert diff['f1'] == pytest.approx(0.1)                   # paired by seed: +0.1, +0.2, 0.0
    assert diff['f1_ci95'] == pytest.approx(half)
    table = markdown_seed_table([rows[('strip', 'none')], rows[('corner', 'ae')]], ['f1'])
    assert f'| strip | none | 3 | +0.600 [{0.6 - half:+.3f}, {0.6 + half:+.3f}] |' in table
    assert '| corner | ae | 1 | +0.400 |' in table            # one seed: no interval
    assert '| strip | pca - none | 3 |' in markdown_seed_table([diff], ['f1'], extra=' vs')


def test_run_summary_averages_the_last_cycles_and_takes_the_median_cost():
    import numpy as np

    from uav_ipp_train.learning.experiments import run_summary
    cycles = np.arange(1, 21, dtype=float)
    history = {'cycle': cycles, 'team_reward': cycles / 10, 'mean_q': -cycles, 'policy_entropy': np.ones(20),
               'collect_s': np.full(20, 1.0), 'update_s': np.r_[np.full(19, 2.0), 100.0]}
    summary = run_summary(history, window=10)
    assert summary['final_team_reward'] == pytest.approx(np.mean(cycles[-10:]) / 10)
    assert summary['final_mean_q'] == pytest.approx(-15.5) and summary['final_policy_entropy'] == 1.0
    assert summary['early_team_reward'] == pytest.approx(np.mean(cycles[:10]) / 10)
    assert (summary['collect_s'], summary['update_s'], summary['cycle_s']) == (1.0, 2.0, 3.0)   # one slow cycle ignored
    assert summary['fastest_cycle_s'] == 3.0


def test_takeoff_is_the_first_window_above_the_threshold_and_the_run_table_counts_the_runs_that_ended_above():
    import numpy as np

    from uav_ipp_train.learning.experiments import markdown_run_table, takeoff_cycle
    cycles = np.arange(1, 41, dtype=float)
    reward = np.where(cycles > 20, 0.3, 0.0)                 # up from cycle 21: the 10-cycle mean passes 0.1 at 24
    assert takeoff_cycle({'cycle': cycles, 'team_reward': reward}, window=10, threshold=0.1) == 24
    assert takeoff_cycle({'cycle': cycles, 'team_reward': np.full(40, 0.09)}, window=10, threshold=0.1) is None
    assert takeoff_cycle({'cycle': cycles[:5], 'team_reward': reward[:5] + 1}, window=10) is None   # too short
    runs = {('corner', 'pca', 0): {'cycles': 320, 'final_team_reward': 0.276, 'takeoff_cycle': 112,
                                   'fastest_cycle_s': 1.449},
            ('corner', 'pca', 1): {'cycles': 280, 'final_team_reward': 0.05, 'takeoff_cycle': None}}
    table = markdown_run_table(runs)
    assert '| corner | pca | 0 | 320 | +0.276 | 112 | 1.45 |' in table
    assert '| corner | pca | 1 | 280 | +0.050 | - | - |' in table
    assert 'corner pca 1 of 2' in table


def test_recipe_table_takes_each_cells_widest_study():
    from uav_ipp_train.learning.experiments import recipe_table

    def study(cycles, seeds, reward):
        return {'preset': {'cycles': cycles}, 'across_seeds': [
            {'scenario': 'strip', 'encoder': 'ae', 'seeds': seeds, 'final_team_reward': reward}]}
    table = recipe_table([study(80, [0, 1, 2], 0.1), study(1300, [0], 0.5), study(1300, [0, 1, 2], 0.36),
                          study(1300, [0, 1], 0.4)], ('strip',), ('ae', 'none'))
    lines = table.splitlines()
    assert lines[0] == '| scenario | encoder | 80 cycles | 1,300 cycles | paper |'
    assert lines[2] == '| strip | ae | +0.100 | +0.360 | ~0.35 |'     # the 3-seed study, not the later 2-seed one
    assert lines[3] == '| strip | none | not run yet | not run yet | ~0.25 |'
    assert recipe_table([study(1300, [0, 1], 0.4)], ('strip',), ('ae',)).splitlines()[2] == \
        '| strip | ae | +0.400 (2 seeds) | ~0.35 |'
