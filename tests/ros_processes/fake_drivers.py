"""Stand-in drivers of one UAV for an agent_node in drivers mode: a pose stream, a camera stream and a
flight controller that teleports to goal_pose on cue. Prints a JSON report on its last line.

Scenarios (--scenario):
  hover    pose at the start node at 20 Hz and a 30 Hz camera. Each commanded goal is ignored for
           --hover-s seconds (the UAV "does not move"), then the pose jumps to it; repeated --waypoints times.
  skew     poses at 2 Hz, every image stamped midway between two pose samples (0.25 s from either).
  never    the UAV never moves: every goal is ignored.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import AgentStatus

from uav_ipp_agent import qos
from uav_ipp_agent.ros_messages import image_msg, pose_stamped, position_of, time_msg


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--uav', type=int, default=0)
    parser.add_argument('--start', type=float, nargs=3, required=True)
    parser.add_argument('--scenario', choices=('hover', 'skew', 'never'), required=True)
    parser.add_argument('--hover-s', type=float, default=2.0)
    parser.add_argument('--waypoints', type=int, default=2)
    parser.add_argument('--duration', type=float, default=20.0)
    parser.add_argument('--pixels', type=int, default=57)
    args = parser.parse_args()
    rclpy.init()
    node = Node('fake_drivers', namespace=f'/uav{args.uav}')
    pose_pub = node.create_publisher(PoseStamped, 'pose', qos_profile_sensor_data)
    image_pub = node.create_publisher(Image, 'camera/image_raw', qos_profile_sensor_data)
    goals, statuses = [], []
    node.create_subscription(PoseStamped, 'goal_pose', lambda m: goals.append((time.monotonic(), position_of(m.pose))),
                             qos.COMMAND)
    node.create_subscription(AgentStatus, 'status', lambda m: statuses.append(m), qos.STATUS_WATCH)
    image = np.full((args.pixels, args.pixels), 0.8, np.float32)
    position = np.array(args.start, np.float64)
    clock = node.get_clock()
    pose_period, image_period = (0.5, 1 / 30) if args.scenario == 'skew' else (1 / 20, 1 / 30)
    # wait for the agent to be ready (it reports WAITING once goal_pose has a subscriber)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not any(s.state == AgentStatus.STATE_WAITING for s in statuses):
        rclpy.spin_once(node, timeout_sec=0.05)
    start = time.monotonic()
    next_pose = next_image = start
    moves, seen_goals, hold_until, last_pose_stamp = 0, 0, None, clock.now().nanoseconds
    samples = {'poses': 0, 'images': 0}
    while time.monotonic() - start < args.duration:
        now_wall = time.monotonic()
        now = clock.now().nanoseconds
        if now_wall >= next_pose:
            last_pose_stamp = now
            pose_pub.publish(pose_stamped(position, time_msg(now)))
            samples['poses'] += 1
            next_pose += pose_period
        if now_wall >= next_image:
            stamp = last_pose_stamp + int(0.25e9) if args.scenario == 'skew' else now
            image_pub.publish(image_msg(image, time_msg(stamp), f'uav{args.uav}/camera_optical_frame'))
            samples['images'] += 1
            next_image += image_period
        if len(goals) > seen_goals:
            seen_goals = len(goals)
            hold_until = now_wall + args.hover_s
        if args.scenario == 'hover' and hold_until is not None and now_wall >= hold_until and moves < args.waypoints:
            position = goals[-1][1].copy()            # the flight controller "arrives"
            moves += 1
            hold_until = None
        last = statuses[-1] if statuses else None
        if last is not None and last.state in (AgentStatus.STATE_DONE, AgentStatus.STATE_FAILED):
            break
        if args.scenario == 'hover' and moves >= args.waypoints and hold_until is not None \
                and now_wall >= hold_until:
            break                                     # hovered at the last reached waypoint long enough
        rclpy.spin_once(node, timeout_sec=0.002)
    for _ in range(20):
        rclpy.spin_once(node, timeout_sec=0.05)
    steps_seen = sorted({int(s.mission_step) for s in statuses if s.state != AgentStatus.STATE_STARTING})
    last = statuses[-1] if statuses else None
    report = {'goals': [g.tolist() for _, g in goals], 'moves': moves, **samples,
              'steps_seen': steps_seen,
              'last': None if last is None else {'state': int(last.state), 'mission_step': int(last.mission_step),
                                                 'remaining_budget': int(last.remaining_budget),
                                                 'message': last.message}}
    print(json.dumps(report))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
