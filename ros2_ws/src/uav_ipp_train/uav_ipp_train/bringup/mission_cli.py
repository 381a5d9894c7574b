"""`mission`: run one mission as a ROS 2 graph of separate OS processes (see bringup/launcher.py)."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pathlib
import sys
import time

import yaml
from ament_index_python.packages import PackageNotFoundError

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.mission import MissionConfig, MissionConfigError
from uav_ipp_agent.onboard import PLANNER_NAMES
from uav_ipp_train.bringup.launcher import (
    GraphOptions,
    MissionLauncher,
    default_mission_file,
    executable_path,
    lease_ros_domain,
    mission_graph,
    prepare_mission,
    team_fits,
    team_key,
)
from uav_ipp_train.cli_args import fraction, nonnegative_float, nonnegative_int, positive_float, ros_domain_id


def _run_dir_problem(run_dir: str) -> str:
    """'' when `run_dir` ('' = a fresh one under --runs-dir) may take this run's records; else why not.

    A run folder holds one mission's records (launcher.py's module doc): an existing folder that is not empty
    is refused, as `ros2 bag record -o` refuses an existing bag folder, so no earlier run is overwritten."""
    if not run_dir:
        return ''
    path = pathlib.Path(run_dir)
    try:
        if not path.exists():
            return ''
        if not path.is_dir():
            return f'--run-dir {path} exists and is not a folder'
        if any(path.iterdir()):
            return (f'--run-dir {path} already exists and is not empty (an earlier run\'s records?): name a new '
                    'folder, or leave --run-dir out for a fresh one under --runs-dir')
    except OSError as error:
        return f'--run-dir {path}: {error}'
    return ''


def _claim_run_dir(args, config: MissionConfig) -> pathlib.Path:
    """Create the run folder and claim it by creating its mission.yaml exclusively, so two runs started at
    once never share a folder; MissionConfigError when the folder is taken after all (main checked it)."""
    if args.run_dir:
        path = pathlib.Path(args.run_dir).resolve()
        path.mkdir(parents=True, exist_ok=True)
    else:
        name = f'{time.strftime("%Y%m%d-%H%M%S")}-seed{config.seed}-{args.planner}'
        pathlib.Path(args.runs_dir).mkdir(parents=True, exist_ok=True)
        k = 0
        while True:
            path = (pathlib.Path(args.runs_dir) / (f'{name}-{k}' if k else name)).resolve()
            try:
                path.mkdir()
                break
            except FileExistsError:
                k += 1
    try:
        os.close(os.open(path / 'mission.yaml', os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
    except FileExistsError:
        raise MissionConfigError(f'run folder {path} was taken by another run: name a new folder') from None
    return path


def _mission_started(record_path: pathlib.Path) -> bool:
    """A record exists and has at least one step measured (a report would show something)."""
    if not record_path.is_file():
        return False
    import numpy as np
    with np.load(record_path) as record:
        return str(record['phase']) != 'waiting'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='mission', description='Run one simulated multi-UAV mission as a ROS 2 graph (sim_node, comms_relay, '
        'one agent_node per UAV, each its own process) and write a run folder with a report.')
    parser.add_argument('--mission', default=None, help='mission YAML (default: the shipped config/mission.yaml)')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a mission field, e.g. --set budget=4 --set scenario.name=corner')
    parser.add_argument('--planner', default=GraphOptions.planner, choices=PLANNER_NAMES)
    parser.add_argument('--policy', default='', help='policy artifact for --planner coma (default: the shipped one)')
    parser.add_argument('--encoder', default='', help='encoder artifact for --planner coma (default: the recorded one)')
    parser.add_argument('--drop-probability', type=fraction, default=GraphOptions.drop_probability,
                        help='relay: per-delivery loss probability')
    parser.add_argument('--latency', type=nonnegative_float, default=GraphOptions.latency,
                        help='relay: delivery delay (s)')
    parser.add_argument('--goal-timeout', type=positive_float, default=GraphOptions.goal_timeout,
                        help='sim: s a UAV has to answer a step')
    parser.add_argument('--round-timeout', type=positive_float, default=GraphOptions.round_timeout,
                        help='relay: s to wait for a step\'s packets')
    parser.add_argument('--comms-wait-timeout', type=positive_float, default=GraphOptions.comms_wait_timeout,
                        help='agents: s to wait for the round-end marker')
    parser.add_argument('--startup-timeout', type=positive_float, default=GraphOptions.startup_timeout,
                        help='sim: s to wait for the graph')
    parser.add_argument('--min-step-period', type=nonnegative_float, default=GraphOptions.min_step_period,
                        help='sim: wall s a step lasts at least (e.g. 1.0 to follow the mission live)')
    parser.add_argument('--timeout', type=positive_float, default=600.0, help='s before the whole mission is given up')
    parser.add_argument('--runs-dir', default='runs', help='parent of the run folder (default: runs/)')
    parser.add_argument('--run-dir', default='',
                        help='exact run folder, new or empty: an earlier run\'s folder is refused (exit 2) '
                             '(default: a fresh runs/<time>-seed<k>-<planner>)')
    parser.add_argument('--domain-id', type=ros_domain_id, default=None,
                        help='ROS_DOMAIN_ID of the graph (default: $ROS_DOMAIN_ID, else a free one leased for the run)')
    parser.add_argument('--mode', choices=('lockstep', 'drivers'), default=GraphOptions.mode,
                        help='lockstep (one image per step) or drivers (pose and camera streams, kinematics, TF; '
                             'docs/drivers.md)')
    parser.add_argument('--real-time-factor', type=positive_float, default=GraphOptions.real_time_factor,
                        help='drivers mode: sim seconds per wall second (default 4)')
    parser.add_argument('--sim-timeout', type=positive_float, default=GraphOptions.sim_timeout,
                        help='agents and relay: s without the sim before they write their records and end')
    parser.add_argument('--observers', type=nonnegative_int, default=0,
                        help='the sim waits for this many more observers (e.g. a live trainer) on every UAV\'s topics')
    parser.add_argument('--record', action='store_true', help='also record a rosbag2 (mcap) of the mission topics')
    parser.add_argument('--no-report', action='store_true', help='skip metrics.json and report.png')
    parser.add_argument('--force', action='store_true', help='start a team larger than the free memory holds')
    parser.add_argument('--team-key', default='', metavar='FILE|none',
                        help='team key file every node signs and checks team messages with (default: a fresh key '
                             'in the run folder, team.key); "none" runs unauthenticated, which every node reports')
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.domain_id is None and os.environ.get('ROS_DOMAIN_ID'):
        try:
            args.domain_id = ros_domain_id(os.environ['ROS_DOMAIN_ID'])
        except argparse.ArgumentTypeError as error:
            parser.error(f'ROS_DOMAIN_ID: {error}')
    try:
        problem = _run_dir_problem(args.run_dir)   # before anything starts: an earlier run's records stay
        if problem:
            raise MissionConfigError(problem)
        mission_file = args.mission or default_mission_file()
        config, ros_parameters = prepare_mission(mission_file, args.set)
        if not args.round_timeout < args.comms_wait_timeout < args.goal_timeout:
            # A slow round must end at the relay before the agents stop waiting for it, and the agents
            # must decide before the sim gives up on them.
            raise MissionConfigError(f'timeouts must satisfy --round-timeout ({args.round_timeout:g}) < '
                                     f'--comms-wait-timeout ({args.comms_wait_timeout:g}) < '
                                     f'--goal-timeout ({args.goal_timeout:g})')
        too_big = '' if args.force else team_fits(config.n_agents)
        if too_big:
            raise MissionConfigError(f'n_agents: {too_big}')
        executables = {(s.package, s.executable) for s in mission_graph(config, GraphOptions())}
        if args.record:
            executables.add(('uav_ipp_train', 'record'))
        for package, exe in sorted(executables):
            if not executable_path(package, exe).is_file():
                raise MissionConfigError(f'{package} {exe} is not installed ({executable_path(package, exe)}): '
                                         'run `make setup`')
    except (MissionConfigError, PackageNotFoundError) as error:
        print(f'mission: {error}', file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        domain_id = args.domain_id if args.domain_id is not None else stack.enter_context(lease_ros_domain())
        return _run(args, config, ros_parameters, domain_id)


def graph_options(args, output_dir: str) -> GraphOptions:
    """The GraphOptions of a parsed command line (the launch file builds its own from the same defaults)."""
    return GraphOptions(planner=args.planner, policy_path=os.path.abspath(args.policy) if args.policy else '',
                        encoder_path=os.path.abspath(args.encoder) if args.encoder else '',
                        drop_probability=args.drop_probability, latency=args.latency,
                        goal_timeout=args.goal_timeout, round_timeout=args.round_timeout,
                        comms_wait_timeout=args.comms_wait_timeout, startup_timeout=args.startup_timeout,
                        min_step_period=args.min_step_period,
                        extra_subscribers=max(args.observers, 0) + (1 if args.record else 0),
                        output_dir=output_dir, mode=args.mode, real_time_factor=args.real_time_factor,
                        sim_timeout=args.sim_timeout)


def _run(args, config: MissionConfig, ros_parameters: dict, domain_id: int) -> int:
    try:
        run_dir = _claim_run_dir(args, config)
        run_mission_file = run_dir / 'mission.yaml'
        with atomic_write(run_mission_file, 'w') as f:
            yaml.safe_dump(ros_parameters, f, sort_keys=False)
        key_file = team_key(args.team_key, str(run_dir))
    except (MissionConfigError, OSError) as error:
        print(f'mission: {error}', file=sys.stderr)
        return 2
    options = dataclasses.replace(graph_options(args, str(run_dir)), team_key_file=key_file)
    launcher = MissionLauncher(run_dir, str(run_mission_file), mission_graph(config, options), domain_id, args.record)
    print(f'mission: {config.n_agents} UAVs, seed {config.seed}, scenario {config.scenario.name}, planner '
          f'{args.planner}, budget {config.budget}, {args.mode} mode; ROS_DOMAIN_ID={domain_id}; run folder {run_dir}; '
          + (f'team key {key_file}' if key_file else 'UNAUTHENTICATED (--team-key none)'), flush=True)
    code = None
    try:
        launcher.start()
        code = launcher.wait(args.timeout)
    except MissionConfigError as error:  # the run folder holds an earlier run's logs or bag: nothing started
        print(f'mission: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('mission: interrupted, stopping the graph', file=sys.stderr)
    finally:
        launcher.stop()
    if code is None:
        print(f'mission: did not finish (timeout {args.timeout:g} s or interrupted); logs in {run_dir / "logs"}',
              file=sys.stderr)
    elif code != 0:
        print(f'mission: the sim ended with code {code} (aborted); logs in {run_dir / "logs"}', file=sys.stderr)
    if not args.no_report and _mission_started(run_dir / 'mission_record.npz'):
        from uav_ipp_train.bringup.mission_report import write_report  # matplotlib: only when a report is made
        summary = write_report(run_dir)
        print(f'mission: report {run_dir / "report.png"}, metrics {run_dir / "metrics.json"}')
        print('mission: ' + ', '.join(f'{k} {v:.4f}' for k, v in summary['global'].items()))
    print(f'mission: run folder {run_dir}')
    return 0 if code == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
