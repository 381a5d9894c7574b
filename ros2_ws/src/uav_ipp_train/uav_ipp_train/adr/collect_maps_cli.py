"""`collect_maps`: a map dataset for ADR encoder fitting from seeded rollouts (see adr/map_collection.py).

``--append`` completes an interrupted collection (same arguments: the dataset ends as an uninterrupted run
leaves it) or adds a new one (the same seed and mix continue the mission indices: no mission twice).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from uav_ipp_agent.mission import MissionConfigError, load_mission
from uav_ipp_sim.team_policies import BASELINE_PLANNERS
from uav_ipp_sim.terrain import GENERATED_SCENARIOS, SCENARIOS
from uav_ipp_train.adr.map_collection import collect_env_maps
from uav_ipp_train.adr.map_dataset import METADATA_FILE, SUPPORTED_DTYPES
from uav_ipp_train.cli_args import nonnegative_int, positive_float, positive_int


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='collect_maps', description=__doc__.splitlines()[0])
    parser.add_argument('--out', required=True, help='dataset directory (created; see map_dataset.py)')
    parser.add_argument('--missions', type=positive_int, default=100, help='missions to fly')
    parser.add_argument('--maps-per-mission', type=positive_int, default=4,
                        help='map sets sampled per mission, at random (step, agent) pairs')
    parser.add_argument('--scenarios', nargs='+', default=list(GENERATED_SCENARIOS),
                        choices=tuple(SCENARIOS))
    parser.add_argument('--secondary-regions', type=nonnegative_int, default=0,
                        help='also fly every scenario with this many secondary regions of interest')
    parser.add_argument('--cluster-radius', type=positive_float, default=None,
                        help="random-field cluster radius in m (default: the mission config's)")
    parser.add_argument('--policies', nargs='+', default=list(BASELINE_PLANNERS),
                        help='team policies, mixed across missions (names of evaluation.make_team_policy)')
    parser.add_argument('--config', default=None, help='mission YAML (default: the built-in mission)')
    parser.add_argument('--seed', type=nonnegative_int, default=0)
    parser.add_argument('--n-envs', type=positive_int, default=4, help='missions stepped at once')
    parser.add_argument('--dtype', choices=SUPPORTED_DTYPES, default='float16')
    parser.add_argument('--chunk-size', type=positive_int, default=64, help='maps per memory-mapped chunk file')
    parser.add_argument('--append', action='store_true',
                        help='complete an interrupted collection at --out (same arguments), or add a new one to it')
    parser.add_argument('--no-progress', action='store_true')
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (Path(args.out) / METADATA_FILE).exists() and not args.append:
        parser.exit(2, f'collect_maps: error: a dataset exists at {args.out}; pass --append to complete an interrupted '
                          'collection there (same arguments) or to add to it\n')
    try:
        config = load_mission(args.config)
        if args.cluster_radius is not None:
            config = config.replace(scenario=dataclasses.replace(config.scenario, cluster_radius=args.cluster_radius))
        dataset = collect_env_maps(args.out, config, args.missions, maps_per_mission=args.maps_per_mission,
                                   scenarios=args.scenarios, secondary_regions=args.secondary_regions,
                                   policies=args.policies, seed=args.seed, n_envs=args.n_envs, dtype=args.dtype,
                                   chunk_size=args.chunk_size, progress=not args.no_progress)
    except (MissionConfigError, ValueError, OSError) as error:
        parser.exit(2, f'collect_maps: error: {error}\n')
    counts = ', '.join(f'{label} {n}' for label, n in sorted(dataset.scenario_counts().items()))
    print(f"collect_maps: {len(dataset)} map sets of {dataset.map_shape} ({dataset.metadata['dtype']}) "
          f"in {dataset.path}: {counts}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
