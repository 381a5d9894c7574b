"""Publish one known CommsPacket on a topic until a subscriber has seen it (test helper process)."""
import sys
import time

import rclpy
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from uav_ipp_msgs.msg import CommsPacket, MeasurementPatch


def known_packet() -> CommsPacket:
    """The packet both sides agree on: every field set to a non-default value."""
    packet = CommsPacket(sender_id=2, sequence=41, mission_step=5, remaining_budget=9)
    packet.header.frame_id = 'map'
    packet.header.stamp.sec = 17
    packet.sender_pose.position.x, packet.sender_pose.position.y, packet.sender_pose.position.z = 5.0, 45.0, 10.0
    packet.patches = [MeasurementPatch(origin_row=10, origin_col=20, rows=2, cols=3, scale=0.125,
                                       data=[-127, -1, 0, 1, 64, 127])]
    return packet


def main() -> int:
    topic, seconds = sys.argv[1], float(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node('packet_publisher')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.VOLATILE)
    publisher = node.create_publisher(CommsPacket, topic, qos)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if publisher.get_subscription_count() > 0:
            publisher.publish(known_packet())
        rclpy.spin_once(node, timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
