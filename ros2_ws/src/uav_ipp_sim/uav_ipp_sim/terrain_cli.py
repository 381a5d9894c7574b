"""`render_terrain`: draw a scenario's ground truth and interest map to PNG (also a template for the
`image` scenario, whose red channel is the interest)."""
from __future__ import annotations

import argparse
import pathlib
import sys

import cv2
import numpy as np

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.mission import MissionConfigError, load_mission

from .terrain import SCENARIOS, make_terrain


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='render_terrain', description=__doc__)
    parser.add_argument('--mission', help='mission YAML (default: the agent package config/mission.yaml)')
    parser.add_argument('--scenario', choices=sorted(SCENARIOS), help='override the mission scenario')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', default='terrain.png', help='PNG path; red = interest, green = target')
    args = parser.parse_args(argv)
    try:
        config = load_mission(args.mission)
        if args.scenario:
            config = config.replace(scenario=config.scenario.__class__(
                **{**config.scenario.__dict__, 'name': args.scenario}))
        terrain = make_terrain(config, np.random.default_rng(args.seed))
    except (MissionConfigError, OSError, ValueError) as error:
        print(f'render_terrain: {error}', file=sys.stderr)
        return 1
    # BGR image, row 0 at the top = north edge, so flip the map's south-first rows.
    image = np.zeros((*terrain.target.shape, 3), dtype=np.uint8)
    image[..., 2] = np.round(terrain.interest * 255).astype(np.uint8)
    image[..., 1] = terrain.target * 255
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode('.png', image[::-1])
    if not ok:
        print('render_terrain: PNG encoding failed', file=sys.stderr)
        return 1
    with atomic_write(out) as handle:
        handle.write(encoded.tobytes())
    share = float(terrain.target.mean())
    print(f'render_terrain: {config.scenario.name} seed {args.seed}: target share {share:.3f} -> {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
