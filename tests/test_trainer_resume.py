"""The live trainer never loses what it learned (trainer_node's module doc: Crash safety, Restart): a restart with
the same --policy-out resumes the export there (actor, critic, rounds, history), a --policy-out it must not
overwrite is refused before it joins a graph, and a crash at any rename of a round's export leaves the previous
round's policy/critic pair or the new one. Rounds are run through the node's own `train_round` with the learner
replaced by a seeded perturbation (no graph, no episodes needed)."""
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import ActorPolicy
from uav_ipp_agent.atomic_files import file_sha256
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.bringup.launcher import default_mission_file, executable_path
from uav_ipp_train.learning import trainer_node
from uav_ipp_train.learning.critic import CriticNetwork
from uav_ipp_train.learning.offline import load_critic
from uav_ipp_train.learning.trainer_node import (
    TrainerNode,
    TrainerStateError,
    build_parser,
    critic_file,
    load_trainer_state,
    rounds_file,
)

sys.path.insert(0, str(pathlib.Path(__file__).parent / 'ros_processes'))
from process_control import stop  # noqa: E402

N_AGENTS = 2


def parse(policy_out, *extra):
    return build_parser().parse_args(['--policy-out', str(policy_out), *map(str, extra)])


def weights(module) -> np.ndarray:
    return np.concatenate([p.detach().numpy().ravel() for p in module.parameters()])


class Logger:
    def info(self, _):
        pass

    warning = error = info


def run_round(args, state, monkeypatch, seed):
    """One round of TrainerNode.train_round from `state`; returns (the node's view after it, actor, critic)."""
    torch.manual_seed(seed)
    actor = ActorPolicy.load(state.source).network
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    critic = CriticNetwork(N_AGENTS, actor.spec.n_actions, actor.spec.grid_shape)
    result = SimpleNamespace(learner=SimpleNamespace(actor=actor, critic=critic), n_agents=N_AGENTS, episodes=1,
                             stats=[{'actor_loss': 0.1 * seed, 'critic_loss': 1.0 + seed}])
    node = SimpleNamespace(args=args, policy=state.policy, policy_source=state.source, critic_path=state.critic_path,
                           origin=state.origin, rounds=state.rounds, history=state.history, fresh=['episode'],
                           get_logger=Logger)
    with monkeypatch.context() as patch:
        patch.setattr(trainer_node, 'offline_updates', lambda *a, **k: result)
        TrainerNode.train_round(node)
    return node, actor, critic


def test_a_restarted_trainer_resumes_its_export(tmp_path, monkeypatch):
    out = tmp_path / 'live.pt'
    args = parse(out)
    fresh = load_trainer_state(args)
    assert not fresh.resumed and fresh.source == str(DEFAULT_POLICY) and fresh.critic_path is None
    _, actor1, critic1 = run_round(args, fresh, monkeypatch, 1)

    resumed = load_trainer_state(args)                      # the restart
    assert resumed.resumed and resumed.rounds == 1 and resumed.source == str(out)
    np.testing.assert_array_equal(weights(resumed.policy.network), weights(actor1))
    assert resumed.critic_path == str(critic_file(out))
    np.testing.assert_array_equal(weights(load_critic(resumed.critic_path, N_AGENTS, 6, (11, 11))), weights(critic1))
    assert resumed.history == json.loads(rounds_file(out).read_text()) and len(resumed.history) == 1

    node, actor2, _ = run_round(args, resumed, monkeypatch, 2)  # its first round is round 2, warm from round 1
    again = ActorPolicy.load(out)
    assert again.info['trainer']['round'] == 2 and again.info['trainer']['init_policy'] == str(out)
    assert again.info['trainer']['init_critic'] == str(critic_file(out))
    assert again.info['trainer']['origin']['policy'] == os.path.abspath(DEFAULT_POLICY)
    assert [e['round'] for e in json.loads(rounds_file(out).read_text())] == [1, 2]
    # the same command line again (explicit --init-policy, the one it started from) resumes too
    assert load_trainer_state(parse(out, '--init-policy', DEFAULT_POLICY)).rounds == 2


@pytest.mark.parametrize('crash_at', [1, 2, 3, 4, 5])
def test_a_crash_during_a_rounds_export_leaves_a_pair_that_resumes(tmp_path, monkeypatch, crash_on_replace, crash_at):
    out = tmp_path / 'live.pt'
    args = parse(out)
    _, actor1, critic1 = run_round(args, load_trainer_state(args), monkeypatch, 1)
    state = load_trainer_state(args)
    crash_on_replace(crash_at)
    with pytest.raises(OSError, match='simulated crash'):
        run_round(args, state, monkeypatch, 2)
    monkeypatch.undo()   # disarmed; run_round patches what it needs again
    # renames: the critic's staging file, its pending file, the policy (the commit), the critic, rounds.json
    after = load_trainer_state(args)
    committed = crash_at >= 4
    assert after.rounds == (2 if committed else 1)
    record = after.policy.info['trainer']
    assert file_sha256(after.critic_path) == record['critic_sha256']      # the export's own critic, whole
    if not committed:
        np.testing.assert_array_equal(weights(after.policy.network), weights(actor1))
        np.testing.assert_array_equal(weights(load_critic(after.critic_path, N_AGENTS, 6, (11, 11))), weights(critic1))
    assert [e['round'] for e in after.history] == list(range(1, after.rounds + 1))   # a lost entry is rebuilt
    assert after.history[-1]['critic_loss'] == 1.0 + after.rounds
    run_round(args, after, monkeypatch, 3)                                  # and training goes on from there
    assert ActorPolicy.load(out).info['trainer']['round'] == after.rounds + 1


def test_what_a_fresh_start_would_overwrite_is_refused(tmp_path, monkeypatch):
    foreign = tmp_path / 'offline.pt'                      # a policy the trainer did not export
    shutil.copy(DEFAULT_POLICY, foreign)
    with pytest.raises(TrainerStateError, match='not a trainer export'):
        load_trainer_state(parse(foreign))
    orphan = tmp_path / 'gone.pt'
    critic_file(orphan).write_bytes(b'a critic')
    with pytest.raises(TrainerStateError, match='without the policy'):
        load_trainer_state(parse(orphan))

    out = tmp_path / 'live.pt'
    run_round(parse(out), load_trainer_state(parse(out)), monkeypatch, 1)
    with pytest.raises(TrainerStateError, match='started from policy'):
        load_trainer_state(parse(out, '--init-policy', foreign))
    with pytest.raises(TrainerStateError, match='started from critic'):
        load_trainer_state(parse(out, '--init-critic', tmp_path / 'other.critic.pt'))
    critic_file(out).write_bytes(b'someone else\'s critic')
    with pytest.raises(TrainerStateError, match='not the one round 1 exported'):
        load_trainer_state(parse(out))


def start_trainer(tmp_path, ros_env, policy_out):
    log = tmp_path / 'trainer.log'
    process = subprocess.Popen([str(executable_path('uav_ipp_train', 'trainer')), '-o', str(tmp_path / 'live'),
                                '--policy-out', str(policy_out), '--mission', str(default_mission_file())],
                               env=ros_env, stdout=log.open('w'), stderr=subprocess.STDOUT, text=True)
    return process, log


@pytest.mark.ros
def test_the_trainer_process_refuses_a_policy_it_would_overwrite_before_joining_a_graph(tmp_path, ros_env):
    foreign = tmp_path / 'offline.pt'
    shutil.copy(DEFAULT_POLICY, foreign)
    before = foreign.read_bytes()
    process, log = start_trainer(tmp_path, ros_env, foreign)
    try:
        assert process.wait(timeout=60) == 2, log.read_text()
    finally:
        stop(process)
    assert 'not a trainer export' in log.read_text() and foreign.read_bytes() == before


@pytest.mark.ros
def test_the_trainer_process_resumes_an_export_it_finds(tmp_path, ros_env, monkeypatch):
    out = tmp_path / 'live.pt'
    run_round(parse(out), load_trainer_state(parse(out)), monkeypatch, 1)
    files = {p: p.read_bytes() for p in (out, critic_file(out), rounds_file(out))}
    process, log = start_trainer(tmp_path, ros_env, out)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and 'resuming' not in log.read_text() and process.poll() is None:
            time.sleep(0.2)
        assert f'resuming {out} after round 1' in log.read_text(), log.read_text()
    finally:
        stop(process)
    assert all(p.read_bytes() == data for p, data in files.items())
