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

Interrupted and appended collections: each collection is recorded in the dataset (`collect_env_maps`). One
left incomplete by a crash is completed by the same arguments (``--append``): only the missions not stored
yet are flown, and the dataset ends bit for bit as an uninterrupted run leaves it. Appending to a complete
dataset with the same seed and mix continues its mission indices, so no mission is stored twice; any other
call on an interrupted collection is refused, naming what differs.

Example::

    collect_maps --out data/maps --missions 1500 --maps-per-mission 4 --seed 0
    collect_maps --out data/maps-heldout --missions 200 --seed 1 --secondary-regions 2
    collect_maps --out data/maps --missions 1500 --maps-per-mission 4 --seed 0 --append   # after a crash
"""

from __future__ import annotations

import dataclasses
import json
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
from uav_ipp_train.adr.map_dataset import METADATA_FILE, SUPPORTED_DTYPES, MapDataset, collect_maps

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
                       dtype: str = 'float16', skip: int = 0) -> Iterator[tuple[np.ndarray, str]]:
    """Fly ``plans`` and yield ``(maps (K, 4, G, G), label)`` per mission, for ``map_dataset.collect_maps``.

    Missions of one (variant, policy) are batched ``n_envs`` at a time; batches of the groups are taken in
    turn so the stream stays mixed. A short last batch is padded with repeats whose maps are dropped.
    ``skip``: the stream's first ``skip`` maps are not yielded (a resumed collection stored them already);
    batches wholly among them are not flown. A batch flies the same wherever it comes in the stream, so the
    rest of the stream is what an uninterrupted one yields.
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
            batch = group_chunks[round_index]
            n_maps = sum(len(plan.samples) for plan in batch)
            if skip >= n_maps:
                skip -= n_maps
                continue
            if variant not in missions_by_variant:
                missions_by_variant[variant] = BatchedMissions(variant.config(base_config), n_envs=envs_per_batch)
            if key not in policies:
                policies[key] = make_team_policy(policy_name, variant.config(base_config))
            for maps, label in _fly_batch(missions_by_variant[variant], policies[key], batch, dtype):
                dropped = min(skip, len(maps))
                skip -= dropped
                if dropped < len(maps):
                    yield maps[dropped:], label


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


# What identifies a collection's missions (its record's fields besides where it starts and how many it holds),
# with the options that set them, for error messages.
IDENTITY = {'collector_seed': '--seed', 'maps_per_mission': '--maps-per-mission',
            'scenario_variants': '--scenarios / --secondary-regions', 'policies': '--policies',
            'mission_config': 'the mission config (--config, --cluster-radius)'}


def dataset_collections(metadata: dict) -> list[dict]:
    """The collections a dataset's maps came from, in storage order (``info['collections']``, see
    `collect_env_maps`); a dataset written before those records were kept: one, from its info."""
    info = metadata.get('info') or {}
    if 'collections' in info:
        return [dict(record) for record in info['collections']]
    if info.get('source') == 'env_rollouts' and 'n_missions' in info:
        return [{'first_map': 0, 'first_mission': 0, 'n_missions': info['n_missions'], 'n_envs': None,
                 **{key: info.get(key) for key in IDENTITY}}]
    return []


def _collection_end(record: dict) -> int:
    return record['first_map'] + record['n_missions'] * record['maps_per_mission']


def _differences(recorded: dict, asked: dict) -> str:
    names = {**IDENTITY, 'n_missions': '--missions', 'first_map': 'maps stored before it',
             'first_mission': 'first mission'}
    return '; '.join(f'{names[key]}: {asked[key]} asked, {recorded.get(key)} recorded'
                     if key not in ('mission_config', 'scenario_variants') else f'{names[key]} differs'
                     for key in asked if recorded.get(key) != asked[key])


def collect_env_maps(out: str | Path, base_config: MissionConfig, n_missions: int, *,
                     maps_per_mission: int = 4, scenarios: Sequence[str] = GENERATED_SCENARIOS,
                     secondary_regions: int = 0, policies: Sequence[str] = BASELINE_PLANNERS, seed: int = 0,
                     n_envs: int = 4, dtype: str = 'float16', chunk_size: int = 64, commit_every: int = 16,
                     progress: bool = True, existing: str = 'append') -> MapDataset:
    """Collect ``n_missions * maps_per_mission`` map sets into the dataset at ``out``.

    Every collection is recorded in the dataset's ``info['collections']`` (committed with its first maps):
    ``first_map`` (maps stored before it), ``first_mission`` (the index of its first mission in the seeded
    plan), ``n_missions``, ``n_envs`` and its identity (seed, maps per mission, scenario variants, policies,
    mission config). When a dataset exists at ``out``:

    * its last collection was interrupted (fewer maps stored than it records): the call must ask for that
      collection (same identity and ``n_missions``, else ValueError naming what differs) and completes it,
      flying only the missions not stored yet, in the recorded ``n_envs`` batches: the dataset ends exactly as
      an uninterrupted collection leaves it;
    * ``existing='append'``: a new collection is appended; with the identity of earlier ones it continues
      their mission indices (mission ``i`` seeded as in one uninterrupted collection), so no mission is
      flown twice;
    * ``existing='resume'``: the dataset must hold this very collection alone (returned as it is when
      complete); anything else is a ValueError.
    """
    if n_missions < 1:
        raise ValueError(f'n_missions must be >= 1, got {n_missions}')
    if n_envs < 1:
        raise ValueError(f'n_envs must be >= 1, got {n_envs}')
    if chunk_size < 1 or commit_every < 1:
        raise ValueError(f'chunk_size and commit_every must be >= 1, got {chunk_size} and {commit_every}')
    if dtype not in SUPPORTED_DTYPES:
        raise ValueError(f'dtype must be one of {SUPPORTED_DTYPES}, got {dtype!r}')
    if existing not in ('append', 'resume'):
        raise ValueError(f"existing must be 'append' or 'resume', got {existing!r}")
    variants = scenario_variants(scenarios, secondary_regions)
    for variant in variants:  # fail before any rollout on a scenario the config cannot fly
        variant.config(base_config)
    for name in dict.fromkeys(policies):
        make_team_policy(name, base_config)
    plan_missions(1, variants, list(policies), maps_per_mission, base_config.budget, base_config.n_agents, seed)
    identity = json.loads(json.dumps({
        'collector_seed': seed, 'maps_per_mission': maps_per_mission,
        'scenario_variants': [dataclasses.asdict(v) for v in variants], 'policies': list(policies),
        'mission_config': base_config.to_dict()}))
    out = Path(out)
    info = skip = None
    if not (out / METADATA_FILE).exists():
        record = {'first_map': 0, 'first_mission': 0, 'n_missions': n_missions, 'n_envs': n_envs, **identity}
        info = {'source': 'env_rollouts', 'channels': list(MAP_CHANNELS), 'n_missions': n_missions,
                'maps_per_mission': maps_per_mission, 'scenario_variants': identity['scenario_variants'],
                'policies': list(policies), 'collector_seed': seed, 'mission_config': identity['mission_config'],
                'n_envs': n_envs, 'collections': [record]}
        skip = 0
    else:
        dataset = MapDataset.open(out)
        metadata = dataset.metadata
        if metadata['dtype'] != dtype:
            raise ValueError(f"the dataset at {out} stores {metadata['dtype']} maps, not {dtype} (--dtype)")
        collections, count = dataset_collections(metadata), len(dataset)
        asked = {**identity, 'n_missions': n_missions}
        if existing == 'resume':
            expected = {'first_map': 0, 'first_mission': 0, **asked}
            if len(collections) != 1 or count > _collection_end(collections[0]) or any(
                    collections[0].get(key) != value for key, value in expected.items()):
                detail = (_differences(collections[0], expected) if len(collections) == 1 else
                          f'it holds {len(collections)} collections')
                raise ValueError(f'{out} holds another map collection than this one ({detail or f"{count} map sets"});'
                                 ' remove it or collect elsewhere')
        last = collections[-1] if collections else None
        if last is not None and count < _collection_end(last):   # interrupted: complete it, or refuse
            if any(last.get(key) != value for key, value in asked.items()):
                raise ValueError(f'{out} holds an interrupted collection ({count - last["first_map"]} of '
                                 f'{_collection_end(last) - last["first_map"]} map sets stored); complete it with '
                                 f'its own arguments first ({_differences(last, asked)})')
            record, skip = last, count - last['first_map']
            n_envs = last.get('n_envs') or n_envs   # the recorded batches fix the order of the stored maps
        elif existing == 'resume':   # complete: nothing to fly
            return dataset
        else:   # a new collection, continuing the mission indices of earlier ones of the same identity
            first_mission = sum(c['n_missions'] for c in collections
                                if all(c.get(key) == identity[key] for key in IDENTITY))
            record = {'first_map': count, 'first_mission': first_mission, 'n_missions': n_missions,
                      'n_envs': n_envs, **identity}
            info = {**metadata['info'], 'collections': collections + [record]}
            skip = 0
    first = record['first_mission']
    plans = plan_missions(first + record['n_missions'], variants, list(policies), maps_per_mission,
                          base_config.budget, base_config.n_agents, seed)[first:]
    total = record['n_missions'] * maps_per_mission
    source = rollout_map_source(base_config, plans, n_envs=n_envs, dtype=dtype, skip=skip)
    return collect_maps(source, out, max_maps=total - skip, dtype=dtype, chunk_size=chunk_size,
                        seed=seed, commit_every=commit_every, progress=progress, info=info)
