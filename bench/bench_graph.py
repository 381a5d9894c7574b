"""The ROS graph under load: demo wall time (start-up vs mission), per-step latency for 4 and 8 UAVs,
comms bytes per step vs sending the full map, agent node CPU (whole process, and per step between
'ready' and 'done') and RSS -> bench-results/graph.json.

Each figure comes from real missions run with the `mission` launcher (separate processes, DDS on
loopback, the shipped mission YAML, greedy planner). Step latency = sim publishes a step's images ->
it has every live UAV's goal pose (the last step: -> every DONE status).

    python bench/bench_graph.py [--teams 4 8] [--repeats 1]
"""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from benchlib import write_report  # noqa: E402

from uav_ipp_train.bringup.launcher import lease_ros_domain  # noqa: E402
from uav_ipp_train.bringup.loopback import loopback_env  # noqa: E402


def agent_mission_cpu(run_dir: pathlib.Path) -> list[float]:
    """CPU seconds each agent process spent between 'ready' and 'done' (the mission itself)."""
    cpu = []
    for path in sorted((run_dir / 'agents').glob('uav*.npz')):
        with np.load(path) as record:
            cpu.append(float(record['cpu_s_mission']))
    return cpu


def run_mission(run_dir: pathlib.Path, n_agents: int, seed: int, domain_id: int) -> dict:
    env = loopback_env(domain_id)
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir),
               '--planner', 'greedy', '--set', f'n_agents={n_agents}', '--set', f'seed={seed}',
               '--domain-id', str(domain_id)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    if result.returncode != 0:
        raise RuntimeError(f'mission failed:\n{result.stdout}\n{result.stderr}')
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    with np.load(run_dir / 'mission_record.npz') as record:
        metrics['step_latency_s'] = record['step_latency_s'].tolist()
    metrics['agent_mission_cpu_s'] = agent_mission_cpu(run_dir)
    return metrics


def summarize(runs: list[dict]) -> dict:
    latencies = np.concatenate([r['step_latency_s'] for r in runs])
    agents = [info for r in runs for label, info in r['processes'].items() if label.startswith('uav')]
    steps = [r['mission']['steps'] for r in runs]
    comms = [r['comms'] for r in runs]
    bytes_per_step = [v for c in comms for v in c['bytes_per_step'].values()]
    full_int8 = comms[0]['full_map_bytes_int8']
    n = runs[0]['mission']['n_agents']
    return {
        'n_agents': n, 'missions': len(runs), 'steps_per_mission': steps[0],
        'startup_s': float(np.mean([r['timing']['startup_s'] for r in runs])),
        'mission_s': float(np.mean([r['timing']['mission_s'] for r in runs])),
        'total_wall_s': float(np.mean([r['timing']['total_s'] for r in runs])),
        'step_latency_ms': {'p50': float(1e3 * np.percentile(latencies, 50)),
                            'p99': float(1e3 * np.percentile(latencies, 99)),
                            'mean': float(1e3 * latencies.mean()), 'max': float(1e3 * latencies.max()),
                            'samples': int(latencies.size)},
        'comms': {'packet_bytes_mean': float(np.mean([c['packet_bytes_mean'] for c in comms])),
                  'team_bytes_per_step_mean': float(np.mean(bytes_per_step)),
                  'full_map_bytes_int8': full_int8, 'full_map_bytes_float32': comms[0]['full_map_bytes_float32'],
                  'team_full_maps_bytes_per_step_int8': n * full_int8,
                  'ratio_patch_vs_full_map_int8': float(np.mean([c['packet_bytes_mean'] for c in comms]) / full_int8),
                  'forwarded_packets_per_step': float(np.mean([c['counts']['forwarded'] / (s + 1)
                                                               for c, s in zip(comms, steps)]))},
        'agent_node': {'cpu_s_mean': float(np.mean([a['cpu_s'] for a in agents])),
                       'mission_cpu_ms_per_step': float(1e3 * np.mean([c / (s + 1) for r, s in zip(runs, steps)
                                                                       for c in r['agent_mission_cpu_s']])),
                       'cpu_s_max': float(np.max([a['cpu_s'] for a in agents])),
                       'peak_rss_mib_mean': float(np.mean([a['peak_rss_mib'] for a in agents])),
                       'peak_rss_mib_max': float(np.max([a['peak_rss_mib'] for a in agents]))},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--teams', type=int, nargs='+', default=[4, 8])
    parser.add_argument('--repeats', type=int, default=1, help='missions per team size (seeds 0, 1, ...)')
    args = parser.parse_args()
    figures = {'planner': 'greedy', 'mission_yaml': 'uav_ipp_agent/config/mission.yaml', 'teams': {}}
    # A domain no concurrent test or mission holds (DDS isolates graphs on one machine only by domain).
    preferred = int(os.environ.get('ROS_DOMAIN_ID', 42))
    with lease_ros_domain(preferred) as domain, tempfile.TemporaryDirectory(prefix='bench-graph-') as tmp:
        for n in args.teams:
            runs = [run_mission(pathlib.Path(tmp) / f'n{n}-s{seed}', n, seed, domain) for seed in range(args.repeats)]
            figures['teams'][str(n)] = summary = summarize(runs)
            print(f'{n} UAVs: start-up {summary["startup_s"]:.1f} s, mission {summary["mission_s"]:.2f} s, '
                  f'step latency p50 {summary["step_latency_ms"]["p50"]:.1f} ms p99 '
                  f'{summary["step_latency_ms"]["p99"]:.1f} ms, packet {summary["comms"]["packet_bytes_mean"]:.0f} B '
                  f'vs full map {summary["comms"]["full_map_bytes_int8"]} B, agent CPU '
                  f'{summary["agent_node"]["cpu_s_mean"]:.2f} s '
                  f'({summary["agent_node"]["mission_cpu_ms_per_step"]:.1f} ms per step in the mission), '
                  f'RSS {summary["agent_node"]["peak_rss_mib_mean"]:.0f} MiB',
                  flush=True)
    if '4' in figures['teams']:
        four = figures['teams']['4']
        figures['demo'] = {'startup_s': four['startup_s'], 'mission_s': four['mission_s'],
                           'total_wall_s': four['total_wall_s']}
    write_report('graph', figures)
    return 0


if __name__ == '__main__':
    sys.exit(main())
