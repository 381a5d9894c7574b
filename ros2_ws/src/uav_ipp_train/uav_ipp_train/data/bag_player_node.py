"""Republish a bag with its original timing (`ros2 run uav_ipp_train play BAG`).

Messages go out raw (the recorded CDR bytes) at their recorded receive times, scaled by `--rate`.
Each topic's publisher uses the QoS its recorded publishers offered (reliable / transient-local only
if all of them were, so maps and mission state stay latched for late joiners); bags without QoS
fall back to reliable + transient-local for maps and mission state, reliable + volatile otherwise.
`--clock HZ` publishes /clock from the bag's time (a /clock topic in the bag is then not replayed),
for nodes run with use_sim_time. Finalized and unfinalized (killed recorder) bags both play.

Example::

    ros2 run uav_ipp_train play runs/demo/bag --rate 2 --clock 50
"""
from __future__ import annotations

import argparse
import sys
import time

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg

from uav_ipp_agent.node_process import parse_node_args, run_node
from uav_ipp_train.cli_args import compile_regex, nonnegative_float, positive_float, regex
from uav_ipp_train.data.bag_io import BagError, BagReader, BagTopic
from uav_ipp_train.data.bag_recorder_node import message_class

LATCHED_TYPES = ('nav_msgs/msg/OccupancyGrid', 'uav_ipp_msgs/msg/MissionState')
_SLEEP_SLICE = 0.05  # s: longest sleep, so a signal or a clock tick is never late by more


def publisher_qos(topic: BagTopic) -> QoSProfile:
    """The QoS to replay a topic with: what its recorded publishers offered, else the type's convention."""
    if topic.qos:
        reliable, latched = topic.reliable, topic.transient_local
        depth = max([q.depth for q in topic.qos if q.depth > 0] or [10])
    else:
        reliable, latched = True, topic.msgtype in LATCHED_TYPES
        depth = 1 if latched else 10
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class BagPlayer(Node):
    """Publishers for a bag's topics and the timed replay loop."""

    def __init__(self, bag: BagReader, rate: float = 1.0, clock_hz: float = 0.0, topics=(), exclude: str = ''):
        super().__init__('bag_player')
        if rate <= 0:
            raise ValueError(f'rate must be > 0, not {rate}')
        self.bag, self.rate, self.clock_hz = bag, rate, clock_hz
        exclude_re = compile_regex(exclude, 'exclude') if exclude else None
        self.publishers_by_topic = {}
        for topic in bag.topics.values():
            if (topics and topic.name not in topics) or (exclude_re and exclude_re.search(topic.name)):
                continue
            if clock_hz > 0 and topic.name == '/clock':
                continue  # the player's own /clock replaces the recorded one
            if topic.name in bag.mistyped:
                found, expected = bag.mistyped[topic.name]
                self.get_logger().warning(f'not playing {topic.name}: it is {found} in the bag, the mission\'s '
                                          f'{topic.name} is {expected}')
                continue
            try:
                cls = message_class(topic.msgtype)
            except (ImportError, AttributeError, ValueError) as exc:
                self.get_logger().error(f'not playing {topic.name}: type {topic.msgtype} not installed ({exc})')
                continue
            self.publishers_by_topic[topic.name] = self.create_publisher(cls, topic.name, publisher_qos(topic))
        self.clock_publisher = self.create_publisher(ClockMsg, '/clock', 10) if clock_hz > 0 else None
        self.published = {name: 0 for name in self.publishers_by_topic}
        self._clock_ns = 0

    def all_subscribed(self) -> bool:
        """Every topic's publisher has at least one matched subscription."""
        publishers = list(self.publishers_by_topic.values()) + ([self.clock_publisher] if self.clock_publisher else [])
        return all(p.get_subscription_count() > 0 for p in publishers)

    def _publish_clock(self, bag_time_ns: int) -> None:
        self._clock_ns = max(self._clock_ns, int(bag_time_ns))  # never backwards
        msg = ClockMsg()
        msg.clock.sec, msg.clock.nanosec = divmod(self._clock_ns, 1_000_000_000)
        self.clock_publisher.publish(msg)

    def play(self) -> int:
        """Replay every message at start + (t - t0) / rate; returns the number published."""
        messages = [m for m in self.bag.messages(self.publishers_by_topic)]
        if not messages:
            self.get_logger().warning('nothing to play')
            return 0
        t0 = messages[0].timestamp
        start = time.monotonic()
        clock_period = 1.0 / self.clock_hz if self.clock_hz > 0 else None
        next_tick = start
        for message in messages:
            due = start + (message.timestamp - t0) * 1e-9 / self.rate
            while True:
                if not self.context.ok():
                    return sum(self.published.values())
                now = time.monotonic()
                if clock_period is not None and next_tick <= min(now, due):
                    self._publish_clock(t0 + int((next_tick - start) * self.rate * 1e9))
                    next_tick += clock_period
                    continue
                if now >= due:
                    break
                wake = due if clock_period is None else min(due, next_tick)
                time.sleep(min(max(wake - now, 0.0), _SLEEP_SLICE))
            if clock_period is not None:
                self._publish_clock(message.timestamp)
            self.publishers_by_topic[message.topic].publish(message.data)
            self.published[message.topic] += 1
        return sum(self.published.values())

    def drain(self, timeout: float = 2.0) -> None:
        """Give reliable subscribers the chance to acknowledge the last messages before exiting."""
        deadline = time.monotonic() + timeout
        for publisher in self.publishers_by_topic.values():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            publisher.wait_for_all_acked(Duration(seconds=left))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='play', description=__doc__.splitlines()[0])
    parser.add_argument('bag', help='rosbag2 folder or .mcap file')
    parser.add_argument('-r', '--rate', type=positive_float, default=1.0, help='playback speed factor')
    parser.add_argument('--clock', type=nonnegative_float, default=0.0, metavar='HZ',
                        help='publish /clock from the bag time at this rate (0: off)')
    parser.add_argument('--topics', nargs='+', default=(), help='play only these topics')
    parser.add_argument('--exclude', default='', type=regex, help='regex of topics not to play')
    parser.add_argument('-d', '--delay', type=nonnegative_float, default=1.0,
                        help='s to wait after creating the publishers (discovery) before playing')
    parser.add_argument('--wait-for-subscribers', type=nonnegative_float, default=0.0, metavar='S',
                        help='before playing, wait up to S s until every topic has a subscriber (after --delay)')
    parser.add_argument('--hold', type=nonnegative_float, default=0.0,
                        help='s to stay up after the last message (latched topics stay available)')
    return parser


def main(argv=None) -> int:
    argv = sys.argv if argv is None else argv
    args = parse_node_args(build_parser(), argv)
    try:
        bag = BagReader(args.bag)
    except BagError as exc:
        print(f'play: error: {exc}', file=sys.stderr)
        return 1
    if not bag.complete:
        print(f'play: warning: {args.bag} was not finalized; playing the {bag.message_count} readable messages',
              file=sys.stderr)

    def run(player: BagPlayer):
        end = time.monotonic() + args.delay
        while time.monotonic() < end and player.context.ok():
            time.sleep(_SLEEP_SLICE)
        end = time.monotonic() + args.wait_for_subscribers
        while time.monotonic() < end and player.context.ok() and not player.all_subscribed():
            time.sleep(_SLEEP_SLICE)
        count = player.play()
        player.get_logger().info(f'played {count} messages of {args.bag}')
        player.drain()
        end = time.monotonic() + args.hold
        while time.monotonic() < end and player.context.ok():
            time.sleep(_SLEEP_SLICE)

    try:
        return run_node('play', argv, lambda: BagPlayer(bag, args.rate, args.clock, args.topics, args.exclude), run,
                        refusals={ValueError: (2, 'error: ')})
    finally:
        bag.close()


if __name__ == '__main__':
    sys.exit(main())
