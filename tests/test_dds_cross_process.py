"""A custom message crosses a real DDS link between two OS processes, intact."""
import pathlib
import subprocess
import sys
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from uav_ipp_msgs.msg import CommsPacket

HELPERS = pathlib.Path(__file__).parent / 'ros_processes'
sys.path.insert(0, str(HELPERS))
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from publish_comms_packet import known_packet  # noqa: E402
from test_interfaces import as_plain, assert_close  # noqa: E402

pytestmark = pytest.mark.ros


def test_comms_packet_between_processes(ros_env, ros_domain_id, monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(ros_domain_id))
    publisher = subprocess.Popen([sys.executable, str(HELPERS / 'publish_comms_packet.py'), '/uav2/comms/out', '30'],
                                 env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    received = []
    try:
        node = rclpy.create_node('packet_listener', context=context)
        node.create_subscription(CommsPacket, '/uav2/comms/out', received.append,
                                 QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 30
        while not received and time.monotonic() < deadline and publisher.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        publisher.terminate()
        output = publisher.communicate(timeout=10)[0]
    assert received, f'no packet arrived from the publisher process; its output:\n{output}'
    # field by field (serialized bytes may differ in CDR alignment padding, which is not zeroed)
    assert_close(as_plain(received[0]), as_plain(known_packet()))
    assert list(received[0].patches[0].data) == [-127, -1, 0, 1, 64, 127]
