"""The COMA learner's pieces against hand computations, brute force and finite differences.

Also the reference-code defects of design.md that live in the learner: a target critic that is never
updated or not used for the targets, and TD(lambda) targets with wrong episode boundaries (first
transition of later episodes given target 0, a truncated Monte-Carlo tail, bootstrapping across
episodes). The reward-timing defect is covered by
test_env.py::test_reward_is_paper_eq1_from_measurements_after_the_actions, the evaluation-reward defect
by test_training.py::test_evaluation_reports_the_real_reward.
"""
import copy

import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import (
    BASE_PLANES,
    ActorArchitecture,
    ActorInputSpec,
    ActorNetwork,
    actor_inputs,
    bounded_policy,
    policy_entropy,
    sample_actions,
)
from uav_ipp_agent.features import ACTOR_PLANES, LOOKAHEAD_PLANES
from uav_ipp_train.learning.coma import (
    ComaConfig,
    ComaLearner,
    EpisodeBatch,
    coma_actor_loss,
    counterfactual_advantage,
    soft_update,
    td_lambda_targets,
)
from uav_ipp_train.learning.critic import CriticArchitecture, CriticNetwork

P = len(ACTOR_PLANES)  # actor planes per UAV

GRID = (11, 11)
SMALL_ACTOR = ActorArchitecture(conv_channels=(4,), conv_strides=(2,), hidden=(8,))
SMALL_CRITIC = CriticArchitecture(conv_channels=(4,), conv_strides=(2,), hidden=(8,))


# ---- TD(lambda) ---------------------------------------------------------------------------------

def brute_force_lambda_return(rewards, dones, values, gamma, lam):
    """Forward view, per episode: (1 - lam) sum_n lam^(n-1) G^(n) + lam^(L-1) G^MC, with
    G^(n)_t = sum_{k<n} gamma^k r_{t+k} + gamma^n v_{t+n}; `values[t]` is the value of step t."""
    n = len(rewards)
    targets = np.zeros(n)
    ends = [t for t in range(n) if dones[t]]
    for t in range(n):
        end = next(e for e in ends if e >= t)
        length = end - t + 1                      # steps left in this episode, t included
        mc = sum(gamma ** k * rewards[t + k] for k in range(length))
        total = lam ** (length - 1) * mc
        for steps in range(1, length):
            n_step = sum(gamma ** k * rewards[t + k] for k in range(steps)) + gamma ** steps * values[t + steps]
            total += (1 - lam) * lam ** (steps - 1) * n_step
        targets[t] = total
    return targets


def test_td_lambda_matches_brute_force_over_episode_boundaries():
    rng = np.random.default_rng(0)
    lengths = [5, 1, 7, 3]                        # four episodes back to back in one sequence
    dones = np.concatenate([[False] * (k - 1) + [True] for k in lengths])
    rewards = rng.normal(size=dones.size)
    values = rng.normal(size=dones.size) * 10     # large values: any leak across an episode end shows
    next_values = np.append(values[1:], 123.0)    # v of the step after t (the last entry is never used)
    gamma, lam = 0.99, 0.8
    expected = brute_force_lambda_return(rewards, dones, values, gamma, lam)
    got = td_lambda_targets(torch.tensor(rewards, dtype=torch.float64)[:, None], torch.tensor(dones)[:, None],
                            torch.tensor(next_values, dtype=torch.float64)[:, None], gamma, lam)[:, 0]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-5)
    starts = np.flatnonzero(np.concatenate([[True], dones[:-1]]))
    assert np.all(np.abs(got.numpy()[starts]) > 1e-3)              # later episodes' first targets are real
    np.testing.assert_allclose(got.numpy()[dones], rewards[dones], rtol=1e-6)  # ends: reward only, no bootstrap


def test_td_lambda_with_lambda_one_is_the_full_monte_carlo_return():
    rewards = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    dones = torch.tensor([[False], [False], [False], [True]])
    got = td_lambda_targets(rewards, dones, torch.full((4, 1), 99.0), 0.5, 1.0)[:, 0]
    np.testing.assert_allclose(got.numpy(),
                               [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4, 4])


def test_td_lambda_bootstraps_an_unfinished_tail():
    rewards = torch.tensor([[1.0], [1.0]])
    dones = torch.tensor([[False], [False]])
    got = td_lambda_targets(rewards, dones, torch.tensor([[5.0], [10.0]]), 1.0, 0.5)[:, 0]
    # G_1 = r_1 + v_2 = 11; G_0 = r_0 + 0.5 v_1 + 0.5 G_1 = 1 + 2.5 + 5.5
    np.testing.assert_allclose(got.numpy(), [9.0, 11.0])


# ---- the policy and the actor loss -------------------------------------------------------------------

def test_bounded_policy_is_masked_renormalised_and_mixed():
    logits = torch.tensor([[0.0, 1.0, 2.0, 3.0], [5.0, 5.0, 5.0, 5.0]])
    masks = torch.tensor([[True, False, True, True], [False, False, False, False]])
    probs = bounded_policy(logits, masks, eps=0.2)
    softmax = torch.softmax(torch.tensor([0.0, 2.0, 3.0]), 0)
    np.testing.assert_allclose(probs[0, [0, 2, 3]].numpy(), (0.8 * softmax + 0.2 / 3).numpy(), rtol=1e-6)
    assert probs[0, 1] == 0
    np.testing.assert_allclose(probs[1].numpy(), [0.25] * 4, rtol=1e-6)  # nothing allowed: uniform, not NaN
    assert torch.allclose(probs.sum(1), torch.ones(2))


def test_counterfactual_baseline_ignores_masked_actions():
    q = torch.tensor([[1.0, 1000.0, 3.0]])
    probs = bounded_policy(torch.zeros(1, 3), torch.tensor([[True, False, True]]), eps=0.0)
    advantage = counterfactual_advantage(q, probs, torch.tensor([2]))
    assert advantage.item() == pytest.approx(3.0 - (0.5 * 1 + 0.5 * 3))


def test_actor_loss_gradient_matches_the_hand_computed_policy_gradient():
    """d/dz_k of -mean(A log pi_u) with pi = (1-eps) softmax_masked(z) + eps/|V|:
    -A/B * (1-eps) sigma_u (delta_uk - sigma_k) / pi_u on allowed k, 0 on masked k."""
    rng = np.random.default_rng(1)
    b, a, eps = 3, 5, 0.3
    z = rng.normal(size=(b, a))
    masks = np.array([[1, 1, 0, 1, 1], [1, 0, 1, 0, 1], [0, 1, 1, 1, 1]], dtype=bool)
    actions = np.array([3, 2, 1])
    q = rng.normal(size=(b, a))
    logits = torch.tensor(z, requires_grad=True)
    loss, _ = coma_actor_loss(logits, torch.tensor(masks), torch.tensor(actions), torch.tensor(q), eps)
    loss.backward()

    expected, expected_loss = np.zeros((b, a)), 0.0
    for i in range(b):
        valid = masks[i]
        sigma = np.where(valid, np.exp(z[i] - z[i][valid].max()), 0.0)
        sigma /= sigma.sum()
        pi = (1 - eps) * sigma + eps * valid / valid.sum()
        advantage = q[i, actions[i]] - (pi * q[i]).sum()
        u = actions[i]
        for k in range(a):
            if valid[k]:
                expected[i, k] = -advantage / b * (1 - eps) * sigma[u] * ((k == u) - sigma[k]) / pi[u]
        expected_loss -= advantage * np.log(pi[u]) / b
    assert loss.item() == pytest.approx(expected_loss, rel=1e-12)
    np.testing.assert_allclose(logits.grad.numpy(), expected, rtol=1e-9, atol=1e-12)


def test_actor_loss_gradient_matches_finite_differences_through_the_network():
    """Policy-gradient surrogate of a tiny actor network in float64: autograd vs central differences
    (the advantage is a constant of the surrogate, as in Eq. 7)."""
    torch.manual_seed(0)
    spec = ActorInputSpec()
    net = ActorNetwork(spec, SMALL_ACTOR).double()
    planes = torch.rand(6, BASE_PLANES, *GRID, dtype=torch.float64)  # what the conv trunk of a 'none' actor reads
    masks = torch.rand(6, 6) > 0.3
    masks[:, 0] = True
    actions = torch.tensor([0, 0, 0, 0, 0, 0])
    q = torch.randn(6, 6, dtype=torch.float64)
    eps = 0.1
    with torch.no_grad():
        advantage = counterfactual_advantage(q, bounded_policy(net(planes), masks, eps), actions)

    def surrogate():
        probs = bounded_policy(net(planes), masks, eps)
        return -(advantage * torch.log(probs.gather(1, actions[:, None])[:, 0])).mean()

    loss, _ = coma_actor_loss(net(planes), masks, actions, q, eps)
    assert loss.item() == pytest.approx(surrogate().item(), rel=1e-12)
    net.zero_grad()
    loss.backward()
    weight = net.head[-1].weight
    analytic = weight.grad.clone()
    numeric = torch.zeros_like(weight)
    h = 1e-6
    with torch.no_grad():
        for idx in np.ndindex(*weight.shape):
            weight[idx] += h
            up = surrogate().item()
            weight[idx] -= 2 * h
            down = surrogate().item()
            weight[idx] += h
            numeric[idx] = (up - down) / (2 * h)
    np.testing.assert_allclose(analytic.numpy(), numeric.numpy(), rtol=1e-5, atol=1e-9)


def test_policy_entropy_and_sampling():
    probs = torch.tensor([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(policy_entropy(probs).numpy(), [np.log(2), 0.0], atol=1e-6)
    draws = sample_actions(np.tile([[0.2, 0.0, 0.8]], (4000, 1)), np.random.default_rng(0))
    assert set(np.unique(draws)) == {0, 2}
    assert abs((draws == 2).mean() - 0.8) < 0.03
    again = sample_actions(np.tile([[0.2, 0.0, 0.8]], (4000, 1)), np.random.default_rng(0))
    np.testing.assert_array_equal(draws, again)


# ---- critic and target critic -----------------------------------------------------------------------

def test_critic_gives_every_own_action_in_one_pass_independent_of_its_own_taken_action():
    torch.manual_seed(0)
    critic = CriticNetwork(n_agents=3, n_actions=6, grid_shape=GRID, architecture=SMALL_CRITIC)
    state, planes = torch.rand(1, 5, *GRID).expand(2, -1, -1, -1), torch.rand(1, P, *GRID).expand(2, -1, -1, -1)
    ids = torch.tensor([1, 1])
    joint = torch.tensor([[2, 0, 4], [2, 5, 4]])           # differ only in agent 1's own action
    q = critic(state, planes, ids, joint)
    assert q.shape == (2, 6)
    torch.testing.assert_close(q[0], q[1])
    other = critic(state, planes, ids, torch.tensor([[3, 0, 4], [2, 5, 1]]))  # a teammate's action changed
    assert not torch.allclose(other[0], q[0]) and not torch.allclose(other[1], q[1])


def test_soft_update_moves_target_weights_by_tau():
    torch.manual_seed(0)
    online = CriticNetwork(2, 6, GRID, SMALL_CRITIC)
    target = CriticNetwork(2, 6, GRID, SMALL_CRITIC)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    soft_update(target, online, 0.01)
    for name, value in target.state_dict().items():
        expected = 0.99 * before[name] + 0.01 * online.state_dict()[name]
        torch.testing.assert_close(value, expected, rtol=1e-6, atol=1e-7)


def tiny_batch(rng, b=2, t=4, n=2, a=6):
    masks = rng.random((b, t, n, a)) > 0.2
    masks[..., 0] = True
    actions = np.where(masks, rng.random((b, t, n, a)), -1).argmax(-1)
    dones = np.zeros((b, t), bool)
    dones[:, -1] = True
    return EpisodeBatch(states=rng.random((b, t, 5, *GRID), dtype=np.float32),
                        planes=rng.random((b, t, n, P, *GRID), dtype=np.float32), map_features=None,
                        masks=masks, actions=actions, rewards=rng.normal(size=(b, t)).astype(np.float32), dones=dones)


def make_learner(n_agents=2, **coma):
    torch.manual_seed(0)
    actor = ActorNetwork(ActorInputSpec(), SMALL_ACTOR)
    critic = CriticNetwork(n_agents, 6, GRID, SMALL_CRITIC)
    return ComaLearner(actor, critic, ComaConfig(**coma))


def test_targets_come_from_the_target_critic_and_it_is_updated():
    """Defect: a stale target critic (never updated) or the online critic used for the targets."""
    rng = np.random.default_rng(0)
    batch = tiny_batch(rng)
    learner = make_learner(tau=0.1, data_passes=1, batch_size=10_000)
    targets = learner.critic_targets(batch)
    with torch.no_grad():                                   # perturbing the online critic changes nothing
        for p in learner.critic.parameters():
            p.add_(1.0)
    torch.testing.assert_close(learner.critic_targets(batch), targets)
    with torch.no_grad():                                   # perturbing the target critic does
        learner.target_critic.head[-1].bias.add_(1.0)
    assert not torch.allclose(learner.critic_targets(batch), targets)

    learner = make_learner(tau=0.1, data_passes=1, batch_size=10_000)  # one critic step per update
    target_before = copy.deepcopy(learner.target_critic.state_dict())
    learner.update(batch, eps=0.1, rng=np.random.default_rng(0))
    online_after = learner.critic.state_dict()
    for name, value in learner.target_critic.state_dict().items():
        torch.testing.assert_close(value, 0.9 * target_before[name] + 0.1 * online_after[name], rtol=1e-5, atol=1e-6)
        assert not torch.equal(value, target_before[name])


def test_whole_batch_passes_in_chunks_equal_one_pass_and_keep_no_graph():
    """The targets and advantages' critic passes run in chunks to bound their memory: same values, no autograd."""
    from uav_ipp_train.learning import coma
    rng = np.random.default_rng(3)
    batch = tiny_batch(rng, b=3, t=5, n=2)                  # 30 agent-samples
    learner = make_learner()
    samples = learner.flatten(batch)
    one_pass = learner._critic_q(learner.critic, samples)
    for chunk in (1, 7, 30, 1000):
        chunked = coma.no_grad_in_chunks(lambda index: learner._critic_q(learner.critic, samples, index), 30, chunk)
        assert chunked.shape == one_pass.shape and not chunked.requires_grad
        torch.testing.assert_close(chunked, one_pass.detach(), rtol=1e-6, atol=1e-7)


def test_batched_critic_targets_match_per_sample_computation():
    """One batched target pass equals, per agent and episode, the recursion on single-sample Q values."""
    rng = np.random.default_rng(3)
    batch = tiny_batch(rng, b=3, t=5, n=2)
    learner = make_learner(gamma=0.9, td_lambda=0.7)
    got = learner.critic_targets(batch).view(3, 5, 2)
    for b in range(3):
        for i in range(2):
            q = []
            for t in range(5):
                with torch.no_grad():
                    out = learner.target_critic(torch.from_numpy(batch.states[b, t][None]),
                                                torch.from_numpy(batch.planes[b, t, i][None]), torch.tensor([i]),
                                                torch.from_numpy(batch.actions[b, t][None]))
                q.append(out[0, batch.actions[b, t, i]].item())
            values = np.array(q)
            expected = brute_force_lambda_return(batch.rewards[b], batch.dones[b], values, 0.9, 0.7)
            np.testing.assert_allclose(got[b, :, i].numpy(), expected, rtol=1e-5, atol=1e-5)


def test_update_lowers_the_critic_loss_and_is_reproducible():
    rng = np.random.default_rng(0)
    batch = tiny_batch(rng, b=4, t=6)
    first = make_learner(data_passes=3, batch_size=16, critic_lr=3e-3)
    stats = [first.update(batch, 0.2, np.random.default_rng(5)) for _ in range(15)]
    assert stats[-1]['critic_loss'] < stats[0]['critic_loss']
    second = make_learner(data_passes=3, batch_size=16, critic_lr=3e-3)
    again = [second.update(batch, 0.2, np.random.default_rng(5)) for _ in range(15)]
    assert again == stats
    for p, q in zip(first.actor.parameters(), second.actor.parameters()):
        assert torch.equal(p, q)


def test_incomplete_episodes_are_refused():
    batch = tiny_batch(np.random.default_rng(0))
    batch.dones[:, -1] = False
    with pytest.raises(ValueError, match='complete episodes'):
        make_learner().critic_targets(batch)


# ---- egocentric view of the actor and critic -----------------------------------------------------------

def test_egocentric_window_recentres_the_world_maps_on_each_uav():
    from uav_ipp_agent.actor import egocentric_window, grid_position
    from uav_ipp_agent.mission import load_mission
    from uav_ipp_sim.batched_world import BatchedMissions

    missions = BatchedMissions(load_mission(), 2)
    missions.reset([1, 2])
    planes = torch.from_numpy(missions.actor_observations().reshape(-1, P, *GRID))
    row, col = grid_position(planes[:, 2])
    nodes = missions.nodes.reshape(-1, 3)
    np.testing.assert_array_equal(row.numpy(), nodes[:, 1])      # planning-grid row = lattice y index
    np.testing.assert_array_equal(col.numpy(), nodes[:, 0])
    window = egocentric_window(planes[:, 3:7], row, col)
    for k in range(len(nodes)):
        for dr in range(-5, 6):
            for dc in range(-5, 6):
                r, c = int(row[k]) + dr, int(col[k]) + dc
                expected = planes[k, 3:7, r, c] if 0 <= r < 11 and 0 <= c < 11 else torch.zeros(4)
                torch.testing.assert_close(window[k, :, 5 + dr, 5 + dc], expected)


# ---- gradient clipping and the entropy bonus ----------------------------------------------------------

def flat_parameters(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()]).clone()


def test_update_clips_the_critic_and_actor_gradient_norms():
    """Defect: clip_grad_norm_ dropped (or given no real limit) for the critic or the actor. With plain SGD
    (no momentum) and one step each, the parameters move by exactly lr * min(raw norm, grad_norm_clip)."""
    rng = np.random.default_rng(0)
    batch = tiny_batch(rng)
    batch.rewards = batch.rewards * 1e4                      # huge TD errors: raw critic gradients far above the limit
    clip, lr = 1.0, 1e-2
    learner = make_learner(optimizer='sgd', momentum=0.0, actor_lr=lr, critic_lr=lr, grad_norm_clip=clip,
                           data_passes=1, batch_size=10_000)  # one critic step, one actor step
    with torch.no_grad():                                   # Q spread of thousands: huge actor gradients too
        learner.critic.head[-1].weight.mul_(1e4)
    critic_before, actor_before = flat_parameters(learner.critic), flat_parameters(learner.actor)
    stats = learner.update(batch, eps=0.1, rng=np.random.default_rng(0))
    assert stats['critic_grad_norm'] > 10 * clip and stats['actor_grad_norm'] > 10 * clip  # raw norms (pre-clip)
    critic_step = float((flat_parameters(learner.critic) - critic_before).norm())
    actor_step = float((flat_parameters(learner.actor) - actor_before).norm())
    assert critic_step == pytest.approx(lr * clip, rel=1e-3)
    assert actor_step == pytest.approx(lr * clip, rel=1e-3)


def test_entropy_bonus_is_subtracted_from_the_actor_loss():
    """Defect: the entropy regulariser added with the wrong sign (a penalty instead of a bonus). With the same
    Q for every action the advantage is 0, so the loss is -entropy_coef * mean entropy and a gradient step on
    the logits raises the entropy."""
    torch.manual_seed(0)
    logits = (torch.randn(8, 6) * 2).requires_grad_(True)
    masks = torch.rand(8, 6) > 0.3
    masks[:, 0] = True
    actions = torch.zeros(8, dtype=torch.long)
    q = torch.full((8, 6), 3.0)
    loss, info = coma_actor_loss(logits, masks, actions, q, eps=0.1, entropy_coef=0.5)
    entropy = policy_entropy(bounded_policy(logits, masks, 0.1))
    assert info['advantage_abs'] < 1e-5
    assert loss.item() == pytest.approx(-0.5 * entropy.mean().item(), rel=1e-5)
    loss.backward()
    with torch.no_grad():
        stepped = policy_entropy(bounded_policy(logits - 2.0 * logits.grad, masks, 0.1))
    assert stepped.mean() > entropy.mean() + 1e-3


def test_update_with_an_entropy_bonus_and_a_flat_critic_raises_the_policy_entropy():
    """Defect: the learner's actor step lowers the entropy under a positive entropy_coef (sign flipped in the loss
    or in what the learner passes). A frozen critic with the same Q for every action makes the bonus the only
    force on the actor."""
    rng = np.random.default_rng(2)
    batch = tiny_batch(rng)
    learner = make_learner(optimizer='sgd', momentum=0.0, actor_lr=0.5, critic_lr=0.0, entropy_coef=0.1,
                           data_passes=1, batch_size=10_000)
    with torch.no_grad():
        learner.critic.head[-1].weight.zero_()
        learner.critic.head[-1].bias.fill_(2.0)
        learner.actor.head[-1].bias.copy_(torch.tensor([3.0, 0.0, -1.0, 0.0, 1.0, -2.0]))  # a peaked start
    samples = learner.flatten(batch)

    def mean_entropy():
        with torch.no_grad():
            logits = learner.actor(*actor_inputs(learner.actor.spec, samples['planes']))
            return float(policy_entropy(bounded_policy(logits, samples['masks'], 0.1)).mean())

    before = mean_entropy()
    stats = learner.update(batch, eps=0.1, rng=np.random.default_rng(0))
    assert stats['advantage_abs'] < 1e-5
    assert mean_entropy() > before + 1e-3


# ---- behaviour-cloning warm start from greedy_weighted --------------------------------------------------------

def test_the_greedy_teacher_is_the_greedy_weighted_planner_read_off_the_actor_planes():
    from uav_ipp_agent.mission import load_mission
    from uav_ipp_sim.batched_world import BatchedMissions
    from uav_ipp_sim.team_policies import make_team_policy
    from uav_ipp_train.learning.coma import greedy_teacher_actions

    config = load_mission()
    missions = BatchedMissions(config, 3)
    missions.reset([11, 12, 13])
    planner = make_team_policy('greedy_weighted', config)
    planner.reset(missions, np.arange(3))
    for _ in range(4):
        planes = torch.from_numpy(missions.actor_observations().reshape(-1, P, *GRID))
        masks = torch.from_numpy(missions.action_masks().reshape(-1, 6))
        actions = planner(missions)
        np.testing.assert_array_equal(greedy_teacher_actions(planes, masks).numpy(), actions.ravel())
        missions.step(actions)


def test_imitation_updates_clone_the_teacher_and_need_a_lookahead_actor():
    rng = np.random.default_rng(0)
    batch = tiny_batch(rng, b=4, t=4)
    batch.planes[..., LOOKAHEAD_PLANES, :, :] = rng.random((4, 4, 2, 6, 1, 1), dtype=np.float32)
    with pytest.raises(ValueError, match='lookahead actor'):
        make_learner().update(batch, 0.0, np.random.default_rng(0), imitate=True)
    torch.manual_seed(0)
    learner = ComaLearner(ActorNetwork(ActorInputSpec(lookahead=True), SMALL_ACTOR),
                          CriticNetwork(2, 6, GRID, SMALL_CRITIC), ComaConfig(batch_size=16, data_passes=4))
    first = learner.update(batch, 0.0, np.random.default_rng(1), imitate=True)
    for seed in range(2, 30):
        last = learner.update(batch, 0.0, np.random.default_rng(seed), imitate=True)
    assert last['actor_loss'] < 0.5 * first['actor_loss']
    assert last['imitation_agreement'] > 0.9 > first['imitation_agreement']
    assert 'imitation_agreement' not in learner.update(batch, 0.0, np.random.default_rng(0))
