"""What one UAV does every mission step, free of ROS: the core of the agent node.

The in-process env (uav_ipp_sim.batched_world.BatchedMissions) is the reference this must match: for
the same seed, planner and a loss-free radio, an `OnboardAgent` fed by the ROS graph ends with the
same trajectory and a bit-identical belief map (tests/test_graph_parity.py). Step t on board UAV i:

1. measurement: a (P, P) likelihood image and the pose it was taken at (the node pairs them by
   header stamp) are validated, the pose is snapped to its lattice node, the image is fused into the
   belief right away, and the UAV's own radio packet for step t is built (`measure`);
2. teammates' step-t packets arrive in any order, possibly duplicated or late: each one is
   validated and buffered (`receive`), deduplicated by (sender, sequence): a re-delivery counts as a
   duplicate; a second, different packet under the same key is an alarm (`conflicting_packets`) and
   neither is fused, so no impostor can make a genuine packet a "duplicate". A packet may be at most
   `future_steps` = 1 ahead of the oldest undecided step (the sim steps once every live UAV answered, so
   a genuine teammate is never further ahead); a patch's scale is bounded by what a measurement gives;
3. the round closes: in the sim the comms relay sends a round-end marker for step t after it has
   handled every live UAV's step-t packet (forwarded, out of range or dropped) or after its own
   timeout; the relay publishes the marker on the same topic, through the same writer, after the
   forwarded packets, so reliable in-order delivery guarantees nothing of step t comes after it. On
   hardware there is no relay: the node closes the round after `comms_wait_timeout`;
4. `decide`: the buffered step-t patches are fused in ascending (sender, sequence) order -- the
   order BatchedMissions uses, which matters once cells saturate at the log-odds clip -- then the
   action mask (bounds, teammates heard this step), the features and the planner or actor give the
   action and the goal node. At step `budget` there is nothing left to decide: the agent is done.

Drivers mode (``fuse_on_arrival=True``: no sim, no relay, no rounds; the node's own clock and
`waypoint_cycle.WaypointCycle` drive it): a valid teammate packet (step in 0 .. budget, deduplicated by
(sender, sequence) over the whole mission, relay markers ignored) is fused into the belief as soon as
it arrives, in arrival order, and kept as that sender's latest packet; `decide` fuses nothing more
and treats a teammate as heard when its latest packet is for the previous step or later (its
position masks the moves and feeds the observation). ros2_ws/src/uav_ipp_agent/test/test_waypoint_cycle.py
checks this mode; the default (False) is the lock-step behaviour above, unchanged.

Radio packets and their fusion are `packets.py` (one format for the agent, bag analysis and
transition rebuilding).
"""
from __future__ import annotations

import math
import os
import pathlib
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from .belief import STAT_PROBABILITY, TOTAL_ENTROPY, BeliefMap, quantize_increments
from .camera import CameraModel
from .features import ACTOR_PLANES, PlanningGrid, actor_planes, map_channels
from .lattice import ACTION_DELTAS, Lattice, action_mask, apply_action
from .mission import MissionConfig
from .packets import (
    RELAY_SENDER_ID,
    TeamPacket,
    encode_patch,
    fuse_patches,
    max_patch_scale,
    packet_digest,
    patch_problem,
    step_problem,
)
from .planners import AgentView, LookaheadGains, make_planner
from .rejections import (
    CONFLICTING_PACKETS,
    COUNTERS,
    DUPLICATE_PACKETS,
    FUSED_PACKETS,
    REJECTED_IMAGES,
    REJECTED_PACKETS,
    REJECTED_POSES,
    Rejected,
)

PLANNER_NAMES = ('greedy', 'greedy_weighted', 'lawnmower', 'random', 'coma')
_PLANNER_STREAM = 0x706C616E    # 'plan': spawn_key of the random planner's stream


class PolicyLoadError(RuntimeError):
    """planner:=coma cannot run: the policy or encoder artifact is missing, corrupt or mismatching."""


@dataclass
class AgentObservation:
    """What a learned actor decides on: actor planes (features.ACTOR_PLANES), the mask, and the map
    channels for an ADR encoder (computed only when asked for): at full resolution, or area-resampled to the
    encoder's input size from the incrementally kept area grid (what flies: no full-map pass)."""

    planes: np.ndarray              # (13, Bh, Bw) float32
    action_mask: np.ndarray         # (6,) bool
    map_channels: Callable[[], np.ndarray]
    encoder_inputs: Callable[[], np.ndarray] | None = None   # (4, S, S), when the agent keeps an area grid


@dataclass
class Decision:
    """The outcome of one step's decision."""

    step: int
    action: int                     # 0..5; the planner's pick (masked)
    goal_node: np.ndarray           # (3,) next lattice node; the current node when no move is allowed
    goal_position: np.ndarray       # (3,) metres in `map`
    action_mask: np.ndarray         # (6,) bool
    heard: tuple[int, ...]          # teammates whose step-t packet was fused
    probabilities: np.ndarray | None = None  # (6,) policy probabilities (actor only)


# The trained actor shipped with the package (policies/README.md says how it was made and regenerated).
DEFAULT_POLICY = pathlib.Path(__file__).resolve().parent / 'policies' / 'default.pt'


def planner_rng(seed: int, agent_id: int) -> np.random.Generator:
    """The random planner's generator of one UAV, from the mission seed (same in env and graph)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_PLANNER_STREAM, int(agent_id))))


def make_decider(name: str, config: MissionConfig, agent_id: int, policy_path: str = '',
                 encoder_path: str = ''):
    """The planner a UAV flies with: a baseline by name, or 'coma' (the trained actor from
    `policy_path`); raises PolicyLoadError / ValueError with a message saying what is wrong."""
    if name == 'coma':
        return load_actor_planner(policy_path, encoder_path, config)
    if name not in PLANNER_NAMES:
        raise ValueError(f'unknown planner {name!r}; known: {", ".join(PLANNER_NAMES)}')
    return make_planner(name, config, planner_rng(config.seed, agent_id))


class ActorPlanner:
    """planner:=coma: the trained decentralized actor (uav_ipp_agent.actor.ActorPolicy), greedy in flight."""

    name = 'coma'

    def __init__(self, policy):
        self.policy = policy

    def reset(self, rng=None):
        pass

    @property
    def encoder_input_size(self) -> int | None:
        """S of the area-resampled map channels its encoder reads; None when it reads none."""
        return self.policy.encoder_input_size if self.policy.uses_map_channels else None

    def act_observed(self, observation: AgentObservation) -> tuple[int, np.ndarray]:
        features = None
        if self.policy.uses_map_channels:
            features = (self.policy.encode_inputs(observation.encoder_inputs()[None])
                        if observation.encoder_inputs is not None
                        else self.policy.encode_maps(observation.map_channels()[None]))
        probs = self.policy.probabilities(observation.planes[None], observation.action_mask[None], features)[0]
        return int(np.argmax(probs)), probs


def load_actor_planner(policy_path: str, encoder_path: str, config: MissionConfig) -> ActorPlanner:
    """Load the COMA actor for planner:=coma (policy_path '' = the shipped DEFAULT_POLICY), or raise
    PolicyLoadError saying why it cannot fly."""
    policy_path = policy_path or str(DEFAULT_POLICY)
    if not os.path.isfile(policy_path):
        raise PolicyLoadError(f'policy artifact {policy_path} does not exist')
    if encoder_path and not os.path.isfile(encoder_path):
        raise PolicyLoadError(f'encoder artifact {encoder_path} does not exist')
    try:
        from . import actor  # torch: imported only when a learned policy flies
    except ImportError as error:
        raise PolicyLoadError(f'cannot load policy {policy_path}: the actor module is unavailable ({error})') from error
    try:
        policy = actor.ActorPolicy.load(policy_path, encoder_path or None,
                                        expected_grid_shape=PlanningGrid(config).shape)
    except Exception as error:  # corrupted zip, wrong format, checksum, shape mismatch: all refuse to fly
        raise PolicyLoadError(f'cannot load policy {policy_path}: {error}') from error
    return ActorPlanner(policy)


def snap_to_lattice(lattice: Lattice, position, area_size: float, tolerance: float) -> np.ndarray:
    """The lattice node (3,) of a metric position (3,), or Rejected(REJECTED_POSES) when it is not
    finite, outside the area, or further than `tolerance` metres from every node."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise Rejected(REJECTED_POSES, f'pose {p.tolist()} is not a finite 3D position')
    if not (-tolerance <= p[0] <= area_size + tolerance and -tolerance <= p[1] <= area_size + tolerance):
        raise Rejected(REJECTED_POSES, f'pose ({p[0]:.2f}, {p[1]:.2f}) m is outside the {area_size:g} m area')
    altitudes = np.asarray(lattice.altitudes)
    node = np.array([round(p[0] / lattice.spacing), round(p[1] / lattice.spacing),
                     int(np.argmin(np.abs(altitudes - p[2])))], dtype=np.int64)
    if not lattice.contains(node):
        raise Rejected(REJECTED_POSES, f'pose {p.tolist()} is outside the lattice')
    error = float(np.linalg.norm(lattice.position(node) - p))
    if error > tolerance:
        raise Rejected(REJECTED_POSES, f'pose {p.tolist()} is {error:.2f} m from the nearest lattice node '
                                       f'(tolerance {tolerance:g} m)')
    return node


class OnboardAgent:
    """One UAV's per-step logic (module doc). Counters: `counts[name]` for name in COUNTERS."""

    def __init__(self, config: MissionConfig, agent_id: int, decider, *, lattice_tolerance: float = 0.5,
                 max_patches: int = 4, future_steps: int = 1, fuse_on_arrival: bool = False):
        if not 0 <= agent_id < config.n_agents:
            raise ValueError(f'uav_id {agent_id} is not in 0 .. n_agents - 1 = {config.n_agents - 1}')
        self.config = config
        self.agent_id = agent_id
        self.decider = decider
        self.lattice = Lattice.from_config(config)
        self.camera = CameraModel(config)
        self.grid = PlanningGrid(config)
        self.belief = BeliefMap(config, pool_shape=self.grid.shape)
        self.lookahead = LookaheadGains.shared(config)
        size = getattr(decider, 'encoder_input_size', None)
        if size:  # an ADR actor: keep its encoder's input resolution up to date as measurements land
            self.belief.stack.enable_area(size)
        self._compile_decision_kernels()
        self.lattice_tolerance = lattice_tolerance
        self.max_patches = max_patches
        self.future_steps = future_steps
        self.fuse_on_arrival = bool(fuse_on_arrival)
        max_side = float(self.camera.footprint_side(max(config.altitudes)))
        # Largest footprint in cells along one axis, plus rounding slack.
        self.max_patch_side = min(config.grid_size, int(math.ceil(max_side / config.cell_size)) + 2)
        self.max_patch_scale = max_patch_scale(config.belief.logodds_clip)
        self.counts = {name: 0 for name in COUNTERS}
        self.last_rejection = ''
        self.step = -1                  # index of the latest measurement taken
        self.sequence = 0               # next own packet sequence number
        self.node: np.ndarray | None = None
        self.position: np.ndarray | None = None
        self.own_bounds = np.zeros(4, np.int64)
        self._decided = True            # the latest step's round has been fused (and decided)
        self._pending: dict[int, dict[tuple[int, int], tuple[TeamPacket, bytes]]] = {}
        self._closed_rounds: set[int] = set()
        self._recent_keys: dict[int, dict[tuple[int, int], bytes]] = {}   # step -> key -> digest, fused
        self._conflicted: set[tuple[int, int]] = set()   # keys with two different packets: never fused
        self._last_increments: np.ndarray | None = None
        # Drivers mode (fuse_on_arrival): every (sender, sequence) fused so far, and each sender's latest packet.
        self._seen_keys: dict[tuple[int, int], bytes] = {}
        self._latest: dict[int, TeamPacket] = {}
        # History, index = step: node and map entropy after fusing the step; decisions per step.
        self.node_history: list[np.ndarray] = []
        self.entropy_history: list[float] = []
        self.decisions: list[Decision] = []
        self.observations: list[np.ndarray] = []

    # ---- state ------------------------------------------------------------------------------
    @property
    def remaining(self) -> int:
        """Actions left after the latest measurement."""
        return self.config.budget - max(self.step, 0)

    @property
    def done(self) -> bool:
        """The last measurement (step == budget) is fused: nothing left to decide."""
        return self.step >= self.config.budget and self._decided

    @property
    def awaiting_round(self) -> bool:
        """Measured this step, teammates' packets not fused yet."""
        return not self._decided

    @property
    def round_closed(self) -> bool:
        return self.step in self._closed_rounds

    def mean_entropy_nats(self) -> float:
        """Mean binary entropy of the belief per cell, in nats (AgentStatus.map_entropy)."""
        return self.belief.total_entropy / self.config.grid_size ** 2 * math.log(2.0)

    def _reject(self, counter: str, message: str):
        self.counts[counter] += 1
        self.last_rejection = message
        raise Rejected(counter, message)

    # ---- 1. own measurement -------------------------------------------------------------------
    def check_image(self, height: int, width: int, encoding: str, is_bigendian: int, row_step: int,
                    data) -> np.ndarray:
        """Validate a camera image (sensor_msgs/Image fields) and return its (P, P) float32
        likelihood; raises Rejected (counted) on a wrong size, encoding, NaN or out-of-range pixel."""
        p = self.config.camera.pixels
        if height != p or width != p:
            self._reject(REJECTED_IMAGES, f'image is {width}x{height}, the camera gives {p}x{p}')
        if encoding != '32FC1':
            self._reject(REJECTED_IMAGES, f"image encoding {encoding!r}, expected '32FC1' (target likelihood)")
        if row_step != 4 * p or len(data) != 4 * p * p:
            self._reject(REJECTED_IMAGES, f'image has step {row_step} and {len(data)} bytes, expected '
                                          f'{4 * p} and {4 * p * p}')
        dtype = '>f4' if is_bigendian else '<f4'
        image = np.frombuffer(data, dtype=dtype).reshape(p, p).astype(np.float32)
        if not np.all(np.isfinite(image)):
            self._reject(REJECTED_IMAGES, 'image has NaN or infinite pixels')
        if image.min() < 0.0 or image.max() > 1.0:
            self._reject(REJECTED_IMAGES, f'image likelihood outside [0, 1]: {image.min():g} .. {image.max():g}')
        return image

    def check_pose(self, position, frame_id: str = 'map') -> np.ndarray:
        """Validate a pose (frame, finite, inside the area, on the lattice); its node or Rejected."""
        if frame_id != 'map':
            self._reject(REJECTED_POSES, f"pose in frame {frame_id!r}, expected 'map'")
        try:
            return snap_to_lattice(self.lattice, position, self.config.area_size, self.lattice_tolerance)
        except Rejected as rejection:
            self._reject(rejection.counter, str(rejection))

    def measure(self, position, likelihood: np.ndarray) -> TeamPacket:
        """Start the next step: fuse the own measurement taken at `position` and return the packet
        that tells the teammates about it. Call `check_pose` / `check_image` first."""
        if self.done:
            raise RuntimeError('measure() after the last step')
        if not self._decided:
            raise RuntimeError(f'measure() while step {self.step} is still undecided')
        node = snap_to_lattice(self.lattice, position, self.config.area_size, self.lattice_tolerance)
        self.step += 1
        self._decided = False
        self.node = node
        self.position = np.asarray(position, dtype=np.float64).reshape(3).copy()
        footprints = self.camera.footprints(self.lattice.position(node))
        self.own_bounds = footprints.bounds[0].astype(np.int64)
        increments = self.belief.update(footprints, np.asarray(likelihood, dtype=np.float32))
        self._last_increments = increments
        codes, scale, _ = quantize_increments(increments)
        packet = TeamPacket(self.agent_id, self.sequence, self.step, self.position.copy(), self.remaining,
                            (encode_patch(footprints, codes, float(scale)),))
        self.sequence += 1
        self._forget_old_rounds()
        return packet

    # ---- 2./3. teammates' packets and the round end --------------------------------------------
    def receive(self, packet: TeamPacket) -> bool:
        """Buffer a teammate's packet (or take a relay round-end marker). False for a duplicate;
        raises Rejected (counted) for an unknown sender, a stale or far-future step, an oversized
        or malformed packet. With fuse_on_arrival the packet is fused at once (module doc), a
        marker is ignored (False) and only a step outside 0 .. budget is out of window."""
        if packet.sender == RELAY_SENDER_ID:
            if self.fuse_on_arrival:
                return False
            self.close_round(packet.step)
            return True
        if not 0 <= packet.sender < self.config.n_agents or packet.sender == self.agent_id:
            self._reject(REJECTED_PACKETS, f'packet from unknown sender {packet.sender} '
                                           f'(team 0..{self.config.n_agents - 1}, self {self.agent_id})')
        if self.fuse_on_arrival:
            problem = step_problem(packet.step, self.config.budget)
            if problem:
                self._reject(REJECTED_PACKETS, f'packet from {packet.sender} for step {packet.step}: {problem}')
        else:
            expected = self.step + 1 if self._decided else self.step  # oldest step whose patches are still fused
            if packet.step < expected:
                self._reject(REJECTED_PACKETS, f'stale packet from {packet.sender} for step {packet.step} '
                                               f'(step {expected - 1} is decided)')
            if packet.step > expected + self.future_steps:
                self._reject(REJECTED_PACKETS, f'packet from {packet.sender} for step {packet.step} is too far '
                                               f'ahead of step {expected}')
        if len(packet.patches) > self.max_patches:
            self._reject(REJECTED_PACKETS, f'oversized packet from {packet.sender}: {len(packet.patches)} patches '
                                           f'(at most {self.max_patches})')
        for patch in packet.patches:
            problem = patch_problem(patch, self.config.grid_size, self.max_patch_side, self.max_patch_scale)
            if problem:
                self._reject(REJECTED_PACKETS, f'{problem} (from {packet.sender})')
        position = np.asarray(packet.position, dtype=np.float64)
        try:
            snap_to_lattice(self.lattice, position, self.config.area_size, self.lattice_tolerance)
        except Rejected as rejection:
            self._reject(REJECTED_PACKETS, f'packet from {packet.sender}: sender {rejection}')
        key, digest = (packet.sender, packet.sequence), packet_digest(packet)
        if self.fuse_on_arrival:
            return self._fuse_on_arrival(key, digest, packet)
        pending = self._pending.get(packet.step, {})
        seen = pending[key][1] if key in pending else next(
            (keys[key] for keys in self._recent_keys.values() if key in keys), None)
        self._check_duplicate(key, digest, seen)
        if seen is not None:
            return False
        self._pending.setdefault(packet.step, {})[key] = (packet, digest)
        return True

    def _check_duplicate(self, key: tuple[int, int], digest: bytes, seen: bytes | None):
        """Count a re-delivery (same digest); a different packet under a key already seen, or under a key in
        conflict, is an alarm: Rejected (conflicting_packets), and a buffered first copy is dropped too."""
        if key in self._conflicted or (seen is not None and seen != digest):
            for step_packets in self._pending.values():
                step_packets.pop(key, None)
            self._conflicted.add(key)
            self._reject(CONFLICTING_PACKETS, f'ALARM: two different packets claim sender {key[0]} sequence '
                                              f'{key[1]} (an impostor or a duplicate agent): neither is fused')
        if seen is not None:
            self.counts[DUPLICATE_PACKETS] += 1

    def _fuse_on_arrival(self, key: tuple[int, int], digest: bytes, packet: TeamPacket) -> bool:
        seen = self._seen_keys.get(key)
        self._check_duplicate(key, digest, seen)
        if seen is not None:
            return False
        self._seen_keys[key] = digest
        fuse_patches(self.belief.stack, 0, packet.patches)
        self.counts[FUSED_PACKETS] += 1
        latest = self._latest.get(packet.sender)
        if latest is None or packet.step >= latest.step:
            self._latest[packet.sender] = packet
        return True

    def close_round(self, step: int) -> None:
        """The relay (or the comms wait timeout) says every step-`step` packet has been delivered."""
        self._closed_rounds.add(int(step))

    def _forget_old_rounds(self):
        keep = self.step - 2
        self._closed_rounds = {s for s in self._closed_rounds if s >= keep}
        self._recent_keys = {s: k for s, k in self._recent_keys.items() if s >= keep}
        for s in [s for s in self._pending if s < self.step]:
            del self._pending[s]

    # ---- 4. fuse and decide ---------------------------------------------------------------------
    def fuse_round(self) -> dict[int, TeamPacket]:
        """Fuse the step's buffered patches in (sender, sequence) order; returns the teammates heard
        (sender -> its latest packet of the step)."""
        packets = self._pending.pop(self.step, {})
        heard: dict[int, TeamPacket] = {}
        for key in sorted(packets):
            packet = packets[key][0]
            fuse_patches(self.belief.stack, 0, packet.patches)
            self.counts[FUSED_PACKETS] += 1
            heard[packet.sender] = packet
        self._recent_keys[self.step] = {key: digest for key, (_, digest) in packets.items()}
        self._decided = True
        self.node_history.append(self.node.copy())
        self.entropy_history.append(self.mean_entropy_nats())
        return heard

    def _compile_decision_kernels(self) -> None:
        """One throwaway decision's kernels (lookahead gains, planes, area channels, the actor's forward) on the
        prior belief, so numba compiles them (or loads its cache) now, before the node reports ready: on a fresh
        install they would otherwise compile inside the first step's goal timeout. Changes no state."""
        n = self.config.n_agents
        nx, ny, _ = self.lattice.shape
        node = np.array([[nx // 2, ny // 2, 0]], np.int64)
        mask = action_mask(self.lattice, node[0], [])[None]
        planes = actor_planes(self.grid, np.array([self.agent_id]), n, np.array([self.config.budget]),
                              self.config.budget, node, np.zeros((1, n, 3), np.int64), np.zeros((1, n), bool),
                              self.belief.stack.pooled_mean(0)[None], np.zeros((1, 4), np.int64),
                              np.zeros((1, n, 4), np.int64),
                              self.lookahead.normalized(self.belief.stack.logodds, [0], node, mask))
        features = None
        if self.belief.stack.area_size:
            channels = self.belief.stack.area_channels(0, np.zeros(4, np.int64), np.zeros((n, 4), np.int64),
                                                       np.zeros(n, bool))
            if isinstance(self.decider, ActorPlanner):
                features = self.decider.policy.encode_inputs(channels[None])
        if isinstance(self.decider, ActorPlanner):
            self.decider.policy.probabilities(planes, mask, features)

    def observation(self, heard: Mapping[int, TeamPacket], mask: np.ndarray) -> AgentObservation:
        """Actor planes of this step, built exactly as BatchedMissions.actor_observations does."""
        n = self.config.n_agents
        team_nodes = np.zeros((1, n, 3), np.int64)
        team_known = np.zeros((1, n), bool)
        team_bounds = np.zeros((1, n, 4), np.int64)
        for sender, packet in heard.items():
            node = snap_to_lattice(self.lattice, packet.position, self.config.area_size, self.lattice_tolerance)
            team_nodes[0, sender] = node
            team_known[0, sender] = True
            team_bounds[0, sender] = self.camera.footprints(self.lattice.position(node)).bounds[0]
        planes = actor_planes(self.grid, np.array([self.agent_id]), n, np.array([self.remaining]),
                              self.config.budget, self.node[None], team_nodes, team_known,
                              self.belief.stack.pooled_mean(0)[None], self.own_bounds[None], team_bounds,
                              self.lookahead.normalized(self.belief.stack.logodds, [0], self.node[None], mask[None]))[0]
        stack, own, bounds, known = self.belief.stack, self.own_bounds, team_bounds[0], team_known[0]
        return AgentObservation(planes, mask.copy(), lambda: map_channels(stack, 0, own, bounds, known),
                                (lambda: stack.area_channels(0, own, bounds, known)) if stack.area_size else None)

    def fresh_teammates(self) -> dict[int, TeamPacket]:
        """Drivers mode: the teammates heard now (sender -> latest packet, for step >= self.step - 1)."""
        return {s: p for s, p in sorted(self._latest.items()) if p.step >= self.step - 1}

    def _close_step_on_arrival(self) -> dict[int, TeamPacket]:
        # Drivers mode: the patches are already fused on arrival; close the step like fuse_round does.
        self._decided = True
        self.node_history.append(self.node.copy())
        self.entropy_history.append(self.mean_entropy_nats())
        return self.fresh_teammates()

    def decide(self) -> Decision | None:
        """Fuse the round (lock-step mode) and pick the next move; None when the budget is spent (agent done)."""
        if self._decided:
            raise RuntimeError(f'decide() with no undecided step (step {self.step})')
        heard = self._close_step_on_arrival() if self.fuse_on_arrival else self.fuse_round()
        if self.remaining <= 0:
            return None
        teammate_nodes = {s: tuple(int(v) for v in snap_to_lattice(self.lattice, p.position, self.config.area_size,
                                                                     self.lattice_tolerance))
                          for s, p in heard.items()}
        mask = action_mask(self.lattice, self.node, list(teammate_nodes.values()))
        observation = self.observation(heard, mask)
        self.observations.append(observation.planes)
        self.last_observation = observation      # its map channels feed an ADR encoder (trainer replay)
        probabilities = None
        if isinstance(self.decider, ActorPlanner):
            action, probabilities = self.decider.act_observed(observation)
        else:
            view = AgentView(agent_id=self.agent_id, node=tuple(int(v) for v in self.node),
                             logodds=self.belief.logodds, action_mask=mask, remaining_budget=self.remaining,
                             teammate_nodes=teammate_nodes, step=self.step)
            action = int(self.decider.act(view))
        if not 0 <= action < len(ACTION_DELTAS):
            raise ValueError(f'planner returned action {action}, not in 0..{len(ACTION_DELTAS) - 1}')
        if mask.any():
            if not mask[action]:  # planners and the masked actor never do this; keep the UAV safe anyway
                action = int(np.flatnonzero(mask)[0])
            goal = apply_action(self.node, action)
        else:  # boxed in: ask to hold (the sim / flight controller keeps the UAV where it is)
            goal = self.node.copy()
        decision = Decision(self.step, action, goal, self.lattice.position(goal), mask,
                            tuple(sorted(heard)), probabilities)
        self.decisions.append(decision)
        return decision

    # ---- outputs --------------------------------------------------------------------------------
    def probability_map(self) -> np.ndarray:
        """(H, W) float32 P(target) of the belief."""
        return self.belief.stack.map_stat(0, STAT_PROBABILITY)

    def record(self) -> dict:
        """Arrays describing this UAV's mission so far (what the node writes at the end)."""
        n_dec = len(self.decisions)
        planes_shape = (0, len(ACTOR_PLANES), *self.grid.shape)
        return {
            'uav_id': np.int64(self.agent_id), 'steps': np.int64(self.step),
            'logodds': self.belief.logodds.copy(),
            'nodes': np.asarray(self.node_history, dtype=np.int64).reshape(-1, 3),
            'map_entropy': np.asarray(self.entropy_history, dtype=np.float64),
            'actions': np.asarray([d.action for d in self.decisions], dtype=np.int64),
            'goal_nodes': np.asarray([d.goal_node for d in self.decisions], dtype=np.int64).reshape(n_dec, 3),
            'action_masks': np.asarray([d.action_mask for d in self.decisions], dtype=bool).reshape(n_dec, 6),
            'heard': np.asarray([[s in d.heard for s in range(self.config.n_agents)] for d in self.decisions],
                                dtype=bool).reshape(n_dec, self.config.n_agents),
            'observations': (np.asarray(self.observations, dtype=np.float32) if self.observations
                             else np.zeros(planes_shape, np.float32)),
            # policy probabilities of each decision (actor only; NaN for the baseline planners)
            'probabilities': np.asarray([d.probabilities if d.probabilities is not None else np.full(6, np.nan)
                                         for d in self.decisions], dtype=np.float64).reshape(n_dec, 6),
            **{name: np.int64(count) for name, count in self.counts.items()},
            'total_entropy_bits': np.float64(self.belief.stack.totals[0, TOTAL_ENTROPY]),
        }
