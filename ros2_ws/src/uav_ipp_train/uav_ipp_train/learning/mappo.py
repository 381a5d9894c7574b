"""MAPPO (Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games") beside COMA.

The same shared actor, the same batches of complete episodes (`coma.EpisodeBatch`) and the same warm start
(cloning greedy_weighted, `coma.imitation_loss`); what differs is the critic and the actor's objective:

1. A centralized *value* critic ``V(s, i)`` (`critic.value_critic`: the global critic planes, agent i's own
   planes and its id; no actions), one per agent-sample.
2. Advantages by GAE(lambda) (`gae`) on the shared team reward, per agent, cut at episode ends, from the
   critic's values before the update; ``returns = advantages + values`` are the critic's targets.
3. ``epochs`` passes of shuffled minibatches of ``batch_size`` agent-samples. Actor: PPO's clipped surrogate
   (`clipped_surrogate`) on the ratio of the bounded policy now to the collecting one (both at the
   collection's eps; the collecting log-probabilities are recomputed with the pre-update actor, which is the
   policy that collected), advantages normalized over the batch, optional entropy bonus and teacher
   cross-entropy. Critic: squared error to the returns, clipped around the pre-update values by
   ``value_clip`` (MAPPO's value clipping). Both clip the gradient norm at ``grad_norm_clip``.

Why the objective is written out here and not taken from TorchRL: TorchRL 0.15 does import beside the pinned
torch 2.13, but its `ClipPPOLoss` expects a TensorDict actor returning a torch Distribution, and the policy
here is the bounded masked mixture of `actor.bounded_policy` (eps-uniform over the allowed moves), which is
no standard distribution; wrapping it would be more code than the ~20 lines below, and the import costs
~10 s and three more packages (tensordict, hoptorch, pyvers). `gae` was checked against TorchRL's
`generalized_advantage_estimate` on random episodes when it was written (docs/experiments/lookahead.md);
`test_mappo.py` checks it against the definition.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from uav_ipp_agent.actor import ActorNetwork, actor_inputs, bounded_policy, policy_entropy
from uav_ipp_train.learning import optimizers
from uav_ipp_train.learning.coma import (
    OPTIMIZERS,
    ComaConfig,
    ComaLearner,
    EpisodeBatch,
    greedy_teacher_actions,
    imitation_loss,
    learner_state,
    load_learner_state,
    make_optimizer,
    minibatches,
    no_grad_in_chunks,
)
from uav_ipp_train.learning.critic import CriticNetwork


@dataclass(frozen=True)
class MappoConfig:
    """MAPPO hyper-parameters (defaults: Yu et al.'s, rates as the lookahead preset's COMA; training.py)."""

    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    epochs: int = 5
    batch_size: int = 420          # agent-samples per gradient step (a 30-mission cycle gives 1680)
    actor_lr: float = 2e-5
    critic_lr: float = 5e-4
    optimizer: str = 'adam'
    momentum: float = 0.9          # sgd / rmsprop only
    grad_norm_clip: float = 10.0
    entropy_coef: float = 0.0
    imitation_lr: float = 1e-4     # the warm start's Adam rate (`update(imitate=True)`)
    imitation_coef: float = 0.0    # weight of the greedy teacher's cross-entropy in the actor loss

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f'optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}')
        for name in ('gamma', 'gae_lambda'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {getattr(self, name)}')
        if self.clip <= 0 or self.value_clip < 0:
            raise ValueError('clip must be > 0 and value_clip >= 0')
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError('epochs and batch_size must be >= 1')


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, gamma: float,
        gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns) ``(B, T, N)`` of team rewards ``(B, T)``, values ``(B, T, N)``, dones ``(B, T)``.

    ``delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t``, ``A_t = delta_t + gamma lambda (1 - d_t) A_{t+1}``;
    past the last step of a row nothing is bootstrapped (rows end with a done: complete episodes)."""
    b, t, n = values.shape
    rewards = rewards.float()[:, :, None].expand(b, t, n)
    continuing = 1.0 - dones.float()[:, :, None].expand(b, t, n)
    advantages = torch.zeros_like(values)
    following_value = torch.zeros(b, n)
    following_advantage = torch.zeros(b, n)
    for k in range(t - 1, -1, -1):
        delta = rewards[:, k] + gamma * continuing[:, k] * following_value - values[:, k]
        following_advantage = delta + gamma * gae_lambda * continuing[:, k] * following_advantage
        advantages[:, k] = following_advantage
        following_value = values[:, k]
    return advantages, advantages + values


def clipped_surrogate(log_pi: torch.Tensor, old_log_pi: torch.Tensor, advantages: torch.Tensor,
                      clip: float) -> tuple[torch.Tensor, dict]:
    """PPO's ``-mean(min(rho A, clip(rho, 1 - c, 1 + c) A))``, ``rho = pi / pi_old``; also the clipped share
    and the approximate KL ``mean(log pi_old - log pi)``."""
    ratio = torch.exp(log_pi - old_log_pi)
    loss = -torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages).mean()
    with torch.no_grad():
        clipped = float(((ratio - 1.0).abs() > clip).float().mean())
        kl = float((old_log_pi - log_pi).mean())
    return loss, {'clip_fraction': clipped, 'approx_kl': kl}


class MappoLearner:
    """Owns the shared actor, the value critic and their optimizers; `update` as `coma.ComaLearner.update`."""

    def __init__(self, actor: ActorNetwork, critic: CriticNetwork, config: MappoConfig):
        if critic.reads_actions or critic.n_actions != 1:
            raise ValueError('MAPPO needs a state-value critic (critic.value_critic)')
        self.actor, self.critic, self.config = actor, critic, config
        optimizer_config = ComaConfig(optimizer=config.optimizer, momentum=config.momentum)
        self.actor_optimizer = make_optimizer(actor.parameters(), config.actor_lr, optimizer_config)
        self.critic_optimizer = make_optimizer(critic.parameters(), config.critic_lr, optimizer_config)
        self.imitation_optimizer = optimizers.Adam(actor.parameters(), lr=config.imitation_lr)

    def _values(self, samples: dict, index=slice(None)) -> torch.Tensor:
        return self.critic(samples['states'][index], samples['planes'][index], samples['agent_ids'][index], None)[:, 0]

    def _log_pi(self, samples: dict, index, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log pi(taken action), probabilities, logits) of the bounded policy on ``index``."""
        features = samples['map_features'][index] if 'map_features' in samples else None
        logits = self.actor(*actor_inputs(self.actor.spec, samples['planes'][index], features))
        probs = bounded_policy(logits, samples['masks'][index], eps)
        taken = probs.gather(1, samples['actions'][index, None])[:, 0]
        return torch.log(taken.clamp_min(1e-12)), probs, logits

    def update(self, batch: EpisodeBatch, eps: float, rng: np.random.Generator,
               imitate: bool = False) -> dict[str, float]:
        """GAE from the current critic, then ``epochs`` x minibatches of critic and actor steps; mean diagnostics.

        ``imitate``: the actor clones the greedy teacher instead (lookahead actor only); the critic learns."""
        cfg = self.config
        if (imitate or cfg.imitation_coef) and not self.actor.spec.lookahead:
            raise ValueError('imitation of the greedy teacher needs a lookahead actor (ActorInputSpec.lookahead)')
        if not np.asarray(batch.dones)[:, -1].all():
            raise ValueError('EpisodeBatch rows must be complete episodes (dones[:, -1] all True)')
        samples = ComaLearner.flatten(batch)
        b, t, n = batch.actions.shape
        old_values = no_grad_in_chunks(lambda index: self._values(samples, index), batch.n_samples)
        old_log_pi = no_grad_in_chunks(lambda index: self._log_pi(samples, index, eps)[0], batch.n_samples)
        with torch.no_grad():
            advantages, returns = gae(torch.from_numpy(np.asarray(batch.rewards, np.float32)), old_values.view(b, t, n),
                                      torch.from_numpy(np.asarray(batch.dones, bool)), cfg.gamma, cfg.gae_lambda)
        advantages, returns = advantages.reshape(-1), returns.reshape(-1)
        normalized = (advantages - advantages.mean()) / advantages.std().clamp_min(1e-8)
        stats: dict[str, list[float]] = {k: [] for k in ('critic_loss', 'actor_loss', 'critic_grad_norm',
                                                         'actor_grad_norm', 'policy_entropy', 'clip_fraction',
                                                         'approx_kl', 'imitation_agreement')}
        actor_optimizer = self.imitation_optimizer if imitate else self.actor_optimizer
        for _ in range(cfg.epochs):
            for index in minibatches(batch.n_samples, cfg.batch_size, rng):
                values = self._values(samples, index)
                clipped = old_values[index] + (values - old_values[index]).clamp(-cfg.value_clip, cfg.value_clip)
                critic_loss = torch.max(F.mse_loss(values, returns[index], reduction='none'),
                                        F.mse_loss(clipped, returns[index], reduction='none')).mean()
                self.critic_optimizer.zero_grad()
                critic_loss.backward()
                stats['critic_grad_norm'].append(float(nn.utils.clip_grad_norm_(self.critic.parameters(),
                                                                                cfg.grad_norm_clip)))
                self.critic_optimizer.step()
                stats['critic_loss'].append(float(critic_loss.detach()))

                log_pi, probs, logits = self._log_pi(samples, index, eps)
                teacher = None
                if imitate or cfg.imitation_coef:
                    teacher = greedy_teacher_actions(samples['planes'][index], samples['masks'][index])
                if imitate:
                    actor_loss, info = imitation_loss(logits, samples['masks'][index], teacher)
                    stats['imitation_agreement'].append(info['imitation_agreement'])
                else:
                    actor_loss, info = clipped_surrogate(log_pi, old_log_pi[index], normalized[index], cfg.clip)
                    stats['clip_fraction'].append(info['clip_fraction'])
                    stats['approx_kl'].append(info['approx_kl'])
                    if cfg.entropy_coef:
                        actor_loss = actor_loss - cfg.entropy_coef * policy_entropy(probs).mean()
                    if cfg.imitation_coef:
                        actor_loss = actor_loss + cfg.imitation_coef * imitation_loss(logits, samples['masks'][index],
                                                                                      teacher)[0]
                actor_optimizer.zero_grad()
                actor_loss.backward()
                stats['actor_grad_norm'].append(float(nn.utils.clip_grad_norm_(self.actor.parameters(),
                                                                               cfg.grad_norm_clip)))
                actor_optimizer.step()
                stats['actor_loss'].append(float(actor_loss.detach()))
                stats['policy_entropy'].append(float(policy_entropy(probs.detach()).mean()))
        explained = 1.0 - float((returns - old_values).var() / returns.var().clamp_min(1e-12))
        result = {k: float(np.mean(v)) for k, v in stats.items() if v}
        # 'mean_q' / 'td_target' keep the history's columns (and the experiments' Q curves) across learners:
        # for MAPPO they are the mean state value and the mean GAE return
        result.update({'critic_explained_variance': explained, 'mean_q': float(old_values.mean()),
                       'td_target': float(returns.mean()), 'advantage_abs': float(advantages.abs().mean())})
        return result

    CHECKPOINT_PARTS = ('actor', 'critic', 'actor_optimizer', 'critic_optimizer', 'imitation_optimizer')

    def state_dict(self) -> dict:
        return learner_state(self, self.CHECKPOINT_PARTS)

    def load_state_dict(self, state: dict) -> None:
        load_learner_state(self, state, self.CHECKPOINT_PARTS)
