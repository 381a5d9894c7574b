"""Evaluation of team policies on fixed held-out missions: metric curves over the budget.

A *team policy* is any callable ``team_policy(missions: BatchedMissions) -> actions (E, N)``; it may
also have ``reset(missions, envs)``, called after missions start. `OnboardTeamPolicy` makes every
UAV decide exactly as its agent node does (`uav_ipp_agent.onboard.make_decider`): one decider per UAV
seeded from the mission seed, all UAVs deciding at once from what each knows (its own belief, the
teammates heard this step). So an evaluation here and a mission of the ROS graph with the same seed
fly the same paths (tests/test_graph_parity.py).

Held-out seeds are fixed (`held_out_seeds`), far from the seeds training draws, so every planner and
every trained policy meets the same 50 missions per scenario.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from uav_ipp_agent.actor import ActorPolicy, sample_actions
from uav_ipp_agent.features import MAP_CHANNELS
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.onboard import make_decider
from uav_ipp_agent.planners import AgentView

from .metrics import METRIC_NAMES
from .missions import BatchedMissions

HELD_OUT_SEED_BASE = 10_000_000
DEFAULT_SCENARIOS = ('strip', 'corner', 'middle_strip')
BASELINE_PLANNERS = ('random', 'lawnmower', 'greedy')
POLICIES = BASELINE_PLANNERS + ('coma',)

TeamPolicy = Callable[[BatchedMissions], np.ndarray]


def held_out_seeds(n_missions: int, base: int = HELD_OUT_SEED_BASE) -> list[int]:
    """The evaluation missions' seeds: base, base + 1, ..."""
    return [base + i for i in range(n_missions)]


def encoded_map_features(missions: BatchedMissions, policy: ActorPolicy, chunk: int = 16) -> np.ndarray:
    """``(E, N, *encoder output)`` features of every UAV's full-resolution map channels.

    The cost is one full-map pass per channel and UAV (`BatchedMissions.map_channels`) plus the encoder;
    ``chunk`` UAVs go through the encoder in one call."""
    e, n = missions.n_envs, missions.n_agents
    size = missions.config.grid_size
    pairs = [(env, agent) for env in range(e) for agent in range(n)]
    out = np.zeros((e * n, *policy.spec.encoder_output_shape), dtype=np.float32)
    buffer = np.empty((min(chunk, len(pairs)), len(MAP_CHANNELS), size, size), dtype=np.float32)
    for start in range(0, len(pairs), chunk):
        block = pairs[start:start + chunk]
        for k, (env, agent) in enumerate(block):
            buffer[k] = missions.map_channels(env, agent)
        out[start:start + len(block)] = policy.encode_maps(buffer[:len(block)])
    return out.reshape(e, n, *out.shape[1:])


def observe(missions: BatchedMissions, policy: ActorPolicy, chunk: int = 16):
    """What the actors see now: planes (E, N, 7, Bh, Bw), masks (E, N, A), encoder features or None.

    Training rollouts and evaluation both read the actors' inputs through this one function."""
    features = encoded_map_features(missions, policy, chunk) if policy.uses_map_channels else None
    return missions.actor_observations(), missions.action_masks(), features


class ActorTeamPolicy:
    """A trained actor as a team policy: ``team_policy(missions) -> actions (E, N)``.

    Every UAV of every mission decides from its own observation in one batched forward: the most
    probable allowed action (as the agent node flies it), or a sample when an ``rng`` is given.
    `last_probabilities` (E, N, A) holds the policy of the last call."""

    def __init__(self, policy: ActorPolicy, rng: np.random.Generator | None = None, eps: float = 0.0,
                 encode_chunk: int = 16):
        self.policy, self.rng, self.eps, self.encode_chunk = policy, rng, eps, encode_chunk
        self.last_probabilities: np.ndarray | None = None

    @classmethod
    def load(cls, policy_path, encoder_path=None, **kwargs) -> 'ActorTeamPolicy':
        return cls(ActorPolicy.load(policy_path, encoder_path), **kwargs)

    def __call__(self, missions: BatchedMissions) -> np.ndarray:
        planes, masks, features = observe(missions, self.policy, self.encode_chunk)
        e, n = masks.shape[:2]
        flat_features = None if features is None else features.reshape(e * n, *features.shape[2:])
        probabilities = self.policy.probabilities(planes.reshape(e * n, *planes.shape[2:]), masks.reshape(e * n, -1),
                                                  flat_features, self.eps)
        self.last_probabilities = probabilities.reshape(e, n, -1)
        if self.rng is None:
            return np.argmax(probabilities, axis=-1).astype(np.int64).reshape(e, n)
        return sample_actions(probabilities, self.rng).reshape(e, n)


class OnboardTeamPolicy:
    """Every UAV of every mission decides with the agent node's decider (a baseline or the actor).

    Baselines get one decider per UAV, seeded as the agent nodes seed theirs. The learned actor is
    stateless, so 'coma' loads it as the agent node does (`make_decider`) and decides for the whole
    batch with `ActorTeamPolicy`; `last_probabilities` (E, N, 6) holds its action probabilities (NaN
    for baselines)."""

    def __init__(self, name: str, config: MissionConfig, policy_path: str = '', encoder_path: str = ''):
        self.name = name
        self.config = config
        self.actor: ActorTeamPolicy | None = None
        if name == 'coma':
            self.actor = ActorTeamPolicy(make_decider('coma', config, 0, policy_path, encoder_path).policy)
        elif name not in BASELINE_PLANNERS:
            raise ValueError(f'unknown team policy {name!r}; known: {", ".join(POLICIES)}')
        self.deciders: dict[int, list] = {}
        self.last_probabilities: np.ndarray | None = None

    def reset(self, missions: BatchedMissions, envs) -> None:
        """Deciders for newly started missions, seeded by the mission seed as the agent nodes are."""
        if self.actor is not None:
            return
        for env in np.atleast_1d(envs):
            config = self.config.replace(seed=int(missions.seeds[env]))
            self.deciders[int(env)] = [make_decider(self.name, config, i) for i in range(missions.n_agents)]

    def __call__(self, missions: BatchedMissions) -> np.ndarray:
        if self.actor is not None:
            actions = self.actor(missions)
            self.last_probabilities = self.actor.last_probabilities
            return actions
        masks = missions.action_masks()
        actions = np.zeros((missions.n_envs, missions.n_agents), dtype=np.int64)
        for env in range(missions.n_envs):
            nodes, links = missions.nodes[env], missions.links[env]
            for i, decider in enumerate(self.deciders[env]):
                heard = np.flatnonzero(links[i])
                view = AgentView(agent_id=i, node=tuple(int(v) for v in nodes[i]),
                                 logodds=missions.agent_logodds(env, i), action_mask=masks[env, i],
                                 remaining_budget=int(missions.remaining[env, i]),
                                 teammate_nodes={int(j): tuple(int(v) for v in nodes[j]) for j in heard},
                                 step=int(missions.steps[env]))
                actions[env, i] = decider.act(view)
        self.last_probabilities = np.full((*actions.shape, masks.shape[-1]), np.nan)
        return actions


def make_team_policy(name: str, config: MissionConfig, policy_path: str = '', encoder_path: str = '') -> TeamPolicy:
    """A team policy by name: one of BASELINE_PLANNERS, or 'coma' with a policy artifact."""
    return OnboardTeamPolicy(name, config, policy_path, encoder_path)


@dataclass
class MissionCurves:
    """Per-mission metric curves: metrics[name] is (n_missions, budget + 1), step 0 = after the first
    measurement; rewards (n_missions, budget); paths (n_missions, budget + 1, N, 3) lattice nodes."""

    seeds: list[int]
    metrics: dict[str, np.ndarray]
    rewards: np.ndarray
    paths: np.ndarray
    final_logodds: list[np.ndarray] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)

    def final(self, name: str) -> np.ndarray:
        return self.metrics[name][:, -1]


def run_missions(config: MissionConfig, team_policy: TeamPolicy, seeds: Sequence[int], n_envs: int = 8,
                 keep_maps: int = 1, progress=None) -> MissionCurves:
    """Fly every mission of `seeds` with `team_policy`, n_envs at a time; record metric curves.

    keep_maps: how many missions (the first ones) keep their final global map and truth for plots.
    progress: optional callable(n_missions_done) for a progress bar."""
    seeds = list(seeds)
    n_steps = config.budget
    metrics = {name: np.zeros((len(seeds), n_steps + 1)) for name in METRIC_NAMES}
    rewards = np.zeros((len(seeds), n_steps), dtype=np.float32)
    paths = np.zeros((len(seeds), n_steps + 1, config.n_agents, 3), dtype=np.int64)
    final_maps, truths = [], []
    missions = BatchedMissions(config, n_envs=min(n_envs, len(seeds)))
    for start in range(0, len(seeds), missions.n_envs):
        chunk = seeds[start:start + missions.n_envs]
        envs = np.arange(len(chunk))
        # pad a short last chunk with repeats so the batch stays full; padded results are dropped
        batch_seeds = chunk + chunk[:1] * (missions.n_envs - len(chunk))
        missions.reset(batch_seeds)
        if hasattr(team_policy, 'reset'):
            team_policy.reset(missions, np.arange(missions.n_envs))
        rows = np.arange(start, start + len(chunk))
        _record(missions, metrics, paths, rows, envs, 0)
        for t in range(n_steps):
            result = missions.step(team_policy(missions))
            rewards[rows, t] = result.rewards[envs]
            _record(missions, metrics, paths, rows, envs, t + 1)
        for env, row in zip(envs, rows):
            if row < keep_maps:
                final_maps.append(missions.global_logodds(env).copy())
                truths.append(missions.truth[env].copy())
        if progress is not None:
            progress(len(chunk))
    return MissionCurves(seeds, metrics, rewards, paths, final_maps, truths)


def _record(missions, metrics, paths, rows, envs, t) -> None:
    for env, row in zip(envs, rows):
        for name, value in missions.metrics(env).items():
            metrics[name][row, t] = value
        paths[row, t] = missions.nodes[env]


def summary_rows(results: dict) -> list[dict]:
    """Mean and std of the final metrics per (scenario, policy): results[(scenario, policy)] = curves."""
    rows = []
    for (scenario, policy), curves in results.items():
        row = {'scenario': scenario, 'policy': policy, 'missions': len(curves.seeds)}
        for name in METRIC_NAMES:
            final = curves.final(name)
            row[f'{name}_mean'] = float(final.mean())
            row[f'{name}_std'] = float(final.std())
        row['return_mean'] = float(curves.rewards.sum(axis=1).mean())
        rows.append(row)
    return rows


PAIRED_METRICS = (('roi_entropy', 'min'), ('f1', 'max'))


def paired_comparisons(results: dict, baselines: Sequence[str] = BASELINE_PLANNERS,
                       metrics: Sequence[tuple[str, str]] = PAIRED_METRICS) -> list[dict]:
    """Every evaluated non-baseline policy against every baseline on the same missions (paired by seed).

    For each metric: the mean of (policy - baseline) over missions with a 95 % t interval, and the share of
    missions where the policy did better. The missions are shared, so a paired interval separates a real
    margin from the spread between terrains that the +- std of the summary table mixes in."""
    from scipy import stats

    rows = []
    for (scenario, policy), curves in results.items():
        if policy in baselines:
            continue
        for baseline in baselines:
            other = results.get((scenario, baseline))
            if other is None:
                continue
            if list(other.seeds) != list(curves.seeds):
                raise ValueError(f'{scenario}: {policy} and {baseline} flew different missions; cannot pair them')
            row = {'scenario': scenario, 'policy': policy, 'baseline': baseline, 'missions': len(curves.seeds)}
            for name, better in metrics:
                diff = curves.final(name) - other.final(name)
                half = (float(stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff)))
                        if len(diff) > 1 else float('nan'))
                row[f'{name}_diff'] = float(diff.mean())
                row[f'{name}_ci95'] = half
                row[f'{name}_win_share'] = float(np.mean(diff < 0 if better == 'min' else diff > 0))
            rows.append(row)
    return rows


def markdown_paired_table(rows: list[dict], metrics: Sequence[tuple[str, str]] = PAIRED_METRICS) -> str:
    """The paired comparisons as a markdown table: mean difference [95 % interval], share of missions won."""
    header = '| scenario | policy | vs | ' + ' | '.join(f'{n} diff [95 % CI], missions won' for n, _ in metrics) + ' |'
    lines = [header, '|' + '---|' * (3 + len(metrics))]
    for row in rows:
        cells = []
        for name, _ in metrics:
            d, h = row[f'{name}_diff'], row[f'{name}_ci95']
            cells.append(f'{d:+.4f} [{d - h:+.4f}, {d + h:+.4f}], {row[f"{name}_win_share"]:.0%}')
        lines.append(f"| {row['scenario']} | {row['policy']} | {row['baseline']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def markdown_table(rows: list[dict]) -> str:
    """The summary as a markdown table, mean +- std of each final metric."""
    header = '| scenario | policy | missions | ' + ' | '.join(METRIC_NAMES) + ' | return |'
    lines = [header, '|' + '---|' * (4 + len(METRIC_NAMES))]
    for row in rows:
        cells = [f"{row[f'{n}_mean']:.4f} +- {row[f'{n}_std']:.4f}" for n in METRIC_NAMES]
        lines.append(f"| {row['scenario']} | {row['policy']} | {row['missions']} | " + ' | '.join(cells)
                     + f" | {row['return_mean']:.3f} |")
    return '\n'.join(lines) + '\n'
