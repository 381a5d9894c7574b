"""Collect /train/transitions into an episode dataset on disk (`ros2 run uav_ipp_train collector -o DATASET`).

Subscribes to `uav_ipp_msgs/Transition` (reliable, deep queue) and to /mission/state (for the seed and
scenario stored with each episode); every finished episode is written at once, atomically, as one .npz
(format: uav_ipp_train.data.episode_dataset). Invalid transitions are logged and counted, never fatal. On
shutdown the open episode is written flagged incomplete (unless --drop-incomplete); a crash loses only
the open episode.

Offline (no DDS): `collector --from-bag BAG -o DATASET` writes the episodes of a bag: from its
/train/transitions if it has that topic, else rebuilt from the mission topics (uav_ipp_train.data.bag_transitions;
--mission names the mission YAML the graph flew, default: mission.yaml next to the bag folder).

Publisher contract (the sim node, which owns the global state and the reward): one Transition per team
step, after the step's moves and measurements, with episode_id unique per mission of the run, step =
0, 1, ... (the step's index, actions taken before it), observations / masks / probabilities from before
the step's actions, the reward of the step and terminated/truncated on the last one.
"""
from __future__ import annotations

import argparse
import sys

from rclpy.node import Node
from uav_ipp_msgs.msg import MissionState, Transition

from uav_ipp_agent import qos
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_agent.node_process import parse_node_args, run_node, spin
from uav_ipp_train.cli_args import output_folder_problem
from uav_ipp_train.data.bag_io import BagError, BagReader
from uav_ipp_train.data.bag_transitions import episodes_from_graph_bag
from uav_ipp_train.data.episode_dataset import (
    TRANSITIONS_TOPIC,
    EpisodeAssembler,
    episodes_from_bag,
    write_dataset_info,
    write_episode,
)


class Collector(Node):
    """Transitions in, episode files out."""

    def __init__(self, output: str, topic: str = TRANSITIONS_TOPIC, keep_incomplete: bool = True):
        super().__init__('collector')
        self.output = self.declare_parameter('output', output).value
        topic = self.declare_parameter('topic', topic).value
        keep_incomplete = self.declare_parameter('keep_incomplete', keep_incomplete).value
        write_dataset_info(self.output)
        self.assembler = EpisodeAssembler(keep_incomplete=keep_incomplete)
        self.written: list[str] = []
        self.create_subscription(Transition, topic, self.on_transition, qos.TRANSITIONS)
        self.create_subscription(MissionState, '/mission/state', self.on_state, qos.STATUS_WATCH)
        self.get_logger().info(f'collecting {topic} into {self.output} (run {self.assembler.run})')

    def on_state(self, msg: MissionState) -> None:
        self.assembler.mission_info.update(seed=int(msg.seed), scenario=msg.scenario)

    def on_transition(self, msg: Transition) -> None:
        before = self.assembler.rejected_total
        episodes = self.assembler.add(msg)
        if self.assembler.rejected_total > before:
            self.get_logger().warning(f'rejected transition (episode {msg.episode_id}, step {msg.step}): '
                                      f'{self.assembler.last_error} [{self.assembler.rejected_total} so far]')
        for episode in episodes:
            self.save(episode)

    def save(self, episode) -> None:
        path = write_episode(self.output, episode)
        self.written.append(str(path))
        state = 'complete' if episode.complete else f"incomplete ({episode.meta['reason']})"
        message = f'episode {episode.meta["episode_id"]}: {episode.length} steps, {state} -> {path}'
        if self.context.ok():
            self.get_logger().info(message)
        else:  # after a signal /rosout is gone
            print(f'collector: {message}', flush=True)

    def close(self) -> None:
        """Write the open episode (incomplete) and report the counts."""
        for episode in self.assembler.close():
            self.save(episode)
        a = self.assembler
        print(f'collector: {len(self.written)} episode files, {a.accepted} transitions accepted, '
              f'{a.duplicates} duplicates, {a.rejected_total} rejected {a.rejected or ""}', flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='collector', description=__doc__.splitlines()[0])
    parser.add_argument('-o', '--output', default='datasets/episodes', help='episode dataset folder')
    parser.add_argument('--topic', default=TRANSITIONS_TOPIC, help='Transition topic')
    parser.add_argument('--drop-incomplete', action='store_true',
                        help='do not write episodes that did not end (stopped, superseded, gaps)')
    parser.add_argument('--from-bag', metavar='BAG', help='offline: write the episodes of this bag (no ROS)')
    parser.add_argument('--mission', help='with --from-bag: the mission YAML the graph flew')
    return parser


def collect_from_bag(bag: str, output: str, topic: str, mission=None, keep_incomplete: bool = True) -> list[str]:
    """Episodes of a bag into a dataset folder: its Transition topic if recorded, else rebuilt from the
    mission topics. Returns the written paths."""
    with BagReader(bag) as reader:
        has_transitions = topic in reader.topics and reader.topics[topic].count > 0
    if has_transitions:
        episodes, assembler = episodes_from_bag(bag, topic, keep_incomplete=keep_incomplete)
    else:
        episodes, assembler = episodes_from_graph_bag(bag, mission)
        episodes = [e for e in episodes if e.complete or keep_incomplete]
    write_dataset_info(output)
    paths = [str(write_episode(output, episode)) for episode in episodes]
    source = topic if has_transitions else 'the mission topics'
    print(f'collector: {len(paths)} episodes from {source} of {bag} -> {output} ({assembler.accepted} transitions, '
          f'{assembler.rejected_total} rejected {assembler.rejected or ""})', flush=True)
    return paths


def main(argv=None) -> int:
    argv = sys.argv if argv is None else argv
    parser = build_parser()
    args = parse_node_args(parser, argv)
    problem = output_folder_problem(args.output)
    if problem:   # before any bag is read or node started
        parser.error(f'argument -o/--output: {problem}')
    if args.from_bag:
        try:
            collect_from_bag(args.from_bag, args.output, args.topic, args.mission, not args.drop_incomplete)
        except (BagError, MissionConfigError, ValueError, OSError) as exc:
            print(f'collector: error: {exc}', file=sys.stderr)
            return 1
        return 0
    return run_node('collector', argv, lambda: Collector(args.output, args.topic, not args.drop_incomplete), spin,
                    refusals={OSError: (2, 'error: ')}, finish=Collector.close)


if __name__ == '__main__':
    sys.exit(main())
