"""`train_offline`: COMA updates from recorded episodes (collector datasets and/or bags), written as a
policy artifact that agent nodes load (planner:=coma -p policy_path:=...).

The episodes come from the graph (`collector`, or `collector --from-bag`), so the learner is the same
`coma.ComaLearner` as in-process training, fed by `episode_dataset.episode_batch_arrays`. COMA is an
on-policy method: episodes flown by an older policy are off-policy data and no importance correction is
applied, so use few updates per dataset (fine-tuning), then fly and record again.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict

import numpy as np
import torch

from uav_ipp_agent.actor import ActorPolicy, PolicyArtifactError, save_policy
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.data.episode_dataset import EpisodeDataset, episode_batch_arrays, episodes_from_bag
from uav_ipp_train.learning.coma import ComaConfig, ComaLearner, EpisodeBatch
from uav_ipp_train.learning.critic import CriticNetwork


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='train_offline', description=__doc__.splitlines()[0])
    parser.add_argument('--episodes', action='append', default=[], help='episode dataset folder (repeatable)')
    parser.add_argument('--bag', action='append', default=[], help='bag with /train/transitions (repeatable)')
    parser.add_argument('--init-policy', default=str(DEFAULT_POLICY), help='actor to start from (default: shipped)')
    parser.add_argument('--out', required=True, help='policy artifact to write (.pt)')
    parser.add_argument('--updates', type=int, default=5, help='learner updates over the episodes')
    parser.add_argument('--eps', type=float, default=0.02, help='exploration floor of the bounded softmax')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--threads', type=int, default=1, help='torch CPU threads')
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
    if policy.spec.encoder_kind != 'none':
        print('train_offline: recorded episodes carry the pooled actor planes only; '
              f'a policy with a {policy.spec.encoder_kind!r} encoder cannot be trained from them', file=sys.stderr)
        return 2
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    by_shape = defaultdict(list)  # one batch per (length, team size): EpisodeBatch holds equal shapes
    for episode in episodes:
        by_shape[(episode.length, episode['actions'].shape[1])].append(episode)
    n_agents = max(by_shape, key=lambda key: len(by_shape[key]))[1]
    critic = CriticNetwork(n_agents, policy.spec.n_actions, policy.spec.grid_shape)
    learner = ComaLearner(policy.network, critic, ComaConfig())
    batches = [EpisodeBatch(**episode_batch_arrays(group)) for (length, n), group in sorted(by_shape.items())
               if n == n_agents]
    for update in range(args.updates):
        for batch in batches:
            stats = learner.update(batch, args.eps, rng)
        print(f'train_offline: update {update + 1}/{args.updates}: '
              + ', '.join(f'{k} {v:.4f}' for k, v in sorted(stats.items())), flush=True)
    info = {'offline': {'episodes': sum(len(b.actions) for b in batches), 'updates': args.updates,
                        'init_policy': args.init_policy, 'eps': args.eps, 'seed': args.seed}}
    path = save_policy(args.out, learner.actor, None, info)
    print(f'train_offline: {sum(len(b.actions) for b in batches)} episodes of {n_agents} UAVs -> {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
