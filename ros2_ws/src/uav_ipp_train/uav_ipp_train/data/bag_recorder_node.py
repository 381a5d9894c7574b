"""Record mission topics raw into a rosbag2 mcap bag (`ros2 run uav_ipp_train record`).

Topics are discovered from the graph (every `--discovery-period` s): those named on the command line
and/or matching `--regex` (default: the mission topics, `bag_io.MISSION_TOPIC_PATTERN`). Each is
subscribed raw (CDR bytes, no deserialization) with a QoS that matches all its publishers
(reliable only if every publisher is; transient-local only if every publisher is, so late joiners
still get the last map), and its publishers' offered QoS profiles are stored in the bag for `play`.

The open mcap chunk is written and fsynced every `--flush-period` s. SIGINT / SIGTERM finalize the bag
(summary, footer, metadata.yaml); a killed recorder leaves an mcap that `analyze`, `play` and
`record --recover` read up to the last flush.

Examples::

    ros2 run uav_ipp_train record -o runs/demo/bag
    ros2 run uav_ipp_train record -o bag /uav0/map /mission/state --regex ''
    ros2 run uav_ipp_train record --recover runs/demo/bag -o runs/demo/bag_recovered
"""
from __future__ import annotations

import argparse
import datetime
import importlib
import sys
import time

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from uav_ipp_agent import qos
from uav_ipp_agent.node_process import parse_node_args, run_node, spin
from uav_ipp_train.cli_args import compile_regex, nonnegative_float, positive_float, regex
from uav_ipp_train.data.bag_io import (
    MISSION_TOPIC_PATTERN,
    BagError,
    BagWriter,
    MessageTypes,
    expected_type,
    make_qos,
    recover_bag,
)

SUBSCRIPTION_DEPTH = 1000  # the recorder must never be the one that drops messages


def message_class(msgtype: str):
    """Python class of 'pkg/msg/Name' (ImportError/AttributeError if not installed)."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def offered_qos(endpoint) -> object:
    """A publisher's QoS as a bag QoS profile."""
    q = endpoint.qos_profile
    return make_qos(q.history.value, q.depth, q.reliability.value, q.durability.value, q.deadline.nanoseconds,
                    q.lifespan.nanoseconds, q.liveliness.value, q.liveliness_lease_duration.nanoseconds)


class BagRecorder(Node):
    """Subscribes raw to the selected topics as they appear and writes them to a BagWriter."""

    def __init__(self, output: str, topics=(), regex: str = MISSION_TOPIC_PATTERN, all_topics: bool = False,
                 compression: str = 'zstd', flush_period: float = 1.0, discovery_period: float = 0.5,
                 max_duration: float = 0.0):
        super().__init__('bag_recorder')
        self.output = self.declare_parameter('output', output).value
        self.topic_list = list(self.declare_parameter('topics', list(topics) or ['']).value)
        self.topic_list = [t for t in self.topic_list if t]
        self.regex = self.declare_parameter('regex', regex).value
        self.all_topics = self.declare_parameter('all', all_topics).value
        compression = self.declare_parameter('compression', compression).value
        flush_period = self.declare_parameter('flush_period', flush_period).value
        discovery_period = self.declare_parameter('discovery_period', discovery_period).value
        self.max_duration = self.declare_parameter('max_duration', max_duration).value
        self._pattern = compile_regex(self.regex, 'regex') if self.regex else None   # ValueError: refused
        self.types = MessageTypes()
        self.writer = BagWriter(self.output, self.types, compression=compression, custom_data={
            'recorder': 'uav_ipp_train record', 'started': datetime.datetime.now().isoformat(timespec='seconds')})
        self._recorded: dict[str, object] = {}
        self._refused: dict[str, str] = {}
        self._mistyped: set[str] = set()      # topics seen only with a type the mission schema does not allow
        self.flushes = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._started = time.monotonic()
        self.create_timer(discovery_period, self.discover, clock=steady)
        self.create_timer(flush_period, self.flush, clock=steady)
        self.get_logger().info(f'recording to {self.writer.path} (topics {self.topic_list or "-"}, '
                               f'regex {self.regex!r}, all {self.all_topics})')
        self.discover()

    def wanted(self, topic: str) -> bool:
        if topic in ('/rosout', '/parameter_events') and topic not in self.topic_list:
            return False
        return (self.all_topics or topic in self.topic_list
                or (self._pattern is not None and self._pattern.search(topic) is not None))

    def discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is not yet recorded."""
        if self.max_duration > 0 and time.monotonic() - self._started > self.max_duration:
            self.get_logger().info(f'max duration {self.max_duration} s reached')
            raise SystemExit(0)
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recorded or topic in self._refused or not self.wanted(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscribers so far: the publishers' QoS decides ours
            expected = expected_type(topic)
            if expected is not None and expected not in types:
                if topic not in self._mistyped:  # not refused for good: the mission's publisher may come later
                    self._mistyped.add(topic)
                    self.get_logger().error(f'{topic} is published as {types}, the mission\'s {topic} is {expected}: '
                                            'not recorded until a publisher of that type appears')
                continue
            msgtype = expected or types[0]
            publishers = [p for p in publishers if p.topic_type == msgtype] or publishers
            if len(types) > 1:
                self.get_logger().warning(f'{topic} has several types {types}; recording {msgtype}')
            try:
                cls = message_class(msgtype)
                self.writer.add_topic(topic, msgtype, [offered_qos(p) for p in publishers])
                self._check_hash(publishers, msgtype)
            except (BagError, ImportError, AttributeError, ValueError) as exc:
                self._refused[topic] = str(exc)
                self.get_logger().error(f'not recording {topic}: {exc}')
                continue
            self._recorded[topic] = self.create_subscription(
                cls, topic, lambda data, info, topic=topic: self.record(topic, data, info.get('received_timestamp')),
                qos.matching(publishers, SUBSCRIPTION_DEPTH), raw=True)
            self.get_logger().info(f'recording {topic} [{msgtype}]')

    def _check_hash(self, publishers, msgtype: str) -> None:
        """Warn when the publishers' type hash differs from the installed definition the bag stores."""
        announced = str(getattr(publishers[0], 'topic_type_hash', '') or '')
        local = self.types.type_hash(msgtype)
        if announced.startswith('RIHS01_') and announced != local:
            self.get_logger().warning(f'{msgtype}: publishers announce {announced}, the installed definition '
                                      f'hashes to {local}; the bag stores the installed definition')

    def record(self, topic: str, data: bytes, received_ns: int | None = None) -> None:
        """Store a message at the time the middleware received it (as rosbag2 does), not when this callback
        ran: the first message of a topic waits for its writer entry, and an executor busy with a flush or a
        discovery pass would otherwise shift every queued message's stamp."""
        stamp = received_ns if received_ns else self.get_clock().now().nanoseconds
        self.writer.write(topic, stamp, data)

    def flush(self) -> None:
        self.writer.flush()
        self.flushes += 1

    def close(self) -> None:
        """Finalize the bag and log what it holds."""
        self.writer.close()
        counts = ', '.join(f'{t.name}: {t.count}' for t in self.writer.topics.values())
        # printed, not logged: after a signal the ROS context (and with it /rosout) is already shut down
        print(f'record: bag {self.writer.path} finalized, {self.writer.message_count} messages ({counts})', flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='record', description=__doc__.splitlines()[0])
    parser.add_argument('topics', nargs='*', help='topics to record (in addition to --regex matches)')
    parser.add_argument('-o', '--output', help='bag folder to create (default: bags/mission_<time>)')
    parser.add_argument('-e', '--regex', default=None, type=regex,
                        help=f"record topics matching this regex ('' for none; default {MISSION_TOPIC_PATTERN!r} "
                             'when no topics are given)')
    parser.add_argument('-a', '--all', action='store_true',
                        help='record every topic (/rosout, /parameter_events only when named)')
    parser.add_argument('--compression', choices=('zstd', 'none'), default='zstd', help='mcap chunk compression')
    parser.add_argument('--flush-period', type=positive_float, default=1.0, help='s between fsynced chunks')
    parser.add_argument('--discovery-period', type=positive_float, default=0.5, help='s between topic discoveries')
    parser.add_argument('--max-duration', type=nonnegative_float, default=0.0, help='stop after this many s (0: never)')
    parser.add_argument('--recover', metavar='BAG',
                        help='rewrite an unfinalized bag (killed recorder) as a finalized one at --output; no ROS')
    return parser


def main(argv=None) -> int:
    argv = sys.argv if argv is None else argv
    args = parse_node_args(build_parser(), argv)
    output = args.output or datetime.datetime.now().strftime('bags/mission_%Y%m%d_%H%M%S')
    if args.recover:
        try:
            reader = recover_bag(args.recover, output, args.compression)
        except BagError as exc:
            print(f'record: error: {exc}', file=sys.stderr)
            return 1
        print(f'recovered {reader.message_count} messages from {args.recover} into {output} '
              f'({reader.truncated_bytes} trailing bytes unreadable)')
        return 0
    regex = args.regex if args.regex is not None else ('' if args.topics else MISSION_TOPIC_PATTERN)

    def run(recorder: BagRecorder):
        try:
            spin(recorder)
        except SystemExit:
            pass   # --max-duration reached

    return run_node('record', argv, lambda: BagRecorder(output, args.topics, regex, args.all, args.compression,
                                                        args.flush_period, args.discovery_period, args.max_duration),
                    run, refusals={BagError: (1, 'error: '), ValueError: (2, 'invalid parameter: ')},
                    finish=BagRecorder.close)


if __name__ == '__main__':
    sys.exit(main())
