"""Helpers of the graph tests: run the `mission` launcher and the probe, collect outputs and records."""
import json
import pathlib
import subprocess
import sys

import numpy as np

PROBE = pathlib.Path(__file__).parent / 'graph_probe.py'


def start_mission(run_dir, ros_env, overrides, *extra):
    planner = [] if '--planner' in extra else ['--planner', 'greedy']  # fast to start; tests pick coma explicitly
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir),
               '--domain-id', ros_env['ROS_DOMAIN_ID'], '--timeout', '90', *planner, *extra]
    for item in overrides:
        command += ['--set', item]
    return subprocess.Popen(command, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(mission, run_dir, probe=None):
    """Wait for the launcher (and the probe); returns (launcher output, probe report or None)."""
    try:
        output, _ = mission.communicate(timeout=150)
        report = None
        if probe is not None:
            probe_out, probe_err = probe.communicate(timeout=30)
            assert probe.returncode == 0, f'probe:\n{probe_out}\n{probe_err}'
            report = json.loads(probe_out.strip().splitlines()[-1])
    finally:
        for process in (mission, probe):
            if process is not None and process.poll() is None:
                process.kill()
    logs = '\n'.join(f'--- {p.name}\n{p.read_text()}' for p in sorted((run_dir / 'logs').glob('*.log')))
    return output + '\n' + logs, report


def start_probe(ros_env, run_dir, n_agents, *args):
    return subprocess.Popen([sys.executable, str(PROBE), '--n-agents', str(n_agents), '--run-dir', str(run_dir),
                             '--timeout', '80', *args], env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def agent_record(run_dir, uav):
    with np.load(run_dir / 'agents' / f'uav{uav}.npz') as record:
        return {name: record[name].copy() for name in record.files}
