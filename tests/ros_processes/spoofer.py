"""An outside node on the mission's domain that sends one UAV bad poses and goals (lock-step mission).

Every step (on each new /mission/state) it publishes to /uavN/pose: a pose in frame 'odom', a NaN pose
and a pose stamped for an old step; and to /uavN/goal_pose: a goal in frame 'odom', a NaN goal, an
off-lattice goal stamped for the current step (before the agent's own goal) and a goal stamped for an
old step. Whenever the agent's own goal for a step appears on goal_pose, it sends a second, different
neighbouring-node goal with the same stamp. Prints a JSON report of what it sent on its last line.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import CommsPacket, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.ros_messages import pose_stamped, position_of, stamp_ns, time_msg


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--uav', type=int, default=0)
    parser.add_argument('--timeout', type=float, default=80.0)
    parser.add_argument('--n-agents', type=int, default=2)
    args = parser.parse_args()
    rclpy.init()
    node = Node('spoofer')
    ns = f'/uav{args.uav}'
    pose_pub = node.create_publisher(PoseStamped, f'{ns}/pose', qos_profile_sensor_data)
    goal_pub = node.create_publisher(PoseStamped, f'{ns}/goal_pose', qos.COMMAND)
    sent = {'poses': 0, 'goals': 0, 'duplicates': 0}
    own_stamps: set[int] = set()
    state = {'msg': None, 'step': -1}
    node.create_subscription(MissionState, '/mission/state', lambda m: state.update(msg=m), qos.LATCHED)

    def send_goal(position, stamp_value, frame='map', own=True):
        msg = pose_stamped(position, time_msg(stamp_value), frame)
        if own:
            own_stamps.add((stamp_value, tuple(np.round(position, 6)), frame))
        goal_pub.publish(msg)
        sent['goals'] += 1

    def on_goal(msg: PoseStamped):
        if not np.all(np.isfinite(position_of(msg.pose))):
            return
        key = (stamp_ns(msg.header.stamp), tuple(np.round(position_of(msg.pose), 6)), msg.header.frame_id)
        if key in own_stamps:
            return
        own_stamps.add(key)
        goal = position_of(msg.pose)  # the agent's goal: answer with another neighbouring node, same stamp
        other = goal + (np.array([5.0, 0.0, 0.0]) if goal[0] <= 40 else np.array([-5.0, 0.0, 0.0]))
        send_goal(other, stamp_ns(msg.header.stamp))
        sent['duplicates'] += 1

    node.create_subscription(PoseStamped, f'{ns}/goal_pose', on_goal, qos.COMMAND)
    # counted by the sim as an observer (mission --observers 1): the mission starts only once it listens
    for i in range(args.n_agents):
        node.create_subscription(Image, f'/uav{i}/camera/image_raw', lambda msg: None, qos_profile_sensor_data)
        node.create_subscription(CommsPacket, f'/uav{i}/comms/out', lambda msg: None, qos.COMMS)
        if i != args.uav:
            node.create_subscription(PoseStamped, f'/uav{i}/goal_pose', lambda msg: None, qos.COMMAND)
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.01)
        msg = state['msg']
        if msg is None:
            continue
        if msg.phase in (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED):
            break
        if msg.phase != MissionState.PHASE_RUNNING or msg.step == state['step']:
            continue
        state['step'] = msg.step
        now = stamp_ns(msg.header.stamp)
        old = max(now - 2_000_000_000, 0) if msg.step >= 2 else None
        somewhere = np.array([12.5, 17.5, 7.0])
        for position, stamp_value, frame in ((somewhere, now, 'odom'), (np.array([math.nan, 1.0, 5.0]), now, 'map')) \
                + (((np.array([20.0, 20.0, 5.0]), old, 'map'),) if old is not None else ()):
            pose_pub.publish(pose_stamped(position, time_msg(stamp_value), frame))
            sent['poses'] += 1
            send_goal(position, stamp_value, frame)
        send_goal(somewhere, now)                                   # off the lattice, for this step
    print(json.dumps(sent))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
