"""COMA: counterfactual multi-agent policy gradients (Foerster et al. 2018), one readable learner.

One update consumes a batch of complete episodes (`EpisodeBatch`) collected by the current actors:

1. Critic. TD(lambda) targets (`td_lambda_targets`) from the *target* critic's Q of the joint action
   actually taken, computed for every (episode, step, agent) at once with one batched forward pass and
   a backward recursion over time that stops at episode ends (`dones`): no bootstrapping across
   episodes, no truncated tail. The online critic regresses its Q of the taken action on them for
   ``data_passes`` passes of shuffled minibatches of ``batch_size`` agent-samples; the targets are
   recomputed at the start of every pass, and after every critic step the target critic moves towards
   the online one by ``tau`` (`soft_update`).
2. Actors (one network shared by all agents, agent id in its input). With the trained critic's
   ``Q(s, (u^-i, a))`` for all of agent i's actions a (one pass), the counterfactual advantage (Eq. 4)
   ``A_i = Q(s, u) - sum_a pi_i(a) Q(s, (u^-i, a))`` uses the bounded masked policy (masked actions have
   probability 0, the rest renormalised), and the policy gradient (Eq. 7) ascends
   ``E[A_i grad log pi_i(u_i)]`` (`coma_actor_loss`), again ``data_passes`` x minibatches.

Both optimizers clip the global gradient norm at ``grad_norm_clip``.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from uav_ipp_agent.actor import ActorNetwork, actor_inputs, bounded_policy, policy_entropy
from uav_ipp_agent.features import LOOKAHEAD_PLANES
from uav_ipp_train.learning import optimizers
from uav_ipp_train.learning.critic import CriticNetwork

OPTIMIZERS = ('adam', 'sgd', 'rmsprop')


@dataclass(frozen=True)
class ComaConfig:
    """Learner hyper-parameters (paper values in mission-parameters.md; presets in training.py)."""

    gamma: float = 0.99
    td_lambda: float = 0.8
    tau: float = 0.01
    actor_lr: float = 5e-5
    critic_lr: float = 1e-3
    optimizer: str = 'adam'
    momentum: float = 0.9          # sgd / rmsprop only
    grad_norm_clip: float = 10.0
    data_passes: int = 2
    batch_size: int = 120          # agent-samples (one UAV at one step) per gradient step
    entropy_coef: float = 0.0      # optional entropy bonus on the actor loss (not in the paper: 0 = off)
    imitation_lr: float = 1e-3     # Adam rate of the behaviour-cloning warm start (`update(imitate=True)`)
    imitation_coef: float = 0.0    # weight of the greedy teacher's cross-entropy in the COMA actor loss

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f'optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}')
        for name in ('gamma', 'td_lambda', 'tau'):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {value}')
        if self.data_passes < 1 or self.batch_size < 1:
            raise ValueError('data_passes and batch_size must be >= 1')


@dataclass
class EpisodeBatch:
    """Complete episodes, B of them with T steps each (arrays numpy, leading axes (B, T))."""

    states: np.ndarray              # (B, T, 5, Bh, Bw) critic planes before step t's actions
    planes: np.ndarray              # (B, T, N, 13, Bh, Bw) each agent's actor planes
    map_features: np.ndarray | None  # (B, T, N, *encoder output) or None for the 'none' encoder
    masks: np.ndarray               # (B, T, N, A) bool
    actions: np.ndarray             # (B, T, N) int64 chosen actions
    rewards: np.ndarray             # (B, T) float32 team reward of step t
    dones: np.ndarray               # (B, T) bool: the episode ended with step t

    @property
    def n_agents(self) -> int:
        return self.actions.shape[2]

    @property
    def n_samples(self) -> int:
        return int(np.prod(self.actions.shape))


# ---- the pieces of the COMA objective ------------------------------------------------------------

def td_lambda_targets(rewards: torch.Tensor, dones: torch.Tensor, next_values: torch.Tensor,
                      gamma: float, td_lambda: float) -> torch.Tensor:
    """TD(lambda) returns of time-major sequences ``(T, ...)`` holding any number of episodes.

    ``G_t = r_t + gamma (1 - d_t) [(1 - lambda) v_{t+1} + lambda G_{t+1}]`` with ``v_{t+1} = next_values[t]``
    (the value of the step after t; ignored where ``d_t``) and ``G_T = next_values[T - 1]`` (bootstrap past
    the end of the sequence when its last episode is unfinished). An episode's last step returns its reward
    alone; a new episode starting at t + 1 never leaks into step t."""
    continuing = 1.0 - dones.float()
    targets = torch.empty_like(rewards, dtype=torch.float32)
    following = next_values[-1].float()
    for t in range(rewards.shape[0] - 1, -1, -1):
        following = rewards[t] + gamma * continuing[t] * ((1.0 - td_lambda) * next_values[t] + td_lambda * following)
        targets[t] = following
    return targets


def counterfactual_advantage(q: torch.Tensor, probs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Eq. 4: ``Q(s, u) - sum_a pi(a) Q(s, (u^-i, a))`` per sample; probs are 0 on masked actions."""
    q_taken = q.gather(1, actions[:, None])[:, 0]
    return q_taken - (probs * q).sum(dim=1)


def coma_actor_loss(logits: torch.Tensor, masks: torch.Tensor, actions: torch.Tensor, q: torch.Tensor,
                    eps: float, entropy_coef: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Eq. 7 as a loss: ``-mean(A_i log pi_i(u_i))``, A held constant (minus an optional entropy bonus);
    also the policy entropy and the mean absolute advantage."""
    probs = bounded_policy(logits, masks, eps)
    advantage = counterfactual_advantage(q, probs, actions).detach()
    log_pi_taken = torch.log(probs.gather(1, actions[:, None])[:, 0].clamp_min(1e-12))
    entropy = policy_entropy(probs)
    loss = -(advantage * log_pi_taken).mean()
    if entropy_coef:
        loss = loss - entropy_coef * entropy.mean()
    return loss, {'policy_entropy': float(entropy.detach().mean()), 'advantage_abs': float(advantage.abs().mean())}


def greedy_teacher_actions(planes: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """``(S,)`` the move of largest lookahead gain among the allowed ones: the decision of the
    `greedy_weighted` planner, read off the actor planes it was computed for (ties: lowest action)."""
    gains = planes[:, LOOKAHEAD_PLANES, 0, 0].masked_fill(~masks, float('-inf'))
    return gains.argmax(dim=1)


def imitation_loss(logits: torch.Tensor, masks: torch.Tensor, teacher: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Cross-entropy of the masked policy (eps = 0) on the teacher's actions, and the share it agrees on."""
    masks = masks | ~masks.any(dim=-1, keepdim=True)
    log_probs = F.log_softmax(logits.masked_fill(~masks, float('-inf')), dim=-1)
    loss = -log_probs.gather(1, teacher[:, None])[:, 0].mean()
    agree = float((log_probs.argmax(dim=1) == teacher).float().mean())
    probs = log_probs.exp()
    return loss, {'policy_entropy': float(policy_entropy(probs).detach().mean()), 'advantage_abs': 0.0,
                  'imitation_agreement': agree}


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """``theta_target <- (1 - tau) theta_target + tau theta_online`` for every parameter and buffer."""
    with torch.no_grad():
        for t, o in zip(target.state_dict().values(), online.state_dict().values()):
            if t.is_floating_point():
                t.lerp_(o, tau)
            else:
                t.copy_(o)


def make_optimizer(parameters, lr: float, config: ComaConfig) -> optimizers.Optimizer:
    if config.optimizer == 'adam':
        return optimizers.Adam(parameters, lr=lr)
    if config.optimizer == 'sgd':
        return optimizers.SGD(parameters, lr=lr, momentum=config.momentum)
    return optimizers.RMSprop(parameters, lr=lr, momentum=config.momentum)


def minibatches(n: int, batch_size: int, rng: np.random.Generator) -> Iterator[torch.Tensor]:
    """Shuffled index minibatches covering 0..n-1 once (the last one may be smaller)."""
    order = torch.from_numpy(rng.permutation(n))
    for start in range(0, n, batch_size):
        yield order[start:start + batch_size]


# ---- the learner ------------------------------------------------------------------------------------

# Agent-samples per chunk of a whole-batch pass without autograd: in one pass the default batch (1,680 samples)
# held ~70 MiB of critic activations for the rest of the process (torch keeps freed blocks); chunks keep a few.
NO_GRAD_CHUNK = 256


def no_grad_in_chunks(forward: Callable[[slice], torch.Tensor], n: int, chunk: int = NO_GRAD_CHUNK) -> torch.Tensor:
    """``forward(index)`` over samples 0..n-1 without autograd, ``chunk`` samples at a time, concatenated: the
    same values as one pass (test_coma), a fraction of its peak memory."""
    with torch.no_grad():
        return torch.cat([forward(slice(start, start + chunk)) for start in range(0, n, chunk)])


class ComaLearner:
    """Owns the shared actor, the critic, its target copy and both optimizers."""

    def __init__(self, actor: ActorNetwork, critic: CriticNetwork, config: ComaConfig):
        self.actor, self.critic, self.config = actor, critic, config
        self.target_critic = copy.deepcopy(critic).requires_grad_(False)
        self.actor_optimizer = make_optimizer(actor.parameters(), config.actor_lr, config)
        self.critic_optimizer = make_optimizer(critic.parameters(), config.critic_lr, config)
        # the warm start's own optimizer: cloning needs ~20x the RL rate, and COMA then starts with fresh moments
        self.imitation_optimizer = optimizers.Adam(actor.parameters(), lr=config.imitation_lr)

    # -- data -------------------------------------------------------------------------------------
    @staticmethod
    def flatten(batch: EpisodeBatch) -> dict[str, torch.Tensor]:
        """Agent-samples in (episode, step, agent) order: sample (b * T + t) * N + i."""
        b, t, n = batch.actions.shape
        s = b * t * n
        states = torch.from_numpy(np.ascontiguousarray(batch.states, dtype=np.float32))
        joint = torch.from_numpy(np.asarray(batch.actions, dtype=np.int64))
        samples = {
            'states': states[:, :, None].expand(b, t, n, *states.shape[2:]).reshape(s, *states.shape[2:]),
            'planes': torch.from_numpy(np.ascontiguousarray(batch.planes, dtype=np.float32)).reshape(
                s, *batch.planes.shape[3:]),
            'masks': torch.from_numpy(np.asarray(batch.masks, dtype=bool)).reshape(s, -1),
            'actions': joint.reshape(s),
            'agent_ids': torch.arange(n).repeat(b * t),
            'joint_actions': joint[:, :, None, :].expand(b, t, n, n).reshape(s, n),
        }
        if batch.map_features is not None:
            features = torch.from_numpy(np.ascontiguousarray(batch.map_features, dtype=np.float32))
            samples['map_features'] = features.reshape(s, *features.shape[3:])
        return samples

    def _critic_q(self, network: CriticNetwork, samples: dict, index=slice(None)) -> torch.Tensor:
        return network(samples['states'][index], samples['planes'][index], samples['agent_ids'][index],
                       samples['joint_actions'][index])

    def critic_targets(self, batch: EpisodeBatch, samples: dict | None = None) -> torch.Tensor:
        """``(S,)`` TD(lambda) targets of every agent-sample, from the target critic (one batched pass)."""
        samples = self.flatten(batch) if samples is None else samples
        b, t, n = batch.actions.shape
        if not np.asarray(batch.dones)[:, -1].all():
            raise ValueError('EpisodeBatch rows must be complete episodes (dones[:, -1] all True)')
        q = no_grad_in_chunks(lambda index: self._critic_q(self.target_critic, samples, index), len(samples['actions']))
        q_taken = q.gather(1, samples['actions'][:, None]).view(b, t, n)
        next_values = torch.cat([q_taken[:, 1:], torch.zeros(b, 1, n)], dim=1)     # v of step t + 1
        rewards = torch.from_numpy(np.asarray(batch.rewards, dtype=np.float32))[:, :, None].expand(b, t, n)
        dones = torch.from_numpy(np.asarray(batch.dones, dtype=bool))[:, :, None].expand(b, t, n)
        targets = td_lambda_targets(rewards.transpose(0, 1), dones.transpose(0, 1), next_values.transpose(0, 1),
                                    self.config.gamma, self.config.td_lambda)
        return targets.transpose(0, 1).reshape(-1)

    # -- one update -------------------------------------------------------------------------------
    def update(self, batch: EpisodeBatch, eps: float, rng: np.random.Generator,
               imitate: bool = False) -> dict[str, float]:
        """Critic passes, then actor passes, on one batch of episodes; returns mean losses and diagnostics.

        ``imitate``: the actor passes clone the greedy teacher (`greedy_teacher_actions`, a lookahead
        actor only) instead of following the counterfactual advantage; the critic learns as always."""
        cfg = self.config
        if (imitate or cfg.imitation_coef) and not self.actor.spec.lookahead:
            raise ValueError('imitation of the greedy teacher needs a lookahead actor (ActorInputSpec.lookahead)')
        samples = self.flatten(batch)
        n = batch.n_samples
        critic_losses, critic_norms, target_means = [], [], []
        for _ in range(cfg.data_passes):
            targets = self.critic_targets(batch, samples)
            target_means.append(float(targets.mean()))
            for index in minibatches(n, cfg.batch_size, rng):
                q_taken = self._critic_q(self.critic, samples, index).gather(1, samples['actions'][index, None])[:, 0]
                loss = F.mse_loss(q_taken, targets[index])
                self.critic_optimizer.zero_grad()
                loss.backward()
                critic_norms.append(float(nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_norm_clip)))
                self.critic_optimizer.step()
                soft_update(self.target_critic, self.critic, cfg.tau)
                critic_losses.append(float(loss.detach()))

        q_all = no_grad_in_chunks(lambda index: self._critic_q(self.critic, samples, index), n)
        actor_losses, actor_norms, entropies, advantages, agreements = [], [], [], [], []
        optimizer = self.imitation_optimizer if imitate else self.actor_optimizer
        for _ in range(cfg.data_passes):
            for index in minibatches(n, cfg.batch_size, rng):
                features = samples['map_features'][index] if 'map_features' in samples else None
                logits = self.actor(*actor_inputs(self.actor.spec, samples['planes'][index], features))
                if imitate:
                    teacher = greedy_teacher_actions(samples['planes'][index], samples['masks'][index])
                    loss, info = imitation_loss(logits, samples['masks'][index], teacher)
                    agreements.append(info['imitation_agreement'])
                else:
                    loss, info = coma_actor_loss(logits, samples['masks'][index], samples['actions'][index],
                                                 q_all[index], eps, cfg.entropy_coef)
                    if cfg.imitation_coef:   # keeps fine-tuning near the teacher while the critic is rough
                        teacher = greedy_teacher_actions(samples['planes'][index], samples['masks'][index])
                        loss = loss + cfg.imitation_coef * imitation_loss(logits, samples['masks'][index], teacher)[0]
                optimizer.zero_grad()
                loss.backward()
                actor_norms.append(float(nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_norm_clip)))
                optimizer.step()
                actor_losses.append(float(loss.detach()))
                entropies.append(info['policy_entropy'])
                advantages.append(info['advantage_abs'])
        q_taken_all = q_all.gather(1, samples['actions'][:, None])[:, 0]
        returns = self.critic_targets(batch, samples)
        explained = 1.0 - float((returns - q_taken_all).var() / returns.var().clamp_min(1e-12))
        return {'critic_explained_variance': explained, 'critic_loss': float(np.mean(critic_losses)),
                'actor_loss': float(np.mean(actor_losses)),
                'mean_q': float(q_taken_all.mean()), 'td_target': float(np.mean(target_means)),
                'policy_entropy': float(np.mean(entropies)), 'advantage_abs': float(np.mean(advantages)),
                'critic_grad_norm': float(np.mean(critic_norms)), 'actor_grad_norm': float(np.mean(actor_norms)),
                **({'imitation_agreement': float(np.mean(agreements))} if imitate else {})}

    # -- checkpointing ------------------------------------------------------------------------------
    CHECKPOINT_PARTS = ('actor', 'critic', 'target_critic', 'actor_optimizer', 'critic_optimizer',
                        'imitation_optimizer')

    def state_dict(self) -> dict:
        return learner_state(self, self.CHECKPOINT_PARTS)

    def load_state_dict(self, state: dict) -> None:
        # checkpoints written before the warm start existed have no imitation optimizer
        load_learner_state(self, state, self.CHECKPOINT_PARTS, optional=('imitation_optimizer',))


def learner_state(learner, parts) -> dict:
    """The state dicts of a learner's networks and optimizers, by attribute name (a checkpoint's 'learner')."""
    return {name: getattr(learner, name).state_dict() for name in parts}


def load_learner_state(learner, state: dict, parts, optional=()) -> None:
    """`learner_state` back into the learner; a missing part raises KeyError unless it is ``optional``."""
    for name in parts:
        if name in state or name not in optional:
            getattr(learner, name).load_state_dict(state[name])
