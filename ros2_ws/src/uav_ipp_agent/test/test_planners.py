import numpy as np
import pytest

from uav_ipp_agent.belief import BeliefMap, entropy_bits
from uav_ipp_agent.lattice import DOWN, UP, Lattice, resolve_moves, sample_start_nodes, team_action_masks
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.planners import (
    AgentView,
    GreedyInformationPlanner,
    LawnmowerPlanner,
    RandomPlanner,
    expected_gain_table,
    make_planner,
)

CONFIG = MissionConfig()
LATTICE = Lattice.from_config(CONFIG)
PRIOR = np.zeros((CONFIG.grid_size,) * 2, np.float32)


def run_team(planner, steps, seed=0):
    """Drive a team in agent order with bounds/collision masks; returns visited nodes (steps+1, n, 3)."""
    nodes = sample_start_nodes(CONFIG, np.random.default_rng(seed))
    path = [nodes]
    for t in range(steps):
        masks = team_action_masks(LATTICE, nodes)
        actions = []
        for i in range(len(nodes)):
            view = AgentView(i, tuple(nodes[i]), PRIOR, masks[i], steps - t,
                             {j: tuple(nodes[j]) for j in range(len(nodes)) if j != i})
            a = planner.act(view)
            assert masks[i, a] or not masks[i].any()
            actions.append(a)
        _, nodes = resolve_moves(LATTICE, nodes, actions, masks)
        path.append(nodes)
    return np.array(path)


def test_random_planner_is_masked_and_seeded():
    mask = np.array([False, True, False, True, False, False])
    view = AgentView(0, (5, 5, 1), PRIOR, mask, 10)
    a = [RandomPlanner(CONFIG, np.random.default_rng(1)).act(view) for _ in range(3)]
    p = RandomPlanner(CONFIG, np.random.default_rng(1))
    choices = [p.act(view) for _ in range(200)]
    assert set(choices) == {1, 3}
    assert a[0] == choices[0]


def test_lawnmower_splits_the_area_and_sweeps_its_lanes():
    planner = LawnmowerPlanner(CONFIG)
    lanes = [planner.lanes(i) for i in range(CONFIG.n_agents)]
    assert [c for band in lanes for c in band] == sorted({c for band in lanes for c in band})
    path = run_team(planner, 30)
    for i, band in enumerate(lanes):
        at_level = path[:, i][path[:, i, 2] == planner.level]
        assert set(at_level[:, 0]) & set(band)  # it reached its lane at the sweep altitude
        on_lane = at_level[np.isin(at_level[:, 0], band)]
        assert len(set(on_lane[:, 1])) >= 8  # and swept along y


def test_gain_table_is_information():
    grid = np.linspace(-9.21, 9.21, 1001)
    perfect = expected_gain_table(grid, 1.0, 9.21)
    assert perfect[500] == pytest.approx(1.0, abs=2e-3)  # a perfect pixel resolves ~1 bit at p=0.5 (clip)
    weak = expected_gain_table(grid, 0.625, 9.21)
    # never negative except within one measurement of the clip, where clipping the update loses a bit
    interior = np.abs(grid) < 9.21 - np.log(0.625 / 0.375)
    assert weak[interior].min() >= -1e-7 and weak.min() > -1e-3
    assert weak[500] == pytest.approx(1 - entropy_bits(np.log(0.625 / 0.375)))
    assert weak[0] < 1e-3 and weak[-1] < 1e-3  # nothing to learn where the map is certain


def test_greedy_prefers_the_sharpest_view_and_deduplicates_teammates():
    planner = GreedyInformationPlanner(CONFIG)
    mask = np.ones(6, bool)
    view = AgentView(0, (5, 5, 1), PRIOR, mask, 10)
    gains = planner.action_gains(view)
    # prior map: 5 m (0.98) beats 10 m (0.75) beats 15 m (0.625) despite smaller footprints
    assert np.argmax(gains) == DOWN and gains[DOWN] > gains[0] > gains[UP]
    claimed = AgentView(0, (5, 5, 1), PRIOR, mask, 10, {1: (5, 5, 0)}, {1: (5, 5, 0)})
    assert planner.action_gains(claimed)[DOWN] == 0.0 and planner.act(claimed) != DOWN


def test_greedy_avoids_what_it_already_knows():
    belief = BeliefMap(CONFIG)
    # make everything east of the UAV certain
    belief.logodds[:, int(27.5 / CONFIG.cell_size):] = 9.0
    view = AgentView(0, (5, 5, 0), belief.logodds, np.ones(6, bool), 10)
    planner = make_planner('greedy', CONFIG)
    assert planner.action_gains(view)[0] < planner.action_gains(view)[2]  # east < west
    assert planner.act(view) != 0


def test_make_planner_names():
    for name in ('lawnmower', 'random', 'greedy'):
        assert make_planner(name, CONFIG, np.random.default_rng(0)).name == name
    with pytest.raises(ValueError, match='unknown planner'):
        make_planner('teleport', CONFIG)


# ---- lookahead gains: one kernel for greedy and the actor's lookahead planes ---------------------------------
def _direct_gains(config, logodds, node, mask, weighted):
    """The expected gain of each move by a plain numpy sum over the footprint (the reference)."""
    from uav_ipp_agent.belief import logodds_tables, table_grid
    from uav_ipp_agent.camera import CameraModel
    from uav_ipp_agent.lattice import ACTION_DELTAS

    clip = float(np.float32(config.belief.logodds_clip))
    tables = logodds_tables(clip)
    index = ((logodds + tables.offset) * tables.inv_step + np.float32(0.5)).astype(np.int32)
    camera, lattice = CameraModel(config), Lattice.from_config(config)
    out = np.full(6, -np.inf)
    for a, delta in enumerate(ACTION_DELTAS):
        if mask[a]:
            dest = np.asarray(node) + delta
            r0, r1, c0, c1 = camera.footprints(lattice.position(dest[None])).bounds[0]
            table = expected_gain_table(table_grid(clip), config.camera.accuracy[dest[2]], clip, weighted)
            out[a] = table[index[r0:r1, c0:c1]].astype(np.float64).sum()
    return out


@pytest.mark.parametrize('objective', ['entropy', 'weighted_entropy'])
def test_lookahead_gains_are_the_footprint_sums_greedy_maximizes(objective):
    from uav_ipp_agent.planners import LookaheadGains

    rng = np.random.default_rng(3)
    clip = CONFIG.belief.logodds_clip
    maps = rng.uniform(-clip, clip, (3, CONFIG.grid_size, CONFIG.grid_size)).astype(np.float32)
    nodes = np.array([[0, 0, 0], [5, 5, 1], [10, 3, 2]])
    masks = team_action_masks(LATTICE, nodes)
    gains = LookaheadGains(CONFIG, objective)
    batch = gains(maps, [2, 0, 1], nodes, masks)
    planner = GreedyInformationPlanner(CONFIG, objective=objective)
    for k, (m, node) in enumerate(zip([2, 0, 1], nodes)):
        direct = _direct_gains(CONFIG, maps[m], node, masks[k], objective == 'weighted_entropy')
        np.testing.assert_allclose(np.where(masks[k], batch[k], -np.inf), direct, rtol=1e-9)
        view = AgentView(k, tuple(node), maps[m], masks[k], 5)
        np.testing.assert_array_equal(planner.action_gains(view), np.where(masks[k], batch[k], -np.inf))
    normalized = gains.normalized(maps, [2, 0, 1], nodes, masks)
    assert normalized.dtype == np.float32 and (normalized >= 0).all() and (normalized <= 1).all()
    assert (normalized[~masks] == 0).all()


def test_weighted_greedy_is_a_named_planner_on_the_weighted_objective():
    planner = make_planner('greedy_weighted', CONFIG)
    assert planner.name == 'greedy_weighted' and planner.gains.objective == 'weighted_entropy'
    assert make_planner('greedy', CONFIG).gains.objective == 'entropy'


def test_footprint_sums_add_cell_by_cell_in_row_major_order():
    """The lookahead planes and the greedy gains are one float64 sum per footprint, added cell by cell, row by row;
    the prefetching fast path (no exclusions) and the path that tests exclusions must keep that order, or every
    recorded run would change in its last bits. np.cumsum adds sequentially, so its last entry is that sum.

    On a map of uniform random log-odds these sums are exact (no rounding), so any order would pass: the map mixes
    cells of large gain with cells of gain below 4e-6 (confident cells, 5 m table), where adding in another order
    (per-row partial sums, say) changes most of the 20 sums."""
    from uav_ipp_agent import planners
    from uav_ipp_agent.belief import logodds_tables, table_grid

    rng = np.random.default_rng(11)
    clip = float(np.float32(CONFIG.belief.logodds_clip))
    tables, grid = logodds_tables(clip), table_grid(clip)
    gain = expected_gain_table(grid, CONFIG.camera.accuracy[0], clip, weighted=True)
    tiny = np.flatnonzero((np.abs(gain) > 0) & (np.abs(gain) < 4e-6))
    large = np.flatnonzero(np.abs(gain) > 0.3)
    assert tiny.size and large.size
    size = CONFIG.grid_size
    entries = np.where(rng.random((size, size)) < 0.5, rng.choice(tiny, (size, size)), rng.choice(large, (size, size)))
    logodds = grid[entries].astype(np.float32)
    index = ((logodds + tables.offset) * tables.inv_step + np.float32(0.5)).astype(np.int64)
    assert (index == entries).all()
    nothing = np.array([[0, 0, 0, 0]], np.int64)   # an empty rectangle: the exclusion-testing path, excluding none
    for _ in range(20):
        r0, c0 = rng.integers(0, size - 1, 2)
        r1, c1 = rng.integers(r0 + 1, size + 1), rng.integers(c0 + 1, size + 1)
        sequential = np.cumsum(gain[index[r0:r1, c0:c1]].astype(np.float64).ravel())[-1]
        fast = planners._footprint_gain(logodds, gain, tables.offset, tables.inv_step, r0, r1, c0, c1,
                                        np.zeros((0, 4), np.int64))
        tested = planners._footprint_gain(logodds, gain, tables.offset, tables.inv_step, r0, r1, c0, c1, nothing)
        assert fast == sequential and tested == sequential, (r0, r1, c0, c1)


def test_one_set_of_gain_tables_serves_every_seed_of_a_mission():
    """LookaheadGains.shared: the deciders of an evaluation (one per UAV per mission seed) share one read-only
    instance; another camera gets its own, and the shared one gains what a fresh one gains."""
    from dataclasses import replace

    from uav_ipp_agent.planners import LookaheadGains

    shared = LookaheadGains.shared(CONFIG.replace(seed=3))
    assert LookaheadGains.shared(CONFIG.replace(seed=4)) is shared
    assert LookaheadGains.shared(CONFIG.replace(seed=3), 'entropy') is not shared
    other_camera = CONFIG.replace(camera=replace(CONFIG.camera, accuracy=(0.9, 0.8, 0.7)))
    assert LookaheadGains.shared(other_camera) is not shared
    assert not (shared._gain.flags.writeable or shared._bounds_at.flags.writeable)
    logodds = np.random.default_rng(2).uniform(-3, 3, PRIOR.shape).astype(np.float32)
    mask = np.ones(6, bool)
    np.testing.assert_array_equal(shared.single(logodds, (4, 6, 1), mask),
                                  LookaheadGains(CONFIG).single(logodds, (4, 6, 1), mask))
    assert make_planner('greedy', CONFIG.replace(seed=9)).gains is make_planner('greedy', CONFIG).gains
