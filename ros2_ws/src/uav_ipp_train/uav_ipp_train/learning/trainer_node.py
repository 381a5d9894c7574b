"""The live trainer: joins a running mission graph and trains the agents' actor from what they fly
(`ros2 run uav_ipp_train trainer -o DATASET --policy-out POLICY.pt`).

1. It subscribes to what every agent sees (camera/image_raw, pose, goal_pose, comms/in of each /uavN) and
   rebuilds each UAV's transitions exactly as `collector --from-bag` does from a bag: the same
   `data.bag_transitions.MissionInputs` container and replay through the agents' own core. A mission
   ends with its FINISHED (or ABORTED) /mission/state; its episode is written at once, atomically, into the
   episode dataset (`data.episode_dataset`, the collector's format). A crash loses at most the open mission.
2. Every `--every` finished missions it runs a round of COMA updates (`learning.offline.offline_updates`,
   the same path as `train_offline`): the actor starts from the last exported one (first round: `--init-policy`)
   and the critic from the last round's critic artifact (first round: `--init-critic`, else fresh), then
   it exports the actor to `--policy-out` (and the critic beside it, `<policy-out>.critic.pt`; the rounds'
   history in `<policy-out>.rounds.json`). Agents load it with `-p policy_path:=...` (`mission --policy`);
   restart them to fly it.
   Crash safety (`export_round`): the exported policy is the commit record of a round. It names its critic by
   SHA-256 and carries the round's number, origin and statistics; the new critic waits in a pending file
   until the policy is replaced atomically, then takes its place (atomic_files' module doc; the policy's
   encoder likewise, `save_policy`). A crash leaves the previous round's pair or the new one, never a mix.
   Restart (`load_trainer_state`): a trainer started with a `--policy-out` that holds a trainer export resumes
   from it: its actor, its critic, its round count and history (a history entry lost to a crash is rebuilt
   from the policy). Nothing learned is overwritten with a fresh start. It refuses (exit 2, before joining
   the graph) a `--policy-out` that is not a trainer export, companions without their policy, a critic that
   is not the export's, and an `--init-policy` / `--init-critic` other than the ones the export started from.
3. On-policy restriction (learning/offline.py): a round learns only from the episodes finished since the
   previous export, i.e. flown by the policy it updates once the agents were restarted on it. Episodes of
   other policies stay in the dataset for `train_offline`, but the trainer does not learn from them.
4. ADR policies: with an encoder, each step's encoder features are rebuilt from the replayed beliefs with the
   policy's own encoder and stored with the episode (`map_features`), so the actor learns from what it saw.

The sim starts a mission only once `extra_subscribers` observers subscribe to every UAV's camera,
goal_pose and comms/out (`mission --observers 1`); the trainer subscribes to comms/out for that reason only.
Its camera and pose readers take the QoS the sim's writers offer (`qos.matching`): reliable from the
lock-step sim, so no frame is lost to a busy trainer; best effort from the drivers-mode sim, as from a camera.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import Image
from uav_ipp_msgs.msg import CommsPacket, MissionState

from uav_ipp_agent import qos
from uav_ipp_agent.actor import ActorPolicy, PolicyArtifactError, save_policy
from uav_ipp_agent.atomic_files import atomic_write, companion_pending, file_sha256, finish_companion, resolve_companion
from uav_ipp_agent.mission import MissionConfigError, load_mission
from uav_ipp_agent.node_process import parse_node_args, run_node, spin
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.cli_args import fraction, nonnegative_int, positive_int
from uav_ipp_train.data.bag_transitions import MissionInputs, episodes_from_inputs
from uav_ipp_train.data.episode_dataset import EpisodeAssembler, write_dataset_info, write_episode
from uav_ipp_train.learning.offline import CriticArtifactError, offline_updates, save_critic

FINISH_GRACE_S = 1.0   # s after a mission's end state before its episode is rebuilt


class TrainerStateError(ValueError):
    """What --policy-out holds cannot be resumed, or a fresh start would overwrite it (module doc, Restart)."""


def critic_file(policy_out) -> Path:
    return Path(f'{policy_out}.critic.pt')


def rounds_file(policy_out) -> Path:
    return Path(f'{policy_out}.rounds.json')


def _same_file(a, b) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


@dataclass
class TrainerState:
    """What the next round continues from: the actor, its source, the critic, the rounds done."""
    policy: ActorPolicy
    source: str
    critic_path: str | None
    origin: dict                      # {'policy': ..., 'critic': ...} the first round started from
    rounds: int = 0
    history: list = field(default_factory=list)
    notes: list = field(default_factory=list)   # what the node logs at startup

    @property
    def resumed(self) -> bool:
        return self.rounds > 0


def load_trainer_state(args) -> TrainerState:
    """A fresh state from --init-policy / --init-critic, or the state of the trainer export in --policy-out
    (module doc, Restart); TrainerStateError (or PolicyArtifactError) saying what stands in the way."""
    out, critic, history_file = Path(args.policy_out), critic_file(args.policy_out), rounds_file(args.policy_out)
    if not out.exists():
        orphans = [str(p) for p in (critic, history_file) if p.exists()]
        if orphans:
            raise TrainerStateError(f'{", ".join(orphans)} exist(s) without the policy {out} they belong to; a fresh '
                                    'start would overwrite them: move them away or pick another --policy-out')
        init = args.init_policy or str(DEFAULT_POLICY)
        origin = {'policy': os.path.abspath(init), 'critic': os.path.abspath(args.init_critic) if args.init_critic
                  else ''}
        return TrainerState(ActorPolicy.load(init), init, args.init_critic or None, origin)
    policy = ActorPolicy.load(out)
    record = (policy.info or {}).get('trainer')
    if not isinstance(record, dict) or not isinstance(record.get('round'), int) or record['round'] < 1:
        raise TrainerStateError(f'--policy-out {out} exists and is not a trainer export; the first round would '
                                'overwrite it: pass it as --init-policy and pick a new --policy-out')
    rounds = record['round']
    origin, notes = record.get('origin'), []
    for flag, given, own in (('--init-policy', args.init_policy, out), ('--init-critic', args.init_critic, critic)):
        if not given or _same_file(given, own):
            continue
        key = flag[len('--init-'):]
        if origin is None:
            notes.append(f'{flag} {given} is not used: resuming {out}, whose origin is not recorded')
        elif not (origin.get(key) and _same_file(given, origin[key])):
            raise TrainerStateError(f'--policy-out {out} holds round {rounds} of a training that started from '
                                    f'{key} {origin.get(key) or "(none)"}, not {flag} {given}: leave {flag} out to '
                                    'resume it, or pick another --policy-out to start afresh')
    if 'critic_sha256' in record:
        found = resolve_companion(critic, record['critic_sha256'])
        if found is None:
            raise TrainerStateError(f'the critic beside {out} ({critic}) is missing or is not the one round {rounds} '
                                    'exported: the pair cannot be resumed; move them away or pick another '
                                    '--policy-out')
    elif critic.is_file():
        found = critic
        notes.append(f'{critic} carries no checksum (an older trainer\'s export): taken as round {rounds}\'s critic')
    else:
        raise TrainerStateError(f'the critic of {out} ({critic}) is missing: the export cannot be resumed')
    history = []
    if history_file.is_file():
        try:
            history = json.loads(history_file.read_text())
        except (OSError, ValueError) as error:
            raise TrainerStateError(f'{history_file} is not a rounds history ({error}): move it away') from None
        if not (isinstance(history, list) and all(isinstance(e, dict) and isinstance(e.get('round'), int)
                                                  for e in history)):
            raise TrainerStateError(f'{history_file} is not a rounds history (a list of rounds): move it away')
        history = [e for e in history if e['round'] <= rounds]
    if not any(e['round'] == rounds for e in history) and 'stats' in record:  # lost after the commit: rebuilt
        history.append({'round': rounds, 'episodes': record.get('episodes'), 'policy': str(out), 'critic': str(critic),
                        **record['stats']})
        notes.append(f'round {rounds}\'s history entry rebuilt from {out}')
    return TrainerState(policy, str(out), str(found), origin or {}, rounds, history, notes)


def export_round(policy_out, result, encoder_path, info: dict) -> tuple[Path, str]:
    """Export a round's actor and critic as one crash-safe pair (module doc): ``(policy path, critic path)``.

    `info` is the policy's info; its ``trainer`` record gets the critic's SHA-256."""
    critic = critic_file(policy_out)
    staging = critic.with_name(f'.{critic.name}.staging')
    spec = result.learner.actor.spec
    save_critic(staging, result.learner.critic, result.n_agents, spec.n_actions, spec.grid_shape)
    sha256 = file_sha256(staging)
    pending = companion_pending(critic, sha256)
    os.replace(staging, pending)                       # the previous round's critic stays in place
    info['trainer']['critic_sha256'] = sha256
    path = save_policy(policy_out, result.learner.actor, encoder_path, info)   # the commit
    finish_companion(critic, sha256, pending)
    return path, str(critic)


class TrainerNode(Node):
    """Topics in, episodes and exported policies out (module doc)."""

    def __init__(self, args, state: TrainerState | None = None):
        super().__init__('trainer')
        self.args = args
        self.config = load_mission(args.mission)
        state = state if state is not None else load_trainer_state(args)
        self.policy = state.policy
        self.policy_source = state.source
        self.critic_path = state.critic_path
        self.origin = state.origin
        write_dataset_info(args.output)
        self.assembler = EpisodeAssembler(run='trainer', source='live_trainer')
        self.inputs = MissionInputs(self.config.n_agents)
        self.mission_phase = None
        self.fresh: list = []            # complete episodes since the last export (on-policy data)
        self.missions = 0
        self.rounds = state.rounds
        self.written: list[str] = []
        self.history: list[dict] = state.history
        for note in state.notes:
            self.get_logger().warning(note)
        if state.resumed:
            self.get_logger().info(f'resuming {args.policy_out} after round {state.rounds} (critic '
                                   f'{state.critic_path}); the next round is {state.rounds + 1}')
        n = self.config.n_agents
        for i in range(n):
            # deep queues: the rebuild needs every step's image, pose, goal and packets, and a round of
            # updates or a busy machine must not make the subscriptions drop any. The sim waits for this
            # node's readers (mission --observers), but the agents' goal_pose and the relay's comms/in writers
            # may match them later: those keep history (qos.COMMAND_OUT / COMMS_OUT) that these readers get
            for kind, msg_type in (('goal_pose', PoseStamped), ('comms/in', CommsPacket)):
                topic = f'/uav{i}/{kind}'
                self.create_subscription(msg_type, topic, lambda msg, topic=topic: self.inputs.add(topic, msg),
                                         qos.OBSERVER_HISTORY)
        self.create_subscription(MissionState, '/mission/state', self.on_state, qos.STATUS_WATCH)
        # The sim starts once it counts this node as an observer of every UAV's camera and comms/out. Those
        # readers are created only when this node sees the sim's camera and pose writers (whose QoS they
        # match: a reliable writer then resends a frame a loaded trainer lost), every agent's goal_pose
        # writer and the relay's comms/in writers, so the mission cannot start before they are all matched.
        self._observing = False
        self.create_timer(0.2, self._announce)
        self._finish_due: tuple[float, int] | None = None   # (monotonic time, seed) of a pending rebuild
        self.create_timer(0.2, self._finish_when_due)
        self.get_logger().info(f'training {self.policy_source} ({self.policy.spec.encoder_kind} encoder) from the '
                               f'graph of {n} UAVs: episodes -> {args.output}, a round every {args.every} '
                               f'mission(s) -> {args.policy_out}')

    def _announce(self) -> None:
        if self._observing:
            return
        n = self.config.n_agents
        needed = [f'/uav{i}/{kind}' for i in range(n) for kind in ('camera/image_raw', 'pose', 'goal_pose', 'comms/in')]
        if all(self.count_publishers(topic) >= 1 for topic in needed):
            for i in range(n):
                for kind, msg_type in (('camera/image_raw', Image), ('pose', PoseStamped)):
                    topic = f'/uav{i}/{kind}'
                    self.create_subscription(msg_type, topic, lambda msg, topic=topic: self.inputs.add(topic, msg),
                                             qos.matching(self.get_publishers_info_by_topic(topic)))
                self.create_subscription(CommsPacket, f'/uav{i}/comms/out', lambda msg: None, qos.COMMS)
            self._observing = True
            self.get_logger().info('every agent and the relay are matched: observing')

    def _finish_when_due(self) -> None:
        if self._finish_due is not None and time.monotonic() >= self._finish_due[0]:
            seed, self._finish_due = self._finish_due[1], None
            self.finish_mission(seed)

    def on_state(self, msg: MissionState) -> None:
        phase, ended = int(msg.phase), (MissionState.PHASE_FINISHED, MissionState.PHASE_ABORTED)
        if phase not in ended and self.mission_phase in ended:
            if self._finish_due is not None:         # the last mission's rebuild first
                seed, self._finish_due = self._finish_due[1], None
                self.finish_mission(seed)
            # a new mission after the last one ended. Its WAITING state is latched and comes seconds before
            # its first image, so nothing of it is lost; the first mission's inputs are never reset (its
            # first state may be taken after its first images).
            self.inputs = MissionInputs(self.config.n_agents)
        if phase not in ended:
            self.assembler.mission_info.update(seed=int(msg.seed), scenario=str(msg.scenario))
        elif self.mission_phase is not None and self.mission_phase not in ended:
            # the last goals and packets may still be on their way: rebuild a moment later
            self._finish_due = (time.monotonic() + FINISH_GRACE_S, int(msg.seed))
        self.mission_phase = phase

    def finish_mission(self, seed: int) -> None:
        """Rebuild, write and (every --every missions) learn."""
        config = self.config.replace(seed=seed)
        episodes = episodes_from_inputs(self.inputs.per_uav, config, self.assembler, self.missions, self.policy)
        episodes += self.assembler.close('mission ended')
        self.missions += 1
        for episode in episodes:
            path = write_episode(self.args.output, episode)
            self.written.append(str(path))
            state = 'complete' if episode.complete else f"incomplete ({episode.meta['reason']})"
            self.get_logger().info(f'mission {self.missions} (seed {seed}): {episode.length} steps, {state} -> {path}')
            if episode.complete:
                self.fresh.append(episode)
        if not episodes:
            got = {uav: {k: len(v) for k, v in box.items()} for uav, box in self.inputs.per_uav.items()}
            self.get_logger().warning(f'mission {self.missions} (seed {seed}): no transitions could be rebuilt '
                                      f'from what arrived: {got}')
        if self.fresh and self.missions % self.args.every == 0:
            self.train_round()

    def train_round(self) -> None:
        self.rounds += 1
        try:
            result = offline_updates(self.policy, self.fresh, updates=self.args.updates, eps=self.args.eps,
                                     seed=self.args.seed + self.rounds, critic_path=self.critic_path)
        except (ValueError, CriticArtifactError) as error:
            self.get_logger().error(f'round {self.rounds}: cannot learn: {error}')
            return
        last = result.stats[-1]
        info = {'trainer': {'round': self.rounds, 'episodes': result.episodes, 'updates': self.args.updates,
                            'init_policy': self.policy_source, 'init_critic': self.critic_path or '',
                            'origin': self.origin, 'stats': {k: float(v) for k, v in last.items()},
                            'on_policy': 'episodes finished since the previous export'}}
        path, critic_path = export_round(self.args.policy_out, result, self.policy.encoder_path, info)
        self.history.append({'round': self.rounds, 'episodes': result.episodes, 'policy': str(path),
                             'critic': critic_path, **{k: float(v) for k, v in last.items()}})
        with atomic_write(str(path) + '.rounds.json', 'w') as f:
            json.dump(self.history, f, indent=2)
        self.get_logger().info(f'round {self.rounds}: {result.episodes} episode(s), {self.args.updates} update(s) -> '
                               f'{path} (critic {critic_path}); ' + ', '.join(f'{k} {v:.4f}' for k, v in
                                                                             sorted(last.items())))
        self.policy = ActorPolicy.load(path)          # the next round continues from the export
        self.policy_source = str(path)
        self.critic_path = critic_path
        self.fresh = []


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='trainer', description=__doc__.splitlines()[0])
    parser.add_argument('-o', '--output', default='datasets/live', help='episode dataset folder')
    parser.add_argument('--policy-out', required=True,
                        help='policy artifact each round exports (.pt); an earlier trainer export there is resumed')
    parser.add_argument('--mission', help='the mission YAML the graph flies (default: the shipped one)')
    parser.add_argument('--init-policy', default='',
                        help='actor the first round starts from (default: shipped; not used when resuming)')
    parser.add_argument('--init-critic', default='',
                        help='critic the first round warm-starts from (a previous <policy>.critic.pt; not used when '
                             'resuming)')
    parser.add_argument('--every', type=positive_int, default=1, help='finished missions per round of updates')
    parser.add_argument('--updates', type=positive_int, default=3, help='learner passes over the round\'s episodes')
    parser.add_argument('--eps', type=fraction, default=0.02, help='exploration floor of the bounded softmax')
    parser.add_argument('--seed', type=nonnegative_int, default=0)
    return parser


def main(argv=None) -> int:
    argv = sys.argv if argv is None else argv
    args = parse_node_args(build_parser(), argv)
    if args.every < 1 or args.updates < 1:
        print('trainer: --every and --updates must be >= 1', file=sys.stderr)
        return 2
    try:   # before joining the graph: what --policy-out holds is resumed, never overwritten
        state = load_trainer_state(args)
    except (TrainerStateError, PolicyArtifactError, OSError) as error:
        print(f'trainer: {error}', file=sys.stderr)
        return 2

    def finish(node: TrainerNode):
        print(f'trainer: {node.missions} missions, {len(node.written)} episode files, {node.rounds} rounds', flush=True)

    return run_node('trainer', argv, lambda: TrainerNode(args, state), spin, finish=finish,
                    refusals={error: (2, '') for error in (MissionConfigError, PolicyArtifactError, OSError)})


if __name__ == '__main__':
    sys.exit(main())
