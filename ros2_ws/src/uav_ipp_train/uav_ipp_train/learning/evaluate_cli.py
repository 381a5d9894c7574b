"""`evaluate`: fly N held-out missions per scenario per policy; write a table, CSV, JSON and plots.

Examples:
    ros2 run uav_ipp_train evaluate --missions 50 --out runs/eval
    ros2 run uav_ipp_train evaluate --policies lawnmower coma mine=runs/default/policy.pt --out runs/eval-mine

A policy is a baseline (random, lawnmower, greedy), ``coma`` (the shipped actor) or ``LABEL=PATH``: the actor
artifact at PATH (with its recorded encoder), reported as LABEL.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import re
import sys

from tqdm import tqdm

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.mission import MissionConfigError, apply_overrides, load_mission
from uav_ipp_agent.onboard import PolicyLoadError
from uav_ipp_sim.metrics import METRIC_NAMES
from uav_ipp_sim.team_policies import BASELINE_PLANNERS, make_team_policy
from uav_ipp_sim.terrain import PAPER_SCENARIOS, SCENARIOS
from uav_ipp_sim.world import HELD_OUT_SEED_BASE, held_out_seeds
from uav_ipp_train.cli_args import nonnegative_int, positive_int
from uav_ipp_train.learning.evaluation import (
    fly_policies,
    markdown_paired_table,
    markdown_table,
    paired_comparisons,
    summary_rows,
    usable_cores,
)
from uav_ipp_train.plots import plot_map_with_paths, plot_metric_curves


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='evaluate', description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog='\n'.join(__doc__.splitlines()[2:]))
    parser.add_argument('--mission', help='mission YAML (default: uav_ipp_agent config/mission.yaml)')
    parser.add_argument('--scenarios', nargs='+', default=list(PAPER_SCENARIOS),
                        choices=tuple(SCENARIOS),
                        help="scenarios to evaluate; 'image' needs --set scenario.image_path=PNG (render_terrain)")
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='mission override, e.g. --set scenario.image_path=t.png --set comms.range=15')
    parser.add_argument('--policies', nargs='+', default=list(BASELINE_PLANNERS),
                        help='baselines, coma, or LABEL=PATH of a trained actor artifact')
    parser.add_argument('--missions', type=positive_int, default=50, help='held-out missions per scenario and policy')
    parser.add_argument('--n-agents', type=positive_int, help='team size (default: the mission file\'s)')
    parser.add_argument('--budget', type=positive_int, help='actions per UAV (default: the mission file\'s)')
    parser.add_argument('--seed-base', type=nonnegative_int, default=HELD_OUT_SEED_BASE, help='first held-out seed')
    parser.add_argument('--envs', type=positive_int, default=10, help='missions stepped at once')
    parser.add_argument('--workers', type=positive_int, default=usable_cores(),
                        help='processes flying the missions, one per core (default: this machine\'s usable cores, '
                             '%(default)s); the results are the same for any count')
    parser.add_argument('--out', default='runs/eval', help='output folder')
    parser.add_argument('--no-progress', action='store_true')
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)   # counts below 1 (--missions, --envs, --workers, ...) exit 2 here
    try:
        base = apply_overrides(load_mission(args.mission), args.set)
        overrides = {k: v for k, v in (('n_agents', args.n_agents), ('budget', args.budget)) if v is not None}
        base = base.replace(**overrides) if overrides else base
        policies = dict(parse_policy(entry) for entry in args.policies)
        # one validated mission per scenario ('image' needs scenario.image_path)
        configs = {scenario: apply_overrides(base, [f'scenario.name={scenario}']) for scenario in args.scenarios}
        for label, (name, path) in policies.items():
            make_team_policy(name, base, path)  # fail here, before any mission, on an unknown or bad policy
    except (MissionConfigError, PolicyLoadError, ValueError, OSError) as error:
        print(f'evaluate: {error}', file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = held_out_seeds(args.missions, args.seed_base)
    results = {}
    total = len(args.scenarios) * len(policies) * len(seeds)
    jobs = {(scenario, label): (configs[scenario], name, path)
            for scenario in args.scenarios for label, (name, path) in policies.items()}
    with tqdm(total=total, unit='mission', disable=args.no_progress, desc='evaluate') as bar:
        results = fly_policies(jobs, seeds, n_envs=args.envs, workers=args.workers, progress=bar.update)
    for scenario in args.scenarios:
        config = configs[scenario]
        plot_metric_curves({p: results[(scenario, p)] for p in policies},
                           f'{scenario}: {len(seeds)} missions, {config.n_agents} UAVs, budget {config.budget}',
                           out / f'curves_{scenario}.png')
        for name in policies:
            curves = results[(scenario, name)]
            plot_map_with_paths(curves.truth[0], curves.final_logodds[0], curves.paths[0],
                                config.lattice_spacing, config.area_size,
                                f'{scenario} / {name} / seed {seeds[0]}', out / f'map_{scenario}_{name}.png')
    rows = summary_rows(results)
    paired = paired_comparisons(results)
    table = markdown_table(rows)
    if paired:
        table += ('\nPaired over the same missions (policy minus baseline; ROI entropy: lower is better, '
                  'F1: higher is better):\n\n' + markdown_paired_table(paired))
    _write_text(out / 'summary.md', table)
    _write_text(out / 'summary.json', json.dumps({'mission': base.to_dict(), 'seeds': seeds, 'rows': rows,
                                                  'paired': paired}, indent=2))
    _write_mission_csv(out / 'missions.csv', results)
    print(table)
    print(f'evaluate: wrote {out}/summary.md, summary.json, missions.csv and PNG plots')
    return 0


def parse_policy(entry: str) -> tuple[str, tuple[str, str]]:
    """``label -> (team policy name, artifact path)`` of one --policies entry (``name`` or ``LABEL=PATH``)."""
    label, sep, path = entry.partition('=')
    if not sep:
        return entry, (entry, '')
    if not re.fullmatch(r'[A-Za-z0-9_.-]+', label) or not path:
        raise ValueError(f'policy {entry!r}: expected LABEL=PATH (LABEL of letters, digits, _ . -) '
                         'of an actor artifact')
    if label in BASELINE_PLANNERS:
        raise ValueError(f'policy {entry!r}: the label {label!r} is a baseline\'s name; pick another')
    return label, ('coma', path)


def _write_text(path: pathlib.Path, text: str) -> None:
    with atomic_write(path, 'w') as handle:
        handle.write(text)


def _write_mission_csv(path: pathlib.Path, results: dict) -> None:
    with atomic_write(path, 'w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(['scenario', 'policy', 'seed', *METRIC_NAMES, 'return'])
        for (scenario, policy), curves in results.items():
            for i, seed in enumerate(curves.seeds):
                writer.writerow([scenario, policy, seed, *(f'{curves.final(n)[i]:.6f}' for n in METRIC_NAMES),
                                 f'{curves.rewards[i].sum():.6f}'])


if __name__ == '__main__':
    sys.exit(main())
