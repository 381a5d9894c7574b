"""`analyze BAG`: report, maps and metrics of a recorded mission from its bag alone (see data/bag_analysis.py)."""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_train.cli_args import output_folder_problem
from uav_ipp_train.data.bag_analysis import analyze_bag
from uav_ipp_train.data.bag_io import BagError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='analyze', description=__doc__.splitlines()[0])
    parser.add_argument('bag', help='rosbag2 folder or .mcap file')
    parser.add_argument('-o', '--out', help='output folder (default: <bag>_analysis next to the bag)')
    parser.add_argument('--mission', help='mission YAML (for belief.logodds_clip; default: the defaults)')
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    bag = pathlib.Path(args.bag)
    out = pathlib.Path(args.out) if args.out else bag.with_name(bag.name.removesuffix('.mcap') + '_analysis')
    problem = output_folder_problem(out) if bag.exists() else None   # a missing bag: its own error below
    if problem:   # before the bag is read
        parser.error(f'argument -o/--out: {problem}' if args.out else problem)
    try:
        result = analyze_bag(bag, out, args.mission)
    except (BagError, MissionConfigError, ValueError, OSError) as exc:   # OSError: e.g. the disk filled up
        print(f'analyze: error: {exc}', file=sys.stderr)
        return 1
    final = result.get('final') or {}
    print(json.dumps({'report': result['report_png'], 'metrics': str(out / 'metrics.json'),
                      'fused_map_source': result['fused_map_source'], 'final': final}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
