"""Bad values on the training-side command lines: argparse's error and exit status 2 at parse time, before any
slow work or file is written; never a traceback, a silent fallback to a default or an untrained artifact."""
import argparse

import pytest

from uav_ipp_train.adr import collect_maps_cli, fit_encoder_cli, select_encoder_cli
from uav_ipp_train.adr.encoder_fitting import resolve_preset
from uav_ipp_train.adr.map_dataset import MapDataset
from uav_ipp_train.bringup import mission_cli
from uav_ipp_train.cli_args import (
    compile_regex,
    fraction,
    nonnegative_float,
    output_folder_problem,
    positive_float,
    ros_domain_id,
)
from uav_ipp_train.data import analyze_cli, bag_player_node, bag_recorder_node, collector_node
from uav_ipp_train.learning import experiments_cli, train_cli, train_offline_cli, trainer_node

NUMBER_CLIS = {   # name -> (main, whether its argv starts with the program name, as a ROS node's does)
    'mission': (mission_cli.main, False), 'play': (bag_player_node.main, True),
    'record': (bag_recorder_node.main, True), 'train': (train_cli.main, False),
    'trainer': (trainer_node.main, True), 'train_offline': (train_offline_cli.main, False),
    'select_encoder': (select_encoder_cli.main, False), 'fit_encoder': (fit_encoder_cli.main, False),
    'collect_maps': (collect_maps_cli.main, False),
}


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


def test_numbers_are_checked_where_they_are_typed():
    for text in ('0', '-1', 'nan', 'inf', 'x'):
        with pytest.raises(argparse.ArgumentTypeError):
            positive_float(text)
    assert positive_float('0.25') == 0.25 and nonnegative_float('0') == 0.0 and fraction('1') == 1.0
    for bad in ('-0.1', 'nan'):
        with pytest.raises(argparse.ArgumentTypeError):
            nonnegative_float(bad)
    for bad in ('1.5', '-0.01', 'nan'):
        with pytest.raises(argparse.ArgumentTypeError):
            fraction(bad)
    assert ros_domain_id('0') == 0 and ros_domain_id('232') == 232
    for bad in ('233', '-1', '1.5'):
        with pytest.raises(argparse.ArgumentTypeError):
            ros_domain_id(bad)


@pytest.mark.parametrize('cli, argv, message', [
    ('mission', ['--latency', 'nan'], 'argument --latency: must be a finite number'),
    ('mission', ['--timeout', '-1'], 'argument --timeout: must be a number > 0'),
    ('mission', ['--drop-probability', '1.5'], 'argument --drop-probability: must be in [0, 1]'),
    ('mission', ['--min-step-period', '-1'], 'argument --min-step-period: must be a number >= 0'),
    ('mission', ['--domain-id', '300'], 'argument --domain-id: must be a ROS domain id in 0 .. 232'),
    ('mission', ['--observers', '-1'], 'argument --observers: must be an integer >= 0'),
    ('play', ['bag', '--rate', '0'], 'argument -r/--rate: must be a number > 0'),
    ('record', ['--flush-period', '0'], 'argument --flush-period: must be a number > 0'),
    ('train', ['--actor-lr', 'nan'], 'argument --actor-lr: must be a finite number'),
    ('train', ['--n-envs', '0'], 'argument --n-envs: must be a positive integer'),
    ('train', ['--seed', '-3'], 'argument --seed: must be an integer >= 0'),
    ('trainer', ['--policy-out', 'p.pt', '--eps', '2'], 'argument --eps: must be in [0, 1]'),
    ('train_offline', ['--out', 'p.pt', '--updates', '0'], 'argument --updates: must be a positive integer'),
    ('select_encoder', ['--min-explained-variance', '1.5'], 'argument --min-explained-variance: must be in [0, 1]'),
    ('fit_encoder', ['--learning-rate', '-1'], 'argument --learning-rate: must be a number > 0'),
    ('collect_maps', ['--cluster-radius', '0'], 'argument --cluster-radius: must be a number > 0'),
])
def test_a_bad_number_is_refused_at_parse_time(tmp_path, capsys, monkeypatch, cli, argv, message):
    monkeypatch.chdir(tmp_path)   # anything a CLI wrote despite the refusal would land here
    main, with_prog = NUMBER_CLIS[cli]
    refused(main, [cli, *argv] if with_prog else argv, capsys, f'{cli}: error: {message}')
    assert not any(tmp_path.iterdir()), list(tmp_path.iterdir())


def test_mission_refuses_a_ros_domain_id_from_the_environment_it_cannot_use(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv('ROS_DOMAIN_ID', 'abc')
    refused(mission_cli.main, [], capsys, "mission: error: ROS_DOMAIN_ID: invalid integer 'abc'")
    assert not (tmp_path / 'runs').exists()
