"""Collector: Transition messages from a real publisher process become episode files, written atomically;
the reader returns them as the offline learner needs them; bad transitions and corrupt files are
reported and skipped, never fatal; a bag of the same topic yields the same episodes."""
import json
import logging
import pathlib
import shutil
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix

from uav_ipp_agent.features import ACTOR_PLANES
from uav_ipp_train.data.episode_dataset import (
    EpisodeAssembler,
    EpisodeDataset,
    episode_batch_arrays,
    episodes_from_bag,
    read_episode,
    write_episode,
)

P = len(ACTOR_PLANES)  # actor planes per UAV

HELPERS = pathlib.Path(__file__).parent / 'ros_processes'
BIN = pathlib.Path(get_package_prefix('uav_ipp_train')) / 'lib' / 'uav_ipp_train'
COMPARED = ('actions', 'action_masks', 'policy_probs', 'actor_inputs', 'state', 'rewards', 'terminated')


def start(command, env, log: pathlib.Path):
    return subprocess.Popen([str(c) for c in command], env=env, stdout=log.open('w'), stderr=subprocess.STDOUT)


def wait_for_text(path: pathlib.Path, text: str, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f'{path.name} never said {text!r}:\n{path.read_text()}')


def same_episodes(a, b):
    assert [e.meta['episode_id'] for e in a] == [e.meta['episode_id'] for e in b]
    for x, y in zip(a, b):
        for name in COMPARED:
            assert np.array_equal(x[name], y[name]), name


@pytest.mark.ros
def test_collector_writes_episodes_atomically_and_the_reader_returns_them(tmp_path, ros_env):
    stopped, killed, bag = tmp_path / 'stopped', tmp_path / 'killed', tmp_path / 'bag'
    expected_path = tmp_path / 'expected.npz'
    logs = {name: tmp_path / f'{name}.log' for name in ('stopped', 'killed', 'record', 'publisher')}
    processes = {}
    try:
        processes['stopped'] = start([BIN / 'collector', '-o', stopped], ros_env, logs['stopped'])
        processes['killed'] = start([BIN / 'collector', '-o', killed], ros_env, logs['killed'])
        processes['record'] = start([BIN / 'record', '-o', bag, '/train/transitions', '/mission/state'], ros_env,
                                    logs['record'])
        processes['publisher'] = start([sys.executable, HELPERS / 'publish_transitions.py', expected_path, 3, 40],
                                       ros_env, logs['publisher'])
        wait_for_text(logs['publisher'], 'published', 90)
        wait_for_text(logs['killed'], 'episode 1: 5 steps, complete', 20)
        wait_for_text(logs['stopped'], 'episode 1: 5 steps, complete', 20)
        time.sleep(0.5)  # episode 2's two transitions
        processes['killed'].kill()  # crash with episode 2 open
        for name in ('stopped', 'record', 'publisher'):
            processes[name].send_signal(signal.SIGINT)
        for name, process in processes.items():
            process.wait(timeout=30)
        assert processes['stopped'].returncode == 0 and processes['record'].returncode == 0
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    stopped_log = logs['stopped'].read_text()
    assert '3 episode files, 12 transitions accepted, 1 duplicates, 3 rejected' in stopped_log, stopped_log
    for reason in ('non-finite actor_inputs / state', 'wrong number of actions', 'masked action taken'):
        assert reason in stopped_log

    expected = np.load(expected_path)
    episodes = EpisodeDataset(stopped).episodes()
    assert [e.meta['episode_id'] for e in episodes] == [0, 1]
    for k, episode in enumerate(episodes):
        assert episode.complete and episode.length == 5 and episode.meta['seed'] == 10
        for name in COMPARED:
            assert np.array_equal(episode[name], expected[f'ep{k}_{name}'].astype(episode[name].dtype)), name
        assert episode['steps'].tolist() == list(range(5)) and episode.dones.tolist() == [False] * 4 + [True]
    everything = EpisodeDataset(stopped, include_incomplete=True).episodes()
    assert len(everything) == 3 and not everything[2].complete and everything[2].length == 2
    assert everything[2].meta['reason'] == 'collector stopped'

    # the killed collector lost only the open episode, and left no partial file behind
    assert sorted(p.suffix for p in killed.iterdir()) == ['.json', '.npz', '.npz']
    same_episodes(EpisodeDataset(killed).episodes(), episodes)
    assert not [p for p in list(stopped.iterdir()) + list(killed.iterdir()) if p.name.endswith('.tmp')]

    # the same function assembles the episodes of a recorded bag
    from_bag, assembler = episodes_from_bag(bag)
    same_episodes(from_bag, episodes)
    assert assembler.rejected_total == 3 and assembler.duplicates == 1

    from uav_ipp_train.learning.coma import EpisodeBatch
    batch = EpisodeBatch(**episode_batch_arrays(episodes))
    assert batch.planes.shape == (2, 5, 4, P, 11, 11) and batch.states.shape == (2, 5, 5, 11, 11)
    assert batch.n_samples == 2 * 5 * 4


def synthetic_transition(episode_id, step, n=2, a=3, terminated=False, reward=0.5, state_shape=(2, 3, 3),
                         probs=True):
    masks = np.ones((n, a), np.uint8)
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=step, nanosec=0)), episode_id=episode_id, step=step,
        n_agents=n, n_actions=a, actions=[step % a] * n, action_masks=masks.ravel().tolist(),
        policy_probs=(np.full(n * a, 1 / a, np.float32) if probs else []),
        actor_inputs=np.full(n * 4, step, np.float32),
        actor_input_shape=[4], state=np.zeros(int(np.prod(state_shape)), np.float32), state_shape=list(state_shape),
        reward=reward, remaining_budget=[5 - step] * n, terminated=terminated, truncated=False)


def test_assembler_rejects_bad_transitions_and_flags_incomplete_episodes():
    assembler = EpisodeAssembler(run='unit')
    assert assembler.add(synthetic_transition(0, 0)) == []
    assert assembler.add(synthetic_transition(0, 1, reward=float('nan'))) == []
    assert assembler.add(synthetic_transition(0, 1, state_shape=(3, 3, 3))) == []   # shape changed
    assert assembler.add(synthetic_transition(0, 0)) == []                            # duplicate step
    assert assembler.add(synthetic_transition(0, 2)) == []                            # step 1 missing
    [gappy] = assembler.add(synthetic_transition(0, 3, terminated=True))
    assert not gappy.complete and 'missing' in gappy.meta['reason'] and gappy['steps'].tolist() == [0, 2, 3]
    assert assembler.add(synthetic_transition(0, 4)) == []                            # episode 0 is over
    assert assembler.rejected == {'non-finite reward': 1, 'state shape changed within an episode': 1,
                                  'transition of a finished episode': 1}
    assert assembler.duplicates == 1

    assembler.add(synthetic_transition(1, 0, probs=False))
    [superseded] = assembler.add(synthetic_transition(2, 0))
    assert superseded.meta['reason'] == 'superseded by episode 2' and not superseded.meta['has_policy_probs']
    assert np.isnan(superseded['policy_probs']).all()
    [done] = assembler.add(synthetic_transition(2, 1, terminated=True))
    assert done.complete and done.length == 2 and done['actor_inputs'].shape == (2, 2, 4)
    strict = EpisodeAssembler(run='strict', keep_incomplete=False)
    strict.add(synthetic_transition(0, 0))
    assert strict.close() == []


def test_corrupt_episode_files_are_reported_and_skipped(tmp_path, caplog):
    assembler = EpisodeAssembler(run='unit')
    good = []
    for episode_id in range(2):
        assembler.add(synthetic_transition(episode_id, 0))
        good += assembler.add(synthetic_transition(episode_id, 1, terminated=True))
    paths = [write_episode(tmp_path, episode) for episode in good]
    assert [read_episode(p).meta['episode_id'] for p in paths] == [0, 1]
    (tmp_path / 'garbage.npz').write_bytes(b'not a zip file at all')
    (tmp_path / 'truncated.npz').write_bytes(paths[0].read_bytes()[:200])
    np.savez(tmp_path / 'missing_arrays.npz', actions=np.zeros((2, 2), np.uint8))
    arrays = {name: good[0][name] for name in good[0].arrays}
    np.savez(tmp_path / 'wrong_shape.npz', meta=np.array(json.dumps(good[0].meta)),
             **dict(arrays, rewards=np.zeros(7, np.float32)))
    np.savez(tmp_path / 'other_format.npz', meta=np.array(json.dumps(dict(good[0].meta, format_version=99))), **arrays)
    shutil.copy(paths[1], tmp_path / 'zz_copy_of_episode_1.npz')

    dataset = EpisodeDataset(tmp_path)
    with caplog.at_level(logging.WARNING):
        episodes = dataset.episodes()
    assert [e.meta['episode_id'] for e in episodes] == [0, 1, 1]
    reasons = dict((pathlib.Path(p).name, r) for p, r in dataset.skipped)
    assert sorted(reasons) == ['garbage.npz', 'missing_arrays.npz', 'other_format.npz', 'truncated.npz',
                               'wrong_shape.npz']
    assert 'unreadable' in reasons['garbage.npz'] and 'unreadable' in reasons['truncated.npz']
    assert 'missing arrays' in reasons['missing_arrays.npz'] and 'rewards has shape' in reasons['wrong_shape.npz']
    assert 'v99' in reasons['other_format.npz']
    assert sum('skipping episode file' in r.message for r in caplog.records) == 5
    with pytest.raises(ValueError, match='different lengths'):
        episode_batch_arrays([good[0], SimpleNamespace(length=3)])


@pytest.mark.ros
def test_a_recorded_graph_mission_becomes_an_episode_and_a_report(tmp_path, ros_env):
    """The real graph (mission launcher: sim, relay, 4 agents) with `record`; then, from the bag alone,
    the episode the collector rebuilds equals what the agents decided on board and what the in-process
    env computes for the same actions, and `analyze` gives the sim's global map."""
    from uav_ipp_agent.mission import load_mission
    from uav_ipp_sim.batched_world import BatchedMissions
    from uav_ipp_sim.metrics import mission_metrics

    run = tmp_path / 'run'
    launcher = subprocess.run([sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run),
                               '--domain-id', ros_env['ROS_DOMAIN_ID'], '--record', '--set', 'budget=3',
                               '--planner', 'greedy',
                               '--timeout', '90', '--no-report'],
                              env=ros_env, capture_output=True, text=True, timeout=150)
    assert launcher.returncode == 0, launcher.stdout + launcher.stderr
    assert (run / 'bag' / 'metadata.yaml').is_file()
    dataset = tmp_path / 'dataset'
    result = subprocess.run([str(BIN / 'collector'), '--from-bag', str(run / 'bag'), '-o', str(dataset)],
                            env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    [episode] = EpisodeDataset(dataset).episodes()
    config = load_mission(run / 'mission.yaml')
    assert episode.complete and episode.length == config.budget == 3 and episode.meta['source'] == 'graph_bag'
    assert not episode.meta['has_policy_probs'] and episode.dones.tolist() == [False, False, True]

    with np.load(run / 'mission_record.npz') as sim:
        assert np.array_equal(episode['rewards'], sim['rewards'].astype(np.float32))
        sim_global, truth, interest, seen = sim['global_logodds'], sim['truth'], sim['interest'], sim['seen']
        positions = sim['positions']
        sim_roi_entropy = sim['interest_entropy'] / interest.astype(np.float64).sum()
    for uav in range(config.n_agents):
        with np.load(run / 'agents' / f'uav{uav}.npz') as on_board:
            assert np.array_equal(episode['actor_inputs'][:, uav], on_board['observations'])
            assert np.array_equal(episode['action_masks'][:, uav], on_board['action_masks'])
            assert np.array_equal(episode['actions'][:, uav], on_board['actions'])
    missions = BatchedMissions(config, 1)
    missions.reset([config.seed])
    for t in range(config.budget):
        assert np.array_equal(episode['actor_inputs'][t], missions.actor_observations()[0])
        assert np.array_equal(episode['state'][t], missions.critic_state()[0])
        assert np.array_equal(episode['action_masks'][t], missions.action_masks()[0])
        assert missions.step(episode['actions'][t][None].astype(np.int64)).rewards[0] == episode['rewards'][t]

    out = tmp_path / 'analysis'
    result = subprocess.run([str(BIN / 'analyze'), str(run / 'bag'), '-o', str(out)], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / 'metrics.json').read_text())
    assert report['fused_map_source'] == 'comms_patches' and report['interest_source'] == '/ground_truth/interest'
    assert report['patches']['fused'] == config.n_agents * (config.budget + 1) and report['patches']['rejected'] == 0
    assert report['mission']['seed'] == config.seed and report['mission']['last_step'] == config.budget
    # the sim's per-step ROI entropy (its kernels' table entropy: within 1e-3 of the exact one)
    assert np.allclose(report['curves']['roi_entropy'], sim_roi_entropy, atol=1e-3)
    png = (out / 'report.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 20_000
    with np.load(out / 'maps.npz') as maps:
        assert np.abs(maps['fused_logodds'] - sim_global).max() < 1e-5
    expected = mission_metrics(sim_global, truth, interest, seen)
    for name in ('roi_entropy', 'rmse', 'covered_area'):
        assert report['final'][name] == pytest.approx(expected[name], abs=1e-6), name
    assert report['final']['f1'] == pytest.approx(expected['f1'], abs=2e-3)  # cells at exactly p = 0.5 +- 1 ulp
    assert report['curves']['step'] == list(range(config.budget + 1))
    for uav in range(config.n_agents):
        assert np.allclose(report['agents'][f'uav{uav}']['path'], positions[:, uav])
