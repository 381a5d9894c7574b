"""The on-board agent: one process per UAV, run as ``agent_node --ros-args -r __ns:=/uavN -p uav_id:=N
--params-file mission.yaml``. A thin ROS adapter around `onboard.OnboardAgent` (see its doc for the
per-step logic and the round rule).

Topics (relative to the UAV namespace):
  in   camera/image_raw (sensor_msgs/Image 32FC1 likelihood, SensorDataQoS), camera/camera_info,
       pose (geometry_msgs/PoseStamped in `map`, SensorDataQoS), comms/in (uav_ipp_msgs/CommsPacket,
       reliable), /mission/state (uav_ipp_msgs/MissionState, reliable + transient-local)
  out  goal_pose (PoseStamped of the next lattice node, stamped with the image it answers),
       comms/out (CommsPacket with this step's MeasurementPatch), map (OccupancyGrid, reliable +
       transient-local, throttled), path (nav_msgs/Path), status (uav_ipp_msgs/AgentStatus, reliable +
       transient-local, on every change and as a heartbeat)
Two modes (`mode`):
  lockstep  (with the lock-step sim): an image and a pose are paired by identical header stamps, and the
            step's decision waits for the relay's round-end marker (`onboard.OnboardAgent`);
  drivers   (real drivers, or the sim in drivers mode): the agent runs on its own clock, driven only by
            pose, camera and comms (`waypoint_cycle.WaypointCycle`: fly, settle, capture the first image
            bracketed by pose samples, fuse and share, decide, command the next waypoint); teammates'
            packets are fused as they arrive. docs/drivers.md is the contract.
Bad inputs are logged, counted in the AgentStatus counters and dropped; the node keeps running. It never
subscribes to ground truth. With `team_key_file` (the launcher makes a fresh key per run) it signs its
CommsPackets and AgentStatus and obeys only CommsPackets and MissionState that carry the team's tag
(`team_auth`); the others are counted (`unauthenticated_messages`) and dropped. In lock-step mode it then
measures only the image and pose that the signed mission state of the step attests (`frame_digests`);
another frame with the step's stamp is counted (rejected_images / rejected_poses) and dropped. Without a
key it says so, as an error, at start and in every status message.
With planner:=coma the node refuses to start (exit code 2, a one-line reason) when the policy or
encoder artifact is missing, corrupt or does not match the mission.
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
import time
import traceback

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Path
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from uav_ipp_msgs.msg import AgentStatus, CommsPacket, MissionState

from . import qos
from .atomic_files import atomic_write
from .graph_watch import PublisherWatch
from .mission import MissionConfigError
from .node_process import ParameterRefused, parse_node_args, require_positive, run_node, spin_until
from .onboard import PLANNER_NAMES, OnboardAgent, PolicyLoadError, make_decider
from .packets import pack_patches
from .rejections import COUNTERS, REJECTED_IMAGES, REJECTED_POSES, UNAUTHENTICATED, Rejected
from .ros_messages import (
    declare_mission,
    declare_parameters,
    occupancy_grid,
    packet_from_msg,
    packet_msg,
    pose_stamped,
    position_of,
    stamp_ns,
    time_msg,
)
from .team_auth import FRAME_DIGEST_BYTES, TeamKeyError, frame_digest, node_team_auth, pose_bytes
from .waypoint_cycle import CycleConfig, CycleState, WaypointCycle

LOG_BURST = 10  # rejection log lines per counter and second (all are counted)
MAX_FRAMES_PER_STAMP = 4  # lock-step with a key: frames of one stamp held until its signed state is here

# Timers run on the steady clock: with use_sim_time the ROS clock stands still until the sim starts it.
WALL_CLOCK = RosClock(clock_type=ClockType.STEADY_TIME)

PARAMETERS = (
    ('uav_id', 0, 'UAV index N (0-based; the node runs in namespace /uavN)'),
    ('mode', 'lockstep', 'lockstep (with the lock-step sim) | drivers (own clock: real drivers or the drivers sim)'),
    ('arrival_tolerance', 0.25, 'drivers: m a pose may be from the waypoint to count as there'),
    ('settle_time', 0.3, 'drivers: s the pose must stay at the waypoint before capturing'),
    ('max_image_pose_skew', 0.06, 'drivers: s pose samples may be before / after an image stamp'),
    ('waypoint_timeout', 20.0, 'drivers: s to reach a commanded waypoint (then re-command, then hold)'),
    ('max_waypoint_retries', 2, 'drivers: re-commands of a waypoint not reached before holding'),
    ('max_stamp_age', 1.0, 'drivers: s a pose / image stamp may be from now'),
    ('sim_timeout', 10.0, 's (wall) without /mission/state, once a sim was seen, before the agent writes its '
                          'record and exits (code 3): the sim is gone'),
    ('planner', 'coma', f'decision maker: {" | ".join(PLANNER_NAMES)} (coma = trained actor from policy_path)'),
    ('policy_path', '', "policy artifact (.pt) for planner:=coma; '' = the shipped default policy"),
    ('encoder_path', '', 'ADR encoder artifact (.npz) for planner:=coma; default: the one recorded with the policy'),
    ('output_dir', '', 'if set, write uav<N>.npz (belief, path, decisions, counters) there when the mission ends'),
    ('comms_wait_timeout', 3.0, 's to wait for the round-end marker after sending the own packet '
                                '(then decide with the packets received; the rule on hardware)'),
    ('wait_for_comms', True, 'report ready only once the radio (radio_node) reads comms/out and writes comms/in, '
                             'and every reader of comms/out the graph shows is matched'),
    ('radio_node', '/comms_relay', "the node that carries comms/out to teammates ('' = any node): an outside "
                                   'reader of comms/out must not make the agent ready before the radio'),
    ('map_publish_period', 1.0, 's between two map publications (wall time; the final map is always published)'),
    ('status_period', 1.0, 's between two status heartbeats'),
    ('lattice_tolerance', 0.5, 'm a pose may be off its lattice node'),
    ('max_patches', 4, 'most MeasurementPatches one packet may carry'),
    ('team_key_file', '', "team key (hex) to sign and check team messages (uav_ipp_agent.team_auth); '' = "
                          'unauthenticated: any node on the domain can forge packets and mission state'),
)
UNAUTHENTICATED_WARNING = 'UNAUTHENTICATED: no team_key_file, forged team messages cannot be told apart'


class StartupError(RuntimeError):
    """The node cannot fly with this configuration; the message says why."""


def guarded(callback):
    """Run a callback; an unexpected error is logged with its traceback, never kills the node."""
    @functools.wraps(callback)
    def wrapper(self, *args):
        try:
            return callback(self, *args)
        except Exception:  # noqa: BLE001 - the UAV must keep flying; the error is logged in full
            self.internal_errors += 1
            self.message = f'internal error in {callback.__name__}: {traceback.format_exc(limit=1).strip()}'
            self.get_logger().error(f'internal error in {callback.__name__} (the node keeps running):\n'
                                    f'{traceback.format_exc()}')
    return wrapper


class AgentNode(Node):
    """One UAV's decision loop over ROS topics (module doc)."""

    def __init__(self):
        super().__init__('agent')
        p = declare_parameters(self, PARAMETERS)
        require_positive(p, 'status_period', 'sim_timeout', 'lattice_tolerance')
        require_positive(p, 'comms_wait_timeout', 'map_publish_period', zero=True)
        if p['max_patches'] < 1:
            raise ParameterRefused(f'max_patches is {p["max_patches"]}, it must be >= 1')
        try:
            self.mission = declare_mission(self)
        except MissionConfigError as error:
            raise StartupError(f'invalid mission parameters: {error}') from error
        self.uav_id = int(p['uav_id'])
        self.planner_name = p['planner']
        self.output_dir = p['output_dir']
        self.comms_wait_timeout = float(p['comms_wait_timeout'])
        self.wait_for_comms = bool(p['wait_for_comms'])
        self.radio_node = str(p['radio_node'])
        self.map_period = float(p['map_publish_period'])
        self.mode = p['mode']
        if self.mode not in ('lockstep', 'drivers'):
            raise StartupError(f"mode {self.mode!r} is not 'lockstep' or 'drivers'")
        self.drivers = self.mode == 'drivers'
        try:
            self.auth = node_team_auth(p['team_key_file'], self.get_logger(),
                                       'forged packets and mission state cannot be told apart')
        except TeamKeyError as error:
            raise StartupError(str(error)) from error
        try:
            decider = make_decider(self.planner_name, self.mission, self.uav_id, p['policy_path'], p['encoder_path'])
            self.core = OnboardAgent(self.mission, self.uav_id, decider,
                                     lattice_tolerance=float(p['lattice_tolerance']),
                                     max_patches=int(p['max_patches']), fuse_on_arrival=self.drivers)
            self.cycle = WaypointCycle(self.core, CycleConfig(
                arrival_tolerance=float(p['arrival_tolerance']), settle_time=float(p['settle_time']),
                max_image_pose_skew=float(p['max_image_pose_skew']), waypoint_timeout=float(p['waypoint_timeout']),
                max_waypoint_retries=int(p['max_waypoint_retries']), max_stamp_age=float(p['max_stamp_age']))) \
                if self.drivers else None
        except (PolicyLoadError, ValueError) as error:
            raise StartupError(str(error)) from error
        self._own_patches: list = []                 # (step, CellPatch) of every own measurement
        self._record_complete = False
        self.sim_timeout = float(p['sim_timeout'])
        self._last_sim_wall: float | None = None     # monotonic time of the latest /mission/state
        self._sim_stamp: int | None = None           # its stamp: the step the lock-step sim is at (ns)
        self.exit_code: int | None = None            # set when the node must end (main returns it)
        self.handled = {'poses': 0, 'images': 0, 'packets': 0}   # messages taken in (drivers bench)
        self._decision_latencies: list[float] = []
        self.frame = f'uav{self.uav_id}/base_link'
        self.state = AgentStatus.STATE_STARTING
        self.message = ''
        self.last_action = 255
        # stamp ns -> {digest: validated likelihood / position}, waiting for the other half and, with a key, for
        # the signed state that says which of the frames claiming the stamp is the sim's (without one: the newest)
        self._images: dict[int, dict[bytes, np.ndarray]] = {}
        self._poses: dict[int, dict[bytes, np.ndarray]] = {}
        self._attested: dict[int, bytes] = {}        # stamp ns -> this UAV's frame digests in the signed state
        self._last_measured_ns = -1
        self._step_stamp = None
        self._round_deadline = None
        self._last_map_wall = -float('inf')
        self._path = Path()
        self._path.header.frame_id = 'map'

        self.goal_pub = self.create_publisher(PoseStamped, 'goal_pose', qos.COMMAND_OUT)
        self.comms_pub = self.create_publisher(CommsPacket, 'comms/out', qos.COMMS)
        self.map_pub = self.create_publisher(OccupancyGrid, 'map', qos.LATCHED)
        self.path_pub = self.create_publisher(Path, 'path', qos.LATCHED)
        self.status_pub = self.create_publisher(AgentStatus, 'status', qos.LATCHED)  # late joiners see the state
        self.create_subscription(Image, 'camera/image_raw', self.on_image, qos.SENSOR)
        self.create_subscription(CameraInfo, 'camera/camera_info', self.on_camera_info, qos.SENSOR)
        self.create_subscription(PoseStamped, 'pose', self.on_pose, qos.SENSOR)
        self.comms_sub = self.create_subscription(CommsPacket, 'comms/in', self.on_packet, qos.COMMS)
        self.create_subscription(MissionState, '/mission/state', self.on_mission_state, qos.STATE_IN)
        self.create_timer(0.05, self.on_tick, clock=WALL_CLOCK)
        self.create_timer(float(p['status_period']), self.publish_status, clock=WALL_CLOCK)
        own = f'/uav{self.uav_id}'
        self.watch = PublisherWatch(self, ['/mission/state'] + [f'{own}/{kind}' for kind in (
            'pose', 'camera/image_raw', 'comms/in', 'goal_pose', 'status')])
        self.create_timer(1.0, self._watch, clock=WALL_CLOCK)
        self._camera_info_warned = False
        self._log_budget: dict[str, tuple[float, int]] = {}
        self.internal_errors = 0
        self._cpu_ready = 0.0
        self._wall_ready = time.monotonic()
        policy = f' ({p["policy_path"] or "the shipped policy"})' if self.planner_name == 'coma' else ''
        self.get_logger().info(f'uav{self.uav_id}: planner {self.planner_name}{policy}, team of '
                               f'{self.mission.n_agents}, budget {self.mission.budget}, {self.mode} mode, '
                               + ('team messages signed' if self.auth.enabled else 'UNAUTHENTICATED'))

    # ---- inputs ---------------------------------------------------------------------------------
    def _rejected(self, rejection: Rejected):
        """Log (at most LOG_BURST lines per counter and second) and publish the updated counters."""
        self.message = str(rejection)
        now = time.monotonic()
        window, logged = self._log_budget.get(rejection.counter, (now, 0))
        if now - window > 1.0:
            window, logged = now, 0
        if logged < LOG_BURST:
            self.get_logger().warning(f'rejected ({rejection.counter} = {self.core.counts[rejection.counter]}): '
                                      f'{rejection}')
        self._log_budget[rejection.counter] = (window, logged + 1)
        self.publish_status()

    @guarded
    def on_image(self, msg: Image):
        if self._done_or_failed():
            return
        self.handled['images'] += 1
        try:
            image = self.core.check_image(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step, msg.data)
        except Rejected as rejection:
            return self._rejected(rejection)
        stamp = stamp_ns(msg.header.stamp)
        if self.drivers:
            return self._cycle_input(lambda now: self.cycle.on_image(stamp * 1e-9, image, now))
        if stamp < self._last_measured_ns:
            return  # older than the measurement already taken
        digest = frame_digest(bytes(msg.data))
        # at the measured stamp: the sim's resend is dropped quietly, another frame is counted
        if self._frame_attested(stamp, digest, 0, REJECTED_IMAGES, 'image') and stamp > self._last_measured_ns:
            self._hold(self._images, stamp, digest, image, REJECTED_IMAGES, 'image')

    @guarded
    def on_pose(self, msg: PoseStamped):
        if self._done_or_failed():
            return
        self.handled['poses'] += 1
        position = position_of(msg.pose)
        stamp = stamp_ns(msg.header.stamp)
        if self.drivers:
            return self._cycle_input(lambda now: self.cycle.on_pose(stamp * 1e-9, position, msg.header.frame_id, now))
        try:
            self.core.check_pose(position, msg.header.frame_id)
            if stamp < self._last_measured_ns:
                self.core._reject(REJECTED_POSES, f'pose stamped {stamp} ns is older than the step already '
                                                  f'measured ({self._last_measured_ns} ns)')
        except Rejected as rejection:
            return self._rejected(rejection)
        digest = frame_digest(pose_bytes(position))
        if self._frame_attested(stamp, digest, 1, REJECTED_POSES, 'pose') and stamp > self._last_measured_ns:
            self._hold(self._poses, stamp, digest, position, REJECTED_POSES, 'pose')

    def _hold(self, buffer: dict, stamp: int, digest: bytes, value, counter: str, kind: str):
        """Buffer a frame until its other half (and, with a key, the signed state of its stamp) is here."""
        candidates = buffer.setdefault(stamp, {})
        if not self.auth.enabled:
            candidates.clear()  # no way to tell the sim's frame from another: the newest is measured
        elif digest not in candidates and len(candidates) >= MAX_FRAMES_PER_STAMP:
            self.core.counts[counter] += 1   # the sim re-sends its own to a UAV that has not answered
            return self._rejected(Rejected(counter, f'more than {MAX_FRAMES_PER_STAMP} {kind}s stamped {stamp} ns '
                                                    'before the signed state of that step: dropped'))
        candidates[digest] = value
        self._trim(buffer, self._sim_stamp)
        self._try_measure(stamp)

    def _frame_attested(self, stamp: int, digest: bytes, part: int, counter: str, kind: str) -> bool:
        """Lock-step with a team key: False (counted) when the signed mission state of this stamp attests
        another frame; True when it attests this one or is not here yet (checked again in _try_measure)."""
        attested = self._attested.get(stamp)
        if attested is None:
            return True
        if digest == attested[part * FRAME_DIGEST_BYTES:(part + 1) * FRAME_DIGEST_BYTES]:
            return True
        self.core.counts[counter] += 1
        self._rejected(Rejected(counter, f'{kind} stamped {stamp} ns is not the frame the sim attests for this '
                                         'step (an outside publisher): dropped'))
        return False

    @guarded
    def on_camera_info(self, msg: CameraInfo):
        pixels = self.mission.camera.pixels
        if (msg.width, msg.height) != (pixels, pixels) and not self._camera_info_warned:
            self._camera_info_warned = True
            self.get_logger().warning(f'camera_info says {msg.width}x{msg.height}, the mission camera is '
                                      f'{pixels}x{pixels}: images of that size will be rejected')

    def _authentic(self, msg) -> bool:
        """True when msg carries the team's tag (or no key is set); else counted, logged, False."""
        problem = self.auth.problem(msg)
        if problem:
            self.core.counts[UNAUTHENTICATED] += 1
            self._rejected(Rejected(UNAUTHENTICATED, f'{problem}: dropped'))
        return not problem

    @guarded
    def on_packet(self, msg: CommsPacket):
        if self._done_or_failed():
            return
        self.handled['packets'] += 1
        if not self._authentic(msg):
            return
        try:
            packet = packet_from_msg(msg)
        except Rejected as rejection:
            self.core.counts[rejection.counter] += 1  # the core counts its own rejections, not this one
            return self._rejected(rejection)
        try:
            self.core.receive(packet)
        except Rejected as rejection:
            return self._rejected(rejection)
        if not self.drivers:
            self._try_decide()

    @guarded
    def on_mission_state(self, msg: MissionState):
        if not self._authentic(msg):
            return  # not the team's sim: never obeyed, and no proof that the sim is alive
        self._last_sim_wall = time.monotonic()
        self._sim_stamp = stamp_ns(msg.header.stamp)
        frame = 2 * FRAME_DIGEST_BYTES
        if self.auth.enabled and not self.drivers and len(msg.frame_digests) == frame * self.mission.n_agents:
            if self._sim_stamp not in self._attested:
                own = self.uav_id * frame
                self._attested[self._sim_stamp] = bytes(msg.frame_digests[own:own + frame])
                for old in sorted(self._attested)[:-4]:
                    del self._attested[old]
                if not self._done_or_failed():
                    self._try_measure(self._sim_stamp)
        if self.uav_id in msg.failed_agents and self.state != AgentStatus.STATE_FAILED:
            self.state = AgentStatus.STATE_FAILED
            self.message = 'the mission marked this UAV failed (it missed a goal timeout)'
            self.get_logger().error(self.message)
            self.publish_status()
        elif msg.phase == MissionState.PHASE_ABORTED and not self._done_or_failed():
            self.state = AgentStatus.STATE_FAILED
            self.message = 'mission aborted'
            self.publish_status()

    @staticmethod
    def _trim(buffer: dict, expected: int | None, keep: int = 8):
        """Keep the `keep` entries stamped nearest the step the sim announced (else the newest): a flood of
        other stamps, future or past, is what gets dropped, never the step's own image or pose."""
        if len(buffer) <= keep:
            return
        order = sorted(buffer, key=(lambda s: (abs(s - expected), -s)) if expected is not None else (lambda s: -s))
        for stamp in order[keep:]:
            del buffer[stamp]

    def _done_or_failed(self) -> bool:
        return self.state in (AgentStatus.STATE_DONE, AgentStatus.STATE_FAILED)

    # ---- drivers mode: the waypoint cycle -----------------------------------------------------------
    def _now(self) -> float:
        """The agent's clock, never behind the newest pose it accepted: under a sim, /clock can reach a busy
        agent after the poses stamped with it, which must not make them look like they come from the future."""
        clock = self.get_clock().now().nanoseconds * 1e-9
        newest = self.cycle.newest_pose_stamp if self.cycle is not None else None
        return clock if newest is None else max(clock, newest)

    def _cycle_input(self, feed):
        """Feed one input to the waypoint cycle and act on what it says (publish, log, finish)."""
        if self.state == AgentStatus.STATE_STARTING:
            return  # not ready yet: the sim does not start before every agent is
        try:
            out = feed(self._now())
        except Rejected as rejection:
            return self._rejected(rejection)
        self._act(out)

    def _act(self, out):
        if out.packet is not None:
            stamp = time_msg(int(round((out.goal_stamp if out.goal_stamp is not None else self._now()) * 1e9)))
            self._step_stamp = stamp
            self.comms_pub.publish(self.auth.sign(packet_msg(out.packet, stamp)))
            self._own_patches.extend((out.packet.step, patch) for patch in out.packet.patches)
            self._decision_latencies.append(self.cycle.last_decision_latency_s)
            self._path.poses.append(pose_stamped(out.packet.position, stamp))
        if out.event:
            self.message = out.event
            self.get_logger().warning(out.event) if 'not reached' in out.event or 'holding' in out.event \
                else self.get_logger().info(out.event)
        if out.goal is not None:
            stamp_s = out.goal_stamp if out.goal_stamp is not None else self._now()
            self.goal_pub.publish(pose_stamped(out.goal, time_msg(int(round(stamp_s * 1e9)))))
            if self.core.decisions:
                self.last_action = self.core.decisions[-1].action
        if out.finished:
            if self.cycle.state == CycleState.HOLDING:
                self.state = AgentStatus.STATE_FAILED
                self._finish(failed=True)
            else:
                self._finish()
            return
        state = {CycleState.FLYING: AgentStatus.STATE_FLYING, CycleState.SETTLING: AgentStatus.STATE_FLYING,
                 CycleState.CAPTURE: AgentStatus.STATE_PLANNING}.get(self.cycle.state, self.state)
        if state != self.state or out.packet is not None:
            self.state = state
            if out.packet is not None and time.monotonic() - self._last_map_wall >= self.map_period:
                self.publish_map()
            self.publish_status()

    # ---- the step -------------------------------------------------------------------------------
    def _try_measure(self, stamp: int):
        if self.auth.enabled:
            if stamp not in self._attested:
                return  # the signed mission state of this step says which frames are the sim's
            for buffer, part, counter, kind in ((self._images, 0, REJECTED_IMAGES, 'image'),
                                                (self._poses, 1, REJECTED_POSES, 'pose')):
                candidates = buffer.get(stamp, {})
                for digest in [d for d in candidates if not self._frame_attested(stamp, d, part, counter, kind)]:
                    del candidates[digest]  # counted; the sim re-sends its own to a UAV that has not answered
        if not self._images.get(stamp) or not self._poses.get(stamp):
            return
        if self.core.awaiting_round:  # a newer measurement while the round is open: decide on what we have
            self.get_logger().warning(f'new measurement before step {self.core.step} closed: deciding now')
            self.core.close_round(self.core.step)
            self._try_decide()
        image, position = (next(reversed(buffer.pop(stamp).values())) for buffer in (self._images, self._poses))
        for buffer in (self._images, self._poses):
            for old in [s for s in buffer if s <= stamp]:
                del buffer[old]
        self._last_measured_ns = stamp
        self._step_stamp = time_msg(stamp)
        packet = self.core.measure(position, image)
        self.comms_pub.publish(self.auth.sign(packet_msg(packet, self._step_stamp)))
        self._own_patches.extend((packet.step, patch) for patch in packet.patches)
        self.state = AgentStatus.STATE_PLANNING
        self._round_deadline = time.monotonic() + self.comms_wait_timeout
        self._path.poses.append(pose_stamped(position, self._step_stamp))
        self._try_decide()

    def _try_decide(self):
        if not self.core.awaiting_round or not self.core.round_closed:
            return
        self._round_deadline = None
        decision = self.core.decide()
        now = self._step_stamp
        if decision is None:
            self._finish()
            return
        goal = pose_stamped(decision.goal_position, now)
        self.goal_pub.publish(goal)
        # boxed in (no move allowed), the goal is the own node: say so, the sim flies what the status names
        self.last_action = AgentStatus.ACTION_HOLD if np.array_equal(decision.goal_node, self.core.node) \
            else decision.action
        self.state = AgentStatus.STATE_FLYING
        if time.monotonic() - self._last_map_wall >= self.map_period:
            self.publish_map()
        self.publish_status()

    @guarded
    def on_tick(self):
        if self.state == AgentStatus.STATE_STARTING and self._ready():
            self.state = AgentStatus.STATE_WAITING
            self._cpu_ready = time.process_time()
            self._wall_ready = time.monotonic()
            self.get_logger().info('ready')
            self.publish_status()
        if self._last_sim_wall is not None and not self._done_or_failed() and \
                time.monotonic() - self._last_sim_wall > self.sim_timeout:
            return self._sim_lost()
        if self.drivers and self.state not in (AgentStatus.STATE_STARTING, AgentStatus.STATE_DONE,
                                               AgentStatus.STATE_FAILED):
            self._act(self.cycle.on_tick(self._now()))
        if self._round_deadline is not None and time.monotonic() > self._round_deadline:
            self.get_logger().warning(f'no round-end marker for step {self.core.step} within '
                                      f'{self.comms_wait_timeout:g} s: deciding with the packets received')
            self.core.close_round(self.core.step)
            self._try_decide()

    def _watch(self):
        if self.watch.check():
            self.message = f'ALARM: {self.watch.last_alarm}'
            self.publish_status()

    def _sim_lost(self):
        """No mission state for sim_timeout: keep what was collected and end (exit code 3)."""
        self.message = (f'the sim is gone: no /mission/state for {self.sim_timeout:g} s; record written, '
                        f'stopping after {max(self.core.step, 0)} steps')
        self.get_logger().error(self.message)
        self.state = AgentStatus.STATE_FAILED
        self.write_record()
        self.publish_status()
        self.exit_code = 3

    def _ready(self) -> bool:
        if self.goal_pub.get_subscription_count() < 1:
            return False
        return not self.wait_for_comms or self._radio_matched()

    def _radio_matched(self) -> bool:
        """The radio node reads comms/out and writes comms/in, and our writer has matched every reader the
        graph shows: a packet sent now reaches the radio (a volatile reader that matches later gets nothing)."""
        readers = self.get_subscriptions_info_by_topic(self.comms_pub.topic_name)
        writers = self.get_publishers_info_by_topic(self.comms_sub.topic_name)
        if self.comms_pub.get_subscription_count() < max(len(readers), 1) or self.comms_sub.get_publisher_count() < 1:
            return False
        if not self.radio_node:
            return True
        names = lambda endpoints: {f'{e.node_namespace.rstrip("/")}/{e.node_name}' for e in endpoints}  # noqa: E731
        return self.radio_node in names(readers) and self.radio_node in names(writers)

    def _finish(self, failed: bool = False):
        self._watch()  # a short mission may end between two periodic checks: the record must hold every alarm
        if failed:
            self.state = AgentStatus.STATE_FAILED
        else:
            self.state = AgentStatus.STATE_DONE
            self.message = f'mission done: {self.core.step} steps'
        self.write_record(complete=True)
        self.publish_map()
        self.publish_status()
        self.get_logger().info(f'{self.message}; fused {self.core.counts["fused_packets"]} teammate packets')

    def write_record(self, complete: bool = False):
        """uav<N>.npz in output_dir (atomic): belief, path, decisions, counters, own patches. At the end of
        the mission, and on shutdown before it (complete=False) so that nothing collected is lost."""
        if not self.output_dir or self._record_complete:
            return
        path = os.path.join(self.output_dir, f'uav{self.uav_id}.npz')
        try:
            extra = {'cpu_s_startup': np.float64(self._cpu_ready),  # process CPU until ready
                     'cpu_s_mission': np.float64(time.process_time() - self._cpu_ready),
                     'mode': np.str_(self.mode), 'complete': np.bool_(complete),
                     'final_message': np.str_(self.message[:200]),
                     'own_patch_step': np.asarray([s for s, _ in self._own_patches], np.int64),
                     **pack_patches([p for _, p in self._own_patches], 'own_patch_'),
                     'decision_latency_s': np.asarray(self._decision_latencies, np.float64),
                     'publisher_alarms': np.int64(self.watch.alarms),
                     'authenticated': np.bool_(self.auth.enabled),
                     'wall_s_mission': np.float64(time.monotonic() - self._wall_ready),
                     **{f'handled_{kind}': np.int64(count) for kind, count in self.handled.items()}}
            if self.cycle is not None:
                extra.update({name: np.int64(v) for name, v in self.cycle.counts.items()})
            with atomic_write(path) as f:
                np.savez_compressed(f, **self.core.record(), **extra)
            self._record_complete = complete
        except OSError as error:
            self.get_logger().error(f'cannot write {path}: {error}')

    # ---- outputs --------------------------------------------------------------------------------
    def publish_map(self):
        stamp = self._step_stamp or time_msg(0)
        self.map_pub.publish(occupancy_grid(self.core.probability_map(), self.mission, stamp))
        self._path.header.stamp = stamp
        self.path_pub.publish(self._path)
        self._last_map_wall = time.monotonic()

    def publish_status(self):
        msg = AgentStatus(uav_id=self.uav_id, state=self.state, mission_step=max(self.core.step, 0),
                          remaining_budget=max(self.core.remaining, 0), planner=self.planner_name,
                          last_action=self.last_action, map_entropy=float(self.core.mean_entropy_nats()),
                          publisher_alarms=int(self.watch.alarms),
                          message=(self.message if self.auth.enabled else
                                   f'{UNAUTHENTICATED_WARNING}; {self.message}')[:200])
        for name in COUNTERS:
            setattr(msg, name, int(self.core.counts[name]))
        msg.header.stamp = self._step_stamp or time_msg(0)
        msg.header.frame_id = 'map'
        self.status_pub.publish(self.auth.sign(msg))


def main(args=None):
    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(
        prog='agent_node', description='On-board agent of one UAV (ROS 2 node). Run with '
        '--ros-args -r __ns:=/uavN -p uav_id:=N --params-file mission.yaml [-p planner:=greedy|lawnmower|random|coma '
        '-p policy_path:=...].')
    parse_node_args(parser, argv)

    def run(node: AgentNode):
        spin_until(node, lambda: node.exit_code is not None)
        return node.exit_code

    def interrupted(node: AgentNode):
        if node.state != AgentStatus.STATE_STARTING:
            node.write_record()  # stopped before the end: keep what was collected

    return run_node('agent_node', argv, AgentNode, run, refusals={StartupError: (2, 'refusing to start: ')},
                    interrupted=interrupted)


if __name__ == '__main__':
    sys.exit(main())
