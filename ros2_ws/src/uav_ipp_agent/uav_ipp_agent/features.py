"""Observation features of the paper (section 3.4.1): actor planes (a)-(e), critic planes (f)-(i).

One set of functions serves the in-process env (batched over every agent of every mission) and the
agent node (a batch of one), so the two build identical inputs from the same knowledge.

Planes live on the planning grid: `grid.shape` blocks, by default the lattice's 11 x 11, indexed
[row = y, col = x] like the maps (docs/conventions.md). Map-derived planes are block means that the
belief kernels maintain incrementally (`BeliefStack.pooled`), so no plane needs a full-map pass.

Actor planes, per UAV (ACTOR_PLANES):
  0 agent id / (n_agents - 1), constant;   1 remaining budget / budget, constant;
  2 (a) position map, egocentric: a window of the planning grid centred on the UAV; -1 outside the
    area, (altitude level + 1) / n_levels at the UAV itself and at teammates it heard this step;
  3 (b) local map state: block mean P(target) of the UAV's own belief;
  4 (c) block mean class-weighted entropy (bits) of its belief;
  5 (d) weighted entropy of the latest measurement: (c) restricted to the UAV's footprint
    (block mean times the share of the block the footprint covers);
  6 (e) footprint map: share of each block under the fields of view of the UAV and of the teammates
    it heard this step (overlaps counted once per UAV, clipped to 1);
  7-12 lookahead, constant planes, one per move (E, S, W, N, up, down): the expected class-weighted
    entropy reduction of the footprint that move leads to, from the UAV's own full-resolution belief,
    over the largest gain a footprint can have (`planners.LookaheadGains.normalized`, the kernel the
    greedy planners use); 0 where the move is not allowed. Not in the paper: what greedy knows, so a
    learned policy can at least match it (docs/experiments/lookahead.md).
Planes 3-6 are what an ADR encoder replaces (`map_channels` gives their full-resolution versions).
Policies trained before the lookahead planes existed read planes 0-6 only (`actor.ActorInputSpec`).

Critic planes, per mission (CRITIC_PLANES): remaining budget; (f) global position map (absolute
grid, (level + 1) / n_levels at each UAV); (g) block mean P(target) and (h) weighted entropy of the
fused global map; (i) footprint map of all UAVs.
"""
from __future__ import annotations

import numba
import numpy as np

from .belief import STAT_PROBABILITY, STAT_WEIGHTED_ENTROPY, block_index
from .mission import MissionConfig

ACTOR_PLANES = ('agent_id', 'budget', 'position', 'map_probability', 'map_weighted_entropy',
                'measurement_weighted_entropy', 'footprints', 'lookahead_E', 'lookahead_S', 'lookahead_W',
                'lookahead_N', 'lookahead_up', 'lookahead_down')
MAP_PLANES = slice(3, 7)  # the planes an ADR encoder computes from full-resolution map channels
LOOKAHEAD_PLANES = slice(7, 13)
LOOKAHEAD_START = LOOKAHEAD_PLANES.start
MAP_CHANNELS = ('probability', 'weighted_entropy', 'measurement_weighted_entropy', 'footprints')
CRITIC_PLANES = ('budget', 'positions', 'global_probability', 'global_weighted_entropy', 'all_footprints')


class PlanningGrid:
    """The pooled planning grid on the map grid: block edges, cell counts, rectangle coverage."""

    def __init__(self, config: MissionConfig):
        nx, ny, nz = config.lattice_shape
        self.shape = (ny, nx)
        self.n_levels = nz
        self.lattice_shape = (nx, ny, nz)
        size = config.grid_size
        self.row_edges = _edges(block_index(size, ny), ny)
        self.col_edges = _edges(block_index(size, nx), nx)
        self.block_cells = np.outer(np.diff(self.row_edges), np.diff(self.col_edges)).astype(np.float64)

    def coverage(self, bounds) -> np.ndarray:
        """(..., Bh, Bw) share of each block covered by rectangles `bounds` (..., 4) = row0, row1, col0, col1."""
        bounds = np.asarray(bounds, dtype=np.int64)
        rows = _overlap(bounds[..., 0], bounds[..., 1], self.row_edges)  # (..., Bh)
        cols = _overlap(bounds[..., 2], bounds[..., 3], self.col_edges)  # (..., Bw)
        return rows[..., :, None] * cols[..., None, :] / self.block_cells


def _edges(blocks: np.ndarray, n_blocks: int) -> np.ndarray:
    """Cell index where each block starts, plus the end: (n_blocks + 1,)."""
    return np.searchsorted(blocks, np.arange(n_blocks + 1)).astype(np.int64)


def _overlap(lo, hi, edges) -> np.ndarray:
    """Cells of [lo, hi) inside each block [edges[b], edges[b + 1])."""
    lo = np.asarray(lo)[..., None]
    hi = np.asarray(hi)[..., None]
    return np.clip(np.minimum(hi, edges[1:]) - np.maximum(lo, edges[:-1]), 0, None).astype(np.float64)


def level_value(nodes, n_levels: int) -> np.ndarray:
    """(altitude level + 1) / n_levels of nodes (..., 3): what position planes store for a UAV."""
    return (np.asarray(nodes)[..., 2] + 1.0) / n_levels


def actor_planes(grid: PlanningGrid, agent_ids, n_agents: int, remaining, budget: int, nodes,
                 team_nodes, team_known, pooled_means, own_bounds, team_bounds, lookahead) -> np.ndarray:
    """(A, 13, Bh, Bw) float32 actor planes for A deciding UAVs.

    agent_ids, remaining: (A,); nodes: (A, 3) own lattice nodes; team_nodes: (A, N, 3) and
    team_known: (A, N) bool, the teammates each UAV heard this step (its own row False or ignored);
    pooled_means: (A, 3, Bh, Bw) block means of each UAV's belief (`BeliefStack.pooled_mean`);
    own_bounds: (A, 4) its current footprint; team_bounds: (A, N, 4) the teammates' footprints;
    lookahead: (A, 6) normalized expected gain of each move (`planners.LookaheadGains.normalized`).
    """
    agent_ids = np.ascontiguousarray(agent_ids, dtype=np.int64).reshape(-1)
    n = agent_ids.shape[0]
    bh, bw = grid.shape
    nx, ny, _ = grid.lattice_shape
    planes = np.zeros((n, len(ACTOR_PLANES), bh, bw), dtype=np.float32)
    _fill_actor_planes(planes, agent_ids, n_agents, np.ascontiguousarray(remaining, dtype=np.float64).reshape(n),
                       budget, np.ascontiguousarray(nodes, dtype=np.int64).reshape(n, 3),
                       np.ascontiguousarray(team_nodes, dtype=np.int64).reshape(n, -1, 3),
                       np.ascontiguousarray(team_known, dtype=np.bool_).reshape(n, -1),
                       np.ascontiguousarray(pooled_means, dtype=np.float64),
                       np.ascontiguousarray(own_bounds, dtype=np.int64).reshape(n, 4),
                       np.ascontiguousarray(team_bounds, dtype=np.int64).reshape(n, -1, 4),
                       np.ascontiguousarray(lookahead, dtype=np.float32).reshape(n, -1),
                       grid.row_edges, grid.col_edges, grid.block_cells, nx, ny, grid.n_levels)
    return planes


@numba.njit(cache=True, nogil=True)
def _fill_actor_planes(planes, agent_ids, n_agents, remaining, budget, nodes, team_nodes, team_known, pooled_means,
                       own_bounds, team_bounds, lookahead, row_edges, col_edges, block_cells, nx, ny, n_levels):
    """`actor_planes` into ``planes`` (zeros), one UAV at a time, in float64 (coverage as `PlanningGrid.coverage`).
    One kernel call, so a one-UAV decision pays no per-plane numpy overhead (test_features.py: equal to the
    planes written out in numpy)."""
    n, n_team = team_nodes.shape[0], team_nodes.shape[1]
    bh, bw = block_cells.shape
    cy, cx = bh // 2, bw // 2
    known = team_known.copy()
    own_cover = np.empty((n, bh, bw), dtype=np.float64)
    rows = np.empty(bh, dtype=np.float64)
    cols = np.empty(bw, dtype=np.float64)
    for a in range(n):
        known[a, agent_ids[a]] = False
        planes[a, 0] = agent_ids[a] / max(n_agents - 1, 1)
        planes[a, 1] = remaining[a] / budget
        ix, iy = nodes[a, 0], nodes[a, 1]
        for r in range(bh):                                   # (a) position plane, egocentric
            for c in range(bw):
                y, x = iy + r - cy, ix + c - cx
                planes[a, 2, r, c] = 0.0 if (0 <= y < ny and 0 <= x < nx) else -1.0
        for j in range(n_team):
            dx, dy = team_nodes[a, j, 0] - ix, team_nodes[a, j, 1] - iy
            if known[a, j] and abs(dx) <= cx and abs(dy) <= cy:
                value = np.float32((team_nodes[a, j, 2] + 1.0) / n_levels)
                planes[a, 2, cy + dy, cx + dx] = max(planes[a, 2, cy + dy, cx + dx], value)
        planes[a, 2, cy, cx] = (nodes[a, 2] + 1.0) / n_levels
        r0, r1, c0, c1 = own_bounds[a, 0], own_bounds[a, 1], own_bounds[a, 2], own_bounds[a, 3]
        for b in range(bh):
            rows[b] = max(min(r1, row_edges[b + 1]) - max(r0, row_edges[b]), 0)
        for b in range(bw):
            cols[b] = max(min(c1, col_edges[b + 1]) - max(c0, col_edges[b]), 0)
        for r in range(bh):
            for c in range(bw):
                own_cover[a, r, c] = rows[r] * cols[c] / block_cells[r, c]
                planes[a, 3, r, c] = pooled_means[a, STAT_PROBABILITY, r, c]
                planes[a, 4, r, c] = pooled_means[a, STAT_WEIGHTED_ENTROPY, r, c]
                planes[a, 5, r, c] = own_cover[a, r, c] * pooled_means[a, STAT_WEIGHTED_ENTROPY, r, c]
        for k in range(lookahead.shape[1]):
            planes[a, LOOKAHEAD_START + k] = lookahead[a, k]
    planes[:, 6] = _footprint_plane(row_edges, col_edges, block_cells, own_cover, team_bounds, known)


@numba.njit(cache=True, nogil=True)
def _footprint_plane(row_edges, col_edges, block_cells, own_cover, team_bounds, known):
    """(A, Bh, Bw) min(own_cover + sum over known teammates of their coverage, 1): the same float64
    operations, in the same order, as `PlanningGrid.coverage` summed over teammates in numpy."""
    n, n_team = team_bounds.shape[0], team_bounds.shape[1]
    bh, bw = block_cells.shape
    out = np.empty((n, bh, bw), dtype=np.float32)
    rows = np.empty(bh, dtype=np.float64)
    cols = np.empty(bw, dtype=np.float64)
    team = np.empty((bh, bw), dtype=np.float64)
    for a in range(n):
        team[:] = 0.0
        for j in range(n_team):
            r0, r1, c0, c1 = team_bounds[a, j, 0], team_bounds[a, j, 1], team_bounds[a, j, 2], team_bounds[a, j, 3]
            for b in range(bh):
                rows[b] = max(min(r1, row_edges[b + 1]) - max(r0, row_edges[b]), 0)
            for b in range(bw):
                cols[b] = max(min(c1, col_edges[b + 1]) - max(c0, col_edges[b]), 0)
            weight = 1.0 if known[a, j] else 0.0
            for br in range(bh):
                for bc in range(bw):
                    team[br, bc] += rows[br] * cols[bc] / block_cells[br, bc] * weight
        for br in range(bh):
            for bc in range(bw):
                out[a, br, bc] = min(own_cover[a, br, bc] + team[br, bc], 1.0)
    return out


def critic_planes(grid: PlanningGrid, nodes, remaining, budget: int, global_pooled_means,
                  bounds) -> np.ndarray:
    """(E, 5, Bh, Bw) float32 critic planes for E missions.

    nodes: (E, N, 3); remaining: (E, N); global_pooled_means: (E, 3, Bh, Bw) of each mission's fused
    global map; bounds: (E, N, 4) every UAV's current footprint."""
    nodes = np.asarray(nodes, dtype=np.int64)
    e, n, _ = nodes.shape
    bh, bw = grid.shape
    planes = np.zeros((e, len(CRITIC_PLANES), bh, bw), dtype=np.float32)
    planes[:, 0] = (np.asarray(remaining, dtype=np.float64).mean(axis=1) / budget)[:, None, None]
    e_idx = np.repeat(np.arange(e), n)
    flat = nodes.reshape(-1, 3)
    np.maximum.at(planes[:, 1], (e_idx, flat[:, 1], flat[:, 0]), level_value(flat, grid.n_levels))
    planes[:, 2] = global_pooled_means[:, STAT_PROBABILITY]
    planes[:, 3] = global_pooled_means[:, STAT_WEIGHTED_ENTROPY]
    planes[:, 4] = np.minimum(grid.coverage(bounds).sum(axis=1), 1.0)
    return planes


def map_channels(stack, m: int, own_bounds, team_bounds, team_known) -> np.ndarray:
    """(4, H, W) float32 full-resolution MAP_CHANNELS of map m of a `BeliefStack`, for ADR encoders.

    own_bounds: (4,) the UAV's footprint; team_bounds: (N, 4) with team_known: (N,) bool the
    teammates' footprints it knows (its own row False)."""
    size = stack.logodds.shape[1]
    out = np.zeros((len(MAP_CHANNELS), size, size), dtype=np.float32)
    out[0] = stack.map_stat(m, STAT_PROBABILITY)
    out[1] = stack.map_stat(m, STAT_WEIGHTED_ENTROPY)
    r0, r1, c0, c1 = (int(v) for v in own_bounds)
    out[2, r0:r1, c0:c1] = out[1, r0:r1, c0:c1]
    out[3, r0:r1, c0:c1] = 1.0
    for (r0, r1, c0, c1), known in zip(np.asarray(team_bounds), np.asarray(team_known, dtype=bool)):
        if known:
            out[3, r0:r1, c0:c1] = 1.0
    return out
