"""The actor planes kernel equals the planes written out in numpy, bit for bit (features module doc)."""
import numpy as np

from uav_ipp_agent.belief import STAT_PROBABILITY, STAT_WEIGHTED_ENTROPY
from uav_ipp_agent.features import LOOKAHEAD_PLANES, PlanningGrid, actor_planes, level_value
from uav_ipp_agent.mission import load_mission


def numpy_actor_planes(grid, agent_ids, n_agents, remaining, budget, nodes, team_nodes, team_known, pooled_means,
                       own_bounds, team_bounds, lookahead):
    known = team_known.copy()
    known[np.arange(len(agent_ids)), agent_ids] = False
    n, (bh, bw), (nx, ny, _) = len(agent_ids), grid.shape, grid.lattice_shape
    cy, cx = bh // 2, bw // 2
    planes = np.zeros((n, 13, bh, bw), np.float32)
    planes[:, 0] = (agent_ids / max(n_agents - 1, 1))[:, None, None]
    planes[:, 1] = (remaining / budget)[:, None, None]
    cols = nodes[:, 0, None] + np.arange(bw) - cx
    rows = nodes[:, 1, None] + np.arange(bh) - cy
    inside = (rows[:, :, None] >= 0) & (rows[:, :, None] < ny) & (cols[:, None, :] >= 0) & (cols[:, None, :] < nx)
    position = np.where(inside, 0.0, -1.0).astype(np.float32)
    offsets = team_nodes[:, :, :2] - nodes[:, None, :2]
    a, t = np.nonzero(known & (np.abs(offsets[..., 0]) <= cx) & (np.abs(offsets[..., 1]) <= cy))
    np.maximum.at(position, (a, cy + offsets[a, t, 1], cx + offsets[a, t, 0]), level_value(team_nodes[a, t], 3))
    position[np.arange(n), cy, cx] = level_value(nodes, 3)
    planes[:, 2] = position
    planes[:, 3] = pooled_means[:, STAT_PROBABILITY]
    planes[:, 4] = pooled_means[:, STAT_WEIGHTED_ENTROPY]
    own = grid.coverage(own_bounds)
    planes[:, 5] = own * pooled_means[:, STAT_WEIGHTED_ENTROPY]
    team = (grid.coverage(team_bounds) * known[..., None, None]).sum(axis=1)
    planes[:, 6] = np.minimum(own + team, 1.0)
    planes[:, LOOKAHEAD_PLANES] = lookahead[:, :, None, None]
    return planes


def test_the_actor_planes_kernel_equals_the_planes_written_out_in_numpy():
    config = load_mission()
    grid = PlanningGrid(config)
    rng = np.random.default_rng(1)
    n_agents = 4
    for n in (1, 6, 40):
        nodes = np.stack([rng.integers(0, 11, n), rng.integers(0, 11, n), rng.integers(0, 3, n)], 1)
        team = np.stack([rng.integers(0, 11, (n, n_agents)), rng.integers(0, 11, (n, n_agents)),
                         rng.integers(0, 3, (n, n_agents))], 2)
        team[:, 0, :2] = nodes[:, :2] + 1                # teammates right next to the UAV, in its window
        team[:, 1] = team[:, 0]                           # and two on one cell: the higher level shows

        def rectangles(shape):
            r0, c0 = rng.integers(0, 400, shape), rng.integers(0, 400, shape)
            return np.stack([r0, r0 + rng.integers(1, 93, shape), c0, c0 + rng.integers(1, 93, shape)], -1)

        args = (rng.integers(0, n_agents, n), n_agents, rng.integers(0, 15, n).astype(np.float64), 14, nodes, team,
                rng.random((n, n_agents)) < 0.6, rng.random((n, 3, 11, 11)), rectangles((n,)),
                rectangles((n, n_agents)), rng.random((n, 6)).astype(np.float32))
        np.testing.assert_array_equal(actor_planes(grid, *args), numpy_actor_planes(grid, *args))
