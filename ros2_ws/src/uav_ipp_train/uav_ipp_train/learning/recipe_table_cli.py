"""`recipe_table`: the final training reward of every grid cell at every recipe, from the studies' records.

Reads every ``evaluation.json`` under the given folders (as `experiments` writes them) and prints
`experiments.recipe_table`: docs/experiments/README.md's "At a glance" table, which a test checks against
the committed records.

    recipe_table docs/experiments
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from uav_ipp_agent.encoders import ENCODER_KINDS
from uav_ipp_sim.terrain import GENERATED_SCENARIOS
from uav_ipp_train.cli_args import positive_int
from uav_ipp_train.learning.experiments import recipe_table


def studies_under(folders: list[Path]) -> list[dict]:
    """Every experiments study (an ``evaluation.json`` with across-seeds rows) under ``folders``, sorted by path
    (on a tie of seeds the first study by path gives a cell's figure). Raises ValueError naming a file that is
    not JSON: a table missing a study would read as complete."""
    studies = []
    for path in sorted(p for folder in folders for p in folder.rglob('evaluation.json')):
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ValueError(f'{path}: not a readable evaluation.json ({error})') from None
        if isinstance(record, dict) and record.get('across_seeds'):
            studies.append(record)
    return studies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='recipe_table', description=__doc__.splitlines()[0])
    parser.add_argument('folders', nargs='+', type=Path, help='folders searched for evaluation.json')
    parser.add_argument('--min-seeds', type=positive_int, default=3,
                        help='a cell with fewer seeds says how many it has')
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.folders if not f.is_dir()]
    if missing:
        parser.error(f"not a folder: {', '.join(missing)}")
    try:
        studies = studies_under(args.folders)
    except ValueError as error:
        print(f'recipe_table: {error}', file=sys.stderr)
        return 2
    if not studies:
        print(f"recipe_table: no evaluation.json with across-seeds rows under {', '.join(map(str, args.folders))}",
              file=sys.stderr)
        return 1
    sys.stdout.write(recipe_table(studies, GENERATED_SCENARIOS, ENCODER_KINDS, args.min_seeds))
    return 0


if __name__ == '__main__':
    sys.exit(main())
