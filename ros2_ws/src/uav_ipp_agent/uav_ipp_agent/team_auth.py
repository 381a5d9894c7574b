"""Team message integrity: an HMAC-SHA256 tag under a per-run team key on every message a node must obey.

Which messages carry a tag (field ``auth_tag``, 32 bytes; empty = unsigned):
  CommsPacket    signed by its sender (an agent) or by the relay (round-end markers); checked by every
                 receiving agent and, for comms/out, by the relay before it forwards anything;
  MissionState   signed by the sim; checked by the agents and the relay;
  AgentStatus    signed by its agent; checked by the sim (readiness, DONE, and the lock-step goal
                 confirmation: a goal is flown only when the agent's signed status names its action).
Camera, pose and goal topics keep their standard types (real drivers publish them); the publisher watch
(`graph_watch`) alarms on any second publisher there. In lock-step mode the sim also attests each step's
frames: the signed MissionState carries a digest of every UAV's image and pose (`frame_digest`), so an
agent measures only the sim's frames; and the sim flies only a goal that the agent's signed status confirms.

The tag covers the message type and every field but the tag, in a canonical encoding derived from the
message's declared field types (`canonical_bytes`): fixed-width little-endian numbers at the declared
width (a float32 field is hashed as the float32 the receiver gets), length-prefixed strings and
sequences, nested messages in field order. So a receiver that deserializes the message recomputes the
sender's bytes exactly, and a forged or altered message fails the check. Receivers compare with
`hmac.compare_digest`.

The key: a file of at least 32 hex characters (16 bytes; `create_key_file` writes 64, mode 0600). The
launcher writes a fresh one for every run and hands its path to every node (`team_key_file`); running
without one is an explicit choice (`--no-team-key`) that every node logs as an error and reports.
SROS2 is the DDS-level answer on full installs (docs/security.md); the PyPI Fast DDS has no security
plugins, hence this. No ROS imports here: messages are duck-typed (`get_fields_and_field_types`).
Tested by test_team_auth.py and tests/test_graph_forgery.py.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat

import numpy as np

TAG_FIELD = 'auth_tag'
TAG_BYTES = 32
MIN_KEY_BYTES = 16
MAX_KEY_FILE_BYTES = 4096

_NUMBER_TYPES = {'boolean': '?', 'octet': 'u1', 'byte': 'u1', 'char': 'u1', 'uint8': 'u1', 'int8': 'i1',
                 'uint16': '<u2', 'int16': '<i2', 'uint32': '<u4', 'int32': '<i4', 'uint64': '<u8', 'int64': '<i8',
                 'float': '<f4', 'double': '<f8'}


FRAME_DIGEST_BYTES = 16


def frame_digest(data: bytes) -> bytes:
    """The attestation of one frame (an image's data bytes, or a pose's x, y, z as '<f8' bytes)."""
    return hashlib.sha256(data).digest()[:FRAME_DIGEST_BYTES]


def pose_bytes(position) -> bytes:
    """The bytes `frame_digest` takes for a pose: x, y, z as little-endian float64."""
    return np.asarray(position, dtype='<f8').reshape(3).tobytes()


class TeamKeyError(ValueError):
    """The team key file is missing, unreadable or too short; the message says which."""


def _element_type(field_type: str) -> tuple[str, bool]:
    """'sequence<uint16>' / 'sequence<T, N>' / 'T[N]' -> ('uint16', True); 'uint16' -> ('uint16', False)."""
    if field_type.startswith('sequence<'):
        return field_type[len('sequence<'):-1].split(',')[0].strip(), True
    if field_type.endswith(']'):
        return field_type[:field_type.index('[')], True
    return field_type, False


def _encode(value, field_type: str, out: list[bytes]):
    element, is_sequence = _element_type(field_type)
    if is_sequence:
        values = value if not isinstance(value, (bytes, bytearray)) else list(value)
        out.append(len(values).to_bytes(4, 'little'))
        if element in _NUMBER_TYPES:
            out.append(np.asarray(values, dtype=_NUMBER_TYPES[element]).tobytes())
        else:
            for item in values:
                _encode(item, element, out)
    elif element in _NUMBER_TYPES:
        if isinstance(value, (bytes, bytearray)):  # byte / char fields arrive as length-1 bytes
            value = value[0] if value else 0
        out.append(np.asarray(value, dtype=_NUMBER_TYPES[element]).tobytes())
    elif element in ('string', 'wstring') or element.startswith('string<'):
        data = value.encode('utf-8')
        out.append(len(data).to_bytes(4, 'little') + data)
    else:  # a nested message
        _encode_message(value, out, skip=())


def _encode_message(msg, out: list[bytes], skip=(TAG_FIELD,)):
    for name, field_type in msg.get_fields_and_field_types().items():
        if name not in skip:
            _encode(getattr(msg, name), field_type, out)


def canonical_bytes(msg) -> bytes:
    """The bytes a tag covers: the message's type name, then every field but `auth_tag` (module doc)."""
    out = [f'{type(msg).__module__.split(".")[0]}/{type(msg).__name__}\0'.encode()]
    _encode_message(msg, out)
    return b''.join(out)


def load_key(path: str) -> bytes:
    """The key in `path` (hex text); TeamKeyError naming the problem. Warns (returns) on loose permissions."""
    try:
        size = os.path.getsize(path)
        if size > MAX_KEY_FILE_BYTES:
            raise TeamKeyError(f'team key file {path} is {size} bytes: not a key file')
        with open(path, encoding='ascii') as f:
            text = f.read().strip()
    except (OSError, UnicodeDecodeError) as error:
        raise TeamKeyError(f'cannot read team key file {path}: {error}') from error
    try:
        key = bytes.fromhex(text)
    except ValueError as error:
        raise TeamKeyError(f'team key file {path} does not hold hex digits') from error
    if len(key) < MIN_KEY_BYTES:
        raise TeamKeyError(f'team key in {path} has {len(key)} bytes, at least {MIN_KEY_BYTES} are needed')
    return key


def key_file_is_private(path: str) -> bool:
    """False when group or others may read the key file."""
    return not (os.stat(path).st_mode & (stat.S_IRWXG | stat.S_IRWXO))


def create_key_file(path: str) -> str:
    """Write a fresh random 32-byte key (64 hex characters) to a new file `path`, readable by the owner only.

    FileExistsError when `path` exists: a key file is never replaced (an earlier run's key is what its
    recorded messages' tags are checked with)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, 'w', encoding='ascii') as f:
        f.write(secrets.token_hex(32) + '\n')
    os.chmod(path, 0o600)
    return path


class TeamAuth:
    """Signs and checks team messages under one key; with key None every message passes unchecked
    (the explicit unauthenticated mode) and nothing is signed."""

    def __init__(self, key: bytes | None):
        self.key = key

    @classmethod
    def from_file(cls, path: str) -> 'TeamAuth':
        """TeamAuth for the key in `path`; '' = unauthenticated."""
        return cls(load_key(path) if path else None)

    @property
    def enabled(self) -> bool:
        return self.key is not None

    def tag(self, msg) -> bytes:
        return hmac.new(self.key, canonical_bytes(msg), hashlib.sha256).digest()

    def sign(self, msg):
        """Set msg.auth_tag (no-op without a key); returns msg."""
        if self.key is not None:
            setattr(msg, TAG_FIELD, list(self.tag(msg)))
        return msg

    def problem(self, msg) -> str:
        """'' when msg carries a valid tag (or no key is set); else why it is not authentic."""
        if self.key is None:
            return ''
        tag = bytes(getattr(msg, TAG_FIELD))
        if not tag:
            return f'unsigned {type(msg).__name__} (no team tag)'
        if len(tag) != TAG_BYTES or not hmac.compare_digest(tag, self.tag(msg)):
            return f'{type(msg).__name__} with a wrong team tag (forged, altered or another team\'s key)'
        return ''


def node_team_auth(path: str, logger, exposed: str) -> TeamAuth:
    """A node's TeamAuth from its team_key_file parameter; without a key, an error line saying what is exposed
    (`exposed`, e.g. 'the relay forwards forged packets'). TeamKeyError for a file that is not a usable key."""
    auth = TeamAuth.from_file(path)
    if not auth.enabled:
        logger.error(f'UNAUTHENTICATED: no team_key_file, {exposed} (pass -p team_key_file:=...)')
    return auth
