"""An outside node on the mission's domain that sends well-formed team messages it is not entitled to send
(lock-step mission; it has no team key, so its tags are missing or made with another key).

On each new RUNNING /mission/state (step t, read off the sim's signed state) it sends, for every UAV N:
  - round-end markers (sender 0xFFFF) for steps t .. t + 2 on /uavN/comms/in;
  - CommsPackets claiming teammate M's next (sender, sequence) for steps t .. t + 2, with a saturated
    patch, on /uavN/comms/in, before M's own (half unsigned, half with a tag under another key), and one
    on /uavM/comms/out for the relay to forward;
  - a valid neighbouring-node goal stamped for step t on /uavN/goal_pose, before the agent's own;
  - a flood of images stamped in the future and in the past, then an all-1.0 image and a lattice-valid pose
    elsewhere, stamped for step t and for step t + 1 (what a second sim or a spoofer would send);
and, at the first step after 0 it sees, a MissionState declaring every UAV failed and the mission aborted
(unsigned, then with a tag under another key). Prints a JSON report of what it sent on its last line.
"""
from __future__ import annotations

import argparse
import array
import json
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import CommsPacket, MeasurementPatch, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.ros_messages import image_msg, marker_msg, pose, pose_stamped, position_of, stamp_ns, time_msg
from uav_ipp_agent.team_auth import TeamAuth

STEP_NS = 1_000_000_000                        # the lock-step sim's default step_duration
OTHER_KEY = TeamAuth(bytes(range(100, 132)))   # another team's key: well-formed tags that do not check


def forged_packet(sender: int, step: int, stamp: int, position) -> CommsPacket:
    msg = CommsPacket(sender_id=sender, sequence=step, mission_step=step, sender_pose=pose(position),
                      remaining_budget=7)
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = 'map'
    msg.patches = [MeasurementPatch(origin_row=0, origin_col=0, rows=8, cols=8, scale=0.07,
                                    data=array.array('b', [127] * 64))]
    return msg


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--n-agents', type=int, default=2)
    parser.add_argument('--timeout', type=float, default=80.0)
    parser.add_argument('--seed', type=int, required=True, help="the real mission's seed")
    args = parser.parse_args()
    n = args.n_agents
    rclpy.init()
    node = Node('forger')
    sent = {'markers': 0, 'packets_in': 0, 'packets_out': 0, 'goals': 0, 'images': 0, 'poses': 0, 'flood': 0,
            'mission_states': 0}
    state_pub = node.create_publisher(MissionState, '/mission/state', qos.LATCHED)
    comms_in = [node.create_publisher(CommsPacket, f'/uav{i}/comms/in', qos.COMMS) for i in range(n)]
    comms_out = [node.create_publisher(CommsPacket, f'/uav{i}/comms/out', qos.COMMS) for i in range(n)]
    goals = [node.create_publisher(PoseStamped, f'/uav{i}/goal_pose', qos.COMMAND) for i in range(n)]
    images = [node.create_publisher(Image, f'/uav{i}/camera/image_raw', qos.SENSOR_RELIABLE) for i in range(n)]
    poses = [node.create_publisher(PoseStamped, f'/uav{i}/pose', qos.SENSOR_RELIABLE) for i in range(n)]
    latest = {'msg': None, 'over': False}

    def on_state(m: MissionState):
        if not bytes(m.auth_tag) or m.seed != args.seed:
            return  # its own forgeries, or the second sim's
        if m.phase == MissionState.PHASE_RUNNING:
            latest['msg'] = m
        latest['over'] = m.phase == MissionState.PHASE_FINISHED   # (ABORTED is what it forges itself)

    node.create_subscription(MissionState, '/mission/state', on_state, qos.STATE_IN)
    truth = {}   # stamp ns -> (n, 3) true positions, from the sim's ground truth
    node.create_subscription(PoseArray, '/ground_truth/poses', lambda m: truth.__setitem__(
        stamp_ns(m.header.stamp), np.array([position_of(p) for p in m.poses])), qos.LATCHED)
    # counted by the sim as an observer (mission --observers 1): the mission starts only once it listens
    for i in range(n):
        node.create_subscription(Image, f'/uav{i}/camera/image_raw', lambda msg: None, qos_profile_sensor_data)
        node.create_subscription(CommsPacket, f'/uav{i}/comms/out', lambda msg: None, qos.COMMS)
        node.create_subscription(PoseStamped, f'/uav{i}/goal_pose', lambda msg: None, qos.COMMAND)
    bright = np.ones((57, 57), np.float32)
    done_step = -1
    deadline = time.monotonic() + args.timeout
    forged_state = False
    while time.monotonic() < deadline and not latest['over']:
        rclpy.spin_once(node, timeout_sec=0.005)
        msg = latest['msg']
        if msg is None or msg.step == done_step or stamp_ns(msg.header.stamp) not in truth:
            continue
        done_step, t, now = msg.step, int(msg.step), stamp_ns(msg.header.stamp)
        for i in range(n):
            position = truth[now][i]  # a goal the sim would fly: the neighbouring node east or west
            goal = position + (np.array([5.0, 0.0, 0.0]) if position[0] <= 40 else np.array([-5.0, 0.0, 0.0]))
            goals[i].publish(pose_stamped(goal, time_msg(now)))
            sent['goals'] += 1
            # the flood first: the camera topic is best effort, depth 5, so frames published after it would push
            # this step's forged frames out of a busy agent's queue before it reads them (what the test counts)
            for k in range(1, 11):
                for stamp in (now + k * 1_000_000_000, max(now - k * 1_000_000_000, 0)):
                    images[i].publish(image_msg(bright, time_msg(stamp), f'uav{i}/camera'))
                    sent['flood'] += 1
            for stamp in (now, now + STEP_NS):  # this step's and, waiting in the agent's buffer, the next one's
                images[i].publish(image_msg(bright, time_msg(stamp), f'uav{i}/camera'))
                poses[i].publish(pose_stamped(goal, time_msg(stamp)))
                sent['images'] += 1
                sent['poses'] += 1
            for step in range(t, t + 3):
                marker = marker_msg(step, time_msg(now))
                comms_in[i].publish(marker if step % 2 else OTHER_KEY.sign(marker))
                sent['markers'] += 1
                for sender in range(n):
                    if sender == i:
                        continue
                    packet = forged_packet(sender, step, now, [27.5, 27.5, 10.0])
                    comms_in[i].publish(packet if step % 2 else OTHER_KEY.sign(packet))
                    sent['packets_in'] += 1
            comms_out[i].publish(OTHER_KEY.sign(forged_packet(i, t, now, [27.5, 27.5, 10.0])))
            sent['packets_out'] += 1
        if not forged_state and t >= 1:
            forged_state = True
            for sign in (False, True):
                fake = MissionState(phase=MissionState.PHASE_ABORTED, step=t, n_agents=n, live_agents=[],
                                    failed_agents=list(range(n)), remaining_budget=[0] * n, seed=msg.seed,
                                    scenario=msg.scenario)
                fake.header = msg.header
                state_pub.publish(OTHER_KEY.sign(fake) if sign else fake)
                sent['mission_states'] += 1
    print(json.dumps(sent))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
