"""Bad values on the training-side command lines: argparse's error and exit status 2 at parse time, before any
slow work or file is written; never a traceback, a silent fallback to a default or an untrained artifact."""
import pytest

from uav_ipp_train.adr import collect_maps_cli, fit_encoder_cli
from uav_ipp_train.adr.encoder_fitting import resolve_preset
from uav_ipp_train.adr.map_dataset import MapDataset
from uav_ipp_train.data import analyze_cli, bag_player_node, bag_recorder_node, collector_node
from uav_ipp_train.data.cli_args import compile_regex, output_folder_problem
from uav_ipp_train.learning import experiments_cli


def refused(main, argv, capsys, message):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert message in err and 'Traceback' not in err
    return err


@pytest.mark.parametrize('bad, message', [
    (['--cycles', '0'], 'argument --cycles: must be a positive integer'),
    (['--cycles', '-2'], 'argument --cycles: must be a positive integer'),
    (['--eval-every', '0'], 'argument --eval-every: must be a positive integer'),
    (['--fit-preset', 'bogus'], "argument --fit-preset: invalid choice: 'bogus'"),
    (['--collect-missions', '0'], 'argument --collect-missions'),
    (['--eval-missions', '0'], 'argument --eval-missions'),
])
def test_experiments_refuse_zero_counts_instead_of_the_presets(tmp_path, capsys, bad, message):
    refused(experiments_cli.main, ['--out', str(tmp_path / 'exp'), '--preset', 'smoke', *bad], capsys,
            f'experiments: error: {message}')
    assert not (tmp_path / 'exp').exists()


@pytest.mark.parametrize('bad', [['--epochs', '0'], ['--batch-size', '0'], ['--components', '-1'],
                                 ['--threads', '0'], ['--downsample-size', '0'], ['--max-images', 'many']])
def test_fit_encoder_refuses_counts_below_one(tmp_path, capsys, bad):
    refused(fit_encoder_cli.main, ['--kind', 'ae', '--dataset', str(tmp_path / 'maps'), '--out',
                                   str(tmp_path / 'ae.npz'), *bad], capsys, f'fit_encoder: error: argument {bad[0]}')
    assert not (tmp_path / 'ae.npz').exists()


def test_fit_presets_and_datasets_refuse_nonsense_in_the_api_too(tmp_path):
    with pytest.raises(ValueError, match="unknown fit preset 'bogus'; known: cpu, paper"):
        resolve_preset('bogus')
    with pytest.raises(ValueError, match='ae_epochs must be >= 1, got 0'):
        resolve_preset('cpu', ae_epochs=0)
    with pytest.raises(ValueError, match='chunk_size must be >= 1'):
        MapDataset.create(tmp_path / 'maps', (4, 8, 8), chunk_size=0)
    assert not (tmp_path / 'maps' / 'metadata.json').exists()


def test_collect_maps_refuses_a_zero_chunk_size_before_flying(tmp_path, capsys):
    refused(collect_maps_cli.main, ['--out', str(tmp_path / 'maps'), '--chunk-size', '0'], capsys,
            'collect_maps: error: argument --chunk-size: must be a positive integer')
    assert not (tmp_path / 'maps').exists()


def test_record_and_play_refuse_a_bad_regex(tmp_path, capsys):
    refused(bag_recorder_node.main, ['record', '-o', str(tmp_path / 'bag'), '--regex', '['], capsys,
            "record: error: argument -e/--regex: regex '[' is not a regular expression")
    refused(bag_player_node.main, ['play', str(tmp_path / 'bag'), '--exclude', '(a'], capsys,
            "play: error: argument --exclude: regex '(a' is not a regular expression")
    assert not (tmp_path / 'bag').exists()
    with pytest.raises(ValueError, match="exclude '\\[' is not a regular expression"):   # a node parameter
        compile_regex('[', 'exclude')
    assert compile_regex('^/uav[0-9]+/').search('/uav3/map')


def test_collector_and_analyze_refuse_an_output_folder_they_cannot_write(tmp_path, capsys):
    (tmp_path / 'file').write_text('not a folder')
    blocked = tmp_path / 'file' / 'dataset'
    refused(collector_node.main, ['collector', '-o', str(blocked)], capsys,
            f'collector: error: argument -o/--output: cannot write to {blocked}')
    refused(collector_node.main, ['collector', '--from-bag', str(tmp_path / 'bag'), '-o', str(blocked)], capsys,
            'collector: error: argument -o/--output')
    (tmp_path / 'bag.mcap').write_bytes(b'')
    refused(analyze_cli.main, [str(tmp_path / 'bag.mcap'), '-o', str(blocked)], capsys,
            f'analyze: error: argument -o/--out: cannot write to {blocked}')
    assert 'not a folder' in output_folder_problem(blocked)
    assert output_folder_problem('/proc/no/such/folder')          # unwritable even for root
    assert output_folder_problem(tmp_path / 'new' / 'folder') is None and not (tmp_path / 'new').exists()
