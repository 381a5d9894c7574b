"""`experiments`: the paper's ADR study from the command line (see learning/experiments.py)."""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from uav_ipp_agent.actor import file_sha256
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import ENCODER_KINDS, library_versions
from uav_ipp_agent.mission import MissionConfigError, load_mission
from uav_ipp_sim.terrain import PAPER_SCENARIOS, SCENARIOS
from uav_ipp_train.adr.encoder_fitting import PRESETS as FIT_PRESETS
from uav_ipp_train.cli_args import nonnegative_int, positive_int
from uav_ipp_train.learning.evaluation import markdown_paired_table, markdown_table, usable_cores
from uav_ipp_train.learning.experiment_grid import Cell, run_cells
from uav_ipp_train.learning.experiments import (
    ENCODERS,
    FINAL_WINDOW,
    TAKEOFF_REWARD,
    across_seeds,
    against_reference,
    encoder_artifact,
    evaluate_policies,
    markdown_run_table,
    markdown_seed_table,
    plot_training_curves,
    read_history,
    run_summary,
    scenario_mission,
    takeoff_cycle,
)
from uav_ipp_train.learning.training import PRESETS

SEED_METRICS = ('roi_entropy', 'f1', 'return')   # held-out metrics carried into the across-seeds tables
SEED_FIGURES = ('final_team_reward', 'final_mean_q', 'final_policy_entropy', 'early_team_reward', 'roi_entropy', 'f1',
                'cycle_s', 'fastest_cycle_s')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='experiments', description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog='\n'.join(__doc__.splitlines()[2:]))
    parser.add_argument('--out', required=True)
    parser.add_argument('--preset', choices=sorted(PRESETS), default='default')
    parser.add_argument('--cycles', type=positive_int,
                        help='training cycles per run (default: the preset\'s); a larger value than a finished '
                             'run\'s extends it (experiments.train_run)')
    parser.add_argument('--scenarios', nargs='+', default=list(PAPER_SCENARIOS), choices=tuple(SCENARIOS))
    parser.add_argument('--encoders', nargs='+', default=list(ENCODERS), choices=ENCODER_KINDS)
    parser.add_argument('--mission', help='mission YAML (default: the packaged paper setup)')
    parser.add_argument('--encoder-dir', help='reuse {kind}_{scenario}.npz artifacts from this folder')
    parser.add_argument('--collect-missions', type=positive_int, default=300,
                        help='rollouts per scenario for encoder maps')
    parser.add_argument('--fit-preset', default='cpu', choices=sorted(FIT_PRESETS), help='encoder_fitting preset')
    parser.add_argument('--eval-missions', type=positive_int, default=50,
                        help='held-out missions per scenario and policy')
    parser.add_argument('--seed', type=nonnegative_int, default=0,
                        help='seed of the encoder fits (and of the run with --seeds unset)')
    parser.add_argument('--seeds', type=nonnegative_int, nargs='+',
                        help='training seeds per cell (default: --seed); curves get 95 %% bands across them, the '
                             'table one row per seed')
    parser.add_argument('--ray', default='', metavar='auto|ADDRESS',
                        help='run one grid cell per Ray task: auto = a local Ray on this machine, ADDRESS = join a '
                             'cluster (learning/experiment_grid.py); finished cells are reused either way')
    parser.add_argument('--eval-every', type=positive_int,
                        help="cycles between a run's validations (default: the preset's)")
    parser.add_argument('--threads', type=positive_int, default=2)
    parser.add_argument('--eval-workers', type=positive_int, default=usable_cores(),
                        help='processes flying the held-out evaluation (default: usable cores, %(default)s); the same '
                             'table for any count')
    parser.add_argument('--smooth', type=positive_int, default=25, help='moving-average window of the curves (cycles)')
    parser.add_argument('--egocentric-actor', action='store_true',
                        help="keep the actor's egocentric map view for 'none' (default: off for a like-for-like study)")
    parser.add_argument('--no-evaluation', action='store_true',
                        help='train and plot only (e.g. one process per scenario; a final run without it evaluates)')
    parser.add_argument('--reuse-evaluation', action='store_true',
                        help='take a scenario\'s held-out results from OUT/evaluation.json when it flew the same '
                             'policy files (by SHA-256) on the same missions; fly only the other scenarios (redraw '
                             'the report, or add a scenario, without flying the rest again)')
    parser.add_argument('--no-progress', action='store_true')
    return parser


def evaluation_keys(base, scenarios, policies: dict, n_missions: int) -> dict[str, dict]:
    """What each scenario's held-out results depend on: its mission, the mission count and the bytes of every
    policy flown (a policy file with its encoder beside it), so an extended run is never taken for its old self."""
    keys = {}
    for scenario in scenarios:
        mission = json.dumps(scenario_mission(base, scenario).to_dict(), sort_keys=True).encode()
        files = {}
        for name, path in sorted(policies.get(scenario, {}).items()):
            encoder = Path(path).with_suffix('.encoder.npz')
            files[name] = [file_sha256(path)] + ([file_sha256(encoder)] if encoder.is_file() else [])
        keys[scenario] = {'missions': n_missions, 'mission_sha256': hashlib.sha256(mission).hexdigest(),
                          'policies': files}
    return keys


def previous_evaluation(path: Path, keys: dict[str, dict]) -> tuple[list[dict], list[dict]]:
    """(rows, paired) of the scenarios an earlier report flew under the same keys (`evaluation_keys`); empty
    lists when there is none, it is unreadable or it predates the keys."""
    try:
        previous = json.loads(path.read_text())
        same = {s for s, key in previous.get('evaluation_keys', {}).items() if keys.get(s) == key}
        return ([row for row in previous['rows'] if row['scenario'] in same],
                [row for row in previous['paired'] if row['scenario'] in same])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return [], []


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    out = Path(args.out)
    progress = not args.no_progress
    try:
        base = load_mission(args.mission)
        preset = PRESETS[args.preset]
        # A shortened run keeps the preset's shape: exploration is annealed over the same share of the cycles.
        shortened = {} if args.cycles is None else {
            'cycles': args.cycles,
            'eps_anneal_cycles': max(1, round(args.cycles * preset.eps_anneal_cycles / preset.cycles))}
        preset = preset.replace(seed=args.seed, threads=args.threads, mission_path=args.mission or '',
                                actor=dataclasses.replace(preset.actor, egocentric=args.egocentric_actor),
                                **shortened)
        if args.eval_every is not None:
            preset = preset.replace(eval_every=args.eval_every)
        encoder_dir = Path(args.encoder_dir) if args.encoder_dir else None
        seeds = args.seeds or [args.seed]
        cells = []
        for scenario in args.scenarios:   # encoders first (shared by a cell's seeds), then one cell per run
            for encoder in args.encoders:
                path = '' if encoder == 'none' else str(encoder_artifact(
                    encoder, scenario, out, scenario_mission(base, scenario), collect_missions=args.collect_missions,
                    fit_preset=args.fit_preset, seed=args.seed, encoder_dir=encoder_dir, progress=progress))
                for seed in seeds:
                    config = preset.replace(scenarios=(scenario,), encoder=encoder, encoder_path=path, seed=seed)
                    cells.append(Cell(scenario, encoder, seed, out / 'runs' / f'{scenario}_{encoder}_s{seed}', config))
        paths = run_cells(cells, args.ray, args.threads)

        def label(cell: Cell) -> str:   # a policy's name in the tables: its seed only when there are several
            return cell.encoder if len(seeds) == 1 else f'{cell.encoder}-s{cell.seed}'

        policies: dict[str, dict[str, Path]] = {}
        figures = []
        samples: dict[tuple[str, str], dict[int, dict[str, float]]] = {}   # per cell: final figures, then metrics
        progress_by_run: dict[tuple[str, str, int], dict] = {}              # per run: cycles, take-off
        for scenario in args.scenarios:
            histories = {}
            for cell, path in zip(cells, paths):
                if cell.scenario == scenario:
                    policies.setdefault(scenario, {})[label(cell)] = Path(path)
                    history = read_history(cell.run_dir)
                    histories.setdefault(cell.encoder, []).append(history)
                    samples.setdefault((scenario, cell.encoder), {})[cell.seed] = run_summary(history)
                    progress_by_run[(scenario, cell.encoder, cell.seed)] = {
                        'cycles': len(history['team_reward']), 'takeoff_cycle': takeoff_cycle(history)}
            figures.append(plot_training_curves(scenario, histories, out / f'fig_{scenario}.png', args.smooth))
        if args.no_evaluation:
            print(f'experiments: trained {sum(map(len, policies.values()))} runs, wrote {len(figures)} figures '
                  f'under {out} (no evaluation)')
            return 0
        keys = evaluation_keys(base, args.scenarios, policies, args.eval_missions)
        rows, paired = previous_evaluation(out / 'evaluation.json', keys) if args.reuse_evaluation else ([], [])
        reused = {row['scenario'] for row in rows}
        missing = [s for s in args.scenarios if s not in reused]
        if reused:
            print(f'experiments: held-out results of {sorted(reused)} reused from {out}/evaluation.json')
        if missing:
            fresh_rows, fresh_paired = evaluate_policies(base, missing, policies, args.eval_missions,
                                                         workers=args.eval_workers)
            order = {s: i for i, s in enumerate(args.scenarios)}   # the report lists scenarios as asked
            rows = sorted(rows + fresh_rows, key=lambda row: order[row['scenario']])
            paired = sorted(paired + fresh_paired, key=lambda row: order[row['scenario']])
        by_policy = {(row['scenario'], row['policy']): row for row in rows}
        for cell in cells:
            row = by_policy[(cell.scenario, f'coma-{label(cell)}')]
            samples[(cell.scenario, cell.encoder)][cell.seed].update(
                {name: row[f'{name}_mean'] for name in SEED_METRICS})
    except (ValueError, OSError, MissionConfigError) as error:
        print(f'experiments: error: {error}', file=sys.stderr)
        return 2
    table = markdown_table(rows)
    runs = {(s, e, seed): {**v, **progress_by_run[(s, e, seed)]} for (s, e), d in samples.items()
            for seed, v in d.items()}
    seed_rows, differences = across_seeds(samples), against_reference(samples)
    report = ['# ADR experiments', '',
              f'Preset `{preset.preset}`, {preset.cycles} cycles per run at most, seeds {seeds}; '
              f'{args.eval_missions} held-out missions per scenario and policy (reward: the mission file\'s Eq. 1).',
              '', '## Training curves (paper Figures 10-15: reward, Q, policy entropy per scenario)', '',
              *[f'- `{f.name}`' for f in figures], '', '## Evaluation', '', table,
              'Paired over the same missions (trained policy minus baseline; ROI entropy: lower is better, '
              'F1: higher is better):', '', markdown_paired_table(paired),
              f'## Across seeds (mean [95 % t interval] over {len(seeds)} training seeds per cell)', '',
              f'Final training figures: the mean of the last {FINAL_WINDOW} cycles of a run; early team reward: the '
              'mean of its first half; held-out metrics: the mean over the evaluation missions of its best '
              'checkpoint; cost: the median cycle and the fastest, the one least disturbed by other load (s).', '',
              markdown_seed_table(seed_rows, SEED_FIGURES), '',
              'Each encoder minus `none` in the same scenario, paired by training seed:', '',
              markdown_seed_table(differences, SEED_FIGURES, extra=' vs'), '',
              '## Per run', '',
              f'Took off at cycle: the cycle ending the first {FINAL_WINDOW} cycles whose mean team reward passed '
              f'{TAKEOFF_REWARD:+.1f} (- : never); cycles: how many it ran (fewer than the preset\'s: stopped early).',
              '', markdown_run_table(runs), '']
    with atomic_write(out / 'experiments.md', 'w') as f:
        f.write('\n'.join(report))
    with atomic_write(out / 'evaluation.json', 'w') as f:
        json.dump({'preset': preset.to_dict(), 'versions': library_versions(), 'rows': rows, 'paired': paired,
                   'across_seeds': seed_rows,
                   'against_none': differences,
                   'runs': {f'{s}/{e}/seed{seed}': v for (s, e, seed), v in runs.items()},
                   'policies': {s: {e: str(p) for e, p in d.items()} for s, d in policies.items()},
                   'evaluation_keys': keys}, f, indent=2)
    print(table)
    print(f'experiments: wrote {out}/experiments.md, evaluation.json and {len(figures)} figures')
    return 0


if __name__ == '__main__':
    sys.exit(main())
