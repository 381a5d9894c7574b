"""The belief update kernel: parallel == serial bit for bit, grouping keeps per-map order, indexed
increments, the float32 weight threshold, refusal of out-of-range input."""
import numba
import numpy as np
import pytest

from uav_ipp_agent import belief
from uav_ipp_agent.belief import TABLE_LIMIT, WEIGHT_LOGODDS_THRESHOLD, BeliefStack, class_weights, group_by_map
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.mission import BeliefConfig, MissionConfig

SMALL = MissionConfig(area_size=20.0, grid_size=120, lattice_spacing=5.0)
CAMERA = CameraModel(SMALL)
P = SMALL.camera.pixels


def random_workload(rng, n_updates, n_maps):
    poses = np.column_stack([rng.uniform(-2, 22, (n_updates, 2)), rng.choice(SMALL.altitudes, n_updates)])
    footprints = CAMERA.footprints(poses)
    accuracy = CAMERA.accuracy(poses[:, 2])[:, None, None]
    images = np.where(rng.random((n_updates, P, P)) < 0.5, accuracy, 1 - accuracy).astype(np.float32)
    increments = 2.5 * likelihood_to_logodds(images, np.float32(SMALL.belief.logodds_clip))  # reach the clip
    return rng.integers(0, n_maps, n_updates), footprints, increments


def stack_with_interest(rng, n_maps):
    stack = BeliefStack(SMALL, n_maps, n_interest_slots=2)
    for slot in range(2):
        stack.set_interest(slot, rng.random((SMALL.grid_size,) * 2).astype(np.float32))
    stack.assign_interest([0, 2], 0)
    stack.assign_interest([3], 1)
    stack.enable_area(8)
    return stack


def run_kernel(kernel, stack, maps, footprints, increments):
    group_map, group_start, order = group_by_map(maps)
    f = footprints
    n = maps.shape[0]
    kernel(*stack._kernel_state(), stack.area, stack.area_rows, stack.area_cols, stack.clip, belief._WEIGHT_THRESHOLD32,
           group_map, group_start, order,
           np.arange(n), np.arange(n), f.row0, f.col0, f.n_rows, f.n_cols, f.pixel_rows, f.pixel_cols,
           np.ascontiguousarray(increments))


def test_parallel_kernel_equals_serial_kernel_bit_for_bit():
    rng = np.random.default_rng(0)
    maps, footprints, increments = random_workload(rng, 60, 6)
    serial, parallel = stack_with_interest(np.random.default_rng(1), 6), stack_with_interest(
        np.random.default_rng(1), 6)
    run_kernel(belief._apply_grouped_serial, serial, maps, footprints, increments)
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        run_kernel(belief._apply_grouped_parallel, parallel, maps, footprints, increments)
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(serial.logodds, parallel.logodds)
    np.testing.assert_array_equal(serial.totals, parallel.totals)
    np.testing.assert_array_equal(serial.pooled, parallel.pooled)
    np.testing.assert_array_equal(serial.area, parallel.area)


def test_interleaved_updates_equal_per_map_sequences():
    """Grouping by map keeps each map's update order: one call == one call per map, bit for bit."""
    rng = np.random.default_rng(2)
    maps, footprints, increments = random_workload(rng, 40, 4)
    together, apart = stack_with_interest(np.random.default_rng(3), 4), stack_with_interest(
        np.random.default_rng(3), 4)
    together.apply(maps, footprints, increments)
    for m in range(4):
        rows = np.flatnonzero(maps == m)
        apart.apply(maps[rows], footprints, increments[rows], footprint_index=rows)
    np.testing.assert_array_equal(together.logodds, apart.logodds)
    np.testing.assert_array_equal(together.totals, apart.totals)
    np.testing.assert_array_equal(together.pooled, apart.pooled)


def test_increment_index_equals_materialized_increments():
    rng = np.random.default_rng(4)
    _, footprints, images = random_workload(rng, 5, 1)
    maps = rng.integers(0, 3, 12)
    footprint_index = rng.integers(0, 5, 12)
    increment_index = rng.integers(0, 5, 12)
    a, b = BeliefStack(SMALL, 3), BeliefStack(SMALL, 3)
    a.apply(maps, footprints, images, footprint_index, increment_index)
    b.apply(maps, footprints, images[increment_index], footprint_index)
    np.testing.assert_array_equal(a.logodds, b.logodds)
    np.testing.assert_array_equal(a.totals, b.totals)
    np.testing.assert_array_equal(a.pooled, b.pooled)


def test_incremental_statistics_follow_the_cells_at_full_size():
    """The 493 x 493 mission map with interest: incremental sums == recomputation."""
    config = MissionConfig()
    rng = np.random.default_rng(5)
    stack = BeliefStack(config, 2, n_interest_slots=1)
    stack.set_interest(0, rng.random((config.grid_size,) * 2).astype(np.float32))
    stack.assign_interest(1, 0)
    camera = CameraModel(config)
    poses = np.column_stack([rng.uniform(0, 50, (30, 2)), rng.choice(config.altitudes, 30)])
    images = np.where(rng.random((30, P, P)) < 0.4, 0.98, 0.02).astype(np.float32)
    stack.apply_likelihood(rng.integers(0, 2, 30), camera.footprints(poses), images)
    totals, pooled = stack.totals.copy(), stack.pooled.copy()
    for m in range(2):
        stack.recompute(m)
    np.testing.assert_allclose(totals, stack.totals, rtol=1e-6, atol=1e-2)
    np.testing.assert_allclose(pooled, stack.pooled, rtol=1e-6, atol=1e-3)


def test_float32_weight_threshold_is_the_float64_rule():
    t = np.float32(WEIGHT_LOGODDS_THRESHOLD)
    around = [t]
    for _ in range(4):
        around = [np.nextafter(around[0], np.float32(-1))] + around + [np.nextafter(around[-1], np.float32(1))]
    l = np.array(around + [-v for v in around] + [0.0, 1.0, -1.0], dtype=np.float32)
    expected = class_weights(l.astype(np.float64))
    kernel_rule = np.array([belief._weight(v, belief._WEIGHT_THRESHOLD32) for v in l])
    np.testing.assert_array_equal(kernel_rule, expected)


def test_out_of_range_input_is_refused():
    stack = BeliefStack(SMALL, 2)
    fp = CAMERA.footprints([[10.0, 10.0, 5.0]])
    inc = np.ones((1, P, P), np.float32)
    with pytest.raises(IndexError):
        stack.apply([2], fp, inc)
    with pytest.raises(IndexError):
        stack.apply([0], fp, inc, increment_index=[1])
    with pytest.raises(ValueError, match='indices'):
        stack.apply([0, 1], fp, inc, footprint_index=[0])
    big = CameraModel(MissionConfig()).footprints([[40.0, 40.0, 15.0]])  # a 493-cell map's footprint
    with pytest.raises(ValueError, match='outside'):
        stack.apply([0], big, inc)
    with pytest.raises(IndexError):
        stack.reset([5])
    with pytest.raises(ValueError, match='slot'):
        stack.assign_interest([0], 3)
    assert np.all(stack.logodds == 0)


def test_clip_beyond_the_table_is_refused():
    with pytest.raises(ValueError, match='logodds_clip'):
        BeliefStack(SMALL.replace(belief=BeliefConfig(logodds_clip=TABLE_LIMIT + 1)), 1)

