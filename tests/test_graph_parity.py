"""Parity: the ROS graph (sim_node + comms_relay + one agent_node process per UAV, real DDS on loopback)
and the in-process BatchedMissions give the same mission for the same seed, planner and a loss-free
radio: same trajectories and executed actions, bit-identical final belief maps of every UAV and of the
fused global map, the same actor observations and rewards."""
import json
import subprocess
import sys

import numpy as np
import pytest

from uav_ipp_agent.mission import load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.team_policies import make_team_policy
from uav_ipp_train.bringup.launcher import default_mission_file, prepare_mission

SEED = 3  # the UAVs start within radio range: the parity covers fusing teammates' patches


def run_graph(tmp_path, ros_env, planner, overrides, extra=()):
    run_dir = tmp_path / 'run'
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir),
               '--planner', planner,
               '--domain-id', ros_env['ROS_DOMAIN_ID'], '--timeout', '90', *extra]
    for item in overrides:
        command += ['--set', item]
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=150)
    logs = '\n'.join(f'--- {p.name}\n{p.read_text()}' for p in sorted((run_dir / 'logs').glob('*.log')))
    assert result.returncode == 0, f'{result.stdout}\n{result.stderr}\n{logs}'
    return run_dir


def run_in_process(config, planner, policy_path=''):
    """The same mission in process, flown by the evaluation's team policy: every UAV decides with the
    decider its agent node builds (onboard.make_decider), all at once, from what it knows."""
    missions = BatchedMissions(config, n_envs=1)
    missions.reset([config.seed])
    policy = make_team_policy(planner, config, policy_path)
    policy.reset(missions, np.arange(1))
    out = {'nodes': [missions.nodes[0].copy()], 'executed': [], 'chosen': [], 'masks': [], 'observations': [],
           'rewards': [], 'probabilities': []}
    for _ in range(config.budget):
        masks, observations = missions.action_masks()[0], missions.actor_observations()[0]
        chosen = policy(missions)
        result = missions.step(chosen)
        out['nodes'].append(missions.nodes[0].copy())
        out['executed'].append(result.executed_actions[0])
        out['chosen'].append(chosen[0])
        out['masks'].append(masks)
        out['observations'].append(observations)
        out['rewards'].append(float(result.rewards[0]))
        out['probabilities'].append(policy.last_probabilities[0])
    return missions, {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture
def untrained_policy(tmp_path):
    """A real actor artifact with seeded random weights (planner:=coma through the real loading path); a
    lookahead actor, like the shipped one, whose decisions the move gains sway (so they must match too)."""
    import torch

    from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, save_policy
    torch.manual_seed(0)
    network = ActorNetwork(ActorInputSpec(lookahead=True))
    with torch.no_grad():
        network.lookahead_scale.fill_(2.0)
    return str(save_policy(tmp_path / 'policy.pt', network))


def untrained_adr_policy(tmp_path, kind: str) -> str:
    """An ADR actor artifact: a seeded `kind` encoder (PCA with a random orthonormal basis, or an untrained
    autoencoder) saved as a real encoder artifact, and a seeded lookahead actor reading its features."""
    import torch

    from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, save_policy
    from uav_ipp_agent.encoders import AutoEncoderMapEncoder, ConvAutoEncoder, PCAEncoder, map_encoder_input_shape
    from uav_ipp_agent.mission import MissionConfig
    shape = map_encoder_input_shape(MissionConfig().grid_size)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    if kind == 'pca':
        basis = np.linalg.qr(rng.normal(size=(32 * 32, 121)))[0].T.astype(np.float32)
        encoder = PCAEncoder(shape, np.stack([basis] * shape[0]), np.full((shape[0], 32 * 32), 0.3, np.float32), 32)
    else:
        encoder = AutoEncoderMapEncoder('ae', shape, ConvAutoEncoder(shape[0], 32))
    encoder_path = encoder.save(tmp_path / f'{kind}.npz')
    network = ActorNetwork(ActorInputSpec.for_encoder(encoder, lookahead=True))
    return str(save_policy(tmp_path / f'{kind}_policy.pt', network, encoder_path))


# The actor runs with fewer UAVs and steps: every agent process imports torch.
@pytest.mark.parametrize('planner, n_agents, budget', [('greedy', 3, 4), ('coma', 2, 3), ('coma-pca', 2, 2),
                                                       ('coma-ae', 2, 2)])
def test_graph_and_in_process_env_fly_the_same_mission(tmp_path, ros_env, planner, n_agents, budget, request):
    """coma-pca / coma-ae: ADR actors; the agent nodes and the batched world feed their encoders the area grid
    each keeps incrementally, and must agree bit for bit."""
    overrides = [f'seed={SEED}', f'n_agents={n_agents}', f'budget={budget}']
    policy = (request.getfixturevalue('untrained_policy') if planner == 'coma'
              else untrained_adr_policy(tmp_path, planner.split('-')[1]) if planner.startswith('coma-') else '')
    planner = planner.split('-')[0]
    run_dir = run_graph(tmp_path, ros_env, planner, overrides, ['--policy', policy] if policy else [])
    config, _ = prepare_mission(default_mission_file(), overrides)
    assert load_mission(run_dir / 'mission.yaml') == config
    missions, env = run_in_process(config, planner, policy)

    with np.load(run_dir / 'mission_record.npz') as record:
        np.testing.assert_array_equal(record['nodes'], env['nodes'])
        np.testing.assert_array_equal(record['actions'], env['executed'])
        np.testing.assert_array_equal(record['truth'], missions.truth[0])
        np.testing.assert_array_equal(record['global_logodds'], missions.global_logodds(0))
        np.testing.assert_allclose(record['rewards'], env['rewards'], rtol=1e-6)  # the env returns float32
        assert record['failed_agents'].size == 0
    fused = 0
    for i in range(n_agents):
        with np.load(run_dir / 'agents' / f'uav{i}.npz') as agent:
            np.testing.assert_array_equal(agent['logodds'], missions.agent_logodds(0, i), err_msg=f'uav{i} map')
            np.testing.assert_array_equal(agent['nodes'], env['nodes'][:, i])
            np.testing.assert_array_equal(agent['actions'], env['chosen'][:, i])
            np.testing.assert_array_equal(agent['action_masks'], env['masks'][:, i])
            np.testing.assert_array_equal(agent['observations'], env['observations'][:, i])
            np.testing.assert_allclose(agent['probabilities'], env['probabilities'][:, i], rtol=1e-6)  # NaN == NaN
            assert agent['rejected_images'] == agent['rejected_poses'] == agent['rejected_packets'] == 0
            fused += int(agent['fused_packets'])
    # The scenario must exercise the radio: teammates' patches were fused on board.
    assert fused > 0
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert metrics['global'] == pytest.approx(missions.metrics(0), rel=1e-12)
    assert (run_dir / 'report.png').stat().st_size > 10_000
