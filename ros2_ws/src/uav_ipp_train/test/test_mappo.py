"""The MAPPO learner's pieces against their definitions, and the learner on small batches."""
import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import ActorArchitecture, ActorInputSpec, ActorNetwork, actor_inputs, bounded_policy
from uav_ipp_agent.features import ACTOR_PLANES, LOOKAHEAD_PLANES
from uav_ipp_train.learning.coma import EpisodeBatch
from uav_ipp_train.learning.critic import CriticArchitecture, CriticNetwork, value_critic
from uav_ipp_train.learning.mappo import MappoConfig, MappoLearner, clipped_surrogate, gae

GRID = (11, 11)
SMALL_ACTOR = ActorArchitecture(conv_channels=(4,), conv_strides=(2,), hidden=(8,))
SMALL_CRITIC = CriticArchitecture(conv_channels=(4,), conv_strides=(2,), hidden=(8,))


def batch_of(rng, b=4, t=5, n=2, rewards=None, actions=None):
    masks = np.ones((b, t, n, 6), bool)
    masks[..., 5] = rng.random((b, t, n)) > 0.5
    if actions is None:
        actions = np.where(masks, rng.random((b, t, n, 6)), -1).argmax(-1)
    dones = np.zeros((b, t), bool)
    dones[:, -1] = True
    planes = rng.random((b, t, n, len(ACTOR_PLANES), *GRID), dtype=np.float32)
    planes[..., LOOKAHEAD_PLANES, :, :] = rng.random((b, t, n, 6, 1, 1), dtype=np.float32)
    return EpisodeBatch(states=rng.random((b, t, 5, *GRID), dtype=np.float32), planes=planes, map_features=None,
                        masks=masks, actions=actions,
                        rewards=(rng.normal(size=(b, t)) if rewards is None else rewards).astype(np.float32),
                        dones=dones)


def make_learner(n_agents=2, lookahead=False, **config):
    torch.manual_seed(0)
    actor = ActorNetwork(ActorInputSpec(lookahead=lookahead), SMALL_ACTOR)
    return MappoLearner(actor, value_critic(n_agents, GRID, SMALL_CRITIC), MappoConfig(**config))


def test_gae_is_the_discounted_sum_of_td_errors_within_each_episode():
    rng = np.random.default_rng(0)
    b, t, n, gamma, lam = 3, 6, 2, 0.9, 0.8
    rewards, values = rng.normal(size=(b, t)), rng.normal(size=(b, t, n))
    dones = np.zeros((b, t), bool)
    dones[:, -1] = True
    dones[1, 2] = True                                   # two episodes in one row: no leak across the end
    advantages, returns = gae(torch.tensor(rewards), torch.tensor(values, dtype=torch.float32), torch.tensor(dones),
                              gamma, lam)
    for row in range(b):
        for step in range(t):
            expected, discount = 0.0, 1.0
            for k in range(step, t):
                following = 0.0 if dones[row, k] else values[row, k + 1]
                expected += discount * (rewards[row, k] + gamma * following - values[row, k])
                if dones[row, k]:
                    break
                discount *= gamma * lam
            np.testing.assert_allclose(advantages[row, step].numpy(), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(returns.numpy(), advantages.numpy() + values, rtol=1e-6, atol=1e-6)


def test_the_clipped_surrogate_stops_the_gradient_outside_the_trust_region():
    old = torch.log(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    log_pi = torch.log(torch.tensor([0.7, 0.55, 0.3, 0.45])).requires_grad_()
    advantages = torch.tensor([1.0, 1.0, -1.0, -1.0])
    loss, info = clipped_surrogate(log_pi, old, advantages, clip=0.2)
    loss.backward()
    # ratios 1.4 and 0.6 are past the clip in the direction their advantage pushes: no gradient
    assert log_pi.grad[0] == 0 and log_pi.grad[2] == 0
    np.testing.assert_allclose(log_pi.grad[[1, 3]].numpy(), [-1.1 / 4, 0.9 / 4], rtol=1e-5)
    assert info['clip_fraction'] == 0.5


def test_a_value_critic_reads_no_actions():
    torch.manual_seed(0)
    critic = value_critic(3, GRID, SMALL_CRITIC)
    states, planes = torch.rand(4, 5, *GRID), torch.rand(4, len(ACTOR_PLANES), *GRID)
    ids = torch.tensor([0, 1, 2, 0])
    assert critic(states, planes, ids, None).shape == (4, 1)
    with pytest.raises(ValueError, match='state-value critic'):
        MappoLearner(ActorNetwork(ActorInputSpec(), SMALL_ACTOR), CriticNetwork(3, 6, GRID, SMALL_CRITIC),
                     MappoConfig())


def test_updates_fit_the_returns_favour_the_rewarded_action_and_are_reproducible():
    rng = np.random.default_rng(1)
    batch = batch_of(rng, b=8, t=4)
    # the team is rewarded when agent 0 takes action 0: its probability must rise
    batch.rewards[:] = (batch.actions[:, :, 0] == 0).astype(np.float32)
    learner = make_learner(epochs=4, batch_size=16, actor_lr=3e-3, critic_lr=3e-3)
    planes = torch.from_numpy(batch.planes[:, :, 0].reshape(-1, len(ACTOR_PLANES), *GRID))
    masks = torch.from_numpy(batch.masks[:, :, 0].reshape(-1, 6))

    def p_action_0():
        with torch.no_grad():
            logits = learner.actor(*actor_inputs(learner.actor.spec, planes))
            return float(bounded_policy(logits, masks, 0.1)[:, 0].mean())

    before = p_action_0()
    stats = [learner.update(batch, 0.1, np.random.default_rng(seed)) for seed in range(12)]
    assert p_action_0() > before + 0.05
    assert stats[-1]['critic_loss'] < stats[0]['critic_loss']
    assert 0.0 <= stats[-1]['clip_fraction'] <= 1.0
    again = make_learner(epochs=4, batch_size=16, actor_lr=3e-3, critic_lr=3e-3)
    assert [again.update(batch, 0.1, np.random.default_rng(seed)) for seed in range(12)] == stats
    restored = make_learner(epochs=4, batch_size=16, actor_lr=3e-3, critic_lr=3e-3)
    restored.load_state_dict(learner.state_dict())
    for p, q in zip(restored.actor.parameters(), learner.actor.parameters()):
        assert torch.equal(p, q)


def test_imitation_updates_clone_the_teacher_and_need_a_lookahead_actor():
    rng = np.random.default_rng(2)
    batch = batch_of(rng)
    with pytest.raises(ValueError, match='lookahead actor'):
        make_learner().update(batch, 0.0, np.random.default_rng(0), imitate=True)
    learner = make_learner(lookahead=True, epochs=4, batch_size=16, imitation_lr=3e-3)
    first = learner.update(batch, 0.0, np.random.default_rng(1), imitate=True)
    for seed in range(2, 20):
        last = learner.update(batch, 0.0, np.random.default_rng(seed), imitate=True)
    assert last['imitation_agreement'] > 0.9 > first['imitation_agreement']
    assert 'clip_fraction' not in last and 'clip_fraction' in learner.update(batch, 0.0, np.random.default_rng(0))
