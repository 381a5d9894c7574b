"""`sros2_policy`: write the SROS2 access-control policy of a mission graph, and on a full ROS 2 install its
keystore (see uav_ipp_train.bringup.sros2_policy and docs/security.md)."""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_train.bringup.launcher import default_mission_file, prepare_mission
from uav_ipp_train.bringup.sros2_policy import enclave_labels, graph_policy


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='sros2_policy', description='Write the SROS2 policy (who may publish and '
                                     'subscribe what) of a mission graph; with --keystore also generate the keystore, '
                                     'enclaves and signed permissions (needs `ros2 security`, a full ROS 2 install).')
    parser.add_argument('--mission', default=None, help='mission YAML (default: the shipped one): sets the team size')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='mission override')
    parser.add_argument('-o', '--output', default='uav_ipp_policy.xml', help='policy file to write')
    parser.add_argument('--keystore', default='', help='also run `ros2 security generate_artifacts` into this folder')
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config, _ = prepare_mission(args.mission or default_mission_file(), args.set)
    except MissionConfigError as error:
        print(f'sros2_policy: {error}', file=sys.stderr)
        return 2
    with atomic_write(args.output, 'w') as f:
        f.write(graph_policy(config.n_agents))
    print(f'sros2_policy: {args.output}: enclaves {", ".join(enclave_labels(config.n_agents))} (under /uav_ipp)')
    if not args.keystore:
        return 0
    ros2 = shutil.which('ros2')
    if ros2 is None:
        print('sros2_policy: --keystore needs `ros2 security` (package sros2, a full ROS 2 install); the PyPI '
              'toolchain this project installs has neither it nor DDS security plugins (docs/security.md)',
              file=sys.stderr)
        return 2
    command = [ros2, 'security', 'generate_artifacts', '-k', os.path.abspath(args.keystore), '-p',
               os.path.abspath(args.output)]
    print('sros2_policy: ' + ' '.join(command), flush=True)
    return subprocess.call(command)


if __name__ == '__main__':
    sys.exit(main())
