import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uav_ipp_agent.belief import (
    STAT_ENTROPY,
    STAT_PROBABILITY,
    STAT_WEIGHTED_ENTROPY,
    TOTAL_ENTROPY,
    TOTAL_INTEREST_ENTROPY,
    TOTAL_WEIGHTED_ENTROPY,
    BeliefMap,
    BeliefStack,
    class_weights,
    entropy_bits,
    interest_weighted_entropy,
    logodds_tables,
    probability,
    quantize_increments,
    table_grid,
)
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.mission import CameraConfig, MissionConfig
from uav_ipp_agent.packets import CellPatch, encode_patch, fuse_patches, patch_problem

# A small map keeps the property tests fast; geometry is the same code as at 493.
SMALL = MissionConfig(area_size=20.0, grid_size=120, lattice_spacing=5.0)
CAMERA = CameraModel(SMALL)
P = SMALL.camera.pixels
CLIP = np.float32(SMALL.belief.logodds_clip)
LATTICE_XY = np.arange(0, 21, 5.0)


def accuracy_image(rng, accuracy, p_target=0.5):
    says = rng.random((P, P)) < p_target
    return np.where(says, accuracy, 1 - accuracy).astype(np.float32)


def test_tables_match_exact_functions():
    t = logodds_tables(9.21)
    grid = table_grid(9.21)
    assert grid[0] <= -9.21 and grid[-2] >= 9.21 and 0.0 in grid
    assert np.abs(t.values[0] - probability(grid)).max() < 1e-6
    assert np.abs(t.values[1] - entropy_bits(grid)).max() < 1e-6
    assert entropy_bits(0.0) == pytest.approx(1.0)
    assert entropy_bits(np.log(0.75 / 0.25)) == pytest.approx(0.811278, abs=1e-6)


def test_prior_statistics():
    belief = BeliefMap(SMALL)
    n = SMALL.grid_size ** 2
    assert belief.total_entropy == pytest.approx(n)
    assert belief.total_weighted_entropy == pytest.approx(0.5 * n)  # prior: weight 0.5
    assert belief.stack.pooled_mean(0)[STAT_PROBABILITY] == pytest.approx(0.5)
    assert belief.stack.pooled.shape == (1, 3, 5, 5)  # the 5 x 5 lattice of this area


def test_near_perfect_measurement_drives_footprint_entropy_to_zero():
    config = SMALL.replace(camera=CameraConfig(accuracy=(0.9999, 0.75, 0.625)))
    belief = BeliefMap(config)
    rng = np.random.default_rng(0)
    fp = CameraModel(config).footprints([10.0, 10.0, 5.0])
    belief.update(fp, accuracy_image(rng, 0.9999))
    r0, r1, c0, c1 = fp.bounds[0]
    entropy = belief.entropy()
    assert entropy[r0:r1, c0:c1].max() < 2e-3
    outside = np.ones_like(entropy, bool)
    outside[r0:r1, c0:c1] = False
    assert np.all(entropy[outside] == pytest.approx(1.0))
    residual = (~outside).sum() * entropy_bits(np.log(0.9999 / 0.0001))
    assert belief.total_entropy == pytest.approx(outside.sum() + residual, abs=0.5)


def test_uninformative_measurement_changes_nothing():
    belief = BeliefMap(SMALL)
    rng = np.random.default_rng(1)
    fp = CAMERA.footprints([10.0, 5.0, 10.0])
    belief.update(fp, accuracy_image(rng, 0.75))
    before = belief.logodds.copy(), belief.stack.totals.copy(), belief.stack.pooled.copy()
    belief.update(fp, np.full((P, P), 0.5, np.float32))
    np.testing.assert_array_equal(belief.logodds, before[0])
    np.testing.assert_array_equal(belief.stack.totals, before[1])
    np.testing.assert_array_equal(belief.stack.pooled, before[2])


def test_update_adds_pixel_logit_to_every_cell_of_the_pixel():
    belief = BeliefMap(SMALL)
    fp = CAMERA.footprints([10.0, 10.0, 15.0])
    image = np.full((P, P), 0.5, np.float32)
    image[3, 7] = 0.625
    belief.update(fp, image)
    rows = fp.row0[0] + np.flatnonzero(fp.pixel_rows[0, :fp.n_rows[0]] == 3)
    cols = fp.col0[0] + np.flatnonzero(fp.pixel_cols[0, :fp.n_cols[0]] == 7)
    assert 1 <= len(rows) <= 2 and 1 <= len(cols) <= 2  # 0.30 m pixels on 0.167 m cells
    changed = np.argwhere(belief.logodds != 0)
    assert set(map(tuple, changed)) == {(r, c) for r in rows for c in cols}
    assert belief.logodds[rows[0], cols[0]] == pytest.approx(np.log(0.625 / 0.375))


def _random_updates(rng, n):
    poses = np.column_stack([rng.choice(LATTICE_XY, n), rng.choice(LATTICE_XY, n),
                             rng.choice(SMALL.altitudes, n)])
    fp = CAMERA.footprints(poses)
    acc = CAMERA.accuracy(poses[:, 2])
    images = np.stack([accuracy_image(rng, a, rng.random()) for a in acc])
    return fp, likelihood_to_logodds(images, CLIP)


def test_incremental_statistics_match_recomputation():
    rng = np.random.default_rng(2)
    stack = BeliefStack(SMALL, 2, n_interest_slots=1)
    stack.set_interest(0, rng.random((SMALL.grid_size,) * 2).astype(np.float32))
    stack.assign_interest(1, 0)
    fp, inc = _random_updates(rng, 40)
    stack.apply(rng.integers(0, 2, 40), fp, inc)
    totals, pooled = stack.totals.copy(), stack.pooled.copy()
    for m in range(2):
        stack.recompute(m)
    np.testing.assert_allclose(totals, stack.totals, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(pooled, stack.pooled, rtol=1e-5, atol=1e-2)
    # and the tables agree with the exact functions on the final maps
    for m in range(2):
        exact = entropy_bits(stack.logodds[m])
        assert stack.totals[m, TOTAL_ENTROPY] == pytest.approx(exact.sum(), rel=1e-3)
        w = class_weights(stack.logodds[m])
        assert stack.totals[m, TOTAL_WEIGHTED_ENTROPY] == pytest.approx((w * exact).sum(), rel=1e-3)
    assert stack.totals[0, TOTAL_INTEREST_ENTROPY] == 0.0
    assert stack.totals[1, TOTAL_INTEREST_ENTROPY] == pytest.approx(
        interest_weighted_entropy(stack.logodds[1], stack.interest[0]), rel=1e-3)
    assert stack.pooled[1, STAT_WEIGHTED_ENTROPY].sum() == pytest.approx(stack.totals[1, 1], rel=1e-6)
    np.testing.assert_allclose(stack.map_stat(1, STAT_ENTROPY), exact, atol=1e-3)


def test_updates_touch_only_their_map():
    rng = np.random.default_rng(3)
    stack = BeliefStack(SMALL, 3)
    fp, inc = _random_updates(rng, 5)
    stack.apply(np.full(5, 1), fp, inc)
    assert np.all(stack.logodds[[0, 2]] == 0)
    assert np.any(stack.logodds[1] != 0)
    assert stack.totals[0, 0] == stack.totals[2, 0] == SMALL.grid_size ** 2


def test_reference_weight_rule():
    p = np.array([0.3, 0.4989, 0.5, 0.5009, 0.5011, 0.7])
    l = np.log(p / (1 - p))
    assert class_weights(l).tolist() == [0.0, 0.0, 0.5, 0.5, 1.0, 1.0]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30))
def test_logodds_stay_clipped_and_probabilities_valid(seed, n):
    rng = np.random.default_rng(seed)
    stack = BeliefStack(SMALL, 1)
    fp, inc = _random_updates(rng, n)
    inc *= 3.0  # push hard against the clip
    stack.apply(np.zeros(n, int), fp, inc)
    assert np.abs(stack.logodds).max() <= CLIP
    p = stack.map_stat(0, STAT_PROBABILITY)
    assert p.min() >= 0.0 and p.max() <= 1.0
    h = stack.map_stat(0, STAT_ENTROPY)
    assert h.min() >= 0.0 and h.max() <= 1.0
    assert 0 <= stack.totals[0, TOTAL_WEIGHTED_ENTROPY] <= stack.totals[0, TOTAL_ENTROPY] + 1e-6


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 8))
def test_order_of_updates_commutes_below_the_clip(seed, n):
    rng = np.random.default_rng(seed)
    fp, inc = _random_updates(rng, n)
    inc *= min(1.0, 0.99 * CLIP / (n * np.abs(inc).max()))  # no partial sum can reach the clip
    order = rng.permutation(n)
    a, b = BeliefStack(SMALL, 1), BeliefStack(SMALL, 1)
    a.apply(np.zeros(n, int), fp, inc)
    b.apply(np.zeros(n, int), fp, inc[order], footprint_index=order)
    np.testing.assert_allclose(a.logodds, b.logodds, atol=1e-5)
    np.testing.assert_allclose(a.totals, b.totals, rtol=1e-4)
    np.testing.assert_allclose(a.pooled, b.pooled, rtol=1e-4, atol=1e-3)


def test_disjoint_updates_commute_exactly():
    rng = np.random.default_rng(4)
    fp = CAMERA.footprints([[0.0, 0.0, 5.0], [20.0, 20.0, 10.0]])
    inc = likelihood_to_logodds(np.stack([accuracy_image(rng, 0.98), accuracy_image(rng, 0.75)]), CLIP)
    a, b = BeliefStack(SMALL, 1), BeliefStack(SMALL, 1)
    a.apply([0, 0], fp, inc)
    b.apply([0, 0], fp, inc[::-1], footprint_index=[1, 0])
    np.testing.assert_array_equal(a.logodds, b.logodds)


def test_radio_patch_quantization_and_fusion():
    """A patch carries the footprint's cells; fusing it equals the sender's own update up to the int8 step,
    exactly for two-valued accuracy images."""
    rng = np.random.default_rng(5)
    fp = CAMERA.footprints([[5.0, 15.0, 15.0]])
    inc = rng.normal(0, 1.5, (P, P)).astype(np.float32)
    codes, scale, _ = quantize_increments(inc)
    patch = encode_patch(fp, codes, float(scale))
    assert (patch.row0, patch.col0) == (fp.row0[0], fp.col0[0])
    assert patch.codes.shape == (fp.n_rows[0], fp.n_cols[0]) and patch.codes.dtype == np.int8
    exact = inc[np.ix_(fp.pixel_rows[0, :fp.n_rows[0]], fp.pixel_cols[0, :fp.n_cols[0]])]
    assert np.abs(patch.codes * patch.scale - exact).max() <= patch.scale / 2 + 1e-7
    acc = likelihood_to_logodds(accuracy_image(rng, 0.75), CLIP)
    codes, scale, _ = quantize_increments(acc)
    received, own = BeliefMap(SMALL), BeliefMap(SMALL)
    assert fuse_patches(received.stack, 0, [encode_patch(fp, codes, float(scale))]) == 1
    own.update(fp, np.where(acc > 0, 0.75, 0.25).astype(np.float32))
    np.testing.assert_allclose(received.logodds, own.logodds, atol=1e-6)
    assert received.total_entropy == pytest.approx(own.total_entropy, rel=1e-6)


@pytest.mark.parametrize('patch, problem', [
    (CellPatch(0, 0, np.zeros((300, 3), np.int8), 0.1), 'oversized'),
    (CellPatch(SMALL.grid_size - 2, 0, np.zeros((5, 5), np.int8), 0.1), 'leaves'),
    (CellPatch(-1, 0, np.zeros((5, 5), np.int8), 0.1), 'leaves'),
    (CellPatch(0, 0, np.zeros((5, 5), np.int8), float('nan')), 'scale'),
    (CellPatch(0, 0, np.zeros((5, 5), np.int8), -1.0), 'scale'),
])
def test_unfusable_patches_are_named(patch, problem):
    assert problem in patch_problem(patch, SMALL.grid_size, max_side=100)
    assert patch_problem(CellPatch(3, 4, np.zeros((5, 5), np.int8), 0.1), SMALL.grid_size, 100) == ''


def test_interest_weighted_belief_map():
    rng = np.random.default_rng(7)
    interest = np.zeros((SMALL.grid_size,) * 2, np.float32)
    interest[:, :60] = 1.0
    belief = BeliefMap(SMALL, interest=interest)
    assert belief.total_interest_entropy == pytest.approx(interest.sum())
    fp = CAMERA.footprints([[5.0, 10.0, 10.0]])
    belief.update(fp, accuracy_image(rng, 0.75))
    assert belief.total_interest_entropy == pytest.approx(
        interest_weighted_entropy(belief.logodds, interest), rel=1e-3)
    assert belief.weighted_entropy().sum() == pytest.approx(belief.total_weighted_entropy, rel=1e-4)
