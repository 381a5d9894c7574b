"""Evaluation of team policies on fixed held-out missions: metric curves over the budget.

Team policies (`uav_ipp_sim.team_policies`) fly the batched world (`uav_ipp_sim.batched_world`) as the
agent nodes would, so an evaluation here and a mission of the ROS graph with the same seed fly the
same paths (tests/test_graph_parity.py). Held-out seeds are fixed (`uav_ipp_sim.world.held_out_seeds`),
far from the seeds training draws, so every planner and every trained policy meets the same 50
missions per scenario.
"""
from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Hashable, Mapping, Sequence

import numpy as np

from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.metrics import METRIC_NAMES
from uav_ipp_sim.mission_workers import one_thread_per_process
from uav_ipp_sim.team_policies import BASELINE_PLANNERS, TeamPolicy, make_team_policy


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
                 keep_maps: int = 1, progress=None, missions: BatchedMissions | None = None) -> MissionCurves:
    """Fly every mission of `seeds` with `team_policy`, n_envs at a time; record metric curves.

    keep_maps: how many missions (the first ones) keep their final global map and truth for plots.
    progress: optional callable(n_missions_done) for a progress bar.
    missions: fly in this world of `config` instead of a new one (its n_envs at a time; its missions are reset),
    e.g. a trainer's collection world between collections, so validating holds no second set of maps. A
    `mission_workers.WorkerWorld` flies too (its maps stay in the workers, so keep_maps must be 0).
    A mission's curves do not depend on the batch it flies in."""
    seeds = list(seeds)
    n_steps = config.budget
    metrics = {name: np.zeros((len(seeds), n_steps + 1)) for name in METRIC_NAMES}
    rewards = np.zeros((len(seeds), n_steps), dtype=np.float32)
    paths = np.zeros((len(seeds), n_steps + 1, config.n_agents, 3), dtype=np.int64)
    final_maps, truths = [], []
    if missions is None:
        missions = BatchedMissions(config, n_envs=min(n_envs, len(seeds)))
    elif missions.config != config:
        raise ValueError('run_missions: the given world flies another mission configuration')
    if keep_maps and not hasattr(missions, 'global_logodds'):
        raise ValueError('run_missions: keep_maps needs a world whose maps are in this process')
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


def join_curves(parts: Sequence[MissionCurves]) -> MissionCurves:
    """The curves of consecutive seed chunks as one MissionCurves, in the chunks' order."""
    return MissionCurves([seed for part in parts for seed in part.seeds],
                         {name: np.concatenate([part.metrics[name] for part in parts]) for name in METRIC_NAMES},
                         np.concatenate([part.rewards for part in parts]),
                         np.concatenate([part.paths for part in parts]),
                         [m for part in parts for m in part.final_logodds], [t for part in parts for t in part.truth])


PolicyJob = tuple[MissionConfig, str, str]   # (mission, team policy name, policy artifact path or '')


def fly_policies(jobs: Mapping[Hashable, PolicyJob], seeds: Sequence[int], n_envs: int = 10, keep_maps: int = 1,
                 workers: int = 1, progress=None) -> dict[Hashable, MissionCurves]:
    """Fly every job's team policy (`make_team_policy(name, config, path)`) on `seeds`: curves by job key.

    workers > 1: the missions go to that many processes (one per core; 1 numba thread each) in the chunks of
    n_envs that `run_missions` flies in process, each chunk in a world of the same size, so the curves are the
    same (uav_ipp_train/test/test_evaluation.py) and the baselines' per-UAV Python deciders run on every core too."""
    seeds = list(seeds)
    world_envs = min(n_envs, len(seeds))
    starts = range(0, len(seeds), world_envs)
    workers = min(workers, len(jobs) * len(starts))   # no process without a chunk to fly
    if workers <= 1:
        return {key: run_missions(config, make_team_policy(name, config, path), seeds, n_envs=n_envs,
                                  keep_maps=keep_maps, progress=progress) for key, (config, name, path) in jobs.items()}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context('spawn'),
                             initializer=one_thread_per_process) as pool:
        futures = {key: [pool.submit(_fly_chunk, config, name, path, seeds[start:start + world_envs], world_envs,
                                     max(0, keep_maps - start)) for start in starts]
                   for key, (config, name, path) in jobs.items()}
        results = {}
        for key, parts in futures.items():
            chunks = []
            for future in parts:
                chunks.append(future.result())
                if progress is not None:
                    progress(len(chunks[-1].seeds))
            results[key] = join_curves(chunks)
    return results


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity), the default worker count."""
    return len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else (os.cpu_count() or 1)


def _fly_chunk(config: MissionConfig, name: str, path: str, seeds: list[int], world_envs: int,
               keep_maps: int) -> MissionCurves:
    """One chunk of `fly_policies` in a worker: a world of the in-process size (a short last chunk padded
    as `run_missions` pads it)."""
    return run_missions(config, make_team_policy(name, config, path), seeds, keep_maps=keep_maps,
                        missions=BatchedMissions(config, n_envs=world_envs))


def _record(missions, metrics, paths, rows, envs, t) -> None:
    for name, values in missions.all_metrics(envs).items():   # not the padding of a short last chunk
        metrics[name][rows, t] = values
    paths[rows, t] = missions.lattice_nodes()[envs]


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


def t_interval(values: Sequence[float]) -> tuple[float, float]:
    """(mean, 95 % t half-width) of independent samples; the half-width is nan for fewer than two."""
    from scipy import stats
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), float('nan')
    return float(values.mean()), float(stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values)))


def paired_comparisons(results: dict, baselines: Sequence[str] = BASELINE_PLANNERS,
                       metrics: Sequence[tuple[str, str]] = PAIRED_METRICS) -> list[dict]:
    """Every evaluated non-baseline policy against every baseline on the same missions (paired by seed).

    For each metric: the mean of (policy - baseline) over missions with a 95 % t interval, and the share of
    missions where the policy did better. The missions are shared, so a paired interval separates a real
    margin from the spread between terrains that the +- std of the summary table mixes in."""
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
                row[f'{name}_diff'], row[f'{name}_ci95'] = t_interval(diff)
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
