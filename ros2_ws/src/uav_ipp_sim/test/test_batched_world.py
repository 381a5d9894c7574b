"""BatchedMissions' vectorized measurement/radio step == the plain per-mission, per-agent loop it
replaced, bit for bit; the same missions with 1 or 2 numba threads; class tables == full images."""
import copy
import types

import numba
import numpy as np
import pytest

from uav_ipp_agent.belief import quantize_increments
from uav_ipp_agent.camera import likelihood_to_logodds
from uav_ipp_agent.mission import load_mission
from uav_ipp_sim import batched_world as missions_module
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.sensor import SAYS_BACKGROUND, SAYS_NOTHING, SAYS_TARGET, class_likelihoods


@pytest.fixture(scope='module')
def config():
    return load_mission()


def loop_measure_and_share(self, envs):
    """The straightforward form: per mission the sensor and links, per agent its update list."""
    n = self.n_agents
    poses = self.lattice.position(self.nodes[envs]).reshape(-1, 3)
    footprints = self.camera.footprints(poses)
    accuracy = self.camera.accuracy(poses[:, 2])
    likelihood = np.empty((len(envs) * n, self.config.camera.pixels, self.config.camera.pixels), np.float32)
    for k, env in enumerate(envs):
        rows = slice(k * n, (k + 1) * n)
        likelihood[rows] = self.sensor.measure(self.truth[env], footprints.take(rows), accuracy[rows],
                                               self._rngs[env]['sensor'])
        self.links[env] = self._comms[env].links(poses[rows])
    increments = likelihood_to_logodds(likelihood, self.stack.clip)
    radio_increments = quantize_increments(increments)[2]
    maps, sources, from_radio = [], [], []
    for k, env in enumerate(envs):
        for i in range(n):
            maps.append(self.agent_maps[env, i]); sources.append(k * n + i); from_radio.append(False)
            for j in np.flatnonzero(self.links[env, i]):
                maps.append(self.agent_maps[env, i]); sources.append(k * n + j); from_radio.append(True)
        for i in range(n):
            maps.append(self.global_maps[env]); sources.append(k * n + i); from_radio.append(False)
    sources = np.asarray(sources)
    pixel_logodds = np.where(np.asarray(from_radio)[:, None, None], radio_increments[sources],
                             increments[sources])
    self.stack.apply(np.asarray(maps), footprints, pixel_logodds, sources)
    bounds = footprints.bounds.reshape(len(envs), n, 4)
    self.bounds[envs] = bounds
    for k, env in enumerate(envs):
        for r0, r1, c0, c1 in bounds[k]:
            self.seen[env, r0:r1, c0:c1] = True


def assert_same_state(a, b):
    for name in ('logodds', 'totals', 'pooled'):
        np.testing.assert_array_equal(getattr(a.stack, name), getattr(b.stack, name), err_msg=name)
    for name in ('seen', 'links', 'bounds', 'nodes', 'remaining'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize('failure_rate', [0.0, 0.3])
def test_vectorized_step_equals_the_loop(config, failure_rate):
    config = config.replace(comms=config.comms.__class__(range=config.comms.range, failure_rate=failure_rate))
    fast = BatchedMissions(config, 3)
    fast.reset([5, 6, 7])
    loop = copy.deepcopy(fast)
    loop._measure_and_share = types.MethodType(loop_measure_and_share, loop)
    loop.reset([5, 6, 7])
    fast.reset([5, 6, 7])
    assert_same_state(fast, loop)
    rng = np.random.default_rng(0)
    for _ in range(4):
        masks = fast.action_masks()
        actions = np.argmax(rng.random(masks.shape) * masks, axis=-1)
        np.testing.assert_array_equal(fast.step(actions).rewards, loop.step(actions).rewards)
        assert_same_state(fast, loop)
        np.testing.assert_array_equal(fast.actor_observations(), loop.actor_observations())
        np.testing.assert_array_equal(fast.critic_state(), loop.critic_state())


def test_missions_do_not_depend_on_the_thread_count(config):
    def rollout(threads):
        previous = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            missions = BatchedMissions(config, 4)
            missions.reset([1, 2, 3, 4])
            rng = np.random.default_rng(1)
            rewards = []
            for _ in range(3):
                masks = missions.action_masks()
                rewards.append(missions.step(np.argmax(rng.random(masks.shape) * masks, axis=-1)).rewards)
            return missions, np.array(rewards)
        finally:
            numba.set_num_threads(previous)

    one, rewards_one = rollout(1)
    many, rewards_many = rollout(numba.config.NUMBA_NUM_THREADS)
    np.testing.assert_array_equal(rewards_one, rewards_many)
    assert_same_state(one, many)


@pytest.mark.parametrize('present', [(0, 1, 2), (0,), (1,), (2,), (0, 2), (1, 2)])
def test_class_tables_equal_full_image_increments(present):
    """Own increments = logit of the image, radio = `quantize_increments` of the image, whatever
    classes the image contains (the radio scale depends on them)."""
    rng = np.random.default_rng(len(present))
    accuracy = np.array([0.98, 0.75, 0.625, 0.9])
    classes = rng.choice(np.array(present, np.int8), (4, 57, 57))
    clip = np.float32(9.21)
    likelihood = np.take_along_axis(class_likelihoods(accuracy), classes.reshape(4, -1).astype(int),
                                    axis=1).reshape(classes.shape)
    own_table = likelihood_to_logodds(class_likelihoods(accuracy), clip)
    here = missions_module._classes_present(classes, 3)
    assert [tuple(np.flatnonzero(row)) for row in here] == [tuple(sorted(present))] * 4
    radio_table = quantize_increments(np.where(here, own_table, 0.0)[:, None, :])[2][:, 0]
    own = np.empty((4, 57, 57), np.float32)
    radio = np.empty((4, 57, 57), np.float32)
    missions_module._decode_classes(classes, own_table, radio_table, own, radio)
    np.testing.assert_array_equal(own, likelihood_to_logodds(likelihood, clip))
    np.testing.assert_array_equal(radio, quantize_increments(likelihood_to_logodds(likelihood, clip))[2])
    assert (SAYS_BACKGROUND, SAYS_TARGET, SAYS_NOTHING) == (0, 1, 2)


def test_the_serial_and_parallel_builds_of_a_kernel_never_share_a_cache_entry():
    """Defect (found 2026-12-17): numba's on-disk cache keys a function by its name and first line, not by its
    flags, so two builds of one function shared an entry and the parallel belief update, loaded from the serial
    build's cache, ran on one thread in every process after the first."""
    from uav_ipp_agent import belief, planners
    from uav_ipp_sim import sensor

    pairs = [(belief._apply_grouped_serial, belief._apply_grouped_parallel),
             (belief._fill_maps_serial, belief._fill_maps_parallel),
             (belief._area_channels_batch_serial, belief._area_channels_batch_parallel),
             (planners._action_gains_serial, planners._action_gains_parallel),
             (sensor._pixel_truth_serial, sensor._pixel_truth_parallel),
             (sensor._classify_serial, sensor._classify_parallel)]
    index_files = [build._cache._cache_file._index_name for pair in pairs for build in pair]
    assert len(set(index_files)) == len(index_files), index_files
    for serial, parallel in pairs:
        assert not serial.targetoptions.get('parallel') and parallel.targetoptions.get('parallel')
        assert serial.py_func.__code__ is parallel.py_func.__code__        # one body: the same results


def test_planes_without_lookahead_decide_as_the_full_planes_for_an_actor_that_does_not_read_them(config):
    from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, ActorPolicy
    from uav_ipp_agent.features import LOOKAHEAD_PLANES
    from uav_ipp_sim.team_policies import ActorTeamPolicy
    missions = BatchedMissions(config, 3)
    missions.reset([5, 6, 7])
    rng = np.random.default_rng(2)
    policy = ActorPolicy(ActorNetwork(ActorInputSpec.for_encoder(None, missions.grid.shape)), None)
    for _ in range(3):
        masks = missions.action_masks()
        missions.step(np.argmax(rng.random(masks.shape) * masks, axis=-1))
        full, lean = missions.actor_observations(), missions.actor_observations(lookahead=False)
        assert full[:, :, LOOKAHEAD_PLANES].any() and not lean[:, :, LOOKAHEAD_PLANES].any()
        np.testing.assert_array_equal(np.delete(full, np.r_[LOOKAHEAD_PLANES], axis=2),
                                      np.delete(lean, np.r_[LOOKAHEAD_PLANES], axis=2))
        flat_masks = missions.action_masks().reshape(-1, masks.shape[-1])
        expected = policy.probabilities(full.reshape(-1, *full.shape[2:]), flat_masks)
        team = ActorTeamPolicy(policy)   # decides from the lean planes: the same probabilities, bit for bit
        actions = team(missions)
        np.testing.assert_array_equal(team.last_probabilities.reshape(expected.shape), expected)
        np.testing.assert_array_equal(actions.ravel(), np.argmax(expected, axis=-1))


def test_mission_bytes_grow_by_one_missions_share_and_hold_every_map(config):
    """`mission_nbytes` (what the benchmarks report as one more mission's cost): E missions are E times one,
    the encoders' area grid included once it is kept, and the float32 maps (agents' and global) are in it."""
    one, three = BatchedMissions(config, 1), BatchedMissions(config, 3)
    assert three.mission_nbytes == 3 * one.mission_nbytes
    maps = (config.n_agents + 1) * config.grid_size ** 2 * 4
    assert maps < one.mission_nbytes < 1.5 * maps
    for world in (one, three):
        world.reset(np.arange(world.n_envs))
        world.encoder_inputs(32)
    assert three.mission_nbytes == 3 * one.mission_nbytes
