"""Baseline planners behind one interface: ``planner.act(view) -> action``.

`AgentView` is what one UAV knows when it decides; the in-process env and the ROS agent node fill
it the same way. A planner may keep per-agent state (keyed by `view.agent_id`), so one instance
can drive a whole team in process, or one UAV on board; call `reset()` between missions.

* `LawnmowerPlanner`: boustrophedon sweep; the lattice columns are split into one contiguous band
  per UAV, each band swept in lanes along y at a fixed altitude level, lanes one footprint apart.
* `RandomPlanner`: uniform over the masked actions, seeded.
* `GreedyInformationPlanner`: the action whose next footprint has the largest expected entropy
  reduction (`greedy`) or class-weighted entropy reduction (`greedy_weighted`, the quantity the team
  reward of paper Eq. 1 counts), not counting cells under the footprints teammates have announced for
  this step (`view.teammate_next_nodes`, e.g. when deciding in agent order).
* `LookaheadGains`: the same expected gains for many UAVs at once, from the same kernel; the actor's
  lookahead planes (`features.ACTOR_PLANES`) hold them, so a learned policy reads what greedy knows.

Every planner returns a masked-valid action when one exists; with an all-False mask it returns 0
and the env's `resolve_moves` holds the UAV.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping, Protocol

import numba
import numpy as np

from .belief import (
    class_weights,
    entropy_bits,
    logodds_tables,
    prefetch_for_read,
    prefetch_row,
    probability,
    run_kernel,
    serial_and_parallel,
    table_grid,
    table_index,
)
from .camera import CameraModel, logit
from .lattice import ACTION_DELTAS, DOWN, EAST, NORTH, SOUTH, UP, WEST, Lattice
from .mission import MissionConfig


@dataclass
class AgentView:
    """One UAV's decision input."""

    agent_id: int
    node: tuple[int, int, int]                 # own lattice node (ix, iy, iz)
    logodds: np.ndarray                        # (H, W) float32 own belief map
    action_mask: np.ndarray                    # (6,) bool
    remaining_budget: int
    # Teammates whose pose this UAV knows (e.g. heard within comm range), id -> node.
    teammate_nodes: Mapping[int, tuple[int, int, int]] = field(default_factory=dict)
    # Teammates that already announced their next node this step, id -> node.
    teammate_next_nodes: Mapping[int, tuple[int, int, int]] = field(default_factory=dict)
    step: int = 0


class Planner(Protocol):
    def reset(self, rng: np.random.Generator | None = None) -> None: ...

    def act(self, view: AgentView) -> int: ...


def _first_valid(mask: np.ndarray, preferred=()) -> int:
    """First of `preferred` allowed by mask, else the lowest allowed action, else 0."""
    for a in preferred:
        if mask[a]:
            return int(a)
    valid = np.flatnonzero(mask)
    return int(valid[0]) if valid.size else 0


class RandomPlanner:
    """Uniformly random valid action."""

    name = 'random'

    def __init__(self, config: MissionConfig | None = None, rng: np.random.Generator | None = None):
        self.rng = rng if rng is not None else np.random.default_rng()

    def reset(self, rng: np.random.Generator | None = None):
        if rng is not None:
            self.rng = rng

    def act(self, view: AgentView) -> int:
        valid = np.flatnonzero(view.action_mask)
        return int(self.rng.choice(valid)) if valid.size else 0


class LawnmowerPlanner:
    """Boustrophedon sweep over the lattice, one band of columns per UAV (module doc)."""

    name = 'lawnmower'

    def __init__(self, config: MissionConfig, rng: np.random.Generator | None = None,
                 altitude_level: int = -1):
        self.lattice = Lattice.from_config(config)
        self.n_agents = config.n_agents
        nz = self.lattice.shape[2]
        self.level = altitude_level % nz
        side = float(CameraModel(config).footprint_side(config.altitudes[self.level]))
        self.lane_step = max(1, int(side // config.lattice_spacing))
        self._plans: dict[int, list[tuple[int, int]]] = {}
        self._progress: dict[int, int] = {}

    def reset(self, rng: np.random.Generator | None = None):
        self._plans.clear()
        self._progress.clear()

    def lanes(self, agent_id: int) -> list[int]:
        """Lattice columns swept by `agent_id`."""
        nx = self.lattice.shape[0]
        band = np.array_split(np.arange(nx), self.n_agents)[agent_id % self.n_agents]
        if band.size == 0:  # more UAVs than columns: share the nearest column
            band = np.array([min(agent_id * nx // self.n_agents, nx - 1)])
        width = band.size
        n_lanes = -(-width // self.lane_step)
        first = int(band[0]) + (width - 1 - (n_lanes - 1) * self.lane_step) // 2
        return [first + k * self.lane_step for k in range(n_lanes)]

    def _plan(self, agent_id: int, node) -> list[tuple[int, int]]:
        ny = self.lattice.shape[1]
        start_north = node[1] > (ny - 1) / 2
        waypoints = []
        for k, col in enumerate(self.lanes(agent_id)):
            north_first = start_north != (k % 2 == 1)
            ends = (ny - 1, 0) if north_first else (0, ny - 1)
            waypoints += [(col, ends[0]), (col, ends[1])]
        return waypoints

    def act(self, view: AgentView) -> int:
        aid, node = view.agent_id, tuple(int(v) for v in view.node)
        if aid not in self._plans:
            self._plans[aid] = self._plan(aid, node)
            self._progress[aid] = 0
        plan, k = self._plans[aid], self._progress[aid]
        for _ in range(len(plan)):  # advance past waypoints reached at the sweep level
            if node[2] != self.level or plan[k] != node[:2]:
                break
            k += 1
            if k == len(plan):  # sweep done: sweep back
                plan.reverse()
                k = 0
        self._progress[aid] = k
        tx, ty = plan[k]
        preferred = []
        if node[2] != self.level:
            preferred.append(UP if node[2] < self.level else DOWN)
        if node[0] != tx:
            preferred.append(EAST if tx > node[0] else WEST)
        if node[1] != ty:
            preferred.append(NORTH if ty > node[1] else SOUTH)
        return _first_valid(view.action_mask, preferred)


# ---- greedy expected information gain ---------------------------------------------------------

# Rows ahead of the one being summed that the kernel asks the CPU to fetch: a footprint row (28 to 171 cells)
# is too short for the hardware prefetcher, and the maps of a batch are far larger than the caches
# (measured, bench_env E = 64: the footprint sums 1.6x faster; 3 rows beat 1, 2, 4 and 6).
_PREFETCH_ROWS = 3


@numba.njit(cache=True, nogil=True)
def _footprint_gain(logodds, gain, offset, inv_step, row0, row1, col0, col1, excluded):
    """Sum of gain[table index of cell] over the rectangle, skipping cells in any excluded
    rectangle (k, 4) = (row0, row1, col0, col1). One float64 sum, row by row, each row in column order."""
    if excluded.shape[0] == 0:
        return _rectangle_gain(logodds, gain, offset, inv_step, row0, row1, col0, col1)
    total = 0.0
    n_ex = excluded.shape[0]
    for r in range(row0, row1):
        for c in range(col0, col1):
            skip = False
            for e in range(n_ex):
                if (excluded[e, 0] <= r < excluded[e, 1]) and (excluded[e, 2] <= c < excluded[e, 3]):
                    skip = True
                    break
            if not skip:
                total += gain[table_index(logodds[r, c], offset, inv_step)]
    return total


@numba.njit(cache=True, nogil=True)
def _rectangle_gain(logodds, gain, offset, inv_step, row0, row1, col0, col1):
    """`_footprint_gain` without exclusions: the same sum in the same order, with the next rows prefetched."""
    total = 0.0
    n_cols = col1 - col0
    for r in range(row0, row1):
        if r + _PREFETCH_ROWS < row1:
            prefetch_row(prefetch_for_read, logodds[r + _PREFETCH_ROWS, col0:col1])
        row = logodds[r, col0:col1]
        for j in range(n_cols):  # from 0 on a slice: no negative-index wraparound code in the loop
            total += gain[table_index(row[j], offset, inv_step)]
    return total


def expected_gain_table(logodds_grid: np.ndarray, accuracy: float, clip: float,
                        weighted: bool = False) -> np.ndarray:
    """Per log-odds l: utility(l) - E_z[utility(l + logit-likelihood of z)], where utility is the
    entropy in bits (or the class-weighted entropy) and z is one pixel of accuracy `accuracy`."""
    def utility(l):
        return entropy_bits(l) * (class_weights(l) if weighted else 1.0)

    step = float(np.clip(logit(accuracy), -clip, clip))
    p = probability(logodds_grid)
    p_says_target = accuracy * p + (1 - accuracy) * (1 - p)
    after = (p_says_target * utility(np.clip(logodds_grid + step, -clip, clip))
             + (1 - p_says_target) * utility(np.clip(logodds_grid - step, -clip, clip)))
    return (utility(logodds_grid) - after).astype(np.float32)


class LookaheadGains:
    """Expected (weighted-)entropy reduction of the footprint each of the 6 moves leads to, per UAV.

    One gain table per altitude level (`expected_gain_table` for that level's pixel accuracy) and the
    footprint of every lattice node; `__call__` evaluates many UAVs in one kernel call, `single`
    one UAV with rectangles to skip (teammates' announced footprints). `reference` bounds the gain of
    any footprint (every cell at its level's largest per-cell gain), so `normalized` gains lie in [0, 1]."""

    def __init__(self, config: MissionConfig, objective: str = 'weighted_entropy'):
        if objective not in ('entropy', 'weighted_entropy'):
            raise ValueError(f"objective must be 'entropy' or 'weighted_entropy', got {objective!r}")
        self.objective = objective
        self.lattice = Lattice.from_config(config)
        camera = CameraModel(config)
        nodes = self.lattice.all_nodes()
        self.footprint_bounds = camera.footprints(self.lattice.position(nodes)).bounds.astype(np.int64)
        nx, ny, nz = self.lattice.shape
        self._bounds_at = np.zeros((nx, ny, nz, 4), dtype=np.int64)   # by node (ix, iy, iz)
        self._bounds_at[nodes[:, 0], nodes[:, 1], nodes[:, 2]] = self.footprint_bounds
        clip = float(np.float32(config.belief.logodds_clip))
        tables = logodds_tables(clip)
        self._offset, self._inv_step = tables.offset, tables.inv_step
        grid = table_grid(clip)  # the belief kernels' grid: a cell's gain uses the same index
        self._gain = np.stack([expected_gain_table(grid, a, clip, objective == 'weighted_entropy')
                               for a in config.camera.accuracy])
        cells = ((self.footprint_bounds[:, 1] - self.footprint_bounds[:, 0])
                 * (self.footprint_bounds[:, 3] - self.footprint_bounds[:, 2]))
        self.reference = float(np.max(cells * self._gain.max(axis=1)[nodes[:, 2]]))
        for table in (self.footprint_bounds, self._bounds_at, self._gain):   # one instance may serve many (`shared`)
            table.setflags(write=False)

    @staticmethod
    def shared(config: MissionConfig, objective: str = 'weighted_entropy') -> 'LookaheadGains':
        """The one instance for `config` up to its seed, which the tables do not depend on: an evaluation's
        deciders (one per UAV per mission, each with the mission's seed) would otherwise build the same tables
        again, ~5 ms each (a third of a greedy evaluation's time, measured)."""
        return _shared_lookahead_gains(config.replace(seed=0), objective)

    def single(self, logodds: np.ndarray, node, mask: np.ndarray, excluded_nodes=()) -> np.ndarray:
        """(6,) gains of one UAV (-inf where masked), skipping the footprints of `excluded_nodes`."""
        claimed = [self.footprint_bounds[self.lattice.node_index(np.asarray(n))] for n in excluded_nodes]
        excluded = np.asarray(claimed, dtype=np.int64).reshape(-1, 4)
        gains = np.full(len(ACTION_DELTAS), -np.inf)
        _action_gains(np.ascontiguousarray(logodds, dtype=np.float32)[None], np.zeros(1, np.int64),
                      np.asarray(node, dtype=np.int64)[None], np.asarray(mask, dtype=np.bool_)[None],
                      self._bounds_at, self._gain, self._offset, self._inv_step, excluded, gains[None])
        return gains

    def __call__(self, logodds_stack: np.ndarray, maps, nodes, masks) -> np.ndarray:
        """(A, 6) float64 gains of A UAVs, 0 where masked: UAV a at `nodes[a]` (lattice) with its belief
        `logodds_stack[maps[a]]` and allowed moves `masks[a]`."""
        n = len(maps)
        out = np.zeros((n, len(ACTION_DELTAS)), dtype=np.float64)
        _action_gains(logodds_stack, np.asarray(maps, dtype=np.int64), np.asarray(nodes, dtype=np.int64),
                      np.asarray(masks, dtype=np.bool_), self._bounds_at, self._gain, self._offset, self._inv_step,
                      np.zeros((0, 4), np.int64), out)
        return out

    def normalized(self, logodds_stack: np.ndarray, maps, nodes, masks) -> np.ndarray:
        """(A, 6) float32 gains / `reference`: in [0, 1], 0 where masked (the actor's lookahead planes)."""
        return (self(logodds_stack, maps, nodes, masks) / self.reference).astype(np.float32)


@lru_cache(maxsize=16)
def _shared_lookahead_gains(config: MissionConfig, objective: str) -> LookaheadGains:
    return LookaheadGains(config, objective)


def _action_gains(logodds_stack, maps, nodes, masks, bounds_at, gain, offset, inv_step, excluded, out):
    """out[a, k] = gain of the footprint move k leads UAV a to (left as is where masked); UAVs on numba threads
    when there are enough of them (a one-UAV decision skips the thread pool's start-up)."""
    run_kernel(_action_gains_serial, _action_gains_parallel, maps.shape[0] >= _PARALLEL_MIN_UAVS, logodds_stack, maps,
               nodes, masks, bounds_at, gain, offset, inv_step, excluded, out)


_PARALLEL_MIN_UAVS = 8


def _action_gains_impl(logodds_stack, maps, nodes, masks, bounds_at, gain, offset, inv_step, excluded, out):
    for a in numba.prange(maps.shape[0]):
        logodds = logodds_stack[maps[a]]
        for k in range(ACTION_DELTAS.shape[0]):
            if not masks[a, k]:
                continue
            x = nodes[a, 0] + ACTION_DELTAS[k, 0]
            y = nodes[a, 1] + ACTION_DELTAS[k, 1]
            z = nodes[a, 2] + ACTION_DELTAS[k, 2]
            out[a, k] = _footprint_gain(logodds, gain[z], offset, inv_step, bounds_at[x, y, z, 0],
                                        bounds_at[x, y, z, 1], bounds_at[x, y, z, 2], bounds_at[x, y, z, 3], excluded)


# One body, two builds: prange is a plain range in the serial one (bit-identical results).
_action_gains_serial, _action_gains_parallel = serial_and_parallel(_action_gains_impl)


class GreedyInformationPlanner:
    """One-step greedy on expected (weighted-)entropy reduction of the next footprint."""

    name = 'greedy'

    def __init__(self, config: MissionConfig, rng: np.random.Generator | None = None,
                 objective: str = 'entropy'):
        self.gains = LookaheadGains.shared(config, objective)

    def reset(self, rng: np.random.Generator | None = None):
        pass

    def action_gains(self, view: AgentView) -> np.ndarray:
        """(6,) expected gain of each action (-inf where masked)."""
        return self.gains.single(view.logodds, view.node, view.action_mask, view.teammate_next_nodes.values())

    def act(self, view: AgentView) -> int:
        gains = self.action_gains(view)
        return int(np.argmax(gains)) if np.isfinite(gains).any() else 0


class WeightedGreedyPlanner(GreedyInformationPlanner):
    """Greedy on the class-weighted entropy reduction: the quantity the team reward counts."""

    name = 'greedy_weighted'

    def __init__(self, config: MissionConfig, rng: np.random.Generator | None = None):
        super().__init__(config, rng, objective='weighted_entropy')


PLANNERS = {'lawnmower': LawnmowerPlanner, 'random': RandomPlanner, 'greedy': GreedyInformationPlanner,
            'greedy_weighted': WeightedGreedyPlanner}


def make_planner(name: str, config: MissionConfig, rng: np.random.Generator | None = None, **kwargs):
    """A planner by name ('lawnmower', 'random', 'greedy', 'greedy_weighted')."""
    try:
        cls = PLANNERS[name]
    except KeyError:
        raise ValueError(f'unknown planner {name!r}; known: {sorted(PLANNERS)}') from None
    return cls(config, rng, **kwargs)
