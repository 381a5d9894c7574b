"""The simulator node: owns the ground truth and the true UAV poses. Two modes (`mode` parameter).

**lockstep** (default; parity, tests, training): a thin ROS adapter around `world.World`. Step t:
  1. publish /clock (sim time t * step_duration), /mission/state (step t), /ground_truth/poses, and for
     every live UAV N: /uavN/pose (PoseStamped in `map`), /uavN/camera/camera_info and
     /uavN/camera/image_raw (sensor_msgs/Image 57x57 32FC1, per-pixel likelihood that the target is
     present, 0.5 = no information; see uav_ipp_agent.ros_messages), all stamped with the step time;
  2. wait for /uavN/goal_pose of every live UAV, stamped with the step time (camera and pose are re-sent
     every resend_period to UAVs that have not answered -- or, after the last step, not reported DONE --
     in case a reader lost them or dropped them for an unattested frame with the same stamp). The
     first goal for the step that is a neighbouring lattice node (or the UAV's own node: hold) is the
     move; later goals for the step are counted (`duplicate_goals`) and ignored; a goal in another frame,
     with another stamp, with non-finite values or when no step waits for one is counted (`rejected_goals`)
     and consumes nothing; an off-lattice goal is held for `goal_grace` s in case a valid one follows (then
     it counts as rejected), else the UAV takes the first free move (counted in `invalid_goals`);
  3. a UAV that has not answered within goal_timeout is marked failed (it holds its node, takes no
     more measurements) and the mission goes on;
  4. move (collision-free, `lattice.resolve_moves`), measure, publish step t + 1.
After the measurement of step `budget` the sim waits for every live agent's DONE status (at most
goal_timeout), publishes the FINISHED mission state, writes its record (record_path, .npz) and exits.

**drivers** (`mode:=drivers`): behaves like the drivers of real UAVs (`driver_world.DriverWorld`): no
steps; /clock runs at `real_time_factor` x wall time; per UAV a pose stream (pose_rate, noise), a camera
stream on its own clock (camera_rate, stamp jitter, best-effort SensorDataQoS like real drivers), flight
to each commanded goal_pose under the kinematic limits, hovering there. A goal_pose is flown when it is in
`map`, finite, inside the area and the altitude band, stamped within max_goal_age of now and newer than the
UAV's last accepted goal (one goal per answered image: a second goal with the same stamp is ignored);
anything else is counted in `rejected_goals`. A UAV whose agent stops sending status for agent_timeout
(wall) s is marked failed and hovers; the mission finishes once every live agent reports DONE (or FAILED)
or after mission_timeout s of sim time. docs/drivers.md is the contract this mode implements.

Both modes: TF per REP 105 (`map` -> `uavN/base_link` on /tf with every pose; `uavN/base_link` ->
`uavN/camera_optical_frame`, REP 103 optical axes of the nadir camera, on /tf_static), the mission starts
once every agent reports ready (status WAITING) and, with wait_for_relay, the comms relay is up; agents
not ready within startup_timeout start as failed. Also published (reliable + transient-local):
/ground_truth/map (truth in percent: 0 or 100) and /ground_truth/interest (interest weight in percent).

Team key (`team_key_file`, uav_ipp_agent.team_auth): the sim signs every MissionState and takes an
AgentStatus only with its agent's tag (others are counted in `unauthenticated_messages` and ignored). In
lock-step mode a goal is then flown only once the agent's signed status for the step (state FLYING,
mission_step = the step) names the same action: a well-formed goal from anyone else, even one that arrives
first, is counted in `rejected_goals` and never moves the UAV; and every RUNNING state carries the digests
of the step's images and poses (`frame_digests`), so agents measure only the sim's frames.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray, PoseStamped, TransformStamped
from nav_msgs.msg import OccupancyGrid
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from tf2_msgs.msg import TFMessage
from uav_ipp_msgs.msg import AgentStatus, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.graph_watch import PublisherWatch
from uav_ipp_agent.lattice import HOLD
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_agent.node_process import (
    ParameterRefused,
    parse_node_args,
    require_positive,
    run_node,
    spin_for,
    spin_until,
)
from uav_ipp_agent.ros_messages import (
    camera_info_msg,
    declare_mission,
    declare_parameters,
    image_bytes,
    image_msg,
    occupancy_grid,
    pose,
    pose_stamped,
    position_of,
    stamp_ns,
    time_msg,
)
from uav_ipp_agent.team_auth import FRAME_DIGEST_BYTES, TeamKeyError, frame_digest, node_team_auth, pose_bytes

from .driver_world import DriverConfig, DriverWorld
from .kinematics import KinematicLimits
from .world import World

PARAMETERS = (
    ('mode', 'lockstep', 'lockstep (one image per step, waits for every goal) | drivers (streams like real drivers)'),
    ('goal_timeout', 5.0, 'lockstep: s (wall) a live UAV has to answer a step with its goal_pose before it is '
                          'marked failed; also the wait for the agents\' DONE at the end'),
    ('goal_grace', 0.5, 'lockstep: s (wall) an off-lattice goal waits for a valid one before the fallback move'),
    ('startup_timeout', 60.0, 's (wall) to wait for every agent (and the relay) before starting anyway'),
    ('resend_period', 0.5, 'lockstep: s between re-sends of pose and image to UAVs that have not answered'),
    ('step_duration', 1.0, 'lockstep: simulated seconds per lattice move (the /clock and header stamps)'),
    ('min_step_period', 0.0, 'lockstep: s (wall) a step lasts at least (0: as fast as the agents answer)'),
    ('wait_for_relay', True, 'start only once the comms relay subscribes to every comms/out'),
    ('extra_subscribers', 0, 'observers (bag recorder, collector) that must subscribe to every UAV\'s '
                             'camera/image_raw, goal_pose and comms/out before the mission starts'),
    ('record_path', '', 'if set, write the mission record (.npz: truth, global map, paths, entropies) there'),
    ('real_time_factor', 4.0, 'drivers: sim seconds per wall second'),
    ('physics_rate', 50.0, 'drivers: Hz (sim time) of the flight model'),
    ('pose_rate', 25.0, 'drivers: Hz (sim time) of every UAV\'s pose stream'),
    ('pose_noise', 0.02, 'drivers: m, std per axis of the published pose around the true one'),
    ('camera_rate', 12.0, 'drivers: Hz (sim time) of every UAV\'s camera'),
    ('camera_jitter', 0.004, 'drivers: s, std of an image stamp around its exposure time'),
    ('max_speed', 5.0, 'drivers: m/s'),
    ('max_acceleration', 2.0, 'drivers: m/s^2'),
    ('max_goal_age', 2.0, 'drivers: s (sim) a goal_pose stamp may be older than now (or newer: 0.5 s)'),
    ('agent_timeout', 5.0, 'drivers: s (wall) without an agent status before its UAV is marked failed'),
    ('mission_timeout', 900.0, 'drivers: s (sim) after which the mission ends whatever the agents do'),
    ('team_key_file', '', "team key (hex) to sign the mission state and check agent statuses (and, lockstep, "
                          "confirm goals); '' = unauthenticated"),
)
MODES = ('lockstep', 'drivers')

WAITING, RUNNING, FINISHING, FINISHED, ABORTED = 'waiting', 'running', 'finishing', 'finished', 'aborted'
# REP 103 optical frame of the nadir camera in base_link (x east, y north, z up at yaw 0): z_optical looks
# down, x_optical east, y_optical south, i.e. a 180 degree turn about x (quaternion x, y, z, w).
CAMERA_IN_BASE_LINK = (1.0, 0.0, 0.0, 0.0)


def base_link(uav: int) -> str:
    return f'uav{uav}/base_link'


def camera_frame(uav: int) -> str:
    return f'uav{uav}/camera_optical_frame'


def transform(parent: str, child: str, stamp, translation, rotation=(0.0, 0.0, 0.0, 1.0)) -> TransformStamped:
    msg = TransformStamped(child_frame_id=child)
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = \
        (float(v) for v in translation)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in rotation)
    return msg


class SimNodeBase(Node):
    """What both modes share: parameters, truth topics, per-UAV publishers, agent readiness, start-up."""

    POSITIVE = ('startup_timeout',)   # the parameters of the mode that must be finite and > 0

    def __init__(self):
        super().__init__('sim')
        self.p = p = declare_parameters(self, PARAMETERS)
        require_positive(p, *self.POSITIVE)
        self.mission = declare_mission(self)
        self.goal_timeout = float(p['goal_timeout'])
        self.startup_timeout = float(p['startup_timeout'])
        self.wait_for_relay = bool(p['wait_for_relay'])
        self.extra_subscribers = int(p['extra_subscribers'])
        self.record_path = p['record_path']
        n = self.mission.n_agents
        self.phase = WAITING
        self.node_start_wall = time.time()
        self.started = time.monotonic()
        self.wall_start = self.wall_end = float('nan')
        self.record_written = False
        self.ready = np.zeros(n, bool)
        self.done = np.zeros(n, bool)
        self.rejected_goals = np.zeros(n, np.int64)
        self.duplicate_goals = np.zeros(n, np.int64)
        self.unauthenticated = 0
        self._log_time: dict[str, float] = {}
        try:
            self.auth = node_team_auth(p['team_key_file'], self.get_logger(),
                                       'any node on the domain can forge agent statuses and goals')
        except TeamKeyError as error:
            raise MissionConfigError(str(error)) from error

    def _create_interfaces(self, sensor_qos, truth, interest):
        n = self.mission.n_agents
        self.clock_pub = self.create_publisher(Clock, '/clock', qos.CLOCK)
        self.state_pub = self.create_publisher(MissionState, 'mission/state', qos.LATCHED)
        self.truth_pub = self.create_publisher(OccupancyGrid, 'ground_truth/map', qos.LATCHED)
        self.interest_pub = self.create_publisher(OccupancyGrid, 'ground_truth/interest', qos.LATCHED)
        self.poses_pub = self.create_publisher(PoseArray, 'ground_truth/poses', qos.LATCHED)
        self.tf_pub = self.create_publisher(TFMessage, '/tf', qos.TF)
        self.tf_static_pub = self.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        self.image_pubs, self.info_pubs, self.pose_pubs, self.goal_subs = [], [], [], []
        for i in range(n):
            self.image_pubs.append(self.create_publisher(Image, f'uav{i}/camera/image_raw', sensor_qos))
            self.info_pubs.append(self.create_publisher(CameraInfo, f'uav{i}/camera/camera_info', sensor_qos))
            self.pose_pubs.append(self.create_publisher(PoseStamped, f'uav{i}/pose', sensor_qos))
            self.goal_subs.append(self.create_subscription(
                PoseStamped, f'uav{i}/goal_pose', lambda msg, i=i: self.on_goal(i, msg), qos.COMMAND))
            self.create_subscription(AgentStatus, f'uav{i}/status', lambda msg, i=i: self.on_status(i, msg),
                                     qos.STATUS_WATCH)
        self.truth_pub.publish(occupancy_grid(truth.astype(np.float32), self.mission, time_msg(0)))
        self.interest_pub.publish(occupancy_grid(interest, self.mission, time_msg(0)))
        self.watch = PublisherWatch(self, ['/mission/state'] + [f'/uav{i}/{kind}' for i in range(n)
                                                                for kind in ('goal_pose', 'status')])
        self.create_timer(1.0, self.watch.check)
        self.tf_static_pub.publish(TFMessage(transforms=[
            transform(base_link(i), camera_frame(i), time_msg(0), (0.0, 0.0, 0.0), CAMERA_IN_BASE_LINK)
            for i in range(n)]))

    def _authentic(self, i: int, msg) -> bool:
        """True when an agent status carries the team's tag (or no key is set); else counted and logged."""
        problem = self.auth.problem(msg)
        if problem:
            self.unauthenticated += 1
            self._warn(f'auth{i}', f'uav{i}/status: {problem}: ignored ({self.unauthenticated} so far)')
        return not problem

    def _warn(self, key: str, text: str):
        """A warning at most once per second per key (every case is counted)."""
        now = time.monotonic()
        if now - self._log_time.get(key, -math.inf) >= 1.0:
            self._log_time[key] = now
            self.get_logger().warning(text)

    def publish_tf(self, positions, stamp, uavs):
        self.tf_pub.publish(TFMessage(transforms=[transform('map', base_link(i), stamp, positions[k])
                                                  for k, i in enumerate(uavs)]))

    def publish_truth_poses(self, positions, stamp):
        truth_poses = PoseArray(poses=[pose(q) for q in positions])
        truth_poses.header.stamp = stamp
        truth_poses.header.frame_id = 'map'
        self.poses_pub.publish(truth_poses)

    def _relay_up(self) -> bool:
        return all(self.count_subscribers(f'/uav{i}/comms/out') >= 1 and self.count_publishers(f'/uav{i}/comms/in') >= 1
                   for i in range(self.mission.n_agents))

    def _observers_up(self) -> bool:
        if self.extra_subscribers <= 0:
            return True
        # goal_pose has the sim itself, comms/out the relay, image_raw the agent as their first subscriber
        base = {'camera/image_raw': 1, 'goal_pose': 1, 'comms/out': 1 if self.wait_for_relay else 0}
        return all(self.count_subscribers(f'/uav{i}/{topic}') >= n + self.extra_subscribers
                   for i in range(self.mission.n_agents) for topic, n in base.items())

    def _agent_up(self, i: int) -> bool:
        return (self.ready[i] and self.image_pubs[i].get_subscription_count() >= 1
                and self.pose_pubs[i].get_subscription_count() >= 1 and self.goal_subs[i].get_publisher_count() >= 1)

    def _tick_waiting(self, fail, live):
        """Start once every agent (and the relay) is up; after startup_timeout start with those that are
        (`fail` marks a UAV failed, `live` is the live mask)."""
        up = [self._agent_up(i) for i in range(self.mission.n_agents)]
        relay = not self.wait_for_relay or self._relay_up()
        if all(up) and relay and self._observers_up():
            self._start()
        elif time.monotonic() - self.started > self.startup_timeout:
            missing = [i for i, ok in enumerate(up) if not ok]
            self.get_logger().error(f'startup timeout: UAVs {missing} not ready' +
                                    ('' if relay else ', comms relay not up'))
            for i in missing:
                fail(i)
            if live.any():
                self._start()
            else:
                self._abort('no agent came up')

    def _start(self):
        raise NotImplementedError

    def _abort(self, reason: str):
        self.phase = ABORTED
        self.wall_end = time.time()
        self.publish_state(MissionState.PHASE_ABORTED)
        self.get_logger().error(f'mission aborted: {reason}')
        self.write_record()

    def _write(self, record: dict):
        self.watch.check()  # a short mission may end between two periodic checks
        if not self.record_path:
            return
        record.update(rejected_goals=self.rejected_goals, duplicate_goals=self.duplicate_goals,
                      publisher_alarms=np.int64(self.watch.alarms),
                      unauthenticated_messages=np.int64(self.unauthenticated),
                      authenticated=np.bool_(self.auth.enabled),
                      wall_node_start=np.float64(self.node_start_wall), wall_start=np.float64(self.wall_start),
                      wall_end=np.float64(self.wall_end), phase=np.str_(self.phase),
                      area_size=np.float64(self.mission.area_size))
        try:
            with atomic_write(self.record_path) as f:
                np.savez_compressed(f, **record)
            self.record_written = True
        except OSError as error:
            self.get_logger().error(f'cannot write the mission record {self.record_path}: {error}')


class SimNode(SimNodeBase):
    """The lock-step mission simulator (module doc)."""

    POSITIVE = SimNodeBase.POSITIVE + ('goal_timeout', 'goal_grace', 'resend_period', 'step_duration')

    def __init__(self):
        super().__init__()
        p = self.p
        require_positive(p, 'min_step_period', zero=True)
        self.goal_grace = float(p['goal_grace'])
        self.resend_period = float(p['resend_period'])
        step_duration = float(p['step_duration'])
        if not 1e-9 <= step_duration < 2 ** 31 / self.mission.budget:  # every step's stamp must be a ROS time
            raise ParameterRefused(f'step_duration is {step_duration:g} s: a step must last 1 ns or more, '
                                   f'the {self.mission.budget} steps less than 2^31 s')
        self.step_ns = int(round(step_duration * 1e9))
        self.min_step_period = float(p['min_step_period'])
        self.advance_at = None          # monotonic time of a step held back by min_step_period
        self.world = World(self.mission)
        n = self.mission.n_agents
        self.goals: dict[int, int] = {}
        self.candidates: dict[int, list[int]] = {}  # team key: actions of this step's valid goals, per UAV
        self.confirmed: dict[int, int] = {}         # team key: the action the agent's signed status names
        self.off_lattice: dict[int, float] = {}    # uav -> monotonic time of its first off-lattice goal this step
        self.invalid_goals = np.zeros(n, np.int64)
        self.images: dict[int, np.ndarray] = {}
        self.frame_digests = b''                   # the step's attestation, in every RUNNING mission state
        self.latencies: list[float] = []
        self.step_published = self.last_resend = 0.0
        self._create_interfaces(qos.SENSOR_RELIABLE, self.world.truth, self.world.interest)
        self.publish_state(MissionState.PHASE_WAITING)
        self.create_timer(0.05, self.on_tick)
        self.create_timer(1.0, self._heartbeat)
        self.get_logger().info(f'lock-step mission seed {self.mission.seed}, scenario {self.world.scenario}, '
                               f'{n} UAVs, budget {self.mission.budget}: waiting for the agents')

    # ---- helpers --------------------------------------------------------------------------------
    @property
    def stamp(self):
        return time_msg(self.world.step * self.step_ns)

    def publish_state(self, phase: int):
        msg = MissionState(phase=phase, step=self.world.step, n_agents=self.mission.n_agents,
                           live_agents=self.world.live_agents, failed_agents=self.world.failed_agents,
                           remaining_budget=[max(int(r), 0) for r in self.world.remaining],
                           seed=self.mission.seed, scenario=self.world.scenario,
                           frame_digests=list(self.frame_digests) if phase == MissionState.PHASE_RUNNING else [])
        msg.header.stamp = self.stamp
        msg.header.frame_id = 'map'
        self.state_pub.publish(self.auth.sign(msg))

    def _heartbeat(self):
        """The current state again every second, so agents and relay can tell a slow step, or a slow start
        (observers that take long to match on a loaded machine), from a dead sim."""
        if self.phase in (RUNNING, FINISHING):
            self.publish_state(MissionState.PHASE_RUNNING)
        elif self.phase == WAITING:
            self.publish_state(MissionState.PHASE_WAITING)

    # ---- callbacks ------------------------------------------------------------------------------
    def on_status(self, i: int, msg: AgentStatus):
        if not self._authentic(i, msg):
            return
        if msg.state == AgentStatus.STATE_WAITING:
            self.ready[i] = True
        if (self.auth.enabled and self.phase == RUNNING and msg.state == AgentStatus.STATE_FLYING
                and msg.mission_step == self.world.step):
            self.confirmed[i] = HOLD if msg.last_action == AgentStatus.ACTION_HOLD else int(msg.last_action)
            self._take_confirmed(i)
        if msg.state == AgentStatus.STATE_DONE and msg.mission_step == self.mission.budget:
            self.done[i] = True
            if self.phase == FINISHING:
                self._maybe_finish()

    def on_goal(self, i: int, msg: PoseStamped):
        if self.phase != RUNNING or not self.world.live[i]:
            self.rejected_goals[i] += 1  # no step is waiting for a goal of this UAV
            return
        goal = position_of(msg.pose)
        if msg.header.frame_id != 'map' or not np.all(np.isfinite(goal)) or \
                stamp_ns(msg.header.stamp) != self.world.step * self.step_ns:
            self.rejected_goals[i] += 1
            self._warn(f'goal{i}', f'uav{i}: goal in frame {msg.header.frame_id!r} at {goal.tolist()} stamped '
                                   f'{stamp_ns(msg.header.stamp)} ns is not a goal for step {self.world.step} in '
                                   f'map: ignored ({int(self.rejected_goals[i])} so far)')
            return
        if i in self.goals:
            self.duplicate_goals[i] += 1
            self._warn(f'dup{i}', f'uav{i}: a second goal for step {self.world.step}: ignored')
            return
        action = self.world.action_to(i, goal)
        if action == HOLD and not np.allclose(goal, self.world.positions()[i], atol=1e-3):
            if self.auth.enabled:  # the agent's own goals are lattice nodes: not its goal
                self.rejected_goals[i] += 1
                return
            # off-lattice: not consumed yet; a valid goal for this step may still come (goal_grace)
            self.off_lattice.setdefault(i, time.monotonic())
            return
        if self.auth.enabled:
            self.candidates.setdefault(i, []).append(action)
            self._take_confirmed(i)
            return
        self._take_goal(i, action)

    def _take_confirmed(self, i: int):
        """With a team key: fly the step's goal that the agent's signed status names; every other goal of the
        step is counted as rejected (someone else's). Waits while either is missing."""
        action = self.confirmed.get(i)
        candidates = self.candidates.get(i, [])
        if i in self.goals or action is None or action not in candidates:
            return
        self.rejected_goals[i] += len(candidates) - 1
        if len(candidates) > 1:
            self._warn(f'goal{i}', f'uav{i}: {len(candidates) - 1} goal(s) for step {self.world.step} that its '
                                   'agent did not send: ignored')
        self.candidates[i] = []
        self._take_goal(i, action)

    def _take_goal(self, i: int, action: int):
        if i in self.off_lattice and action != HOLD:
            self.rejected_goals[i] += 1  # the off-lattice goal a valid one replaced
        self.goals[i] = action
        if all(a in self.goals for a in self.world.live_agents):
            self.latencies.append(time.monotonic() - self.step_published)
            self._advance_when_due()

    def on_tick(self):
        now = time.monotonic()
        if self.phase == WAITING:
            self._tick_waiting(self.world.fail, self.world.live)
        elif self.phase == RUNNING and self.advance_at is not None:
            if now >= self.advance_at:
                self._advance()
        elif self.phase == RUNNING:
            for i, since in list(self.off_lattice.items()):
                if i not in self.goals and now - since > self.goal_grace:
                    self.invalid_goals[i] += 1
                    self.get_logger().warning(f'uav{i}: goal is no neighbouring lattice node: the UAV takes '
                                              'the first free move')
                    self._take_goal(i, HOLD)
            if self.phase != RUNNING or self.advance_at is not None:
                return
            unanswered = [i for i in self.world.live_agents if i not in self.goals]
            if now - self.step_published > self.goal_timeout:
                for i in unanswered:
                    self.get_logger().error(f'uav{i}: no goal_pose for step {self.world.step} within '
                                            f'{self.goal_timeout:g} s: marked failed, the mission goes on')
                    self.world.fail(i)
                self.latencies.append(now - self.step_published)
                if self.world.live.any():
                    self._advance_when_due()
                else:
                    self._abort('every UAV failed')
            elif now - self.last_resend > self.resend_period:
                for i in unanswered:
                    self._publish_measurement(i)
                self.last_resend = now
        elif self.phase == FINISHING and now - self.step_published <= self.goal_timeout:
            if now - self.last_resend > self.resend_period:  # the last frame must not be lost either
                for i in self.world.live_agents:
                    if not self.done[i]:
                        self._publish_measurement(i)
                self.last_resend = now
        elif self.phase == FINISHING:
            late = [i for i in self.world.live_agents if not self.done[i]]
            self.get_logger().error(f'UAVs {late} did not report DONE within {self.goal_timeout:g} s: marked '
                                    'failed (their last measurement may be lost)')
            for i in late:  # 'finished' with no failures only when it is true
                self.world.fail(i)
            self._finish()

    # ---- mission flow ---------------------------------------------------------------------------
    def _start(self):
        time.sleep(0.2)  # let the last discovery handshakes settle before the first volatile messages
        self.wall_start = time.time()
        startup = time.monotonic() - self.started
        self.get_logger().info(f'starting: UAVs {self.world.live_agents} (start-up {startup:.1f} s)')
        self.phase = RUNNING
        self.watch.check()
        self._publish_step()

    def _publish_step(self):
        self.images = self.world.measure()
        positions = self.world.positions()
        self.frame_digests = b''.join(  # a failed UAV gets no frame: zeros
            frame_digest(image_bytes(self.images[i])) + frame_digest(pose_bytes(positions[i])) if i in self.images
            else bytes(2 * FRAME_DIGEST_BYTES) for i in range(self.mission.n_agents))
        stamp = self.stamp
        self.clock_pub.publish(Clock(clock=stamp))
        self.publish_state(MissionState.PHASE_RUNNING)
        self.publish_truth_poses(self.world.positions(), stamp)
        self.publish_tf(self.world.positions(), stamp, range(self.mission.n_agents))
        self.goals = {}
        self.off_lattice = {}
        self.candidates = {}
        self.confirmed = {}
        self.step_published = self.last_resend = time.monotonic()
        for i in self.world.live_agents:
            self._publish_measurement(i)
        if self.world.finished:
            self.phase = FINISHING
            self._maybe_finish()

    def _publish_measurement(self, i: int):
        stamp = self.stamp
        self.pose_pubs[i].publish(pose_stamped(self.world.positions()[i], stamp))
        self.info_pubs[i].publish(camera_info_msg(self.mission, stamp, camera_frame(i)))
        self.image_pubs[i].publish(image_msg(self.images[i], stamp, camera_frame(i)))

    def _advance_when_due(self):
        due = self.step_published + self.min_step_period
        if time.monotonic() >= due:
            self._advance()
        else:
            self.advance_at = due

    def _advance(self):
        self.advance_at = None
        actions = np.full(self.mission.n_agents, HOLD, np.int64)
        for i, a in self.goals.items():
            actions[i] = a
        self.world.advance(actions)
        self._publish_step()

    def _maybe_finish(self):
        if all(self.done[i] for i in self.world.live_agents):
            self.latencies.append(time.monotonic() - self.step_published)
            self._finish()

    def _finish(self):
        self.phase = FINISHED
        self.wall_end = time.time()
        self.publish_state(MissionState.PHASE_FINISHED)
        self.write_record()
        self.get_logger().info(f'mission finished after {self.world.step} steps '
                               f'({self.wall_end - self.wall_start:.2f} s); failed UAVs: {self.world.failed_agents}')

    def write_record(self):
        """Write the mission record (record_path) atomically; safe to call more than once."""
        record = self.world.record()
        record.update(mode=np.str_('lockstep'), step_latency_s=np.asarray(self.latencies, np.float64),
                      invalid_goals=self.invalid_goals)
        self._write(record)


class DriversSimNode(SimNodeBase):
    """The drivers-mode simulator (module doc): streams on its own clock, flight under kinematic limits."""

    POSITIVE = SimNodeBase.POSITIVE + ('max_goal_age', 'agent_timeout', 'mission_timeout')

    def __init__(self):
        super().__init__()
        p = self.p
        self.real_time_factor = float(p['real_time_factor'])
        if not (math.isfinite(self.real_time_factor) and self.real_time_factor > 0):
            raise MissionConfigError(f'real_time_factor: {self.real_time_factor} must be > 0')
        try:
            drivers = DriverConfig(physics_rate=float(p['physics_rate']), pose_rate=float(p['pose_rate']),
                                   pose_noise=float(p['pose_noise']), camera_rate=float(p['camera_rate']),
                                   camera_jitter=float(p['camera_jitter']),
                                   limits=KinematicLimits(float(p['max_speed']), float(p['max_acceleration'])))
        except ValueError as error:
            raise MissionConfigError(str(error)) from error
        self.max_goal_age = float(p['max_goal_age'])
        self.agent_timeout = float(p['agent_timeout'])
        self.mission_timeout = float(p['mission_timeout'])
        self.sim = DriverWorld(self.mission, drivers)
        n = self.mission.n_agents
        self.steps = np.zeros(n, np.int64)              # each agent's latest reported mission step
        self.last_status = np.full(n, math.inf)         # monotonic time of each agent's latest status
        self.goal_stamps = np.full(n, -math.inf)        # stamp (s) of each UAV's latest accepted goal
        self.goal_latencies: list[float] = []
        self.wall_origin = 0.0
        self._create_interfaces(qos.SENSOR, self.sim.world.truth, self.sim.world.interest)
        self.publish_state(MissionState.PHASE_WAITING)
        self.create_timer(1.0 / (drivers.physics_rate * self.real_time_factor), self.on_tick)
        self.create_timer(0.5, self._heartbeat)
        self.get_logger().info(f'drivers-mode mission seed {self.mission.seed}, scenario {self.sim.world.scenario}, '
                               f'{n} UAVs, budget {self.mission.budget}, real-time factor '
                               f'{self.real_time_factor:g}: waiting for the agents')

    @property
    def live(self) -> np.ndarray:
        return self.sim.live

    def publish_state(self, phase: int):
        msg = MissionState(phase=phase, step=int(self.steps.max(initial=0)), n_agents=self.mission.n_agents,
                           live_agents=np.flatnonzero(self.live).tolist(),
                           failed_agents=np.flatnonzero(~self.live).tolist(),
                           remaining_budget=[max(int(self.mission.budget - s), 0) for s in self.steps],
                           seed=self.mission.seed, scenario=self.sim.world.scenario)
        msg.header.stamp = time_msg(int(round(self.sim.time * 1e9)))
        msg.header.frame_id = 'map'
        self.state_pub.publish(self.auth.sign(msg))

    # ---- callbacks ------------------------------------------------------------------------------
    def on_status(self, i: int, msg: AgentStatus):
        if not self._authentic(i, msg):
            return
        self.last_status[i] = time.monotonic()
        if msg.state == AgentStatus.STATE_WAITING:
            self.ready[i] = True
        self.steps[i] = max(self.steps[i], int(msg.mission_step))
        if msg.state in (AgentStatus.STATE_DONE, AgentStatus.STATE_FAILED) and not self.done[i]:
            self.done[i] = True
            self.get_logger().info(f'uav{i}: {"done" if msg.state == AgentStatus.STATE_DONE else "failed"} '
                                   f'after {int(msg.mission_step)} steps ({msg.message})')

    def on_goal(self, i: int, msg: PoseStamped):
        if self.phase != RUNNING or not self.live[i]:
            return
        goal = position_of(msg.pose)
        stamp = stamp_ns(msg.header.stamp) * 1e-9
        now = self.sim.time
        if msg.header.frame_id != 'map':
            problem = f'frame {msg.header.frame_id!r} is not map'
        elif not (now - self.max_goal_age <= stamp <= now + 0.5):
            problem = f'stamp {stamp:.3f} s is far from now ({now:.3f} s)'
        elif stamp <= self.goal_stamps[i]:
            self.duplicate_goals[i] += 1
            self._warn(f'dup{i}', f'uav{i}: goal stamped {stamp:.3f} s is not newer than the accepted one: ignored')
            return
        else:
            problem = self.sim.command(i, goal)
        if problem:
            self.rejected_goals[i] += 1
            self._warn(f'goal{i}', f'uav{i}: goal {goal.tolist()} rejected ({int(self.rejected_goals[i])} so far): '
                                   f'{problem}')
            return
        self.goal_stamps[i] = stamp
        self.goal_latencies.append(max(now - stamp, 0.0))

    def _heartbeat(self):
        if self.phase == RUNNING:
            self.publish_state(MissionState.PHASE_RUNNING)

    def on_tick(self):
        if self.phase == WAITING:
            self._tick_waiting(self.sim.fail, self.sim.live)
            return
        if self.phase != RUNNING:
            return
        wall_now = time.monotonic()
        target = (wall_now - self.wall_origin) * self.real_time_factor
        for _ in range(20):  # catch up in fixed physics steps; a stalled process slows sim time, never skips
            if self.sim.time + self.sim.dt > target + 1e-9:
                break
            self._physics_step()
        self.clock_pub.publish(Clock(clock=time_msg(int(round(self.sim.time * 1e9)))))
        for i in np.flatnonzero(self.live):
            if wall_now - self.last_status[i] > self.agent_timeout:
                self.get_logger().error(f'uav{i}: no status for {self.agent_timeout:g} s: marked failed, it hovers '
                                        'and the mission goes on')
                self.sim.fail(int(i))
                self.publish_state(MissionState.PHASE_RUNNING)
        if all(self.done[i] for i in np.flatnonzero(self.live)):
            self._finish()
        elif self.sim.time > self.mission_timeout:
            self.get_logger().error(f'mission timeout after {self.mission_timeout:g} s of sim time')
            self._finish()

    def _physics_step(self):
        events = self.sim.step()
        for sample in events.poses:
            stamp = time_msg(int(round(sample.stamp * 1e9)))
            self.pose_pubs[sample.uav].publish(pose_stamped(sample.position, stamp))
        if events.poses:
            stamp = time_msg(int(round(self.sim.time * 1e9)))
            uavs = [s.uav for s in events.poses]
            self.publish_tf([s.position for s in events.poses], stamp, uavs)
            self.publish_truth_poses(self.sim.positions(), stamp)
        for frame in events.frames:
            stamp = time_msg(int(round(frame.stamp * 1e9)))
            self.info_pubs[frame.uav].publish(camera_info_msg(self.mission, stamp, camera_frame(frame.uav)))
            self.image_pubs[frame.uav].publish(image_msg(frame.likelihood, stamp, camera_frame(frame.uav)))

    # ---- mission flow ---------------------------------------------------------------------------
    def _start(self):
        time.sleep(0.2)
        self.wall_start = time.time()
        self.wall_origin = time.monotonic()
        self.last_status[:] = time.monotonic()
        self.get_logger().info(f'starting: UAVs {np.flatnonzero(self.live).tolist()} '
                               f'(start-up {time.monotonic() - self.started:.1f} s)')
        self.phase = RUNNING
        self.watch.check()
        self.publish_state(MissionState.PHASE_RUNNING)

    def _finish(self):
        self.phase = FINISHED
        self.wall_end = time.time()
        self.publish_state(MissionState.PHASE_FINISHED)
        self.write_record()
        self.get_logger().info(f'mission finished after {self.sim.time:.1f} s of sim time '
                               f'({self.wall_end - self.wall_start:.2f} s wall); failed UAVs: '
                               f'{np.flatnonzero(~self.live).tolist()}')

    def write_record(self):
        """Write the mission record (record_path) atomically; safe to call more than once."""
        record = self.sim.record()
        record.update(steps=np.int64(self.steps.max(initial=0)), agent_steps=self.steps.copy(),
                      goal_latency_s=np.asarray(self.goal_latencies, np.float64),
                      step_latency_s=np.zeros(0), invalid_goals=np.zeros(self.mission.n_agents, np.int64),
                      real_time_factor=np.float64(self.real_time_factor))
        self._write(record)


def requested_mode(argv) -> str:
    """The `mode` parameter of a sim_node command line (-p mode:=... or a params file), before any node exists."""
    rclpy_context = rclpy.context.Context()
    rclpy.init(args=argv, context=rclpy_context)
    try:
        probe = Node('sim', context=rclpy_context, start_parameter_services=False,
                     enable_rosout=False)
        mode = probe.declare_parameter('mode', 'lockstep').value
        probe.destroy_node()
    finally:
        rclpy.shutdown(context=rclpy_context)
    return str(mode)


def main(args=None):
    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog='sim_node', description='Mission simulator (ROS 2 node), lock-step or '
                                     'like real drivers. Run with --ros-args --params-file mission.yaml '
                                     '[-p mode:=drivers -p real_time_factor:=4.0 -p goal_timeout:=5.0 ...].')
    parse_node_args(parser, argv)

    def make_node() -> SimNodeBase:
        mode = requested_mode(argv)
        if mode not in MODES:
            raise ParameterRefused(f'mode {mode!r} is not one of {", ".join(MODES)}')
        return DriversSimNode() if mode == 'drivers' else SimNode()

    def run(node: SimNodeBase):
        spin_until(node, lambda: node.phase in (FINISHED, ABORTED))
        spin_for(node, 0.5)  # linger: late joiners get the final transient-local state
        return 0 if node.phase == FINISHED else 1

    def interrupted(node: SimNodeBase):
        if node.phase not in (FINISHED, ABORTED):
            node.write_record()  # keep what was simulated so far
        return 1

    return run_node('sim_node', argv, make_node, run,
                    refusals={MissionConfigError: (2, 'invalid mission: ')}, interrupted=interrupted)


if __name__ == '__main__':
    sys.exit(main())
