"""The simulator node: owns the ground truth and the true UAV poses, advances the mission in lock-step.

A thin ROS adapter around `world.World`. Step t:
  1. publish /clock (sim time t * step_duration), /mission/state (step t), /ground_truth/poses, and for
     every live UAV N: /uavN/pose (PoseStamped in `map`), /uavN/camera/camera_info and
     /uavN/camera/image_raw (sensor_msgs/Image 57x57 32FC1, per-pixel likelihood that the target is
     present, 0.5 = no information; see uav_ipp_agent.ros_messages), all stamped with the step time;
  2. wait for /uavN/goal_pose of every live UAV, stamped with the step time (camera and pose are re-sent
     every resend_period to UAVs that have not answered, in case a best-effort reader lost them);
  3. a UAV that has not answered within goal_timeout is marked failed (it holds its node, takes no
     more measurements) and the mission goes on;
  4. move (collision-free, `lattice.resolve_moves`), measure, publish step t + 1.
After the measurement of step `budget` the sim waits for every live agent's DONE status (at most
goal_timeout), publishes the FINISHED mission state, writes its record (record_path, .npz) and exits.
It starts the mission once every agent reports ready (status WAITING) and, with wait_for_relay, the
comms relay is up; agents that are not ready within startup_timeout start as failed.

Also published (reliable + transient-local): /ground_truth/map (OccupancyGrid, truth in percent: 0 or
100) and /ground_truth/interest (OccupancyGrid, interest weight in percent).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray, PoseStamped
from nav_msgs.msg import OccupancyGrid
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from uav_ipp_msgs.msg import AgentStatus, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.lattice import HOLD
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_agent.ros_messages import (
    camera_info_msg,
    declare_mission,
    declare_parameters,
    image_msg,
    occupancy_grid,
    pose,
    pose_stamped,
    position_of,
    stamp_ns,
    time_msg,
)

from .world import World

PARAMETERS = (
    ('goal_timeout', 5.0, 's (wall) a live UAV has to answer a step with its goal_pose before it is marked failed'),
    ('startup_timeout', 60.0, 's (wall) to wait for every agent (and the relay) before starting anyway'),
    ('resend_period', 0.5, 's between re-sends of pose and image to UAVs that have not answered'),
    ('step_duration', 1.0, 'simulated seconds per lattice move (the /clock and header stamps)'),
    ('min_step_period', 0.0, 's (wall) a step lasts at least (0: as fast as the agents answer; 1.0: watch it live)'),
    ('wait_for_relay', True, 'start only once the comms relay subscribes to every comms/out'),
    ('extra_subscribers', 0, 'observers (bag recorder, collector) that must subscribe to every UAV\'s '
                             'camera/image_raw, goal_pose and comms/out before the mission starts'),
    ('record_path', '', 'if set, write the mission record (.npz: truth, global map, paths, entropies) there'),
)

WAITING, RUNNING, FINISHING, FINISHED, ABORTED = 'waiting', 'running', 'finishing', 'finished', 'aborted'


class SimNode(Node):
    """The lock-step mission simulator (module doc)."""

    def __init__(self):
        super().__init__('sim')
        p = declare_parameters(self, PARAMETERS)
        self.mission = declare_mission(self)
        self.goal_timeout = float(p['goal_timeout'])
        self.startup_timeout = float(p['startup_timeout'])
        self.resend_period = float(p['resend_period'])
        self.step_ns = int(round(float(p['step_duration']) * 1e9))
        self.wait_for_relay = bool(p['wait_for_relay'])
        self.extra_subscribers = int(p['extra_subscribers'])
        self.record_path = p['record_path']
        self.min_step_period = float(p['min_step_period'])
        self.advance_at = None          # monotonic time of a step held back by min_step_period
        self.world = World(self.mission)
        n = self.mission.n_agents
        self.phase = WAITING
        self.node_start_wall = time.time()
        self.started = time.monotonic()
        self.ready = np.zeros(n, bool)
        self.done = np.zeros(n, bool)
        self.goals: dict[int, int] = {}
        self.invalid_goals = np.zeros(n, np.int64)
        self.images: dict[int, np.ndarray] = {}
        self.step_published = 0.0
        self.last_resend = 0.0
        self.latencies: list[float] = []
        self.wall_start = self.wall_end = float('nan')
        self.record_written = False

        self.clock_pub = self.create_publisher(Clock, '/clock', qos.CLOCK)
        self.state_pub = self.create_publisher(MissionState, 'mission/state', qos.LATCHED)
        self.truth_pub = self.create_publisher(OccupancyGrid, 'ground_truth/map', qos.LATCHED)
        self.interest_pub = self.create_publisher(OccupancyGrid, 'ground_truth/interest', qos.LATCHED)
        self.poses_pub = self.create_publisher(PoseArray, 'ground_truth/poses', qos.LATCHED)
        self.image_pubs, self.info_pubs, self.pose_pubs, self.goal_subs = [], [], [], []
        for i in range(n):
            self.image_pubs.append(self.create_publisher(Image, f'uav{i}/camera/image_raw', qos.SENSOR_RELIABLE))
            self.info_pubs.append(self.create_publisher(CameraInfo, f'uav{i}/camera/camera_info', qos.SENSOR_RELIABLE))
            self.pose_pubs.append(self.create_publisher(PoseStamped, f'uav{i}/pose', qos.SENSOR_RELIABLE))
            self.goal_subs.append(self.create_subscription(
                PoseStamped, f'uav{i}/goal_pose', lambda msg, i=i: self.on_goal(i, msg), qos.COMMAND))
            self.create_subscription(AgentStatus, f'uav{i}/status', lambda msg, i=i: self.on_status(i, msg),
                                     qos.STATUS_WATCH)
        self.truth_pub.publish(occupancy_grid(self.world.truth.astype(np.float32), self.mission, time_msg(0)))
        self.interest_pub.publish(occupancy_grid(self.world.interest, self.mission, time_msg(0)))
        self.publish_state(MissionState.PHASE_WAITING)
        self.create_timer(0.05, self.on_tick)
        self.get_logger().info(f'mission seed {self.mission.seed}, scenario {self.world.scenario}, '
                               f'{n} UAVs, budget {self.mission.budget}: waiting for the agents')

    # ---- helpers --------------------------------------------------------------------------------
    @property
    def stamp(self):
        return time_msg(self.world.step * self.step_ns)

    def publish_state(self, phase: int):
        msg = MissionState(phase=phase, step=self.world.step, n_agents=self.mission.n_agents,
                           live_agents=self.world.live_agents, failed_agents=self.world.failed_agents,
                           remaining_budget=[max(int(r), 0) for r in self.world.remaining],
                           seed=self.mission.seed, scenario=self.world.scenario)
        msg.header.stamp = self.stamp
        msg.header.frame_id = 'map'
        self.state_pub.publish(msg)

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

    # ---- callbacks ------------------------------------------------------------------------------
    def on_status(self, i: int, msg: AgentStatus):
        if msg.state == AgentStatus.STATE_WAITING:
            self.ready[i] = True
        if msg.state == AgentStatus.STATE_DONE and msg.mission_step == self.mission.budget:
            self.done[i] = True
            if self.phase == FINISHING:
                self._maybe_finish()

    def on_goal(self, i: int, msg: PoseStamped):
        if self.phase != RUNNING or not self.world.live[i] or i in self.goals:
            return
        if stamp_ns(msg.header.stamp) != self.world.step * self.step_ns:
            self.get_logger().warning(f'uav{i}: goal stamped {stamp_ns(msg.header.stamp)} ns is not for step '
                                      f'{self.world.step}: ignored')
            return
        goal = position_of(msg.pose)
        action = self.world.action_to(i, goal)
        if action == HOLD and not np.allclose(goal, self.world.positions()[i], atol=1e-3):
            self.invalid_goals[i] += 1
            self.get_logger().warning(f'uav{i}: goal {goal.tolist()} is no neighbouring lattice node: '
                                      'the UAV takes the first free move')
        self.goals[i] = action
        if all(a in self.goals for a in self.world.live_agents):
            self.latencies.append(time.monotonic() - self.step_published)
            self._advance_when_due()

    def on_tick(self):
        now = time.monotonic()
        if self.phase == WAITING:
            up = [self._agent_up(i) for i in range(self.mission.n_agents)]
            relay = not self.wait_for_relay or self._relay_up()
            if all(up) and relay and self._observers_up():
                self._start()
            elif now - self.started > self.startup_timeout:
                missing = [i for i, ok in enumerate(up) if not ok]
                self.get_logger().error(f'startup timeout: UAVs {missing} not ready' +
                                        ('' if relay else ', comms relay not up'))
                for i in missing:
                    self.world.fail(i)
                if self.world.live.any():
                    self._start()
                else:
                    self._abort('no agent came up')
        elif self.phase == RUNNING and self.advance_at is not None:
            if now >= self.advance_at:
                self._advance()
        elif self.phase == RUNNING:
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
        elif self.phase == FINISHING and now - self.step_published > self.goal_timeout:
            late = [i for i in self.world.live_agents if not self.done[i]]
            self.get_logger().warning(f'UAVs {late} did not report DONE within {self.goal_timeout:g} s')
            self._finish()

    # ---- mission flow ---------------------------------------------------------------------------
    def _start(self):
        time.sleep(0.2)  # let the last discovery handshakes settle before the first volatile messages
        self.wall_start = time.time()
        startup = time.monotonic() - self.started
        self.get_logger().info(f'starting: UAVs {self.world.live_agents} (start-up {startup:.1f} s)')
        self.phase = RUNNING
        self._publish_step()

    def _publish_step(self):
        self.images = self.world.measure()
        stamp = self.stamp
        self.clock_pub.publish(Clock(clock=stamp))
        state = MissionState.PHASE_RUNNING
        self.publish_state(state)
        truth_poses = PoseArray(poses=[pose(p) for p in self.world.positions()])
        truth_poses.header.stamp = stamp
        truth_poses.header.frame_id = 'map'
        self.poses_pub.publish(truth_poses)
        self.goals = {}
        self.step_published = self.last_resend = time.monotonic()
        for i in self.world.live_agents:
            self._publish_measurement(i)
        if self.world.finished:
            self.phase = FINISHING
            self._maybe_finish()

    def _publish_measurement(self, i: int):
        stamp = self.stamp
        self.pose_pubs[i].publish(pose_stamped(self.world.positions()[i], stamp))
        self.info_pubs[i].publish(camera_info_msg(self.mission, stamp, f'uav{i}/camera'))
        self.image_pubs[i].publish(image_msg(self.images[i], stamp, f'uav{i}/camera'))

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

    def _abort(self, reason: str):
        self.phase = ABORTED
        self.wall_end = time.time()
        self.publish_state(MissionState.PHASE_ABORTED)
        self.get_logger().error(f'mission aborted: {reason}')
        self.write_record()

    def write_record(self):
        """Write the mission record (record_path) atomically; safe to call more than once."""
        if not self.record_path:
            return
        record = self.world.record()
        record.update(step_latency_s=np.asarray(self.latencies, np.float64), invalid_goals=self.invalid_goals,
                      wall_node_start=np.float64(self.node_start_wall), wall_start=np.float64(self.wall_start),
                      wall_end=np.float64(self.wall_end), phase=np.str_(self.phase),
                      area_size=np.float64(self.mission.area_size))
        try:
            with atomic_write(self.record_path) as f:
                np.savez_compressed(f, **record)
            self.record_written = True
        except OSError as error:
            self.get_logger().error(f'cannot write the mission record {self.record_path}: {error}')


def main(args=None):
    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog='sim_node', description='Lock-step mission simulator (ROS 2 node). '
                                     'Run with --ros-args --params-file mission.yaml [-p goal_timeout:=5.0 ...].')
    parser.parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node = None
    try:
        node = SimNode()
        while rclpy.ok() and node.phase not in (FINISHED, ABORTED):
            rclpy.spin_once(node, timeout_sec=0.1)
        deadline = time.monotonic() + 0.5  # linger: late joiners get the final transient-local state
        while rclpy.ok() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        return 0 if node.phase == FINISHED else 1
    except MissionConfigError as error:
        print(f'sim_node: invalid mission: {error}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None and node.phase not in (FINISHED, ABORTED):
            node.write_record()  # keep what was simulated so far
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
