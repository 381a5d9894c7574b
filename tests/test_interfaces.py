"""Every uav_ipp_msgs interface: generated, documented, and intact through CDR serialization."""
import pathlib
import re

import pytest
from geometry_msgs.msg import Pose
from rclpy.serialization import deserialize_message, serialize_message
from uav_ipp_msgs.msg import AgentStatus, CommsPacket, MeasurementPatch, MissionState, Transition

MSG_DIR = pathlib.Path(__file__).resolve().parents[1] / 'ros2_ws/src/uav_ipp_msgs/msg'


def make_patch(seed: int = 0) -> MeasurementPatch:
    patch = MeasurementPatch(origin_row=100 + seed, origin_col=200, rows=3, cols=4, scale=0.05)
    patch.data = [(-127 + 17 * i + seed) % 255 - 127 for i in range(12)]
    return patch


def sample_messages():
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = 25.0, 10.0, 15.0
    packet = CommsPacket(sender_id=3, sequence=4_000_000_000, mission_step=7, sender_pose=pose,
                         remaining_budget=6, patches=[make_patch(0), make_patch(1)])
    packet.header.frame_id = 'map'
    packet.header.stamp.sec, packet.header.stamp.nanosec = 12, 345
    status = AgentStatus(uav_id=2, state=AgentStatus.STATE_PLANNING, mission_step=5, remaining_budget=9,
                         planner='greedy', last_action=3, map_entropy=0.42, rejected_images=1,
                         rejected_poses=2, rejected_packets=3, fused_packets=40, duplicate_packets=4,
                         message='ok')
    mission = MissionState(phase=MissionState.PHASE_RUNNING, step=3, n_agents=4, live_agents=[0, 1, 3],
                           failed_agents=[2], remaining_budget=[11, 11, 0, 11], seed=2**63 + 5,
                           scenario='corner_rectangle')
    transition = Transition(episode_id=9, step=2, n_agents=2, n_actions=6, actions=[0, 5],
                            action_masks=[1] * 12, policy_probs=[1 / 6] * 12,
                            actor_inputs=[0.25] * (2 * 7 * 4), actor_input_shape=[7, 2, 2],
                            state=[0.5] * 12, state_shape=[12], reward=-0.125, remaining_budget=[3, 4],
                            terminated=False, truncated=True)
    return [make_patch(), packet, status, mission, transition]


def as_plain(value):
    """A message as nested Python values, for equality that does not depend on array types."""
    if hasattr(value, 'get_fields_and_field_types'):
        return {name: as_plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return [as_plain(v) for v in (value.tolist() if hasattr(value, 'tolist') else value)]
    return value


@pytest.mark.parametrize('message', sample_messages(), ids=lambda m: type(m).__name__)
def test_serialization_round_trip(message):
    data = serialize_message(message)
    restored = deserialize_message(data, type(message))
    assert_close(as_plain(restored), as_plain(message))
    # a second trip gives the same values (bytes may differ: CDR alignment padding is not zeroed)
    assert_close(as_plain(deserialize_message(serialize_message(restored), type(message))), as_plain(message))


def assert_close(actual, expected, path='msg'):
    """Equal, except floats compare at float32 precision (the wire type of most float fields)."""
    if isinstance(expected, dict):
        assert actual.keys() == expected.keys(), path
        for key in expected:
            assert_close(actual[key], expected[key], f'{path}.{key}')
    elif isinstance(expected, list):
        assert len(actual) == len(expected), path
        for i, (a, e) in enumerate(zip(actual, expected)):
            assert_close(a, e, f'{path}[{i}]')
    elif isinstance(expected, float):
        assert actual == pytest.approx(expected, rel=1e-6), path
    else:
        assert actual == expected, path


def test_every_interface_has_a_sample():
    names = {p.stem for p in MSG_DIR.glob('*.msg')}
    assert names == {type(m).__name__ for m in sample_messages()}


@pytest.mark.parametrize('msg_file', sorted(MSG_DIR.glob('*.msg')), ids=lambda p: p.stem)
def test_every_field_is_documented(msg_file):
    """Each field or group of fields is preceded by a comment (units, frames) or carries one inline."""
    lines = msg_file.read_text().splitlines()
    field = re.compile(r'^[A-Za-z_][\w/]*(\[\d*\])?\s+[a-z_]\w*(\s*=.*)?$')
    for index, line in enumerate(lines):
        code = line.split('#')[0].strip()
        if not code or not field.match(code):
            continue
        previous = index - 1
        while (previous >= 0 and field.match(lines[previous].split('#')[0].strip() or '-')
               and '#' not in lines[previous]):
            previous -= 1
        documented = '#' in line or (previous >= 0 and lines[previous].lstrip().startswith('#'))
        assert documented, f'{msg_file.name}:{index + 1}: field "{code}" has no comment'
