"""Many multi-UAV mapping missions stepped at once, in process: sim core + agent core, no DDS.

This is the world that training, evaluation and ADR map collection step; read it beside `world.py`,
the per-mission form the sim node steps (the same step, one mission at a time, with failures).
`uav_ipp_train.learning.env.MultiUAVMappingEnv` wraps one mission as a PettingZoo `ParallelEnv`, and
`team_policies.py` makes every UAV decide as its agent node would. A mission step is the same as in
the ROS graph:

1. every UAV's chosen action is made collision-free (`lattice.resolve_moves`) and executed;
2. every UAV takes one measurement at its new pose (the sim's noisy camera);
3. it fuses its own measurement, then the int8 radio patches of the teammates within range this
   step (3D distance, optional link failure), in ascending sender order - the order the agent node
   uses too, which matters once cells saturate at the log-odds clip;
4. the fused global map receives every measurement, and the team reward (paper Eq. 1) is computed
   from its weighted entropy before and after these measurements: the measurements taken *after*
   the step's actions, so rewards do not lag a step (a defect of the reference code).

`reset` takes one measurement at the start poses, so a budget of B actions yields B + 1 measurements.
Maps: each mission owns N + 1 maps of one `BeliefStack` (N agents' beliefs, then the global map),
so every update of a step is one kernel call whatever the batch size. A step has no Python loop over
missions or agents except each mission's own noise draws (split over the numba threads' count of Python
threads, numpy fills without the GIL): one sensor kernel over all footprints (a
truth stack), three-entry increment tables per measurement, one belief kernel that updates different
maps on different numba threads. Results do not depend on the batch size, the slot or the thread count
(uav_ipp_sim/test/test_batched_world.py); `bench/bench_env.py` measures the speed.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from uav_ipp_agent.belief import TOTAL_INTEREST_ENTROPY, TOTAL_WEIGHTED_ENTROPY, BeliefStack, quantize_increments
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.features import PlanningGrid, actor_planes, critic_planes, map_channels
from uav_ipp_agent.lattice import N_ACTIONS, Lattice, resolve_moves, sample_start_nodes, team_action_masks
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.planners import LookaheadGains

from .comms_model import CommsModel, neighbour_matrix
from .metrics import mission_metrics
from .sensor import CameraSensor, class_likelihoods
from .terrain import make_terrain
from .world import mission_rngs, team_reward  # one definition for the env and the sim node


@dataclass
class StepResult:
    """Outcome of one team step of every mission."""

    rewards: np.ndarray           # (E,) team reward
    terminated: np.ndarray        # (E,) bool: budgets spent
    executed_actions: np.ndarray  # (E, N) actions actually flown (HOLD = -1 where none was free)
    entropy_reduction: np.ndarray  # (E,) relative weighted-entropy reduction u of the global map


_NOISE_POOLS: dict[int, ThreadPoolExecutor] = {}


def _noise_pool(threads: int) -> ThreadPoolExecutor:
    """One shared pool per thread count for the per-mission noise draws (`BatchedMissions._draw_noise`)."""
    if threads not in _NOISE_POOLS:
        _NOISE_POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix='uav-ipp-noise')
    return _NOISE_POOLS[threads]


@numba.njit(cache=True, nogil=True)
def _classes_present(classes, n_classes):
    """(n, n_classes) bool: which class codes occur in each of the n images (n, P, P)."""
    present = np.zeros((classes.shape[0], n_classes), dtype=np.bool_)
    for k in range(classes.shape[0]):
        flags = 0
        image = classes[k]
        for r in range(image.shape[0]):
            for c in range(image.shape[1]):
                flags |= 1 << image[r, c]
        for v in range(n_classes):
            present[k, v] = (flags >> v) & 1
    return present


@numba.njit(cache=True, nogil=True)
def _decode_classes(classes, table_a, table_b, out_a, out_b):
    """out_x[k, r, c] = table_x[k, classes[k, r, c]] for class codes 0, 1, 2 (selects, no gathers)."""
    for k in range(classes.shape[0]):
        a0, a1, a2 = table_a[k, 0], table_a[k, 1], table_a[k, 2]
        b0, b1, b2 = table_b[k, 0], table_b[k, 1], table_b[k, 2]
        for r in range(classes.shape[1]):
            codes = classes[k, r]
            row_a = out_a[k, r]
            row_b = out_b[k, r]
            for c in range(codes.shape[0]):
                code = codes[c]
                row_a[c] = a0 if code == 0 else (a1 if code == 1 else a2)
                row_b[c] = b0 if code == 0 else (b1 if code == 1 else b2)


@numba.njit(cache=True, nogil=True)
def _mark_rectangles(masks, mask_index, bounds):
    """masks[mask_index[k], r0:r1, c0:c1] = True for bounds[k] = (r0, r1, c0, c1)."""
    for k in range(bounds.shape[0]):
        mask = masks[mask_index[k]]
        for r in range(bounds[k, 0], bounds[k, 1]):
            row = mask[r]
            for c in range(bounds[k, 2], bounds[k, 3]):
                row[c] = True


class BatchedMissions:
    """E missions of one configuration; all per-mission arrays have a leading E axis."""

    def __init__(self, config: MissionConfig, n_envs: int = 1):
        self.config = config
        self.n_envs = n_envs
        self.n_agents = config.n_agents
        self.budget = config.budget
        self.lattice = Lattice.from_config(config)
        self.camera = CameraModel(config)
        self.sensor = CameraSensor(config)
        self.grid = PlanningGrid(config)
        self.lookahead = LookaheadGains.shared(config)
        e, n, g = n_envs, self.n_agents, config.grid_size
        self.maps_per_env = n + 1
        self.stack = BeliefStack(config, e * (n + 1), pool_shape=self.grid.shape, n_interest_slots=e)
        self.agent_maps = (np.arange(e)[:, None] * (n + 1) + np.arange(n)[None, :])   # (E, N)
        self.global_maps = np.arange(e) * (n + 1) + n                               # (E,)
        for env in range(e):
            self.stack.map_interest[self.global_maps[env]] = env
        self.truth = np.zeros((e, g, g), dtype=np.uint8)
        self._seen = np.zeros((e, g, g), dtype=bool)
        self._seen_pending: list[tuple[np.ndarray, np.ndarray]] = []  # (missions, bounds) not yet marked
        self.nodes = np.zeros((e, n, 3), dtype=np.int64)
        self.remaining = np.zeros((e, n), dtype=np.int64)
        self.steps = np.zeros(e, dtype=np.int64)
        self.links = np.zeros((e, n, n), dtype=bool)
        self.bounds = np.zeros((e, n, 4), dtype=np.int64)
        self.seeds = np.zeros(e, dtype=np.int64)
        self.scenario_info: list[dict] = [{} for _ in range(e)]
        self._rngs: list[dict] = [mission_rngs(0) for _ in range(e)]
        self._comms = [CommsModel(config, rngs['comms']) for rngs in self._rngs]
        # Footprints, poses and accuracy of every lattice node, computed once: a step only looks up
        # the nodes the UAVs are at.
        self._node_poses = self.lattice.position(self.lattice.all_nodes())
        self._node_footprints = self.camera.footprints(self._node_poses)
        self._node_accuracy = self.camera.accuracy(self._node_poses[:, 2])
        # row i: agent i's own measurement first, then the teammates in ascending order
        self._fusion_order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)],
                                      dtype=np.int64).reshape(n, n)

    # ---- lifecycle -------------------------------------------------------------------------
    def reset(self, seeds, envs=None) -> None:
        """Start new missions with `seeds` in missions `envs` (default all): terrain, start poses, first
        measurement. The same seed gives the same mission wherever it sits in the batch."""
        envs = np.arange(self.n_envs) if envs is None else np.atleast_1d(envs)
        seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), envs.shape)
        for env, seed in zip(envs, seeds):
            rngs = mission_rngs(int(seed))
            self._rngs[env] = rngs
            self._comms[env] = CommsModel(self.config, rngs['comms'])
            terrain = make_terrain(self.config, rngs['terrain'])
            self.truth[env] = terrain.target
            self.scenario_info[env] = dict(terrain.info, scenario=terrain.scenario)
            self.stack.set_interest(env, terrain.interest, refresh=False)  # reset below sets totals
            self.nodes[env] = sample_start_nodes(self.config, rngs['starts'])
            self.seeds[env] = seed
        self.remaining[envs] = self.budget
        self.steps[envs] = 0
        self._drop_pending_seen(envs)
        self._seen[envs] = False
        self.stack.reset(np.concatenate([self.agent_maps[envs].ravel(), self.global_maps[envs]]))
        self._measure_and_share(envs)

    def step(self, actions) -> StepResult:
        """One team step of every mission with actions (E, N) in 0..5."""
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs, self.n_agents)
        if np.any(self.remaining <= 0):
            raise RuntimeError('step() on a finished mission: reset it first')
        executed, self.nodes = resolve_moves(self.lattice, self.nodes, actions, self.action_masks())
        self.remaining -= 1
        self.steps += 1
        before = self.stack.totals[self.global_maps, TOTAL_WEIGHTED_ENTROPY].copy()
        self._measure_and_share(np.arange(self.n_envs))
        after = self.stack.totals[self.global_maps, TOTAL_WEIGHTED_ENTROPY]
        rewards, reduction = team_reward(self.config, before, after)
        return StepResult(rewards=rewards.astype(np.float32), terminated=self.remaining[:, 0] <= 0,
                          executed_actions=executed, entropy_reduction=reduction)

    # ---- the measurement / radio core of a step ----------------------------------------------
    def _measure_and_share(self, envs: np.ndarray) -> None:
        """Measurements of every UAV of missions `envs`, fused into own, teammates' and global maps.

        No Python loop over missions except the per-mission noise draws (each mission has its own
        generator) and link failures: one sensor kernel over all footprints, increments from
        three-entry tables, one belief kernel for every update of the step."""
        k, n = len(envs), self.n_agents
        pixels = self.config.camera.pixels
        flat = self.lattice.node_index(self.nodes[envs]).reshape(-1)            # (k N,)
        poses = self._node_poses[flat]
        footprints = self._node_footprints.take(flat)
        accuracy = self._node_accuracy[flat]
        noise = np.empty((k * n, pixels, pixels), dtype=np.float32)
        self._draw_noise(envs, noise.reshape(k, n, pixels, pixels))
        classes = self.sensor.classify(self.truth, footprints, accuracy, noise,
                                       truth_index=np.repeat(envs, n))
        self.links[envs] = self._links(envs, poses.reshape(k, n, 3))

        # Own increments: logit of the three likelihoods a footprint can report. Radio increments:
        # the same values through the radio quantization, whose scale is the peak |increment| of
        # the values the image actually contains (exactly what `quantize_increments` of the image
        # gives, see test_env).
        own_table = likelihood_to_logodds(class_likelihoods(accuracy), self.stack.clip)  # (k N, 3)
        present = _classes_present(classes, own_table.shape[1])
        radio_table = quantize_increments(np.where(present, own_table, 0.0)[:, None, :])[2][:, 0]
        increments = np.empty((2, k * n, pixels, pixels), dtype=np.float32)
        _decode_classes(classes, own_table, radio_table, increments[0], increments[1])

        # Updates per map in fusion order: an agent's own measurement, then the teammates it hears
        # in ascending sender order (radio increments); the global map gets every measurement.
        heard = self.links[envs] | np.eye(n, dtype=bool)                         # (k, N, N)
        candidate = self._fusion_order                                          # (N, N)
        take = np.take_along_axis(heard, np.broadcast_to(candidate, heard.shape), axis=2)
        slot_idx, agent_idx, position = np.nonzero(take)
        sender = candidate[agent_idx, position]
        sources = slot_idx * n + sender
        agent_updates = self.agent_maps[envs[slot_idx], agent_idx]
        radio = sender != agent_idx
        all_sources = np.arange(k * n)
        maps = np.concatenate([agent_updates, np.repeat(self.global_maps[envs], n)])
        footprint_index = np.concatenate([sources, all_sources])
        increment_index = np.concatenate([sources + radio * (k * n), all_sources])
        self.stack.apply(maps, footprints, increments.reshape(2 * k * n, pixels, pixels),
                         footprint_index, increment_index)

        bounds = footprints.bounds.reshape(k, n, 4)
        self.bounds[envs] = bounds
        self._seen_pending.append((np.repeat(envs, n), footprints.bounds))

    def _draw_noise(self, envs: np.ndarray, out: np.ndarray) -> None:
        """out[slot] = the sensor noise of mission envs[slot]'s UAVs, from that mission's own generator.

        With more than one numba thread the missions are split over that many threads (numpy fills without
        the GIL): each generator still fills only its own mission's slice, so the draws do not change."""
        def fill(slots):
            for slot in slots:
                self.sensor.noise(out.shape[1], self._rngs[envs[slot]]['sensor'], out=out[slot])

        threads = numba.get_num_threads()
        if threads > 1 and len(envs) >= 2 * threads:
            list(_noise_pool(threads).map(fill, np.array_split(np.arange(len(envs)), threads)))
        else:
            fill(range(len(envs)))

    @property
    def seen(self) -> np.ndarray:
        """(E, H, W) bool: cells under at least one camera footprint of the mission so far.

        Footprints are marked when this is read, not every step: most training runs never read it."""
        if self._seen_pending:
            missions, bounds = (np.concatenate(parts) for parts in zip(*self._seen_pending))
            self._seen_pending.clear()
            _mark_rectangles(self._seen, missions, bounds)
        return self._seen

    def _drop_pending_seen(self, envs: np.ndarray) -> None:
        """Forget the unmarked footprints of missions `envs` (they are being reset)."""
        if self._seen_pending:
            missions, bounds = (np.concatenate(parts) for parts in zip(*self._seen_pending))
            keep = ~np.isin(missions, envs)
            self._seen_pending = [(missions[keep], bounds[keep])] if keep.any() else []

    def _links(self, envs: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(k, N, N) links of missions `envs` at metric poses (k, N, 3): one batched distance test,
        or per mission when links fail at random (each mission draws from its own generator)."""
        if self.config.comms.failure_rate > 0:
            return np.stack([self._comms[env].links(poses[slot]) for slot, env in enumerate(envs)])
        return neighbour_matrix(poses, self.config.comms.range)

    # ---- what the agents and the critic see ---------------------------------------------------
    def action_masks(self) -> np.ndarray:
        """(E, N, 6) bool: in bounds and not onto a teammate heard this step."""
        return team_action_masks(self.lattice, self.nodes, known=self.links)

    def actor_observations(self, lookahead: bool = True) -> np.ndarray:
        """(E, N, 13, Bh, Bw) float32 actor planes (features.ACTOR_PLANES).

        lookahead=False leaves the 6 lookahead planes zero instead of computing them: an actor that does not
        read them (`ActorInputSpec.lookahead` off, the paper's) decides the same, and the footprint sums of
        the gains are most of the planes' cost (bench_env)."""
        e, n = self.n_envs, self.n_agents
        team_nodes = np.repeat(self.nodes, n, axis=0)                 # (E N, N, 3)
        team_bounds = np.repeat(self.bounds, n, axis=0)
        pooled = self.stack.pooled_mean()[self.agent_maps.ravel()]
        if lookahead:
            lookahead = self.lookahead.normalized(self.stack.logodds, self.agent_maps.ravel(),
                                                  self.nodes.reshape(-1, 3), self.action_masks().reshape(e * n, -1))
        else:
            lookahead = np.zeros((e * n, N_ACTIONS), np.float32)
        planes = actor_planes(self.grid, np.tile(np.arange(n), e), n, self.remaining.ravel(), self.budget,
                              self.nodes.reshape(-1, 3), team_nodes, self.links.reshape(e * n, n), pooled,
                              self.bounds.reshape(-1, 4), team_bounds, lookahead)
        return planes.reshape(e, n, *planes.shape[1:])

    def critic_state(self) -> np.ndarray:
        """(E, 5, Bh, Bw) float32 global state for the centralized critic (features.CRITIC_PLANES)."""
        pooled = self.stack.pooled_mean()[self.global_maps]
        return critic_planes(self.grid, self.nodes, self.remaining, self.budget, pooled, self.bounds)

    def map_channels(self, env: int, agent: int) -> np.ndarray:
        """(4, H, W) full-resolution map channels of one agent, the input of learned ADR encoders."""
        known = self.links[env, agent]
        return map_channels(self.stack, int(self.agent_maps[env, agent]), self.bounds[env, agent],
                            self.bounds[env], known)

    def encoder_inputs(self, size: int) -> np.ndarray:
        """(E, N, 4, size, size) float32: every agent's map channels area-resampled to an ADR encoder's input
        size, from the incrementally kept area grid (`BeliefStack.area_channels`; the first call switches
        it on): what `map_channels` followed by the encoder's own downsampling gives, without a full-map pass."""
        self.stack.enable_area(size)
        e, n = self.n_envs, self.n_agents
        team_bounds = np.broadcast_to(self.bounds[:, None], (e, n, n, 4)).reshape(e * n, n, 4)
        return self.stack.area_channels_batch(self.agent_maps.reshape(-1), self.bounds.reshape(e * n, 4), team_bounds,
                                              self.links.reshape(e * n, n)).reshape(e, n, 4, size, size)

    @property
    def mission_nbytes(self) -> int:
        """Bytes of the per-mission arrays (maps and their statistics, truth, interest, poses, ...), all missions:
        what one more mission at once costs, next to the libraries' fixed share (bench_env, bench_training)."""
        stack = self.stack
        arrays = [stack.logodds, stack.pooled, stack.totals, stack.interest, stack.area, self.truth, self._seen,
                  self.nodes, self.links, self.bounds, self.remaining, self.steps, self.seeds]
        return sum(array.nbytes for array in arrays if array is not None)

    @property
    def encoder_input_size(self) -> int:
        """The size the area grid is kept at (0 before the first `encoder_inputs`); another size switches it."""
        return self.stack.area_size

    def agent_logodds(self, env: int, agent: int) -> np.ndarray:
        """(H, W) view of one agent's belief log-odds."""
        return self.stack.logodds[self.agent_maps[env, agent]]

    def global_logodds(self, env: int) -> np.ndarray:
        """(H, W) view of a mission's fused global map."""
        return self.stack.logodds[self.global_maps[env]]

    def interest_entropy(self) -> np.ndarray:
        """(E,) interest-weighted entropy sum (bits) of the global maps, kept incrementally."""
        return self.stack.totals[self.global_maps, TOTAL_INTEREST_ENTROPY].copy()

    def interest_totals(self) -> np.ndarray:
        """(E,) float64 sum of each mission's interest weights (normalizes `interest_entropy`)."""
        return np.array([float(self.stack.interest[env].sum()) for env in range(self.n_envs)])

    def metrics(self, env: int) -> dict:
        """Evaluation metrics of one mission's global map against its ground truth."""
        return mission_metrics(self.global_logodds(env), self.truth[env], self.stack.interest[env],
                               self.seen[env])

    def all_metrics(self, envs=None) -> dict[str, np.ndarray]:
        """`metrics` of missions `envs` (default all): float64 per metric name, in `envs`' order; {} for none."""
        rows = [self.metrics(int(env)) for env in (range(self.n_envs) if envs is None else envs)]
        return {name: np.array([row[name] for row in rows], dtype=np.float64) for name in (rows[0] if rows else ())}

    def lattice_nodes(self) -> np.ndarray:
        """(E, N, 3) lattice node of every UAV (a copy of `nodes`)."""
        return self.nodes.copy()

    @property
    def n_actions(self) -> int:
        return N_ACTIONS
