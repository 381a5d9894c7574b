"""tf2_msgs/msg/TFMessage (the type of /tf and /tf_static) is available and identical to ROS 2 Jazzy's.

Where the toolchain lacks tf2_msgs (the PyPI wheels), ros2_ws/compat/tf2_msgs provides it; a full ROS
install's own is used instead. Either way: the type imports under its ROS name, survives CDR
serialization, and has upstream's RIHS01 type hash, so bags and visualizers interoperate.
"""
from __future__ import annotations

import json
import pathlib

import pytest
from ament_index_python.packages import get_package_share_directory
from geometry_msgs.msg import TransformStamped
from rclpy.serialization import deserialize_message, serialize_message
from tf2_msgs.msg import TFMessage

REPO = pathlib.Path(__file__).resolve().parents[1]
COMPAT_MSG = REPO / 'ros2_ws/compat/tf2_msgs/msg/TFMessage.msg'
UPSTREAM_DEFINITION = 'geometry_msgs/TransformStamped[] transforms'
# tf2_msgs/msg/TFMessage on ROS 2 Jazzy, as `ros2 topic info -v /tf` reports it for a stock install (the same
# value appears in public rmw_zenoh liveliness keys and client libraries that hard-code Jazzy's hashes).
UPSTREAM_HASH = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'


def share_dir() -> pathlib.Path:
    return pathlib.Path(get_package_share_directory('tf2_msgs')).resolve()


def compat_is_provider() -> bool:
    return (REPO / 'ros2_ws/install').resolve() in share_dir().parents


def transform(child: str, x: float, yaw_quarter: bool) -> TransformStamped:
    t = TransformStamped()
    t.header.frame_id = 'map'
    t.header.stamp.sec, t.header.stamp.nanosec = 17, 250_000_000
    t.child_frame_id = child
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = x, -2.5, 15.0
    if yaw_quarter:
        t.transform.rotation.z, t.transform.rotation.w = 0.5 ** 0.5, 0.5 ** 0.5
    return t


def test_type_name_and_fields():
    assert f'{TFMessage.__module__.split(".")[0]}/msg/{TFMessage.__name__}' == 'tf2_msgs/msg/TFMessage'
    assert TFMessage.get_fields_and_field_types() == {'transforms': 'sequence<geometry_msgs/TransformStamped>'}
    assert TFMessage().transforms == []


def test_serialization_round_trip_with_two_transforms():
    message = TFMessage(transforms=[transform('uav_0', 25.0, False), transform('uav_1', -7.75, True)])
    restored = deserialize_message(serialize_message(message), TFMessage)
    assert restored == message
    assert [t.child_frame_id for t in restored.transforms] == ['uav_0', 'uav_1']
    assert restored.transforms[1].transform.rotation.z == pytest.approx(0.5 ** 0.5)
    assert restored.transforms[0].header.stamp.nanosec == 250_000_000


def test_generated_type_hash_is_upstreams():
    """The hash rosidl generated for the installed provider (compat stand-in or a full install)."""
    description = json.loads((share_dir() / 'msg/TFMessage.json').read_text())
    hashes = {entry['type_name']: entry['hash_string'] for entry in description['type_hashes']}
    assert hashes['tf2_msgs/msg/TFMessage'] == UPSTREAM_HASH


@pytest.mark.ros
def test_announced_type_hash_is_upstreams(ros_domain_id):
    """What a publisher announces on the graph (what RViz, Foxglove and rosbag2 see)."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        node = rclpy.create_node('tf_hash_probe', context=context)
        node.create_publisher(TFMessage, '/tf_hash_probe', 10)
        (info,) = node.get_publishers_info_by_topic('/tf_hash_probe')
        assert info.topic_type == 'tf2_msgs/msg/TFMessage'
        assert str(info.topic_type_hash) == UPSTREAM_HASH
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_compat_definition_is_upstreams():
    assert COMPAT_MSG.read_text().strip() == UPSTREAM_DEFINITION
    if not compat_is_provider():
        pytest.skip(f'tf2_msgs comes from {share_dir()} (not the workspace stand-in)')
    assert (share_dir() / 'msg/TFMessage.msg').read_text().strip() == UPSTREAM_DEFINITION
