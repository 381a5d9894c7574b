"""Map datasets from real environment rollouts: the collector CLI, fitting on them, selection on them."""

import json
import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest
import torch
from ament_index_python.packages import get_package_prefix

from uav_ipp_agent.encoders import EncoderArtifactError, load_map_encoder
from uav_ipp_agent.features import MAP_CHANNELS
from uav_ipp_agent.mission import load_mission
from uav_ipp_sim.team_policies import BASELINE_PLANNERS
from uav_ipp_train.adr import map_collection
from uav_ipp_train.adr.collect_maps_cli import main as collect_main
from uav_ipp_train.adr.fit_encoder_cli import main as fit_main
from uav_ipp_train.adr.map_collection import plan_missions, scenario_variants
from uav_ipp_train.adr.map_dataset import MapDataset, collect_maps, synthetic_map_source
from uav_ipp_train.adr.select_encoder_cli import main as select_main
from uav_ipp_train.adr.select_encoder_cli import scenario_halves

torch.set_num_threads(1)
GRID = 493  # the built-in mission's map


def collect(path, *extra):
    assert collect_main(['--out', str(path), '--no-progress', *extra]) == 0
    return MapDataset.open(path)


@pytest.fixture(scope='module')
def tiny_dataset(tmp_path_factory):
    """2 missions x 3 map sets, mixed scenarios and planners, seed 7."""
    return collect(tmp_path_factory.mktemp('maps') / 'tiny', '--missions', '2', '--maps-per-mission', '3',
                   '--seed', '7')


# ---- collector ------------------------------------------------------------------------------------------------
def test_collector_stores_labelled_full_resolution_map_channels(tiny_dataset):
    assert tiny_dataset.shape == (6, len(MAP_CHANNELS), GRID, GRID)
    assert tiny_dataset.labels == ['strip'] * 3 + ['corner'] * 3  # mission i flies variant i % 4
    info = tiny_dataset.metadata['info']
    assert info['channels'] == list(MAP_CHANNELS) and info['source'] == 'env_rollouts'
    assert info['policies'] == list(BASELINE_PLANNERS)
    maps = tiny_dataset.read(range(6))
    assert maps.min() >= 0.0 and maps.max() <= 1.0
    probability, entropy, latest, footprints = maps[:, 0], maps[:, 1], maps[:, 2], maps[:, 3]
    assert np.all((footprints == 0) | (footprints == 1)) and np.all(footprints.mean(axis=(1, 2)) > 0)
    assert np.all(latest <= entropy + 1e-3)  # the latest measurement's entropy is a masked copy of channel 1
    assert np.all(np.abs(probability - 0.5).max(axis=(1, 2)) > 0.2)  # measured: beliefs moved off the prior


def test_collector_is_seeded_and_independent_of_batching(tmp_path, tiny_dataset):
    again = collect(tmp_path / 'again', '--missions', '2', '--maps-per-mission', '3', '--seed', '7', '--n-envs', '1')
    assert again.labels == tiny_dataset.labels
    np.testing.assert_array_equal(again.read(range(6)), tiny_dataset.read(range(6)))
    other = collect(tmp_path / 'other', '--missions', '2', '--maps-per-mission', '3', '--seed', '8')
    assert not np.array_equal(other.read(range(6)), tiny_dataset.read(range(6)))
    # two missions of one variant and policy batched together give the same maps as flown one by one
    one_by_one = collect(tmp_path / 'single', '--missions', '2', '--maps-per-mission', '2', '--scenarios', 'strip',
                         '--policies', 'greedy', '--n-envs', '1')
    batched = collect(tmp_path / 'batched', '--missions', '2', '--maps-per-mission', '2', '--scenarios', 'strip',
                      '--policies', 'greedy', '--n-envs', '2')
    np.testing.assert_array_equal(one_by_one.read(range(4)), batched.read(range(4)))


def test_mission_plan_mixes_scenarios_policies_and_steps():
    variants = scenario_variants(['strip', 'random_field'], secondary_regions=2)
    assert [v.label for v in variants] == ['strip', 'random_field', 'strip+secondary', 'random_field+secondary']
    plans = plan_missions(24, variants, ['random', 'greedy', 'lawnmower'], 5, budget=14, n_agents=4, seed=0)
    combos = {(p.variant.label, p.policy) for p in plans}
    assert len(combos) == 12  # every variant meets every policy
    assert len({p.seed for p in plans}) == 24
    for plan in plans:
        assert len(set(plan.samples)) == 5
        assert all(0 <= step <= 14 and 0 <= agent < 4 for step, agent in plan.samples)
    assert plan_missions(24, variants, ['random'], 5, 14, 4, seed=0)[3].seed == plans[3].seed
    with pytest.raises(ValueError, match='maps_per_mission'):
        plan_missions(1, variants, ['random'], 61, budget=14, n_agents=4, seed=0)


def test_collector_refuses_bad_input_with_clear_errors(tmp_path, tiny_dataset, capsys):
    with pytest.raises(SystemExit) as exit_info:
        collect_main(['--out', str(tiny_dataset.path), '--missions', '1'])
    assert exit_info.value.code == 2 and '--append' in capsys.readouterr().err
    for bad in (['--maps-per-mission', '100'], ['--missions', '0'], ['--policies', 'teleport'],
                ['--scenarios', 'image'], ['--chunk-size', '0'], ['--n-envs', '-1'], ['--secondary-regions', '-2']):
        with pytest.raises(SystemExit) as exit_info:
            collect_main(['--out', str(tmp_path / 'bad'), '--no-progress', *bad])
        assert exit_info.value.code == 2
        assert 'collect_maps: error:' in capsys.readouterr().err
    assert not (tmp_path / 'bad' / 'metadata.json').exists()


def test_collector_appends_only_maps_of_the_same_shape(tmp_path):
    dataset = collect(tmp_path / 'maps', '--missions', '1', '--maps-per-mission', '1', '--scenarios', 'middle_strip')
    assert collect_main(['--out', str(dataset.path), '--missions', '1', '--maps-per-mission', '2', '--seed', '3',
                         '--append', '--no-progress']) == 0
    assert len(MapDataset.open(dataset.path)) == 3
    collect_maps(synthetic_map_source(np.random.default_rng(0), 1, grid_size=32), tmp_path / 'small', progress=False)
    with pytest.raises(SystemExit):
        collect_main(['--out', str(tmp_path / 'small'), '--missions', '1', '--append', '--no-progress'])


# ---- interrupted and appended collections -------------------------------------------------------------------
SMALL = dict(maps_per_mission=2, scenarios=('strip', 'corner'), policies=('random', 'lawnmower'), seed=5, n_envs=2,
             commit_every=2, chunk_size=3, progress=False)   # 6 missions: batches [0, 4] [1, 5] [2] [3]


def crash_after(monkeypatch, n_batches):
    """Make the collection die (as a kill would) when it starts flying batch ``n_batches + 1``."""
    real, flown = map_collection._fly_batch, []

    def fly(missions, policy, batch, dtype):
        if len(flown) == n_batches:
            raise KeyboardInterrupt
        flown.append([plan.index for plan in batch])
        yield from real(missions, policy, batch, dtype)

    monkeypatch.setattr(map_collection, '_fly_batch', fly)
    return flown


def same_dataset(a, b):
    """Bit for bit: metadata and every committed chunk file."""
    a, b = pathlib.Path(a), pathlib.Path(b)
    assert json.loads((a / 'metadata.json').read_text()) == json.loads((b / 'metadata.json').read_text())
    chunks = json.loads((a / 'metadata.json').read_text())['chunks']
    return all((a / name).read_bytes() == (b / name).read_bytes() for name in chunks)


@pytest.fixture(scope='module')
def uninterrupted(tmp_path_factory):
    path = tmp_path_factory.mktemp('maps') / 'full'
    map_collection.collect_env_maps(path, load_mission(), 6, **SMALL)
    return path


def test_an_interrupted_collection_resumes_to_the_uninterrupted_dataset(tmp_path, monkeypatch, uninterrupted):
    with monkeypatch.context() as patch:
        crash_after(patch, 2)
        with pytest.raises(KeyboardInterrupt):
            map_collection.collect_env_maps(tmp_path / 'maps', load_mission(), 6, **SMALL)
    assert len(MapDataset.open(tmp_path / 'maps')) == 8          # batches [0, 4] and [1, 5] committed
    shutil.copytree(tmp_path / 'maps', tmp_path / 'legacy')
    flown = crash_after(monkeypatch, 99)
    dataset = map_collection.collect_env_maps(tmp_path / 'maps', load_mission(), 6, **SMALL)
    assert flown == [[2], [3]]                                   # only the missions not stored yet
    assert len(dataset) == 12 and same_dataset(tmp_path / 'maps', uninterrupted)

    # a dataset written before collections were recorded resumes from its info the same way
    metadata = json.loads((tmp_path / 'legacy' / 'metadata.json').read_text())
    del metadata['info']['collections'], metadata['info']['n_envs']
    (tmp_path / 'legacy' / 'metadata.json').write_text(json.dumps(metadata))
    resumed = map_collection.collect_env_maps(tmp_path / 'legacy', load_mission(), 6, **SMALL)
    np.testing.assert_array_equal(resumed.read(range(12)), MapDataset.open(uninterrupted).read(range(12)))
    assert resumed.labels == MapDataset.open(uninterrupted).labels


def test_a_resume_inside_a_mission_and_through_the_cli(tmp_path, monkeypatch, uninterrupted, capsys):
    shutil.copytree(uninterrupted, tmp_path / 'maps')       # as if committed mid-mission: 3 of batch [0, 4]'s 4
    metadata = json.loads((tmp_path / 'maps' / 'metadata.json').read_text())
    metadata.update(count=3, labels=metadata['labels'][:3], chunks=metadata['chunks'][:1])
    (tmp_path / 'maps' / 'metadata.json').write_text(json.dumps(metadata))
    for name in os.listdir(tmp_path / 'maps'):
        if name.startswith('chunk-') and name != 'chunk-00000.npy':
            os.remove(tmp_path / 'maps' / name)
    common = ['--out', str(tmp_path / 'maps'), '--missions', '6', '--maps-per-mission', '2', '--scenarios', 'strip',
              'corner', '--policies', 'random', 'lawnmower', '--n-envs', '2', '--no-progress']
    with pytest.raises(SystemExit) as exit_info:                  # other arguments than the interrupted run's
        collect_main([*common, '--seed', '6', '--append'])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert 'interrupted collection (3 of 12 map sets stored)' in err and '--seed: 6 asked, 5 recorded' in err
    assert len(MapDataset.open(tmp_path / 'maps')) == 3          # refused before anything was flown or stored
    with pytest.raises(SystemExit) as exit_info:                  # no --append: refused, pointing to it
        collect_main([*common, '--seed', '5'])
    assert exit_info.value.code == 2 and 'complete an interrupted collection' in capsys.readouterr().err
    assert collect_main([*common, '--seed', '5', '--append']) == 0
    assert same_dataset(tmp_path / 'maps', uninterrupted)


def test_append_with_the_same_arguments_continues_the_missions(tmp_path, uninterrupted):
    shutil.copytree(uninterrupted, tmp_path / 'maps')
    dataset = map_collection.collect_env_maps(tmp_path / 'maps', load_mission(), 2, **SMALL)
    assert len(dataset) == 16
    records = map_collection.dataset_collections(dataset.metadata)
    assert [(r['first_map'], r['first_mission'], r['n_missions']) for r in records] == [(0, 0, 6), (12, 6, 2)]
    maps = dataset.read(range(16))
    assert not any(np.array_equal(new, old) for new in maps[12:] for old in maps[:12])   # no mission twice
    # missions 6 and 7 of the seeded plan, as one longer collection flies them (n_envs 1: in index order)
    longer = map_collection.collect_env_maps(tmp_path / 'longer', load_mission(), 8, **{**SMALL, 'n_envs': 1})
    np.testing.assert_array_equal(maps[12:], longer.read(range(12, 16)))


def test_experiments_reuse_only_their_own_complete_collection(tmp_path, monkeypatch, uninterrupted):
    """experiments' encoder maps (5 missions x 4 map sets, committed every 16): a crash's partial dataset is
    completed, a complete one of the same arguments reused as it is, any other refused, never fitted on."""
    from uav_ipp_train.learning.experiments import scenario_maps
    base = load_mission()
    with monkeypatch.context() as patch:
        crash_after(patch, 3)                                    # batches [0, 4] [1] [2] flown, [3] not
        with pytest.raises(KeyboardInterrupt):
            scenario_maps(tmp_path / 'crashed', base, 'strip', 5, seed=3, progress=False)
    assert len(MapDataset.open(tmp_path / 'crashed')) == 16
    resumed = scenario_maps(tmp_path / 'crashed', base, 'strip', 5, seed=3, progress=False)
    straight = scenario_maps(tmp_path / 'straight', base, 'strip', 5, seed=3, progress=False)
    assert len(resumed) == len(straight) == 20 and same_dataset(tmp_path / 'crashed', tmp_path / 'straight')
    flown = crash_after(monkeypatch, 0)                          # complete and the same: reused, nothing flown
    assert len(scenario_maps(tmp_path / 'straight', base, 'strip', 5, seed=3, progress=False)) == 20 and not flown
    for scenario, missions, seed in (('strip', 6, 3), ('strip', 5, 4), ('corner', 5, 3)):
        with pytest.raises(ValueError, match='another map collection'):
            scenario_maps(tmp_path / 'straight', base, scenario, missions, seed=seed, progress=False)
    with pytest.raises(ValueError, match='another map collection'):   # collect_maps' dataset of other arguments
        scenario_maps(uninterrupted, base, 'strip', 6, seed=5, progress=False)


# ---- fitting on collected maps -------------------------------------------------------------------------------
def test_fit_encoder_on_collected_maps_gives_an_artifact_the_actor_can_load(tmp_path, tiny_dataset):
    common = ['--dataset', str(tiny_dataset.path), '--downsample-size', '16', '--no-progress']
    assert fit_main(['--kind', 'pca', '--out', str(tmp_path / 'pca.npz'), '--components', '4', *common]) == 0
    assert fit_main(['--kind', 'ae', '--out', str(tmp_path / 'ae.npz'), '--epochs', '2', '--batch-size', '4',
                     *common]) == 0
    pca = load_map_encoder(tmp_path / 'pca.npz', GRID, expected_kind='pca')
    ae = load_map_encoder(tmp_path / 'ae.npz', GRID, expected_kind='ae')
    assert pca.fit_info['channels'] == list(MAP_CHANNELS)
    assert pca.fit_info['dataset']['scenario_counts'] == {'strip': 3, 'corner': 3}
    one_decision = tiny_dataset.read([0])[0]
    assert pca.encode(one_decision).shape == (4, 2, 2) and ae.encode(one_decision).shape == (64,)
    with pytest.raises(EncoderArtifactError, match='takes maps of shape'):
        load_map_encoder(tmp_path / 'pca.npz', 101)
    with pytest.raises(EncoderArtifactError, match="'pca' encoder, expected 'ae'"):
        load_map_encoder(tmp_path / 'pca.npz', GRID, expected_kind='ae')


def test_map_encoder_loader_refuses_other_channels(tmp_path):
    maps = np.random.default_rng(0).random((6, 4, 32, 32), dtype=np.float32)
    dataset = collect_maps([(maps, 'strip')], tmp_path / 'maps', progress=False,
                           info={'channels': ['a', 'b', 'c', 'd']})
    assert fit_main(['--kind', 'none', '--dataset', str(dataset.path), '--out', str(tmp_path / 'none.npz'),
                     '--no-progress']) == 0
    with pytest.raises(EncoderArtifactError, match='fitted on channels'):
        load_map_encoder(tmp_path / 'none.npz', 32)


def test_fit_encoder_cli_reports_unusable_datasets(tmp_path, tiny_dataset, capsys):
    with pytest.raises(SystemExit) as exit_info:
        fit_main(['--kind', 'pca', '--dataset', str(tmp_path / 'missing'), '--out', str(tmp_path / 'x.npz')])
    assert exit_info.value.code == 2 and 'fit_encoder: error:' in capsys.readouterr().err
    with pytest.raises(SystemExit):  # 121 components from 6 maps
        fit_main(['--kind', 'pca', '--dataset', str(tiny_dataset.path), '--out', str(tmp_path / 'x.npz'),
                  '--no-progress'])
    assert '121 components need at least 121 fit maps' in capsys.readouterr().err
    assert not (tmp_path / 'x.npz').exists()


def test_installed_console_scripts_collect_and_fit(tmp_path):
    lib = pathlib.Path(get_package_prefix('uav_ipp_train')) / 'lib' / 'uav_ipp_train'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    subprocess.run([str(lib / 'collect_maps'), '--out', str(tmp_path / 'maps'), '--missions', '1',
                    '--maps-per-mission', '2', '--no-progress'], env=env, check=True, timeout=120)
    result = subprocess.run([str(lib / 'fit_encoder'), '--kind', 'none', '--dataset', str(tmp_path / 'maps'),
                             '--out', str(tmp_path / 'none.npz'), '--no-progress'],
                            env=env, check=True, timeout=120, capture_output=True, text=True)
    assert json.loads(result.stdout)['input_shape'] == [4, GRID, GRID]
    assert load_map_encoder(tmp_path / 'none.npz', GRID).output_shape == (4, 11, 11)


# ---- adaptive selection on env maps --------------------------------------------------------------------------
def test_selection_on_env_maps_orders_strip_below_fine_random_field(tmp_path, capsys):
    """A strip is simpler than a random field of 2 m clusters; every measure and the CLI's ranking agree."""
    scenario_args = ['--scenarios', 'strip', 'random_field', '--cluster-radius', '2', '--maps-per-mission', '4']
    fit_set = collect(tmp_path / 'fit', '--missions', '10', '--seed', '0', *scenario_args)
    heldout = collect(tmp_path / 'heldout', '--missions', '10', '--seed', '1', *scenario_args)
    assert heldout.scenario_counts() == {'strip': 20, 'random_field': 20}
    out = tmp_path / 'choice.json'
    assert select_main(['--dataset', str(fit_set.path), '--heldout', str(heldout.path), '--components', '16',
                        '--out', str(out)]) == 0
    result = json.loads(out.read_text())
    assert result['complexity_order'] == ['strip', 'random_field']
    assert result['complexity_order_by_unexplained_variance'] == ['strip', 'random_field']
    strip, field = (result['scenarios'][label] for label in ('strip', 'random_field'))
    # boundary density separates them on each held-out half; explained variance is only compared on the
    # whole held-out set above (with 5 missions per half its estimate is too noisy to order them)
    for half in ('selection', 'validation'):
        assert strip[half]['boundary_density'] < field[half]['boundary_density']
        # what the 11 x 11 summary loses of the probability map
        assert strip[half]['heldout_mse_per_channel']['none'][0] < field[half]['heldout_mse_per_channel']['none'][0]
    for entry in (strip, field):
        assert entry['choice'] in ('none', 'pca', 'ae') and entry['reason']
        # 5 missions of 4 maps each: missions 1, 3, 5 measure, missions 2, 4 validate
        assert entry['selection']['n_heldout_maps'] == 12 and entry['validation']['n_heldout_maps'] == 8
        assert isinstance(entry['validated'], bool)
    assert 'complexity order (boundary density): strip < random_field' in capsys.readouterr().out


def test_scenario_halves_alternate_whole_missions():
    labels = ['a', 'a', 'b', 'b', 'a', 'a', 'b', 'b', 'a', 'a', 'c', 'c']  # 2 maps per mission
    halves = scenario_halves(labels, block=2)
    assert [h.tolist() for h in halves['a']] == [[0, 1, 8, 9], [4, 5]]
    assert [h.tolist() for h in halves['b']] == [[2, 3], [6, 7]]
    assert 'c' not in halves  # one mission cannot be both measured and validated
    assert [h.tolist() for h in scenario_halves(labels)['c']] == [[10], [11]]
