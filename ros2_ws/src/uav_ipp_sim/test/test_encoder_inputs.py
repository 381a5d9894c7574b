"""ADR encoder inputs kept incrementally (BeliefStack.enable_area / area_channels) equal the full-resolution path
(features.map_channels, then the encoder's own area downsampling) to float tolerance, on maps of real missions,
and so do the PCA and autoencoder features computed from them."""
import numpy as np
import pytest
import torch

from uav_ipp_agent.belief import BeliefStack, area_matrix, area_weights
from uav_ipp_agent.encoders import AutoEncoderMapEncoder, ConvAutoEncoder, PCAEncoder, area_resize
from uav_ipp_agent.features import MAP_CHANNELS
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.batched_world import BatchedMissions

SIZE = 32


def full_path(missions, env, agent):
    matrix = area_matrix(missions.config.grid_size, SIZE)
    return np.stack([matrix @ channel.astype(np.float64) @ matrix.T for channel in missions.map_channels(env, agent)])


def flown_missions(steps, seed=0, n_envs=2):
    config = MissionConfig(seed=seed)
    missions = BatchedMissions(config, n_envs)
    missions.reset(np.arange(n_envs) + 100 * seed)
    missions.encoder_inputs(SIZE)                     # switched on before the first step, like an ADR actor
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        masks = missions.action_masks()
        actions = np.array([[rng.choice(np.flatnonzero(m)) for m in env] for env in masks])
        missions.step(actions)
    return missions


@pytest.mark.parametrize('steps', [0, 8])
def test_incremental_inputs_equal_the_full_resolution_path(steps):
    missions = flown_missions(steps, seed=steps)
    inputs = missions.encoder_inputs(SIZE)
    assert inputs.shape == (2, missions.n_agents, len(MAP_CHANNELS), SIZE, SIZE) and inputs.dtype == np.float32
    for env in range(missions.n_envs):
        for agent in range(missions.n_agents):
            np.testing.assert_allclose(inputs[env, agent], full_path(missions, env, agent), rtol=0, atol=2e-6)
    assert steps == 0 or np.any(inputs[..., 3, :, :] > 0)


def test_switching_on_late_recomputes_and_a_reset_is_followed():
    fresh = BatchedMissions(MissionConfig(), 3)
    fresh.reset(np.arange(3))
    rng = np.random.default_rng(5)
    for _ in range(5):
        masks = fresh.action_masks()
        fresh.step(np.array([[rng.choice(np.flatnonzero(m)) for m in env] for env in masks]))
    late = fresh.encoder_inputs(SIZE)                 # enabled after 5 steps: recomputed from the maps
    for agent in range(fresh.n_agents):
        np.testing.assert_allclose(late[1, agent], full_path(fresh, 1, agent), rtol=0, atol=2e-6)
    fresh.reset(np.arange(3) + 7)                     # the area grid follows the reset (and first measurement)
    again = fresh.encoder_inputs(SIZE)
    for agent in range(fresh.n_agents):
        np.testing.assert_allclose(again[2, agent], full_path(fresh, 2, agent), rtol=0, atol=2e-6)


def test_a_batch_of_encoder_inputs_on_threads_equals_one_uav_at_a_time():
    """12 UAVs take the parallel build (with more than one numba thread), one UAV the serial one: the same bits."""
    import numba

    missions = flown_missions(6, seed=1, n_envs=3)
    threads = numba.get_num_threads()
    numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    try:
        batch = missions.encoder_inputs(SIZE)
    finally:
        numba.set_num_threads(threads)
    for env in range(missions.n_envs):
        for agent in range(missions.n_agents):
            one = missions.stack.area_channels(missions.agent_maps[env, agent], missions.bounds[env, agent],
                                               missions.bounds[env], missions.links[env, agent])
            np.testing.assert_array_equal(batch[env, agent], one)


def test_area_weights_are_the_area_matrix_and_parallel_equals_serial():
    for n_in, n_out in ((493, 32), (120, 8), (64, 64)):
        matrix, weights = area_matrix(n_in, n_out), area_weights(n_in, n_out)
        rebuilt = np.zeros_like(matrix)
        for k in range(n_in):
            for s in range(2):
                rebuilt[weights.index[k, s], k] += weights.weight[k, s]
        np.testing.assert_allclose(rebuilt, matrix, rtol=0, atol=1e-15)
        np.testing.assert_allclose(area_resize(torch.ones(1, n_in, n_in), n_out).numpy(), 1.0, atol=1e-5)
    config = MissionConfig()
    stack = BeliefStack(config, 2)
    with pytest.raises(ValueError, match='enable_area'):
        stack.area_channels(0, np.zeros(4, np.int64), np.zeros((0, 4), np.int64), np.zeros(0, bool))


def test_pca_and_autoencoder_features_from_incremental_inputs_equal_the_full_path():
    missions = flown_missions(8, seed=3, n_envs=2)
    size = missions.config.grid_size
    shape = (len(MAP_CHANNELS), size, size)
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(SIZE * SIZE, 121)))[0].T.astype(np.float32)   # orthonormal rows
    pca = PCAEncoder(shape, np.stack([basis] * 4), rng.random((4, SIZE * SIZE)).astype(np.float32), SIZE)
    torch.manual_seed(0)
    ae = AutoEncoderMapEncoder('ae', shape, ConvAutoEncoder(4, SIZE))
    full = np.stack([missions.map_channels(env, agent) for env in range(2) for agent in range(missions.n_agents)])
    incremental = missions.encoder_inputs(SIZE).reshape(-1, *full.shape[1:2], SIZE, SIZE)
    for encoder in (pca, ae):
        assert encoder.resample_size == SIZE
        reference = encoder.encode(full)
        np.testing.assert_allclose(encoder.encode_resampled(incremental), reference, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match='resampled maps'):
        pca.encode_resampled(full)
