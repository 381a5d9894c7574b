"""Collect a map dataset for ADR encoder fitting from rollouts of the in-process environment.

Every mission flies one scenario variant (``strip``, ``corner``, ``middle_strip``, ``random_field``, each
optionally with secondary regions of interest) under one team policy (the baseline planners ``random`` /
``lawnmower`` / ``greedy``, mixed; any name ``evaluation.make_team_policy`` knows). At a few random steps a
random UAV's full-resolution map channels are stored: ``uav_ipp_agent.features.MAP_CHANNELS`` =
probability, weighted entropy, latest-measurement weighted entropy, footprints, ``(4, G, G)`` each, exactly
what an actor's ADR encoder receives (``BatchedMissions.map_channels``). Maps go into a memory-mapped
``MapDataset`` labelled by scenario variant (``strip``, ``strip+secondary``, ...), committed every few maps.

Seeding: mission ``i`` draws its variant and policy by cycling (``i % n_variants``, then
``(i // n_variants) % n_policies``, so the mix stays balanced), and its mission seed and sampled
``(step, agent)`` pairs from ``numpy.random.default_rng([seed, i])``. Its maps therefore do not depend on
``--n-envs`` (missions are batched per variant and policy), and the same arguments give the same dataset.

Example::

    collect_maps --out data/maps --missions 1500 --maps-per-mission 4 --seed 0
    collect_maps --out data/maps-heldout --missions 200 --seed 1 --secondary-regions 2
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from uav_ipp_agent.features import MAP_CHANNELS
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.team_policies import BASELINE_PLANNERS, make_team_policy
from uav_ipp_sim.terrain import GENERATED_SCENARIOS
from uav_ipp_sim.world import HELD_OUT_SEED_BASE
from uav_ipp_train.adr.map_dataset import SUPPORTED_DTYPES, MapDataset, collect_maps

SECONDARY_SUFFIX = '+secondary'


@dataclass(frozen=True)
class ScenarioVariant:
    """One terrain scenario of the mix: a scenario name and its number of secondary regions of interest."""

    name: str
    n_secondary: int = 0

    @property
    def label(self) -> str:
        """The dataset label: the scenario name, ``+secondary`` when it has secondary regions."""
        return self.name + (SECONDARY_SUFFIX if self.n_secondary else '')

    def config(self, base: MissionConfig) -> MissionConfig:
        return base.replace(scenario=dataclasses.replace(base.scenario, name=self.name,
                                                         n_secondary=self.n_secondary))


@dataclass(frozen=True)
class MissionPlan:
    """What mission ``index`` of a collection flies and where it samples map sets."""

    index: int
    variant: ScenarioVariant
    policy: str
    seed: int                                  # the mission seed (terrain, starts, sensor, comms)
    samples: tuple[tuple[int, int], ...]       # (step, agent) pairs, step 0 = after the first measurement


def scenario_variants(scenarios: Sequence[str], secondary_regions: int = 0) -> list[ScenarioVariant]:
    """Each scenario plain, plus (with ``secondary_regions`` > 0) the same with that many secondary regions."""
    variants = [ScenarioVariant(name) for name in scenarios]
    if secondary_regions > 0:
        variants += [ScenarioVariant(name, secondary_regions) for name in scenarios]
    return variants


def plan_missions(n_missions: int, variants: Sequence[ScenarioVariant], policies: Sequence[str],
                  maps_per_mission: int, budget: int, n_agents: int, seed: int) -> list[MissionPlan]:
    """The seeded plan of a whole collection (see module doc)."""
    n_states = (budget + 1) * n_agents
    if not 1 <= maps_per_mission <= n_states:
        raise ValueError(f'maps_per_mission must be in 1..{n_states} ((budget + 1) x n_agents distinct '
                         f'(step, agent) pairs), got {maps_per_mission}')
    if not variants or not policies:
        raise ValueError('need at least one scenario and one policy')
    plans = []
    for i in range(n_missions):
        rng = np.random.default_rng([seed, i])
        mission_seed = int(rng.integers(0, HELD_OUT_SEED_BASE))  # never one of evaluation's held-out seeds
        picks = np.sort(rng.choice(n_states, size=maps_per_mission, replace=False))
        samples = tuple((int(k // n_agents), int(k % n_agents)) for k in picks)
        plans.append(MissionPlan(i, variants[i % len(variants)],
                                 policies[(i // len(variants)) % len(policies)], mission_seed, samples))
    return plans


def rollout_map_source(base_config: MissionConfig, plans: Sequence[MissionPlan], *, n_envs: int = 4,
                       dtype: str = 'float16') -> Iterator[tuple[np.ndarray, str]]:
    """Fly ``plans`` and yield ``(maps (K, 4, G, G), label)`` per mission, for ``map_dataset.collect_maps``.

    Missions of one (variant, policy) are batched ``n_envs`` at a time; batches of the groups are taken in
    turn so the stream stays mixed. A short last batch is padded with repeats whose maps are dropped.
    """
    groups: dict[tuple[ScenarioVariant, str], list[MissionPlan]] = {}
    for plan in plans:
        groups.setdefault((plan.variant, plan.policy), []).append(plan)
    chunks = {key: [group[k:k + n_envs] for k in range(0, len(group), n_envs)] for key, group in groups.items()}
    envs_per_batch = min(n_envs, max(len(group) for group in groups.values())) if groups else 1
    missions_by_variant: dict[ScenarioVariant, BatchedMissions] = {}
    policies: dict[tuple[ScenarioVariant, str], object] = {}
    for round_index in range(max((len(c) for c in chunks.values()), default=0)):
        for key, group_chunks in chunks.items():
            if round_index >= len(group_chunks):
                continue
            variant, policy_name = key
            if variant not in missions_by_variant:
                missions_by_variant[variant] = BatchedMissions(variant.config(base_config), n_envs=envs_per_batch)
            if key not in policies:
                policies[key] = make_team_policy(policy_name, variant.config(base_config))
            yield from _fly_batch(missions_by_variant[variant], policies[key], group_chunks[round_index], dtype)


def _fly_batch(missions: BatchedMissions, team_policy, batch: Sequence[MissionPlan],
               dtype: str) -> Iterator[tuple[np.ndarray, str]]:
    padded = list(batch) + [batch[0]] * (missions.n_envs - len(batch))
    missions.reset([plan.seed for plan in padded])
    if hasattr(team_policy, 'reset'):
        team_policy.reset(missions, np.arange(missions.n_envs))
    sampled: list[list[np.ndarray]] = [[] for _ in batch]
    last_step = max(step for plan in batch for step, _ in plan.samples)
    for step in range(last_step + 1):
        if step > 0:
            missions.step(team_policy(missions))
        for env, plan in enumerate(batch):
            for sample_step, agent in plan.samples:
                if sample_step == step:
                    sampled[env].append(missions.map_channels(env, agent).astype(dtype))
    for plan, maps in zip(batch, sampled):
        yield np.stack(maps), plan.variant.label


def collect_env_maps(out: str | Path, base_config: MissionConfig, n_missions: int, *,
                     maps_per_mission: int = 4, scenarios: Sequence[str] = GENERATED_SCENARIOS,
                     secondary_regions: int = 0, policies: Sequence[str] = BASELINE_PLANNERS, seed: int = 0,
                     n_envs: int = 4, dtype: str = 'float16', chunk_size: int = 64, commit_every: int = 16,
                     progress: bool = True) -> MapDataset:
    """Collect ``n_missions * maps_per_mission`` map sets into the dataset at ``out`` (appends if it exists)."""
    if n_missions < 1:
        raise ValueError(f'n_missions must be >= 1, got {n_missions}')
    if n_envs < 1:
        raise ValueError(f'n_envs must be >= 1, got {n_envs}')
    if dtype not in SUPPORTED_DTYPES:
        raise ValueError(f'dtype must be one of {SUPPORTED_DTYPES}, got {dtype!r}')
    variants = scenario_variants(scenarios, secondary_regions)
    for variant in variants:  # fail before any rollout on a scenario the config cannot fly
        variant.config(base_config)
    for name in dict.fromkeys(policies):
        make_team_policy(name, base_config)
    plans = plan_missions(n_missions, variants, list(policies), maps_per_mission, base_config.budget,
                          base_config.n_agents, seed)
    info = {'source': 'env_rollouts', 'channels': list(MAP_CHANNELS), 'n_missions': n_missions,
            'maps_per_mission': maps_per_mission, 'scenario_variants': [dataclasses.asdict(v) for v in variants],
            'policies': list(policies), 'collector_seed': seed, 'mission_config': base_config.to_dict()}
    source = rollout_map_source(base_config, plans, n_envs=n_envs, dtype=dtype)
    return collect_maps(source, out, max_maps=n_missions * maps_per_mission, dtype=dtype, chunk_size=chunk_size,
                        seed=seed, commit_every=commit_every, progress=progress, info=info)
