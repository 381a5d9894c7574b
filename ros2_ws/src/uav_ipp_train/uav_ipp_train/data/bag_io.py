"""rosbag2 (mcap) reading and writing without rclpy or rosbag2: the core of `record`, `play`, `analyze`.

Bags are written the way ROS 2 Jazzy's `ros2 bag record` writes them: a folder with `metadata.yaml`
(rosbag2 format version 9, storage `mcap`) and one `.mcap` file whose schemas carry each type's full
message definition (`ros2msg`, dependencies after `===` separators) and RIHS01 type hash, and whose
channels carry the publishers' offered QoS profiles. `ros2 bag info/play` and Foxglove open it.

Type definitions come from ROS 2 Jazzy's standard types (rosbags' built-in store) and, for any other
package (uav_ipp_msgs), from the `.msg` files installed in its share directory (ament index).

Reading (`BagReader`) accepts a rosbag2 folder or a bare `.mcap` file, finalized or not: a recorder
killed before it could finalize leaves an mcap without summary and no `metadata.yaml`; such a file is
scanned record by record up to the last complete chunk (`BagWriter.flush` ends a chunk and fsyncs
it, so the recorder loses at most one flush period). `recover_bag` rewrites it as a finalized bag.
Messages are decoded with the definitions stored in the bag itself, so a bag is readable anywhere.
"""
from __future__ import annotations

import os
import pathlib
import re
import struct
import sys
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2.errors import WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

# Topics of a mission graph (docs/architecture.md): per-UAV namespaces, mission state, sim-only
# ground truth, training transitions, the sim clock and tf.
MISSION_TOPIC_PATTERN = r'^/(clock|tf|tf_static|mission/.+|ground_truth/.+|train/.+|uav\d+/.+)$'
# The type every mission topic must have (what the graph's nodes publish). A topic of another type in a bag
# (an outside node publishing, say, std_msgs/String on /mission/state) is skipped by every reader with a
# warning; the recorder warns and records the expected type when a topic has several.
MISSION_TOPIC_TYPES = (
    (r'^/clock$', 'rosgraph_msgs/msg/Clock'),
    (r'^/tf(_static)?$', 'tf2_msgs/msg/TFMessage'),
    (r'^/mission/state$', 'uav_ipp_msgs/msg/MissionState'),
    (r'^/ground_truth/(map|interest)$', 'nav_msgs/msg/OccupancyGrid'),
    (r'^/ground_truth/poses$', 'geometry_msgs/msg/PoseArray'),
    (r'^/train/transitions$', 'uav_ipp_msgs/msg/Transition'),
    (r'^/uav\d+/camera/image_raw$', 'sensor_msgs/msg/Image'),
    (r'^/uav\d+/camera/camera_info$', 'sensor_msgs/msg/CameraInfo'),
    (r'^/uav\d+/(pose|goal_pose)$', 'geometry_msgs/msg/PoseStamped'),
    (r'^/uav\d+/comms/(in|out)$', 'uav_ipp_msgs/msg/CommsPacket'),
    (r'^/uav\d+/map$', 'nav_msgs/msg/OccupancyGrid'),
    (r'^/uav\d+/path$', 'nav_msgs/msg/Path'),
    (r'^/uav\d+/status$', 'uav_ipp_msgs/msg/AgentStatus'),
)


def expected_type(topic: str) -> str | None:
    """The type a mission topic must have (None for topics outside the mission's schema)."""
    for pattern, msgtype in MISSION_TOPIC_TYPES:
        if re.match(pattern, topic):
            return msgtype
    return None


BAG_VERSION = 9  # what ROS 2 Jazzy's rosbag2 writes (and reads, with 1..8)
_BUILTIN_FIELD_TYPES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
                        'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring', 'time', 'duration'}


class BagError(RuntimeError):
    """A bag that cannot be read or written (with the reason)."""


class UnknownMessageType(BagError):
    """A message type whose definition is neither built in nor installed."""


def _split_type(msgtype: str) -> tuple[str, str, str]:
    parts = msgtype.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise UnknownMessageType(f'malformed message type {msgtype!r} (expected pkg/msg/Name)')
    return parts[0], parts[1], parts[2]


def _field_types(text: str, package: str) -> set[str]:
    """Non-builtin field types named by a .msg text, as pkg/msg/Name (constants are always builtin)."""
    found = set()
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        token = re.sub(r'\[.*\]$', '', line.split()[0]).split('<=')[0]
        if token in _BUILTIN_FIELD_TYPES:
            continue
        if token == 'Header':
            found.add('std_msgs/msg/Header')
        elif '/' in token:
            found.add(f"{token.split('/')[0]}/msg/{token.split('/')[-1]}")
        else:
            found.add(f'{package}/msg/{token}')
    return found


class MessageTypes:
    """Message definitions and type hashes by type name ('pkg/msg/Name').

    Starts from ROS 2 Jazzy's standard types; any other type is loaded, with its dependencies, from
    the `.msg` file installed in its package's share directory (found through the ament index)."""

    def __init__(self, share_dirs: dict[str, str | os.PathLike] | None = None):
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self._share_dirs = {k: pathlib.Path(v) for k, v in (share_dirs or {}).items()}

    def _msg_file(self, msgtype: str) -> pathlib.Path:
        package, kind, name = _split_type(msgtype)
        share = self._share_dirs.get(package)
        if share is None:
            from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
            try:
                share = pathlib.Path(get_package_share_directory(package))
            except PackageNotFoundError:
                raise UnknownMessageType(f'{msgtype}: package {package!r} is not installed '
                                         '(no share directory in the ament index)') from None
        path = share / kind / f'{name}.msg'
        if not path.is_file():
            raise UnknownMessageType(f'{msgtype}: no definition at {path}')
        return path

    def ensure(self, msgtype: str) -> None:
        """Make `msgtype` (and every type it uses) known; raises UnknownMessageType if impossible."""
        pending, loaded = [msgtype], {}
        while pending:
            name = pending.pop()
            if name in self.store.fielddefs or name in loaded:
                continue
            text = self._msg_file(name).read_text()
            loaded.update(get_types_from_msg(text, name))
            pending.extend(_field_types(text, _split_type(name)[0]))
        if loaded:
            self.store.register(loaded)

    def definition(self, msgtype: str) -> str:
        """Full `ros2msg` definition text of `msgtype` (dependencies appended, as rosbag2 stores it)."""
        self.ensure(msgtype)
        return self.store.generate_msgdef(msgtype, ros_version=2)[0]

    def type_hash(self, msgtype: str) -> str:
        """RIHS01 hash of the type description (equal to what rosidl generates)."""
        self.ensure(msgtype)
        return self.store.hash_rihs01(msgtype)


def make_qos(history: int = 1, depth: int = 10, reliability: int = 1, durability: int = 2,
             deadline_ns: int = 0, lifespan_ns: int = 0, liveliness: int = 1,
             liveliness_lease_ns: int = 0) -> Qos:
    """A bag QoS profile from rmw enum values (the same numbers as rclpy's QoS policies)."""
    def time(ns: int) -> QosTime:
        sec, nsec = divmod(int(ns), 1_000_000_000)
        return QosTime(sec, nsec)

    return Qos(QosHistory(history), int(depth), QosReliability(reliability), QosDurability(durability),
               time(deadline_ns), time(lifespan_ns), QosLiveliness(liveliness), time(liveliness_lease_ns),
               False)


@dataclass
class BagTopic:
    """One topic of a bag."""

    name: str
    msgtype: str
    definition: str = ''
    type_hash: str = ''
    qos: list = field(default_factory=list)  # offered QoS profiles (rosbags Qos)
    count: int = 0

    @property
    def transient_local(self) -> bool:
        """Every recorded publisher offered transient-local durability (late joiners get the last)."""
        return bool(self.qos) and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in self.qos)

    @property
    def reliable(self) -> bool:
        """Every recorded publisher offered reliable delivery."""
        return bool(self.qos) and all(q.reliability == QosReliability.RELIABLE for q in self.qos)


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int  # ns (receive time at the recorder)
    data: bytes     # CDR as on the wire


class BagWriter:
    """A rosbag2 mcap bag being written; `flush` makes everything written so far crash-proof.

    compression: 'zstd' (mcap chunk compression, read by Jazzy's mcap plugin and Foxglove) or 'none'.
    """

    def __init__(self, path: str | os.PathLike, types: MessageTypes | None = None, compression: str = 'zstd',
                 custom_data: dict[str, str] | None = None):
        self.path = pathlib.Path(path)
        self.types = types or MessageTypes()
        if compression not in ('zstd', 'none'):
            raise BagError(f"compression must be 'zstd' or 'none', not {compression!r}")
        try:
            self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
            if compression == 'zstd':
                self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in (custom_data or {}).items():
                self._writer.set_custom_data(key, str(value))
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f'cannot create bag {self.path}: {exc}') from exc
        self._connections: dict[str, object] = {}
        self.topics: dict[str, BagTopic] = {}
        self._closed = False

    @property
    def mcap_path(self) -> pathlib.Path:
        return self.path / f'{self.path.name}.mcap'

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Qos] = (), definition: str | None = None,
                  type_hash: str | None = None) -> BagTopic:
        """Register a topic (once); the definition and hash default to the installed type's."""
        if topic in self.topics:
            return self.topics[topic]
        definition = definition or self.types.definition(msgtype)
        type_hash = type_hash or self.types.type_hash(msgtype)
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, msgdef=definition, rihs01=type_hash, offered_qos_profiles=list(qos))
        self.topics[topic] = BagTopic(topic, msgtype, definition, type_hash, list(qos))
        return self.topics[topic]

    def write(self, topic: str, timestamp: int, data: bytes | memoryview) -> None:
        self._writer.write(self._connections[topic], int(timestamp), bytes(data))
        self.topics[topic].count += 1

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def flush(self) -> None:
        """End the open chunk, write it out and fsync: a kill after this loses nothing written so far."""
        storage = self._writer.storage
        if storage is None:
            return
        # rosbags' McapWriter keeps the open chunk in memory until it holds 1 MiB; end it early.
        chunk = getattr(storage, 'chunk', None)
        if chunk is not None and chunk.msgs and hasattr(storage, 'close_chunk'):
            storage.close_chunk()
        storage.bio.flush()
        os.fsync(storage.bio.fileno())

    def close(self) -> None:
        """Finalize: chunk index, summary, footer, then metadata.yaml (atomically)."""
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        _fsync_path(self.mcap_path)
        _fsync_path(self.path / 'metadata.yaml')

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _fsync_path(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _mcap_file(path: pathlib.Path) -> pathlib.Path:
    if path.is_file():
        return path
    files = sorted(path.glob('*.mcap'))
    if not files:
        raise BagError(f'{path}: no .mcap file (and no metadata.yaml)')
    if len(files) > 1:
        raise BagError(f'{path}: several .mcap files without metadata.yaml; open one of them directly')
    return files[0]


class BagReader:
    """Topics and messages of a rosbag2 folder (any storage rosbags reads) or of a bare .mcap file.

    `complete` is False for a bag that was never finalized (recorder killed): its messages are read
    up to the last complete chunk and `truncated_bytes` says how much of the file was unreadable.
    Decoding uses the message definitions stored in the bag."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise BagError(f'{self.path}: no such bag')
        self.topics: dict[str, BagTopic] = {}
        self.truncated_bytes = 0
        self.truncation_error = ''
        self._warned: set[str] = set()
        self._messages: list[BagMessage] | None = None
        self.complete = self.path.is_dir() and (self.path / 'metadata.yaml').is_file()
        if self.complete:
            try:
                self._open_indexed()
            except BagError as error:
                # a finalized bag cut short (copy interrupted, disk full): read it as a killed recorder's
                mcap = sorted(self.path.glob('*.mcap'))
                if not mcap:
                    raise
                self.complete = False
                self.topics = {}
                self._scan_mcap(mcap[0])
                self.truncation_error = self.truncation_error or str(error)
        else:
            self._scan_mcap(_mcap_file(self.path))
        self.store = get_typestore(Stores.EMPTY)
        types = {}
        for topic in self.topics.values():
            if topic.definition and topic.msgtype not in types:
                types.update(get_types_from_msg(topic.definition, topic.msgtype))
        self.store.register(types)
        for topic in self.topics.values():
            if not topic.type_hash and topic.msgtype in self.store.fielddefs:
                topic.type_hash = self.store.hash_rihs01(topic.msgtype)

    def _open_indexed(self) -> None:
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as exc:  # rosbags raises several types for broken files
            raise BagError(f'{self.path}: cannot open bag: {exc}') from exc
        for conn in self._reader.connections:
            self.topics[conn.topic] = BagTopic(conn.topic, conn.msgtype, conn.msgdef.data, conn.digest,
                                               list(getattr(conn.ext, 'offered_qos_profiles', []) or []),
                                               conn.msgcount)

    def _scan_mcap(self, path: pathlib.Path) -> None:
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas, channels, messages = {}, {}, []
        size = path.stat().st_size
        with path.open('rb') as stream:
            reader = StreamReader(stream, record_size_limit=size)
            consumed = 0
            try:
                for record in reader.records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                        schema = schemas.get(record.schema_id)
                        if schema is None:
                            continue
                        qos_text = record.metadata.get('offered_qos_profiles', '')
                        try:
                            qos = parse_qos(qos_text) if qos_text else []
                        except Exception:  # malformed QoS text: keep the topic, drop its QoS
                            qos = []
                        self.topics.setdefault(record.topic, BagTopic(
                            record.topic, schema.name, schema.data.decode(), '', qos))
                    elif isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None or channel.topic not in self.topics:
                            continue
                        topic = self.topics[channel.topic]
                        messages.append(BagMessage(topic.name, topic.msgtype, record.log_time, bytes(record.data)))
                        topic.count += 1
                    consumed = stream.tell()
            except (McapError, struct.error, EOFError, ValueError, KeyError) as exc:
                # A cut-off record (killed writer): everything before it is intact.
                self.truncated_bytes = size - consumed
                self.truncation_error = f'{type(exc).__name__}: {exc}'
        if not self.topics and not messages:
            raise BagError(f'{path}: not a readable mcap file')
        messages.sort(key=lambda m: m.timestamp)
        self._messages = messages

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages in timestamp order, optionally only those of `topics`."""
        wanted = None if topics is None else set(topics)
        if self._messages is not None:
            for message in self._messages:
                if wanted is None or message.topic in wanted:
                    yield message
            return
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        for conn, timestamp, data in self._reader.messages(connections=connections):
            yield BagMessage(conn.topic, conn.msgtype, timestamp, bytes(data))

    def decode(self, message: BagMessage):
        """The message as a rosbags dataclass (fields named as in the .msg)."""
        return self.store.deserialize_cdr(message.data, message.msgtype)

    @property
    def mistyped(self) -> dict[str, tuple[str, str]]:
        """topic -> (type in the bag, type the mission schema expects) for the topics that do not match."""
        found = {}
        for name, topic in self.topics.items():
            expected = expected_type(name)
            if expected is not None and topic.msgtype != expected:
                found[name] = (topic.msgtype, expected)
        return found

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[BagMessage, object]]:
        """(message, decoded) in timestamp order; topics whose type is not the mission schema's are skipped,
        with one warning each (`mistyped` lists them)."""
        mistyped = self.mistyped
        for name in sorted(set(mistyped) & (set(self.topics) if topics is None else set(topics))):
            if name not in self._warned:
                self._warned.add(name)
                print(f'bag: {self.path}: {name} is {mistyped[name][0]}, not {mistyped[name][1]}: skipped',
                      file=sys.stderr)
        wanted = [t for t in (self.topics if topics is None else topics) if t not in mistyped]
        for message in self.messages(wanted):
            yield message, self.decode(message)

    def close(self) -> None:
        if self.complete:
            self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def recover_bag(source: str | os.PathLike, destination: str | os.PathLike, compression: str = 'zstd') -> BagReader:
    """Rewrite a bag (typically one a killed recorder left unfinalized) as a finalized rosbag2 folder.

    Returns the reader of the source, whose `truncated_bytes` tells what was lost."""
    reader = BagReader(source)
    with BagWriter(destination, compression=compression,
                   custom_data={'recovered_from': str(pathlib.Path(source).resolve())}) as writer:
        for topic in reader.topics.values():
            writer.add_topic(topic.name, topic.msgtype, topic.qos, topic.definition or None,
                             topic.type_hash or None)
        for message in reader.messages():
            writer.write(message.topic, message.timestamp, message.data)
    reader.close()
    return reader
