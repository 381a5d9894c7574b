"""`experiments`: the paper's ADR study - train none / pca / ae actors per scenario, plot, evaluate.

For every scenario (default: the paper's three, ``strip`` / ``corner`` / ``middle_strip``) and encoder:

1. pca / ae artifacts: maps collected from baseline rollouts of that scenario (`map_collection.collect_env_maps`;
   a collection left partial by a crash is completed, one of other arguments refused, `scenario_maps`)
   and fitted with the ADR fitting code (`encoder_fitting.fit_encoder`, its ``cpu`` preset unless told
   otherwise), or reused from ``--encoder-dir`` (``{kind}_{scenario}.npz``);
2. a COMA run of the chosen training preset restricted to that scenario (resumed if its folder holds an
   unfinished run, skipped if finished). The actor's egocentric re-centring of the pooled map planes only
   exists for ``none`` (PCA coefficients and AE latents are not maps), so by default it is switched off for
   every encoder here: the comparison is the paper's, same actor, different inputs (``--egocentric-actor``
   keeps it for ``none``). The critic, which always reads the pooled planes, is the same for all;
3. per scenario one figure with the training curves of the three encoders - team reward, mean Q of the
   taken actions, policy entropy (the paper's Figures 10-15: reward, Q and entropy per scenario);
4. the evaluation table: each trained policy (its best validation checkpoint) against the baselines
   random / lawnmower / greedy IG on the same held-out missions (`evaluation.fly_policies`), with the mission
   file's reward (paper Eq. 1), as the ``evaluate`` CLI reports it.

Writes ``OUT/experiments.md`` (table + figure list), ``OUT/evaluation.json``, ``OUT/fig_<scenario>.png``;
runs under ``OUT/runs/<scenario>_<encoder>_s<seed>``, encoders under ``OUT/encoders``. ``--seeds`` trains every
cell with several seeds (curves: mean and 95 % band across them; evaluation table: one row per seed; then the
across-seeds tables: every run's final training figures, early reward, held-out metrics and cost as mean and
95 % t interval over its seeds (`across_seeds`), and each encoder minus ``none`` paired by seed
(`against_reference`)); ``--ray auto`` runs one cell per Ray task on this machine, ``--ray ADDRESS`` on a
cluster (`experiment_grid`), with the same results.

    experiments --preset smoke --out runs/experiments-smoke --eval-missions 5
    experiments --preset default --cycles 300 --out runs/experiments --eval-missions 50 --seeds 0 1 2 --ray auto

Cost (bench/bench_training.py, default preset batch of 30 missions): a cycle costs about the same with every
encoder (2026-12-17: none 3.9 s, pca 1.07x, ae 1.11x; their inputs are kept incrementally), so a run's cost is
its cycles. docs/experiments/README.md's grid (4 encoders x 3 scenarios x 3 seeds at 80 cycles, two cells at a
time on 2 cores) took about 2 h 10 min; the default recipe's 1,300 cycles for 48 cells would take ~22x that.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np

from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.team_policies import BASELINE_PLANNERS
from uav_ipp_sim.world import held_out_seeds
from uav_ipp_train.learning.evaluation import fly_policies, paired_comparisons, summary_rows, t_interval
from uav_ipp_train.learning.training import Trainer, read_checkpoint

ENCODERS = ('none', 'pca', 'ae')
# the paper's final training reward in its scenario 1 (strip), Figure 10; it gives no figures for the others
PAPER_FINAL_REWARD = {('strip', 'none'): '~0.25', ('strip', 'pca'): '~0.30', ('strip', 'ae'): '~0.35'}
CURVES = (('team_reward', 'team reward per step'), ('mean_q', 'mean Q of the taken actions'),
          ('policy_entropy', 'policy entropy (nats)'))
COST_COLUMNS = ('collect_s', 'update_s')
FINAL_WINDOW = 10   # cycles averaged for a run's final training figures
TAKEOFF_REWARD = 0.1   # a run has learned ("took off") once its FINAL_WINDOW-cycle mean team reward passes this


def scenario_mission(base: MissionConfig, scenario: str) -> MissionConfig:
    return base.replace(scenario=dataclasses.replace(base.scenario, name=scenario))


def encoder_artifact(kind: str, scenario: str, out: Path, base: MissionConfig, *, collect_missions: int,
                     fit_preset: str, seed: int, encoder_dir: Path | None, progress: bool) -> Path:
    """A fitted ``kind`` encoder for ``scenario``: reused from encoder_dir / out, else collected and fitted."""
    from uav_ipp_train.adr.encoder_fitting import fit_encoder

    name = f'{kind}_{scenario}.npz'
    for folder in (encoder_dir, out / 'encoders'):
        if folder is not None and (folder / name).is_file():
            return folder / name
    dataset = scenario_maps(out / 'maps' / scenario, base, scenario, collect_missions, seed=seed, progress=progress)
    return fit_encoder(kind, dataset, preset=fit_preset, seed=seed, progress=progress).save(out / 'encoders' / name)


def scenario_maps(maps: Path, base: MissionConfig, scenario: str, collect_missions: int, *, seed: int,
                  progress: bool):
    """The map dataset the encoders of ``scenario`` are fitted on: ``collect_missions`` baseline rollouts at
    ``maps``. One already there is reused only if it is this collection (seed, scenario, mission, count) and
    complete; one left partial by a crash is completed to what an uninterrupted collection gives; any other
    is refused (ValueError), never fitted on."""
    from uav_ipp_train.adr.map_collection import collect_env_maps

    return collect_env_maps(maps, base, collect_missions, scenarios=(scenario,), seed=seed, progress=progress,
                            existing='resume')


def train_run(run_dir: Path, config, progress: bool) -> Path:
    """Train (or resume, or skip a finished) run; returns its best policy.

    A run that finished fewer cycles than ``config.cycles`` is extended to them (a grid re-run with a larger
    ``--cycles``). It keeps its own schedule: the exploration annealed over its first cycles stays at its final
    value, where a fresh run of as many cycles would anneal over their same share. An early-stopped run stays
    stopped."""
    checkpoint = run_dir / 'checkpoint.pt'
    if checkpoint.exists():
        state = read_checkpoint(checkpoint)
        if state['stopped'] or state['progress']['cycle'] >= config.cycles:
            return run_dir / 'policy.pt'
        extend = config.cycles if config.cycles > state['config']['cycles'] else None
        trainer = Trainer.resume(run_dir, cycles=extend, progress=progress)
    else:
        trainer = Trainer(config, run_dir, progress=progress)
    try:
        trainer.train()
    finally:
        trainer.close()
    return run_dir / 'policy.pt'


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    if len(values) < 2 or window <= 1:
        return values
    window = min(window, len(values))
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window - 1, values[0]), values])
    return np.convolve(padded, kernel, mode='valid')


def read_history(run_dir: Path) -> dict[str, np.ndarray]:
    import csv

    with open(run_dir / 'history.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    keys = ('cycle', *(k for k, _ in CURVES), *COST_COLUMNS)
    return {key: np.array([float(r[key]) for r in rows]) for key in keys if not rows or key in rows[0]}


def run_summary(history: dict[str, np.ndarray], window: int = FINAL_WINDOW) -> dict[str, float]:
    """A run's end of training: team reward, Q and policy entropy averaged over its last ``window`` cycles; its
    early training: the team reward averaged over the first half of its cycles (how fast it learns, the paper's
    "AE ahead early"); its median cycle cost (collect, update and their sum, seconds) and its fastest cycle,
    the one least disturbed by whatever else shared the machine."""
    summary = {f'final_{key}': float(history[key][-window:].mean()) for key, _ in CURVES}
    summary['early_team_reward'] = float(history['team_reward'][:max(1, len(history['team_reward']) // 2)].mean())
    for key in COST_COLUMNS:
        if key in history:
            summary[key] = float(np.median(history[key]))
    if all(key in history for key in COST_COLUMNS):
        summary['cycle_s'] = float(np.median(history['collect_s'] + history['update_s']))
        summary['fastest_cycle_s'] = float(np.min(history['collect_s'] + history['update_s']))
    return summary


def takeoff_cycle(history: dict[str, np.ndarray], window: int = FINAL_WINDOW,
                  threshold: float = TAKEOFF_REWARD) -> int | None:
    """The cycle that ends the first ``window`` cycles whose mean team reward exceeds ``threshold``: when the
    run started to learn; None if it never did."""
    reward = history['team_reward']
    if len(reward) < window:
        return None
    means = np.convolve(reward, np.ones(window) / window, mode='valid')
    above = np.flatnonzero(means > threshold)
    return int(history['cycle'][above[0] + window - 1]) if above.size else None


def markdown_run_table(runs: dict[tuple[str, str, int], dict]) -> str:
    """One row per run (``runs[(scenario, encoder, seed)]`` = `run_summary` plus ``cycles`` and
    ``takeoff_cycle``), then per cell how many of its runs ended above `TAKEOFF_REWARD`."""
    lines = ['| scenario | encoder | seed | cycles | final team reward | took off at cycle | fastest cycle s |',
             '|---|---|---|---|---|---|---|']
    cells: dict[tuple[str, str], list[float]] = {}
    for (scenario, encoder, seed), run in runs.items():
        takeoff = '-' if run['takeoff_cycle'] is None else str(run['takeoff_cycle'])
        fastest = f"{run['fastest_cycle_s']:.2f}" if 'fastest_cycle_s' in run else '-'
        lines.append(f"| {scenario} | {encoder} | {seed} | {run['cycles']} | {run['final_team_reward']:+.3f} | "
                     f'{takeoff} | {fastest} |')
        cells.setdefault((scenario, encoder), []).append(run['final_team_reward'])
    lines += ['', f'Ended above {TAKEOFF_REWARD:+.1f} (final team reward): ' + ', '.join(
        f'{scenario} {encoder} {sum(r > TAKEOFF_REWARD for r in finals)} of {len(finals)}'
        for (scenario, encoder), finals in cells.items()) + '.']
    return '\n'.join(lines) + '\n'


def across_seeds(samples: dict[tuple[str, str], dict[int, dict[str, float]]]) -> list[dict]:
    """Per (scenario, encoder): every figure's mean and 95 % t half-width across its seeds' runs
    (``samples[(scenario, encoder)][seed] = {figure: value}``; each seed's run is one sample)."""
    rows = []
    for (scenario, encoder), by_seed in samples.items():
        row = {'scenario': scenario, 'encoder': encoder, 'seeds': sorted(by_seed)}
        for figure in next(iter(by_seed.values())):
            row[figure], row[f'{figure}_ci95'] = t_interval([run[figure] for run in by_seed.values()])
        rows.append(row)
    return rows


def against_reference(samples: dict[tuple[str, str], dict[int, dict[str, float]]],
                      reference: str = 'none') -> list[dict]:
    """Every encoder minus ``reference`` in the same scenario, paired by training seed (same seed, same
    training missions): mean difference of each figure and its 95 % t half-width across the shared seeds."""
    rows = []
    for (scenario, encoder), by_seed in samples.items():
        base = samples.get((scenario, reference))
        if encoder == reference or base is None:
            continue
        shared = sorted(set(by_seed) & set(base))
        if not shared:
            continue
        row = {'scenario': scenario, 'encoder': encoder, 'reference': reference, 'seeds': shared}
        for figure in by_seed[shared[0]]:
            row[figure], row[f'{figure}_ci95'] = t_interval([by_seed[s][figure] - base[s][figure] for s in shared])
        rows.append(row)
    return rows


def markdown_seed_table(rows: list[dict], figures: Sequence[str], key: str = 'encoder',
                        extra: str = '') -> str:
    """Rows of `across_seeds` / `against_reference` as a markdown table: mean [95 % interval] per figure."""
    lines = [f'| scenario | {key}{extra} | seeds | ' + ' | '.join(figures) + ' |', '|' + '---|' * (3 + len(figures))]
    for row in rows:
        cells = []
        for figure in figures:
            mean, half = row[figure], row[f'{figure}_ci95']
            cells.append(f'{mean:+.3f}' if np.isnan(half) else f'{mean:+.3f} [{mean - half:+.3f}, {mean + half:+.3f}]')
        name = row[key] if not extra else f"{row[key]} - {row['reference']}"
        lines.append(f"| {row['scenario']} | {name} | {len(row['seeds'])} | " + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def recipe_table(studies: Sequence[dict], scenarios: Sequence[str], encoders: Sequence[str],
                 min_seeds: int = 3) -> str:
    """Every (scenario, encoder) cell's final team reward at each recipe, one column per recipe (the
    studies' preset cycles), beside the paper's figure. ``studies`` are loaded ``evaluation.json`` files;
    per cell and recipe the across-seeds row with the most seeds is taken; one with fewer than ``min_seeds``
    says how many it has, and a cell no study has reads 'not run yet'."""
    best: dict[tuple[str, str, int], dict] = {}
    for study in studies:
        cycles = study['preset']['cycles']
        for row in study.get('across_seeds', []):
            key = (row['scenario'], row['encoder'], cycles)
            if key not in best or len(row['seeds']) > len(best[key]['seeds']):
                best[key] = row
    recipes = sorted({cycles for _, _, cycles in best})
    lines = ['| scenario | encoder | ' + ' | '.join(f'{c:,} cycles' for c in recipes) + ' | paper |',
             '|' + '---|' * (3 + len(recipes))]
    for scenario in scenarios:
        for encoder in encoders:
            cells = []
            for cycles in recipes:
                row = best.get((scenario, encoder, cycles))
                if row is None:
                    cells.append('not run yet')
                    continue
                n = len(row['seeds'])
                cells.append(f"{row['final_team_reward']:+.3f}" + ('' if n >= min_seeds else
                                                                   f" ({n} seed{'s' * (n > 1)})"))
            lines.append(f'| {scenario} | {encoder} | ' + ' | '.join(cells)
                         + f" | {PAPER_FINAL_REWARD.get((scenario, encoder), '')} |")
    return '\n'.join(lines) + '\n'


def seed_band(runs: Sequence[dict], key: str, smooth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cycles, mean, 95 % half-width) of a curve over the seeds' runs (t interval; 0 for one run), each run
    smoothed first and all cut to the shortest run."""
    from scipy import stats
    length = min(len(run['cycle']) for run in runs)
    curves = np.stack([moving_average(run[key][:length], smooth) for run in runs])
    half = np.zeros(length) if len(runs) < 2 else \
        stats.t.ppf(0.975, len(runs) - 1) * curves.std(axis=0, ddof=1) / np.sqrt(len(runs))
    return runs[0]['cycle'][:length], curves.mean(axis=0), half


def plot_training_curves(scenario: str, histories: dict[str, list[dict]], path: Path, smooth: int) -> Path:
    """One figure per scenario: reward, Q and policy entropy over training cycles, a line per encoder (the mean
    over its seeds' runs) with a 95 % band across seeds."""
    from uav_ipp_train.plots import plt, save_figure

    fig, axes = plt.subplots(1, len(CURVES), figsize=(15, 4))
    for ax, (key, label) in zip(axes, CURVES):
        for encoder, runs in histories.items():
            runs = runs if isinstance(runs, list) else [runs]
            cycles, mean, half = seed_band(runs, key, smooth)
            line, = ax.plot(cycles, mean, label=f'{encoder} ({len(runs)} seeds)' if len(runs) > 1 else encoder)
            if len(runs) > 1:
                ax.fill_between(cycles, mean - half, mean + half, color=line.get_color(), alpha=0.2)
        ax.set_xlabel('training cycle')
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f'{scenario}: COMA training per ADR encoder (moving average of {smooth} cycles)')
    return save_figure(fig, path)


def evaluate_policies(base: MissionConfig, scenarios: Sequence[str], policies: dict, n_missions: int,
                      baselines: Sequence[str] = BASELINE_PLANNERS, n_envs: int = 10,
                      workers: int = 1) -> tuple[list[dict], list[dict]]:
    """Summary rows and paired comparisons of every trained policy and baseline on the same held-out
    missions per scenario (`workers` processes: the same rows)."""
    seeds = held_out_seeds(n_missions)
    jobs = {}
    for scenario in scenarios:
        config = scenario_mission(base, scenario)
        for encoder, path in policies.get(scenario, {}).items():  # flown as the agent nodes fly them
            jobs[(scenario, f'coma-{encoder}')] = (config, 'coma', str(path))
        for name in baselines:
            jobs[(scenario, name)] = (config, name, '')
    results = fly_policies(jobs, seeds, n_envs=n_envs, keep_maps=0, workers=workers)
    return summary_rows(results), paired_comparisons(results, baselines)
