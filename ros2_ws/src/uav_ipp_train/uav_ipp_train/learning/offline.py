"""COMA updates from recorded episodes: the one path `train_offline` and the live `trainer` node share.

Episodes (`data.episode_dataset.Episode`, from the collector, a bag or the live trainer) are grouped into
`coma.EpisodeBatch`es of equal length and team size and fed to the same `coma.ComaLearner` as in-process
training. The critic is warm-started from the previous run's critic artifact when one is given, so a
sequence of offline rounds keeps its value estimates instead of relearning them from scratch each time.

COMA is on-policy. The honest restriction used here: a round learns only from episodes flown by the actor
it starts from (the caller passes just those: the trainer the episodes since its last export, which the
agents fly after a restart; train_offline what the user gives it), with few updates per round. No
importance correction is applied, so data from another policy is off-policy and biases the gradient;
the policy probabilities are not on any topic, so the ratio could not be formed from graph data anyway.

Policies with an ADR encoder learn from the same episodes when they carry the encoder features of each
step (`map_features`, rebuilt on the trainer with the policy's own encoder); the encoder itself is frozen.
"""
from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from uav_ipp_agent.actor import ActorPolicy
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_train.data.episode_dataset import Episode, episode_batch_arrays
from uav_ipp_train.learning.coma import ComaConfig, ComaLearner, EpisodeBatch
from uav_ipp_train.learning.critic import CriticNetwork

CRITIC_FORMAT = 'uav-ipp-critic/1'


class CriticArtifactError(ValueError):
    """A critic artifact that cannot warm-start this learner (missing, corrupt, other team or grid)."""


@dataclass
class OfflineResult:
    learner: ComaLearner
    stats: list[dict]           # the learner's statistics of every batch update, in order
    episodes: int               # episodes learned from
    n_agents: int


def episode_batches(episodes: Sequence[Episode]) -> tuple[int, list[EpisodeBatch]]:
    """(team size, batches) of the most common team size; one batch per episode length."""
    by_shape = defaultdict(list)
    for episode in episodes:
        by_shape[(episode.length, episode['actions'].shape[1])].append(episode)
    if not by_shape:
        raise ValueError('no episodes')
    n_agents = max(by_shape, key=lambda key: len(by_shape[key]))[1]
    return n_agents, [EpisodeBatch(**episode_batch_arrays(group)) for (length, n), group in sorted(by_shape.items())
                      if n == n_agents]


def save_critic(path: str | os.PathLike, critic: CriticNetwork, n_agents: int, n_actions: int, grid_shape) -> None:
    """Write a critic artifact atomically (its weights and the shapes it was built for)."""
    with atomic_write(path) as f:
        torch.save({'format': CRITIC_FORMAT, 'n_agents': int(n_agents), 'n_actions': int(n_actions),
                    'grid_shape': [int(v) for v in grid_shape], 'state_dict': critic.state_dict()}, f)


def load_critic(path: str | os.PathLike, n_agents: int, n_actions: int, grid_shape) -> CriticNetwork:
    """The critic of an artifact, checked against the team and grid it must serve (CriticArtifactError)."""
    try:
        record = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as error:  # missing, truncated, not a torch file
        raise CriticArtifactError(f'cannot read critic {path}: {error}') from error
    if not isinstance(record, dict) or record.get('format') != CRITIC_FORMAT:
        raise CriticArtifactError(f'{path} is not a uav-ipp critic artifact')
    expected = {'n_agents': int(n_agents), 'n_actions': int(n_actions), 'grid_shape': [int(v) for v in grid_shape]}
    found = {key: record.get(key) for key in expected}
    if found != expected:
        raise CriticArtifactError(f'critic {path} was built for {found}, this learner needs {expected}')
    critic = CriticNetwork(n_agents, n_actions, tuple(grid_shape))
    try:
        critic.load_state_dict(record['state_dict'])
    except (RuntimeError, KeyError) as error:
        raise CriticArtifactError(f'critic {path} does not fit: {error}') from error
    return critic


def offline_updates(policy: ActorPolicy, episodes: Sequence[Episode], *, updates: int, eps: float, seed: int,
                    critic_path: str | os.PathLike | None = None, log=None) -> OfflineResult:
    """`updates` passes of COMA updates over the episodes, the actor starting from `policy` and the critic from
    `critic_path` (warm start) or fresh; `log(update, stats)` after each pass."""
    if updates < 1:
        raise ValueError('updates must be >= 1')
    if policy.spec.encoder_kind != 'none' and any('map_features' not in e.arrays for e in episodes):
        raise ValueError(f'a {policy.spec.encoder_kind!r} policy needs episodes with map_features (the encoder '
                         'features of every step); these episodes carry the pooled planes only')
    n_agents, batches = episode_batches(episodes)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    spec = policy.spec
    critic = (load_critic(critic_path, n_agents, spec.n_actions, spec.grid_shape) if critic_path
              else CriticNetwork(n_agents, spec.n_actions, spec.grid_shape))
    learner = ComaLearner(policy.network, critic, ComaConfig())
    stats = []
    for update in range(updates):
        for batch in batches:
            stats.append(learner.update(batch, eps, rng))
        if log is not None:
            log(update, stats[-1])
    return OfflineResult(learner, stats, sum(len(b.actions) for b in batches), n_agents)
