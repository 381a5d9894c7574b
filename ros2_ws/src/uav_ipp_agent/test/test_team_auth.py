"""team_auth: the tag survives the wire (CDR round trip, float32 fields), covers every field, and fails for an
altered message, another key, no tag; key files are checked and written private."""
import array
import os
import stat

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from uav_ipp_msgs.msg import AgentStatus, CommsPacket, MeasurementPatch, MissionState

from uav_ipp_agent.ros_messages import marker_msg, time_msg
from uav_ipp_agent.team_auth import (
    TAG_FIELD,
    TeamAuth,
    TeamKeyError,
    canonical_bytes,
    create_key_file,
    key_file_is_private,
    load_key,
)

KEY = bytes(range(32))


def comms_packet():
    msg = CommsPacket(sender_id=1, sequence=7, mission_step=3, remaining_budget=11)
    msg.header.stamp = time_msg(3_000_000_000)
    msg.header.frame_id = 'map'
    msg.sender_pose.position.x, msg.sender_pose.position.y, msg.sender_pose.position.z = 12.5, 17.5, 7.0
    msg.sender_pose.orientation.w = 1.0
    msg.patches = [MeasurementPatch(origin_row=4, origin_col=5, rows=2, cols=3, scale=0.0123456789,  # not a float32
                                    data=array.array('b', [1, -2, 3, -127, 127, 0]))]
    return msg


def mission_state():
    msg = MissionState(phase=MissionState.PHASE_RUNNING, step=3, n_agents=4, live_agents=[0, 1, 2, 3],
                       failed_agents=[], remaining_budget=[11, 11, 11, 11], seed=2 ** 64 - 1, scenario='strip')
    msg.header.stamp = time_msg(3_000_000_000)
    msg.header.frame_id = 'map'
    return msg


def agent_status():
    return AgentStatus(uav_id=2, state=AgentStatus.STATE_FLYING, mission_step=3, remaining_budget=11, planner='coma',
                       last_action=4, map_entropy=0.4242, message='ü-umlaut and all')


MESSAGES = (comms_packet, mission_state, agent_status, lambda: marker_msg(3, time_msg(3_000_000_000)))


@pytest.mark.parametrize('make', MESSAGES)
def test_a_signed_message_checks_after_the_wire_and_fails_when_altered(make):
    auth = TeamAuth(KEY)
    msg = auth.sign(make())
    assert len(getattr(msg, TAG_FIELD)) == 32
    received = deserialize_message(serialize_message(msg), type(msg))
    assert auth.problem(received) == ''
    assert 'wrong team tag' in TeamAuth(bytes(32)).problem(received)     # another team's key
    unsigned = make()
    assert 'unsigned' in auth.problem(unsigned)
    assert TeamAuth(None).problem(unsigned) == ''                         # no key: nothing is checked
    assert TeamAuth(None).sign(make()).auth_tag.tolist() == []
    received.header.stamp.nanosec += 1
    assert 'wrong team tag' in auth.problem(received)


def _perturbed(value, field_type):
    """A different value of the same type (one level deep for nested messages)."""
    if field_type in ('string',):
        return value + 'x'
    if field_type in ('float', 'double'):
        return value + 0.5
    if field_type == 'boolean':
        return not value
    if field_type.startswith('sequence<') and '/' not in field_type:
        return list(value) + [1]
    if field_type.startswith('sequence<'):
        return list(value) + [type(value[0])()] if len(value) else value
    if '/' in field_type:
        nested = type(value)()
        name, kind = next(iter(value.get_fields_and_field_types().items()))
        setattr(nested, name, _perturbed(getattr(value, name), kind))
        return nested
    return (value + 1) % 200


@pytest.mark.parametrize('make', (comms_packet, mission_state, agent_status))
def test_the_tag_covers_every_field(make):
    """A field the canonical encoding skipped could be changed by anyone without breaking the tag."""
    base = canonical_bytes(make())
    fields = make().get_fields_and_field_types()
    for name, field_type in fields.items():
        if name == TAG_FIELD:
            continue
        msg = make()
        changed = _perturbed(getattr(msg, name), field_type)
        setattr(msg, name, changed)
        assert canonical_bytes(msg) != base, name
    msg = make()
    setattr(msg, TAG_FIELD, [1] * 32)
    assert canonical_bytes(msg) == base                                   # the tag itself is not covered


def test_a_patch_scale_is_hashed_as_the_float32_a_receiver_gets():
    msg = comms_packet()
    wire = deserialize_message(serialize_message(msg), CommsPacket)
    assert wire.patches[0].scale != msg.patches[0].scale                   # the wire rounds it ...
    assert canonical_bytes(wire) == canonical_bytes(msg)                   # ... the tag does the same
    assert np.float32(wire.patches[0].scale) == np.float32(msg.patches[0].scale)


def test_a_tag_for_one_message_type_does_not_fit_another():
    auth = TeamAuth(KEY)
    marker = auth.sign(marker_msg(0, time_msg(0)))
    state = MissionState()
    state.auth_tag = marker.auth_tag
    assert auth.problem(state)


def test_key_files(tmp_path):
    path = create_key_file(str(tmp_path / 'team.key'))
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and key_file_is_private(path)
    assert len(load_key(path)) == 32
    assert create_key_file(str(tmp_path / 'other.key')) and load_key(str(tmp_path / 'other.key')) != load_key(path)
    for text, match in (('abcd', 'at least'), ('not hex at all, not hex at all!!', 'hex'), ('', 'at least')):
        (tmp_path / 'bad.key').write_text(text)
        with pytest.raises(TeamKeyError, match=match):
            load_key(str(tmp_path / 'bad.key'))
    with pytest.raises(TeamKeyError, match='cannot read'):
        load_key(str(tmp_path / 'missing.key'))
    (tmp_path / 'big.key').write_bytes(b'0' * 10_000)
    with pytest.raises(TeamKeyError, match='not a key file'):
        load_key(str(tmp_path / 'big.key'))
    assert TeamAuth.from_file('').enabled is False and TeamAuth.from_file(path).enabled
