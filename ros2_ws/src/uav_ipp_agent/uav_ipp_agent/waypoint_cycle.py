"""One UAV's own-clock waypoint cycle (drivers mode), free of ROS: fly, settle, capture, measure, decide.

Driven only by what a real UAV has -- pose samples, camera images, teammates' packets and a clock
(`now`, float seconds; the node passes its ROS clock, sim time in the sim) -- a `WaypointCycle` runs an
`OnboardAgent` built with ``fuse_on_arrival=True`` (teammates' packets are fused when they arrive; a
decision never waits for them). States (`CycleState`):

* WAITING  no valid pose yet. The first valid pose makes the lattice node nearest to it the first
  waypoint (the UAV is expected to start on a node); it is commanded only when the pose is farther
  than `arrival_tolerance` from it. -> FLYING.
* FLYING   a waypoint is commanded; a pose within `arrival_tolerance` of it -> SETTLING.
* SETTLING a pose leaving the tolerance -> FLYING; a pose stamped `settle_time` after the first one
  inside it -> CAPTURE (counted `waypoints_reached`; that pose's stamp is the arrival stamp).
* CAPTURE  waiting for a usable image: stamped at or after the arrival, with buffered pose samples at
  or before and at or after its stamp, each within `max_image_pose_skew` (an image newer than the
  newest pose, within the skew, waits as the one pending image and is retried on every pose), and
  the pose interpolated at its stamp within `arrival_tolerance` of the waypoint. The first such image
  is measured (`OnboardAgent.measure`, own packet out) and `decide` runs at once: the next waypoint is
  commanded (goal stamped with the image stamp) -> FLYING, or the budget is spent -> DONE.
* DONE     the budget is spent; HOLDING: a waypoint was not reached within `waypoint_timeout` after
  `max_waypoint_retries` re-commands -- the fallback is to hold and give up the rest of the budget,
  never to hang. Both are final and reported once with ``finished=True``.

One measurement per waypoint: the budget counts waypoints reached (`OnboardAgent.step`), never frames.
Refused input raises `Rejected`, counted in the core's counters (poses: wrong frame, not a finite 3D
position, outside the area, stamp farther than `max_stamp_age` from now -> REJECTED_POSES; images with
such stamps -> REJECTED_IMAGES; packets: `OnboardAgent.receive`) and changes nothing else. Images
that are valid but unusable are dropped and counted in `WaypointCycle.counts` (CYCLE_COUNTERS):
images_in_flight (not in CAPTURE), images_before_arrival, images_skewed, images_off_waypoint,
images_after_mission (DONE / HOLDING), images_superseded (a pending image replaced by a newer one, or
an image older than the pending one that would have to wait as well); and waypoints_reached,
waypoint_timeouts, out_of_order_poses (stamp not after the newest buffered one: ignored), measurements.
A UAV that has arrived but gets no usable image within `waypoint_timeout` (a dead camera, a drifting
pose) also goes HOLDING (counted `capture_timeouts`). Checked by
ros2_ws/src/uav_ipp_agent/test/test_waypoint_cycle.py.
"""
from __future__ import annotations

import enum
import math
import time
from bisect import bisect_left, bisect_right
from dataclasses import dataclass, fields

import numpy as np

from .onboard import OnboardAgent, snap_to_lattice
from .packets import TeamPacket
from .rejections import REJECTED_IMAGES, REJECTED_POSES, Rejected

CYCLE_COUNTERS = ('images_in_flight', 'images_before_arrival', 'images_skewed', 'images_off_waypoint',
                  'images_after_mission', 'images_superseded', 'waypoints_reached', 'waypoint_timeouts',
                  'out_of_order_poses', 'measurements', 'capture_timeouts')


@dataclass(frozen=True)
class CycleConfig:
    """Timing and tolerances of the waypoint cycle (module doc); validated on construction."""

    arrival_tolerance: float = 0.25    # m: pose within this of the commanded waypoint counts as there
    settle_time: float = 0.3           # s the pose must stay within arrival_tolerance before capturing
    max_image_pose_skew: float = 0.06  # s: an image is measured only with pose samples this close before AND after
    waypoint_timeout: float = 20.0     # s from commanding a waypoint to arriving there
    max_waypoint_retries: int = 2      # re-commands after a timeout before the UAV gives up and holds
    max_stamp_age: float = 1.0         # s: pose / image stamps farther than this from now are rejected
    pose_history: float = 2.0          # s of pose samples kept for interpolation

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field for a non-positive or non-finite value (retries: an int >= 0)."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == 'max_waypoint_retries':
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                    raise ValueError(f'{f.name}: {value!r} must be an integer >= 0')
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0:
                raise ValueError(f'{f.name}: {value!r} must be a finite number > 0')


class CycleState(str, enum.Enum):
    """Where the UAV is in its cycle; the value is the word used in status messages."""

    WAITING = 'waiting'
    FLYING = 'flying'
    SETTLING = 'settling'
    CAPTURE = 'capture'
    DONE = 'done'
    HOLDING = 'holding'


FINAL_STATES = (CycleState.DONE, CycleState.HOLDING)


@dataclass
class CycleOutput:
    """What the node publishes after one call (all optional)."""

    packet: TeamPacket | None = None   # publish on comms/out
    goal: np.ndarray | None = None     # (3,) m in `map`: publish on goal_pose
    goal_stamp: float | None = None    # stamp of the image the goal answers (the goal_pose header stamp)
    finished: bool = False             # DONE or HOLDING reached in this call
    event: str = ''                    # one-line status change for the log / AgentStatus.message


def _xyz(position) -> str:
    return '(' + ', '.join(f'{float(v):.2f}' for v in position) + ')'


class WaypointCycle:
    """The own-clock state machine of one UAV around an OnboardAgent built with fuse_on_arrival=True."""

    def __init__(self, core: OnboardAgent, config: CycleConfig | None = None):
        if not getattr(core, 'fuse_on_arrival', False):
            raise ValueError('WaypointCycle needs an OnboardAgent built with fuse_on_arrival=True')
        self.core = core
        self.config = config if config is not None else CycleConfig()
        self.config.validate()
        self._state = CycleState.WAITING
        self._counts = {name: 0 for name in CYCLE_COUNTERS}
        self._capture_since: float | None = None   # clock time CAPTURE was first seen by on_tick
        self._stamps: list[float] = []              # pose buffer, ascending stamps
        self._positions: list[np.ndarray] = []
        self._node: np.ndarray | None = None        # commanded waypoint (lattice node) and its position
        self._waypoint: np.ndarray | None = None
        self._goal_stamp: float | None = None       # stamp of the image the current waypoint answers
        self._deadline = math.inf
        self._retries = 0
        self._settle_start: float | None = None
        self._arrival_stamp: float | None = None
        self._pending: tuple[float, np.ndarray] | None = None
        self.last_decision_latency_s = 0.0          # perf_counter s of the latest measure + decide (0 before)
        cfg = core.config
        tol = self.config.arrival_tolerance
        self._low = np.array([-tol, -tol, -tol])
        self._high = np.array([cfg.area_size + tol, cfg.area_size + tol, max(cfg.altitudes) + tol])

    # ---- state ------------------------------------------------------------------------------------
    @property
    def state(self) -> CycleState:
        return self._state

    @property
    def waypoint(self) -> np.ndarray | None:
        """(3,) m of the commanded waypoint (None before the first pose)."""
        return None if self._waypoint is None else self._waypoint.copy()

    @property
    def counts(self) -> dict[str, int]:
        """The cycle's own counters (CYCLE_COUNTERS); the core's are `core.counts`."""
        return dict(self._counts)

    @property
    def latest_pose(self) -> np.ndarray | None:
        """(3,) m of the newest buffered pose sample (e.g. where to hold in HOLDING)."""
        return self._positions[-1].copy() if self._positions else None

    @property
    def newest_pose_stamp(self) -> float | None:
        """Stamp of the newest accepted pose sample (None before the first)."""
        return self._stamps[-1] if self._stamps else None

    @property
    def pose_buffer(self) -> list[tuple[float, np.ndarray]]:
        """The buffered (stamp, position) samples, oldest first (a copy)."""
        return [(t, p.copy()) for t, p in zip(self._stamps, self._positions, strict=True)]

    # ---- inputs -----------------------------------------------------------------------------------
    def on_pose(self, stamp: float, position, frame_id: str, now: float) -> CycleOutput:
        """A pose sample: validate (Rejected, counted in REJECTED_POSES), buffer, advance the state."""
        p = self._check_pose(stamp, position, frame_id, now)
        stamp = float(stamp)
        if self._stamps and stamp <= self._stamps[-1]:
            self._counts['out_of_order_poses'] += 1
            return CycleOutput()
        self._stamps.append(stamp)
        self._positions.append(p)
        cut = bisect_left(self._stamps, stamp - self.config.pose_history)
        if cut:
            del self._stamps[:cut], self._positions[:cut]
        out = CycleOutput()
        if self._state == CycleState.WAITING:
            self._start(p, now, out)
        if self._state in (CycleState.FLYING, CycleState.SETTLING):
            self._track(stamp, p, out)
        if self._state == CycleState.CAPTURE and self._pending is not None:
            pending_stamp, likelihood = self._pending
            self._pending = None
            self._try_image(pending_stamp, likelihood, now, out)
        return out

    def on_image(self, stamp: float, likelihood: np.ndarray, now: float) -> CycleOutput:
        """A camera image (already validated by `core.check_image`): measure it if it is usable (module doc)."""
        self._check_stamp(stamp, now, REJECTED_IMAGES, 'image')
        stamp = float(stamp)
        out = CycleOutput()
        if self._state in FINAL_STATES:
            self._counts['images_after_mission'] += 1
        elif self._state != CycleState.CAPTURE:
            self._counts['images_in_flight'] += 1
        elif stamp < self._arrival_stamp:
            self._counts['images_before_arrival'] += 1
        elif self._pending is not None and stamp <= self._pending[0]:
            self._try_image(stamp, likelihood, now, out, may_wait=False)  # older than the pending one
        else:
            if self._pending is not None:
                self._counts['images_superseded'] += 1
                self._pending = None
            self._try_image(stamp, likelihood, now, out)
        return out

    def on_packet(self, packet: TeamPacket, now: float) -> CycleOutput:
        """A teammate's packet: fused at once by the core (Rejected propagates to the caller)."""
        self.core.receive(packet)
        return CycleOutput()

    def on_tick(self, now: float) -> CycleOutput:
        """Clock tick: re-command a waypoint not reached in time, or give up and hold after the retries."""
        out = CycleOutput()
        if self._state == CycleState.CAPTURE:
            if self._capture_since is None:
                self._capture_since = now
            elif now - self._capture_since > self.config.waypoint_timeout:
                self._counts['capture_timeouts'] += 1
                self._hold(out, f'no usable image within {self.config.waypoint_timeout:g} s of arriving at '
                                f'{_xyz(self._waypoint)}')
            return out
        self._capture_since = None
        if self._state not in (CycleState.FLYING, CycleState.SETTLING) or not now > self._deadline:
            return out
        self._counts['waypoint_timeouts'] += 1
        retries = self.config.max_waypoint_retries
        timeout = self.config.waypoint_timeout
        if self._retries < retries:
            self._retries += 1
            self._deadline = now + timeout
            out.goal, out.goal_stamp = self._waypoint.copy(), now  # a fresh command: stamped now
            out.event = (f'waypoint {_xyz(self._waypoint)} not reached within {timeout:g} s: '
                         f're-commanding (retry {self._retries} of {retries})')
        else:
            self._hold(out, f'waypoint {_xyz(self._waypoint)} not reached after {retries} retries')
        return out

    def _hold(self, out: CycleOutput, reason: str) -> None:
        """The fallback: stop commanding, give up the rest of the budget, report it once."""
        self._state = CycleState.HOLDING
        self._pending = None
        out.finished = True
        out.event = f'{reason}: holding ({self.core.remaining} steps of the budget given up)'

    # ---- internals --------------------------------------------------------------------------------
    def _check_stamp(self, stamp, now, counter: str, what: str) -> None:
        try:
            stamp, now = float(stamp), float(now)
        except (TypeError, ValueError):
            self.core._reject(counter, f'{what} stamp {stamp!r} is not a number')
        if not math.isfinite(stamp) or not abs(stamp - now) <= self.config.max_stamp_age:
            self.core._reject(counter, f'{what} stamped {stamp:.3f} s is more than {self.config.max_stamp_age:g} s '
                                       f'from now ({now:.3f} s)')

    def _check_pose(self, stamp, position, frame_id, now) -> np.ndarray:
        if frame_id != 'map':
            self.core._reject(REJECTED_POSES, f"pose in frame {frame_id!r}, expected 'map'")
        try:
            p = np.asarray(position, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            self.core._reject(REJECTED_POSES, f'pose {position!r} is not a 3D position')
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            self.core._reject(REJECTED_POSES, f'pose {p.tolist()} is not a finite 3D position')
        if np.any(p < self._low) or np.any(p > self._high):
            self.core._reject(REJECTED_POSES, f'pose {_xyz(p)} m is outside the {self.core.config.area_size:g} m '
                                              f'area (up to {max(self.core.config.altitudes):g} m)')
        self._check_stamp(stamp, now, REJECTED_POSES, 'pose')
        return p.copy()

    def _command(self, node, now: float, goal_stamp: float | None) -> None:
        self._node = np.asarray(node, dtype=np.int64).copy()
        self._waypoint = self.core.lattice.position(self._node)
        self._goal_stamp = goal_stamp
        self._deadline = now + self.config.waypoint_timeout
        self._retries = 0
        self._settle_start = self._arrival_stamp = None
        self._pending = None
        self._state = CycleState.FLYING

    def _start(self, p: np.ndarray, now: float, out: CycleOutput) -> None:
        lattice = self.core.lattice
        nx, ny, _ = lattice.shape
        node = (int(np.clip(round(p[0] / lattice.spacing), 0, nx - 1)),
                int(np.clip(round(p[1] / lattice.spacing), 0, ny - 1)),
                int(np.argmin(np.abs(np.asarray(lattice.altitudes) - p[2]))))
        self._command(node, now, None)
        if np.linalg.norm(p - self._waypoint) > self.config.arrival_tolerance:
            out.goal = self._waypoint.copy()
            out.event = f'first pose {_xyz(p)}: flying to the nearest lattice node {_xyz(self._waypoint)}'
        else:
            out.event = f'first pose {_xyz(p)}: on lattice node {_xyz(self._waypoint)}'

    def _track(self, stamp: float, p: np.ndarray, out: CycleOutput) -> None:
        inside = np.linalg.norm(p - self._waypoint) <= self.config.arrival_tolerance
        if self._state == CycleState.FLYING:
            if inside:
                self._state = CycleState.SETTLING
                self._settle_start = stamp
        elif not inside:
            self._state = CycleState.FLYING
            self._settle_start = None
        elif stamp >= self._settle_start + self.config.settle_time:
            self._state = CycleState.CAPTURE
            self._arrival_stamp = stamp
            self._counts['waypoints_reached'] += 1
            out.event = f'arrived at waypoint {_xyz(self._waypoint)}: capturing step {self.core.step + 1}'

    def _pose_at(self, stamp: float) -> np.ndarray | str | None:
        """The pose interpolated at `stamp`; None to wait for a newer pose; 'skewed' when it cannot be had."""
        skew = self.config.max_image_pose_skew
        if not self._stamps:
            return 'skewed'
        newest = self._stamps[-1]
        if newest < stamp:
            return None if stamp - newest <= skew else 'skewed'
        after = bisect_left(self._stamps, stamp)          # first sample at or after the stamp
        before = bisect_right(self._stamps, stamp) - 1    # last sample at or before the stamp
        if before < 0:
            return 'skewed'
        t0, t1 = self._stamps[before], self._stamps[after]
        if stamp - t0 > skew or t1 - stamp > skew:
            return 'skewed'
        p0, p1 = self._positions[before], self._positions[after]
        if t1 == t0:
            return p0.copy()
        w = (stamp - t0) / (t1 - t0)
        return (1.0 - w) * p0 + w * p1

    def _try_image(self, stamp: float, likelihood: np.ndarray, now: float, out: CycleOutput,
                   may_wait: bool = True) -> None:
        pose = self._pose_at(stamp)
        if pose is None:
            if may_wait:
                self._pending = (stamp, likelihood)
            else:  # a newer image already waits for the next pose
                self._counts['images_superseded'] += 1
            return
        if isinstance(pose, str):
            self._counts['images_skewed'] += 1
            return
        if np.linalg.norm(pose - self._waypoint) > self.config.arrival_tolerance:
            self._counts['images_off_waypoint'] += 1
            return
        core = self.core
        try:
            same_node = bool(np.array_equal(snap_to_lattice(core.lattice, pose, core.config.area_size,
                                                            core.lattice_tolerance), self._node))
        except Rejected:
            same_node = False
        position = pose if same_node else self._waypoint
        started = time.perf_counter()
        packet = core.measure(position, likelihood)
        decision = core.decide()
        self.last_decision_latency_s = time.perf_counter() - started
        self._counts['measurements'] += 1
        out.packet = packet
        step = core.step
        if decision is None:
            self._state = CycleState.DONE
            self._pending = None
            out.finished = True
            out.event = f'measured step {step} at {_xyz(self._waypoint)}: budget spent, done'
            return
        here = self._waypoint
        self._command(decision.goal_node, now, stamp)
        out.goal, out.goal_stamp = self._waypoint.copy(), stamp
        out.event = (f'measured step {step} at {_xyz(here)}, heard {list(decision.heard)}: '
                     f'next waypoint {_xyz(self._waypoint)}')
