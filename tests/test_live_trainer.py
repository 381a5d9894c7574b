"""The live trainer (uav_ipp_train.learning.trainer_node) attached to a running graph: it rebuilds the episode of
each mission from the topics exactly as `collector --from-bag` does from the bag of the same mission, runs a
round of COMA updates per mission with the critic warm-started from the previous round, and exports a policy
that the agents, restarted on it, fly in the next mission."""
import json
import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from uav_ipp_agent.actor import ActorPolicy
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.bringup.launcher import default_mission_file, executable_path, prepare_mission
from uav_ipp_train.data.episode_dataset import EpisodeDataset

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from process_control import stop  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def fly(run_dir, mission_file, ros_env, *extra):
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir), '--mission',
               str(mission_file), '--planner', 'coma', '--observers', '1', '--domain-id', ros_env['ROS_DOMAIN_ID'],
               '--timeout', '120', '--no-report', *extra]
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=200)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def wait_for_rounds(path: pathlib.Path, rounds: int, trainer, timeout: float = 90.0) -> list:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file():
            history = json.loads(path.read_text())
            if len(history) >= rounds:
                return history
        assert trainer.poll() is None, f'the trainer ended:\n{trainer.log.read_text()}'
        time.sleep(0.5)
    raise AssertionError(f'no round {rounds} in {path}; trainer log:\n{trainer.log.read_text()}')


def start_trainer(tmp_path, ros_env, *args):
    """The trainer node as its own process; its output goes to tmp_path / trainer.log (`.log`)."""
    log = tmp_path / 'trainer.log'
    process = subprocess.Popen([str(executable_path('uav_ipp_train', 'trainer')), *map(str, args)], env=ros_env,
                               stdout=log.open('w'), stderr=subprocess.STDOUT, text=True)
    process.log = log
    return process


def stop_trainer(trainer) -> str:
    stop(trainer)
    return trainer.log.read_text()


def test_trainer_learns_from_the_live_graph_and_the_agents_fly_its_policy(tmp_path, ros_env):
    _, parameters = prepare_mission(default_mission_file(), ['n_agents=2', 'budget=3', 'seed=4'])
    mission_file = tmp_path / 'mission.yaml'
    mission_file.write_text(yaml.safe_dump(parameters))
    dataset, policy_out = tmp_path / 'live', tmp_path / 'live.pt'
    trainer = start_trainer(tmp_path, ros_env, '-o', dataset, '--policy-out', policy_out, '--mission', mission_file,
                            '--every', '1', '--updates', '2')
    try:
        # mission 1 on the shipped policy, recorded: the trainer's episode is the bag's episode
        fly(tmp_path / 'run1', mission_file, ros_env, '--record')
        first = wait_for_rounds(pathlib.Path(str(policy_out) + '.rounds.json'), 1, trainer)
        collected = tmp_path / 'from_bag'
        result = subprocess.run([str(executable_path('uav_ipp_train', 'collector')), '--from-bag',
                                 str(tmp_path / 'run1' / 'bag'), '--mission', str(mission_file), '-o', str(collected)],
                                env=ros_env, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        live, offline = list(EpisodeDataset(dataset)), list(EpisodeDataset(collected))
        assert len(live) == 1 and len(offline) == 1 and live[0].complete
        for name in ('actions', 'action_masks', 'actor_inputs', 'state', 'rewards'):
            np.testing.assert_array_equal(live[0][name], offline[0][name], err_msg=name)
        assert first[0]['episodes'] == 1 and first[0]['critic'].endswith('live.pt.critic.pt')
        exported = ActorPolicy.load(policy_out)
        shipped = ActorPolicy.load(DEFAULT_POLICY)
        assert exported.info['trainer']['init_policy'] == str(DEFAULT_POLICY)
        assert any(not np.array_equal(a.detach().numpy(), b.detach().numpy())
                   for a, b in zip(exported.network.parameters(), shipped.network.parameters()))
        # mission 2: the agents restart on the exported policy; the trainer's round 2 warm-starts its critic
        fly(tmp_path / 'run2', mission_file, ros_env, '--policy', str(policy_out))
        assert f'({policy_out})' in (tmp_path / 'run2' / 'logs' / 'uav0.log').read_text()
        second = wait_for_rounds(pathlib.Path(str(policy_out) + '.rounds.json'), 2, trainer)
        assert second[1]['episodes'] == 1
        again = ActorPolicy.load(policy_out)
        assert again.info['trainer']['round'] == 2 and again.info['trainer']['init_policy'] == str(policy_out)
        assert again.info['trainer']['init_critic'] == first[0]['critic']
        assert len(list(EpisodeDataset(dataset))) == 2
    finally:
        output = stop_trainer(trainer)
    assert '2 missions, 2 episode files, 2 rounds' in output, output


def test_trainer_learns_an_adr_policy_from_the_encoder_features_its_agents_saw(tmp_path, ros_env):
    """With a PCA policy the trainer rebuilds each step's encoder features with the policy's own encoder, stores
    them with the episode and learns from them; the export carries its encoder and loads."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'ros2_ws/src/uav_ipp_train/test'))
    from test_training_encoders import TINY, pca_artifact  # noqa: E402 - the tiny ADR recipe of the unit tests

    from uav_ipp_train.learning.training import Trainer
    encoder = pca_artifact(tmp_path / 'pca.npz')
    Trainer(TINY.replace(cycles=1, encoder='pca', encoder_path=str(encoder)), tmp_path / 'pretrain',
            tensorboard=False).train()
    initial = tmp_path / 'pretrain' / 'last_policy.pt'
    _, parameters = prepare_mission(default_mission_file(), ['n_agents=2', 'budget=2', 'seed=6'])
    mission_file = tmp_path / 'mission.yaml'
    mission_file.write_text(yaml.safe_dump(parameters))
    policy_out = tmp_path / 'adr.pt'
    trainer = start_trainer(tmp_path, ros_env, '-o', tmp_path / 'live', '--policy-out', policy_out, '--mission',
                            mission_file, '--init-policy', initial, '--updates', '1')
    try:
        fly(tmp_path / 'run', mission_file, ros_env, '--policy', str(initial))
        wait_for_rounds(pathlib.Path(str(policy_out) + '.rounds.json'), 1, trainer)
    finally:
        stop_trainer(trainer)
    (episode,) = list(EpisodeDataset(tmp_path / 'live'))
    assert episode['map_features'].shape == (2, 2, 4, 11, 11) and np.isfinite(episode['map_features']).all()
    exported = ActorPolicy.load(policy_out)
    assert exported.uses_map_channels and exported.spec.encoder_kind == 'pca'
