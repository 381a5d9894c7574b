"""The multi-agent environment: PettingZoo API, determinism, reward timing and sign, batching."""
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from uav_ipp_agent.belief import TOTAL_WEIGHTED_ENTROPY, quantize_increments
from uav_ipp_agent.features import ACTOR_PLANES, CRITIC_PLANES
from uav_ipp_agent.mission import load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_train.learning.env import MultiUAVMappingEnv


@pytest.fixture(scope='module')
def config():
    return load_mission()


def random_actions(missions, rng):
    masks = missions.action_masks()
    return np.array([[rng.choice(np.flatnonzero(m)) for m in env] for env in masks])


def rollout(config, seeds, policy_seed=0):
    missions = BatchedMissions(config, n_envs=len(seeds))
    missions.reset(seeds)
    rng = np.random.default_rng(policy_seed)
    rewards = []
    while True:
        result = missions.step(random_actions(missions, rng))
        rewards.append(result.rewards)
        if result.terminated.all():
            return missions, np.array(rewards)


def test_pettingzoo_parallel_api(config):
    parallel_api_test(MultiUAVMappingEnv(config), num_cycles=30)


def test_observation_and_state_shapes(config):
    env = MultiUAVMappingEnv(config)
    observations, infos = env.reset(seed=3)
    assert set(observations) == set(env.possible_agents)
    obs = observations['uav_0']
    assert obs['observation'].shape == (len(ACTOR_PLANES), 11, 11)
    assert obs['action_mask'].dtype == np.int8 and obs['action_mask'].shape == (6,)
    assert env.state().shape == (len(CRITIC_PLANES), 11, 11)
    assert env.observation_space('uav_0').contains(obs)


def test_same_seed_same_mission(config):
    a, rewards_a = rollout(config, [11, 12])
    b, rewards_b = rollout(config, [11, 12])
    np.testing.assert_array_equal(rewards_a, rewards_b)
    np.testing.assert_array_equal(a.stack.logodds, b.stack.logodds)
    np.testing.assert_array_equal(a.nodes, b.nodes)


def test_mission_does_not_depend_on_its_batch_slot(config):
    """Seed 12 alone and seed 12 second in a batch give the same terrain, starts and first maps."""
    alone = BatchedMissions(config, 1)
    alone.reset([12])
    pair = BatchedMissions(config, 2)
    pair.reset([11, 12])
    np.testing.assert_array_equal(alone.truth[0], pair.truth[1])
    np.testing.assert_array_equal(alone.nodes[0], pair.nodes[1])
    np.testing.assert_array_equal(alone.global_logodds(0), pair.global_logodds(1))


def test_episode_length_is_the_budget(config):
    _, rewards = rollout(config, [5])
    assert rewards.shape[0] == config.budget


def test_reward_is_paper_eq1_from_measurements_after_the_actions(config):
    """r_t = alpha * (H_before - H_after) / H_before + beta with H of the global map around step t's
    measurements; the measurements are those taken at the poses the actions led to."""
    missions = BatchedMissions(config, 1)
    missions.reset([7])
    before = missions.stack.totals[missions.global_maps[0], TOTAL_WEIGHTED_ENTROPY]
    result = missions.step(random_actions(missions, np.random.default_rng(1)))
    after = missions.stack.totals[missions.global_maps[0], TOTAL_WEIGHTED_ENTROPY]
    assert after < before  # new, informative measurements reduce entropy
    expected = config.reward.alpha * (before - after) / before + config.reward.beta
    assert result.rewards[0] == pytest.approx(expected, rel=1e-5)
    assert result.rewards[0] > config.reward.beta  # entropy reduction is rewarded, not punished
    # the footprints used are those of the new poses
    poses = missions.lattice.position(missions.nodes[0])
    np.testing.assert_array_equal(missions.bounds[0], missions.camera.footprints(poses).bounds)


def test_global_map_sums_every_measurement_and_teammates_get_radio_patches(config):
    """With all UAVs in range, each agent map equals own + quantized teammates; global gets everything."""
    wide = config.replace(comms=config.comms.__class__(range=1000.0, failure_rate=0.0))
    missions = BatchedMissions(wide, 1)
    missions.reset([4])
    assert missions.links[0].sum() == wide.n_agents * (wide.n_agents - 1)
    # Re-derive the first measurement's increments: agent maps differ from the global map only by
    # quantization, which is exact for two-valued accuracy images up to float rounding.
    for i in range(wide.n_agents):
        np.testing.assert_allclose(missions.agent_logodds(0, i), missions.global_logodds(0), atol=1e-4)


def test_quantization_is_exact_for_accuracy_images():
    increments = np.where(np.random.default_rng(0).random((3, 57, 57)) < 0.5, 3.89, -3.89).astype(np.float32)
    codes, scale, dequantized = quantize_increments(increments)
    assert np.all(np.abs(codes) == 127)
    np.testing.assert_allclose(dequantized, increments, rtol=1e-6)


def test_comms_out_of_range_means_no_sharing(config):
    deaf = config.replace(comms=config.comms.__class__(range=0.0, failure_rate=0.0))
    missions = BatchedMissions(deaf, 1)
    missions.reset([4])
    assert not missions.links.any()
    for i in range(deaf.n_agents):
        seen_by_i = missions.agent_logodds(0, i) != 0
        r0, r1, c0, c1 = missions.bounds[0, i]
        outside = seen_by_i.copy()
        outside[r0:r1, c0:c1] = False
        assert not outside.any()  # nothing but its own footprint


def test_masks_keep_uavs_on_the_lattice_and_apart(config):
    missions, _ = rollout(config, [21, 22, 23])
    nodes = missions.nodes
    for env in nodes:
        assert len({tuple(n) for n in env}) == len(env)
    assert missions.lattice.contains(nodes).all()


def test_step_after_the_end_is_refused(config):
    missions, _ = rollout(config, [2])
    with pytest.raises(RuntimeError, match='reset'):
        missions.step(np.zeros((1, config.n_agents), dtype=int))
