"""`train_offline`: COMA updates from recorded episodes (collector datasets and/or bags), written as a
policy artifact that agent nodes load (planner:=coma -p policy_path:=...).

The episodes come from the graph (`collector`, or `collector --from-bag`), so the learner is the same
`coma.ComaLearner` as in-process training (through `learning.offline.offline_updates`, shared with the live
`trainer` node). `--init-critic` warm-starts the critic from a previous run's `--critic-out`. COMA is an
on-policy method: give it episodes flown by the `--init-policy` actor (learning/offline.py says why).
"""
from __future__ import annotations

import argparse
import sys

import torch

from uav_ipp_agent.actor import ActorPolicy, PolicyArtifactError, save_policy
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.cli_args import fraction, nonnegative_int, positive_int
from uav_ipp_train.data.episode_dataset import EpisodeDataset, episodes_from_bag
from uav_ipp_train.learning.offline import CriticArtifactError, offline_updates, save_critic


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='train_offline', description=__doc__.splitlines()[0])
    parser.add_argument('--episodes', action='append', default=[], help='episode dataset folder (repeatable)')
    parser.add_argument('--bag', action='append', default=[], help='bag with /train/transitions (repeatable)')
    parser.add_argument('--init-policy', default=str(DEFAULT_POLICY), help='actor to start from (default: shipped)')
    parser.add_argument('--out', required=True, help='policy artifact to write (.pt)')
    parser.add_argument('--init-critic', default='', help='critic artifact to warm-start from (a --critic-out)')
    parser.add_argument('--critic-out', default='', help='write the trained critic here (default: <out>.critic.pt)')
    parser.add_argument('--updates', type=positive_int, default=5, help='learner updates over the episodes')
    parser.add_argument('--eps', type=fraction, default=0.02, help='exploration floor of the bounded softmax')
    parser.add_argument('--seed', type=nonnegative_int, default=0)
    parser.add_argument('--threads', type=positive_int, default=1, help='torch CPU threads')
    return parser


def load_episodes(folders, bags) -> list:
    """Complete episodes from dataset folders and bags (corrupt files are skipped by the dataset)."""
    episodes = []
    for folder in folders:
        episodes.extend(EpisodeDataset(folder))
    for bag in bags:
        episodes.extend(episodes_from_bag(bag)[0])
    return episodes


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.updates < 1:
        print('train_offline: --updates must be >= 1', file=sys.stderr)
        return 2
    try:
        episodes = load_episodes(args.episodes, args.bag)
        policy = ActorPolicy.load(args.init_policy)
    except (OSError, ValueError, PolicyArtifactError) as error:
        print(f'train_offline: {error}', file=sys.stderr)
        return 2
    if not episodes:
        print('train_offline: no complete episodes in the given datasets / bags', file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)

    def log(update, stats):
        print(f'train_offline: update {update + 1}/{args.updates}: '
              + ', '.join(f'{k} {v:.4f}' for k, v in sorted(stats.items())), flush=True)

    try:
        result = offline_updates(policy, episodes, updates=args.updates, eps=args.eps, seed=args.seed,
                                 critic_path=args.init_critic or None, log=log)
    except (ValueError, CriticArtifactError) as error:
        print(f'train_offline: {error}', file=sys.stderr)
        return 2
    info = {'offline': {'episodes': result.episodes, 'updates': args.updates, 'init_policy': args.init_policy,
                        'init_critic': args.init_critic, 'eps': args.eps, 'seed': args.seed}}
    path = save_policy(args.out, result.learner.actor, policy.encoder_path, info)
    critic_out = args.critic_out or str(path) + '.critic.pt'
    save_critic(critic_out, result.learner.critic, result.n_agents, policy.spec.n_actions, policy.spec.grid_shape)
    print(f'train_offline: {result.episodes} episodes of {result.n_agents} UAVs -> {path} (critic {critic_out})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
