"""Publish a few known messages on mission topics of several types, with the graph's QoS (test helper process).

Usage: publish_mission_topics.py ROUNDS PERIOD_S [WAIT_S]

/ground_truth/map is published once, transient-local, before anyone subscribes (a recorder must get it
latched). Then, once every topic has a subscriber (or WAIT_S passed), ROUNDS rounds of one message per
topic, PERIOD_S apart; then the process lingers 1 s so reliable deliveries complete, and exits.
"""
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import CommsPacket, MeasurementPatch, MissionState

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
GRID = 12


def grid(values: np.ndarray, stamp_sec: int) -> OccupancyGrid:
    msg = OccupancyGrid()
    msg.header.frame_id = 'map'
    msg.header.stamp.sec = stamp_sec
    msg.info.resolution = 0.5
    msg.info.width = msg.info.height = GRID
    msg.info.origin.orientation.w = 1.0
    msg.data = values.astype(np.int8).ravel().tolist()
    return msg


def ground_truth() -> OccupancyGrid:
    truth = np.zeros((GRID, GRID), dtype=np.int8)
    truth[:, : GRID // 2] = 100
    return grid(truth, 0)


def round_messages(i: int) -> dict:
    """The messages of round i, by topic: every field depends on i, so the test can check contents."""
    packet = CommsPacket(sender_id=0, sequence=i, mission_step=i, remaining_budget=10 - i)
    packet.header.frame_id = 'map'
    packet.header.stamp.sec = i
    packet.sender_pose.position.x = float(i)
    packet.sender_pose.orientation.w = 1.0
    packet.patches = [MeasurementPatch(origin_row=i, origin_col=2 * i, rows=2, cols=2, scale=0.25,
                                       data=[i, -i, 127, -127])]
    belief = np.full((GRID, GRID), -1, dtype=np.int8)
    belief[: i + 1] = 10 * i
    image = Image(height=4, width=4, encoding='32FC1', is_bigendian=0, step=16)
    image.header.frame_id = 'uav0/camera'
    image.header.stamp.sec = i
    image.data = np.full(16, 0.5 + 0.1 * i, dtype=np.float32).tobytes()
    pose = PoseStamped()
    pose.header.frame_id = 'map'
    pose.header.stamp.sec = i
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = 5.0 * i, 10.0, 5.0
    pose.pose.orientation.w = 1.0
    state = MissionState(phase=MissionState.PHASE_RUNNING, step=i, n_agents=1, live_agents=[0],
                         remaining_budget=[10 - i], seed=7, scenario='strip')
    state.header.stamp.sec = i
    return {'/uav0/comms/out': packet, '/uav0/map': grid(belief, i), '/uav0/camera/image_raw': image,
            '/uav0/pose': pose, '/mission/state': state}


TOPICS = {'/uav0/comms/out': (CommsPacket, RELIABLE), '/uav0/map': (OccupancyGrid, LATCHED),
          '/uav0/camera/image_raw': (Image, qos_profile_sensor_data), '/uav0/pose': (PoseStamped, RELIABLE),
          '/mission/state': (MissionState, LATCHED)}


def main() -> int:
    rounds, period = int(sys.argv[1]), float(sys.argv[2])
    wait = float(sys.argv[3]) if len(sys.argv) > 3 else 30.0
    rclpy.init()
    node = rclpy.create_node('mission_topics_publisher')
    truth_publisher = node.create_publisher(OccupancyGrid, '/ground_truth/map', LATCHED)
    truth_publisher.publish(ground_truth())
    publishers = {topic: node.create_publisher(cls, topic, qos) for topic, (cls, qos) in TOPICS.items()}
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and not all(p.get_subscription_count() for p in publishers.values()):
        time.sleep(0.05)
    print('subscribed:', {t: p.get_subscription_count() for t, p in publishers.items()}, flush=True)
    start = time.monotonic()
    for i in range(rounds):
        time.sleep(max(0.0, start + i * period - time.monotonic()))
        for topic, msg in round_messages(i).items():
            publishers[topic].publish(msg)
    time.sleep(1.0)
    print('published', rounds, 'rounds', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
