"""One simulated mission as the sim node runs it: ground truth, true UAV nodes, noisy camera, lattice
motion, the fused global map and the mission record. Free of ROS (the sim node is a thin adapter).

The per-mission random streams (`mission_rngs`) live here so that the in-process env
(uav_ipp_sim.batched_world) and the sim node draw the same terrain, start nodes, sensor noise and link
failures from the same seed. A `World` step is the same as a `BatchedMissions` step while no UAV has
failed:

1. `advance(actions)`: the live UAVs' actions are made collision-free by `lattice.resolve_moves` and
   executed; a failed UAV holds its node (it hovers in place, still an obstacle) and spends nothing;
2. `measure()`: every live UAV takes one measurement at its pose, in agent order, in one sensor call;
   the global map fuses all of them (unquantized), and the team reward (paper Eq. 1) follows from its
   weighted entropy before and after.

`measure()` at the start poses is step 0, so a budget of B actions gives B + 1 measurements.
"""
from __future__ import annotations

import numpy as np

from uav_ipp_agent.belief import TOTAL_INTEREST_ENTROPY, TOTAL_WEIGHTED_ENTROPY, BeliefStack
from uav_ipp_agent.camera import CameraModel
from uav_ipp_agent.lattice import HOLD, Lattice, bounds_mask, candidate_nodes, resolve_moves, sample_start_nodes
from uav_ipp_agent.mission import MissionConfig

from .sensor import CameraSensor
from .terrain import make_terrain

# spawn_key of the relay's packet-drop stream: beyond mission_rngs' four children, so independent of them.
_RELAY_DROP_STREAM = 100
# Evaluation missions' seeds start here, far from the seeds training and map collection draw.
HELD_OUT_SEED_BASE = 10_000_000


def held_out_seeds(n_missions: int, base: int = HELD_OUT_SEED_BASE) -> list[int]:
    """The evaluation missions' seeds: base, base + 1, ... (the same for every planner and policy)."""
    return [base + i for i in range(n_missions)]


def mission_rngs(seed: int) -> dict:
    """Independent generators of one mission, all derived from its seed."""
    terrain, starts, sensor, comms = np.random.SeedSequence(int(seed)).spawn(4)
    return {'terrain': np.random.default_rng(terrain), 'starts': np.random.default_rng(starts),
            'sensor': np.random.default_rng(sensor), 'comms': np.random.default_rng(comms)}


def team_reward(config: MissionConfig, before, after):
    """Paper Eq. 1 from the global map's weighted entropy before / after a step's measurements:
    (reward, u) with u = (before - after) / before, the relative reduction, reward = alpha u + beta.
    Works on scalars and arrays (one value per mission)."""
    before = np.asarray(before, dtype=np.float64)
    reduction = (before - np.asarray(after, dtype=np.float64)) / np.maximum(before, 1e-12)
    return config.reward.alpha * reduction + config.reward.beta, reduction


def relay_drop_rng(seed: int) -> np.random.Generator:
    """The comms relay's packet-drop draws (the radio's extra unreliability), from the mission seed."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_RELAY_DROP_STREAM,)))


class World:
    """The truth side of one mission (module doc). Agents are 0 .. n_agents - 1."""

    def __init__(self, config: MissionConfig):
        self.config = config
        self.n_agents = config.n_agents
        self.lattice = Lattice.from_config(config)
        self.camera = CameraModel(config)
        self.sensor = CameraSensor(config)
        self.rngs = mission_rngs(config.seed)
        terrain = make_terrain(config, self.rngs['terrain'])
        self.truth = terrain.target
        self.interest = terrain.interest
        self.scenario = terrain.scenario
        self.scenario_info = dict(terrain.info)
        self.nodes = sample_start_nodes(config, self.rngs['starts']).astype(np.int64)
        self.live = np.ones(self.n_agents, dtype=bool)
        self.remaining = np.full(self.n_agents, config.budget, dtype=np.int64)
        self.step = 0
        self.global_map = BeliefStack(config, 1, n_interest_slots=1)
        self.global_map.map_interest[0] = 0
        self.global_map.set_interest(0, self.interest, refresh=False)
        self.global_map.reset()
        self.seen = np.zeros(self.truth.shape, dtype=bool)
        # Per-step history (index = step): nodes after the step's move, actions flown, reward, entropies.
        self.node_history = [self.nodes.copy()]
        self.action_history: list[np.ndarray] = []
        self.reward_history: list[float] = []
        self.weighted_entropy_history: list[float] = []
        self.interest_entropy_history: list[float] = []
        self.live_history: list[np.ndarray] = []

    # ---- queries --------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """(n_agents, 3) true metric poses (x, y, altitude) in frame `map`."""
        return self.lattice.position(self.nodes)

    @property
    def live_agents(self) -> list[int]:
        return np.flatnonzero(self.live).tolist()

    @property
    def failed_agents(self) -> list[int]:
        return np.flatnonzero(~self.live).tolist()

    @property
    def finished(self) -> bool:
        """Every live UAV spent its budget (or none is left)."""
        return not self.live.any() or bool(np.all(self.remaining[self.live] <= 0))

    def action_to(self, agent: int, goal_position) -> int:
        """The action that takes `agent` from its node to the lattice node at `goal_position` (m),
        or HOLD when the goal is no neighbouring node (an agent with no allowed move sends its pose)."""
        goal = np.asarray(goal_position, dtype=np.float64)
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            return HOLD
        dest = candidate_nodes(self.nodes[agent])                      # (6, 3), possibly off-lattice
        xy = dest[:, :2] * self.lattice.spacing
        altitudes = np.asarray(self.lattice.altitudes)
        iz = np.clip(dest[:, 2], 0, len(altitudes) - 1)
        on_level = (dest[:, 2] >= 0) & (dest[:, 2] < len(altitudes))
        z = np.where(on_level, altitudes[iz], np.nan)
        close = np.all(np.abs(xy - goal[:2]) < 1e-3, axis=1) & (np.abs(z - goal[2]) < 1e-3)
        hits = np.flatnonzero(close)
        return int(hits[0]) if hits.size else HOLD

    # ---- stepping -------------------------------------------------------------------------------
    def fail(self, agent: int) -> None:
        """Mark `agent` failed: it holds its node from now on and takes no more measurements."""
        self.live[agent] = False

    def advance(self, actions) -> np.ndarray:
        """Execute one move for every live UAV; actions (n_agents,) ints (HOLD / anything for failed
        ones). Returns the executed actions (HOLD for failed UAVs or where no move was free)."""
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_agents)
        if self.finished:
            raise RuntimeError('advance() on a finished mission')
        masks = bounds_mask(self.lattice, self.nodes) & self.live[:, None]
        executed, self.nodes = resolve_moves(self.lattice, self.nodes, actions, masks)
        self.remaining[self.live] -= 1
        self.step += 1
        self.node_history.append(self.nodes.copy())
        self.action_history.append(executed.copy())
        return executed

    def measure(self) -> dict[int, np.ndarray]:
        """One measurement per live UAV at its current pose: {agent: (P, P) float32 likelihood}.

        Also fuses them into the global map and records the step's reward and entropies."""
        agents = np.flatnonzero(self.live)
        before = float(self.global_map.totals[0, TOTAL_WEIGHTED_ENTROPY])
        images: dict[int, np.ndarray] = {}
        if agents.size:
            poses = self.positions()[agents]
            footprints = self.camera.footprints(poses)
            likelihood = self.sensor.measure(self.truth, footprints, self.camera.accuracy(poses[:, 2]),
                                             self.rngs['sensor'])
            self.global_map.apply_likelihood(np.zeros(agents.size, dtype=np.int64), footprints, likelihood)
            for r0, r1, c0, c1 in footprints.bounds:
                self.seen[r0:r1, c0:c1] = True
            images = {int(a): likelihood[k] for k, a in enumerate(agents)}
        after = float(self.global_map.totals[0, TOTAL_WEIGHTED_ENTROPY])
        if self.step > 0:
            self.reward_history.append(float(team_reward(self.config, before, after)[0]))
        self.weighted_entropy_history.append(after)
        self.interest_entropy_history.append(float(self.global_map.totals[0, TOTAL_INTEREST_ENTROPY]))
        self.live_history.append(self.live.copy())
        return images

    # ---- the mission record -------------------------------------------------------------------
    def record(self) -> dict:
        """Arrays describing the mission so far (what the sim writes to its record file)."""
        n_steps = len(self.action_history)
        return {
            'seed': np.int64(self.config.seed), 'scenario': np.str_(self.scenario),
            'n_agents': np.int64(self.n_agents), 'budget': np.int64(self.config.budget),
            'steps': np.int64(self.step),
            'truth': self.truth, 'interest': self.interest, 'seen': self.seen,
            'global_logodds': self.global_map.logodds[0].copy(),
            'nodes': np.asarray(self.node_history, dtype=np.int64),                    # (T + 1, N, 3)
            'positions': self.lattice.position(np.asarray(self.node_history)),         # (T + 1, N, 3)
            'actions': np.asarray(self.action_history, dtype=np.int64).reshape(n_steps, self.n_agents),
            'rewards': np.asarray(self.reward_history, dtype=np.float64),
            'weighted_entropy': np.asarray(self.weighted_entropy_history, dtype=np.float64),
            'interest_entropy': np.asarray(self.interest_entropy_history, dtype=np.float64),
            'live': np.asarray(self.live_history, dtype=bool).reshape(-1, self.n_agents),
            'failed_agents': np.asarray(self.failed_agents, dtype=np.int64),
        }
