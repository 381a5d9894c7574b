"""Drivers mode under load: 4-UAV missions of the shipped mission YAML with the sim streaming like real drivers
(pose 25 Hz, camera 12 Hz per UAV, kinematics, TF) at the default real-time factor -> bench-results/drivers.json.

Per mission: wall time (start-up and mission), sim time, the achieved real-time factor; per agent: CPU
seconds of the mission, pose / image / packet messages handled per wall second, the decision latency inside
the state machine (measure + decide, perf_counter) and the cycle's counters. Also the mean final ROI entropy
and F1 against the lock-step missions of the same seeds and planner (in process: the lock-step graph is
bit-identical to it, tests/test_graph_parity.py).

    python bench/bench_drivers.py [--seeds 0 1] [--planner coma] [--real-time-factor 4]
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

from uav_ipp_sim.team_policies import make_team_policy  # noqa: E402
from uav_ipp_train.bringup.launcher import default_mission_file, lease_ros_domain, prepare_mission  # noqa: E402
from uav_ipp_train.bringup.loopback import loopback_env  # noqa: E402
from uav_ipp_train.learning.evaluation import run_missions  # noqa: E402


def run_mission(run_dir: pathlib.Path, seed: int, planner: str, rtf: float, domain_id: int) -> dict:
    env = loopback_env(domain_id)
    command = [sys.executable, '-m', 'uav_ipp_train.bringup.mission_cli', '--run-dir', str(run_dir), '--mode',
               'drivers', '--real-time-factor', str(rtf), '--planner', planner, '--set', f'seed={seed}',
               '--domain-id', str(domain_id)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    if result.returncode != 0:
        raise RuntimeError(f'mission failed:\n{result.stdout}\n{result.stderr}')
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    with np.load(run_dir / 'mission_record.npz') as sim:
        metrics['sim_time_s'] = float(sim['sim_time_s'])
    agents = []
    for path in sorted((run_dir / 'agents').glob('uav*.npz')):
        with np.load(path) as record:
            wall = float(record['wall_s_mission'])
            agents.append({'cpu_s_mission': float(record['cpu_s_mission']), 'wall_s_mission': wall,
                           'poses_per_s': float(record['handled_poses']) / wall,
                           'images_per_s': float(record['handled_images']) / wall,
                           'packets_per_s': float(record['handled_packets']) / wall,
                           'decision_latency_s': record['decision_latency_s'].tolist(),
                           'images_in_flight': int(record['images_in_flight']),
                           'measurements': int(record['measurements']), 'steps': int(record['steps'])})
    metrics['agent_runs'] = agents
    return metrics


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1])
    parser.add_argument('--planner', default='coma')
    parser.add_argument('--real-time-factor', type=float, default=4.0)
    args = parser.parse_args()
    preferred = int(os.environ.get('ROS_DOMAIN_ID', 43))
    runs = []
    with lease_ros_domain(preferred) as domain, tempfile.TemporaryDirectory(prefix='bench-drivers-') as tmp:
        for seed in args.seeds:
            runs.append(run_mission(pathlib.Path(tmp) / f's{seed}', seed, args.planner, args.real_time_factor, domain))
            r = runs[-1]
            print(f'seed {seed}: mission {r["timing"]["mission_s"]:.1f} s wall for {r["sim_time_s"]:.1f} s of sim time '
                  f'(start-up {r["timing"]["startup_s"]:.1f} s), ROI entropy {r["global"]["roi_entropy"]:.3f}, '
                  f'F1 {r["global"]["f1"]:.3f}', flush=True)
    agents = [a for r in runs for a in r['agent_runs']]
    latencies = np.concatenate([a['decision_latency_s'] for a in agents])
    config, _ = prepare_mission(default_mission_file())
    lockstep = run_missions(config, make_team_policy(args.planner, config), list(args.seeds), n_envs=len(args.seeds))
    figures = {
        'planner': args.planner, 'seeds': args.seeds, 'n_agents': config.n_agents, 'budget': config.budget,
        'real_time_factor': args.real_time_factor,
        'mission_wall_s': float(np.mean([r['timing']['mission_s'] for r in runs])),
        'startup_s': float(np.mean([r['timing']['startup_s'] for r in runs])),
        'sim_time_s': float(np.mean([r['sim_time_s'] for r in runs])),
        'achieved_real_time_factor': float(np.mean([r['sim_time_s'] / r['timing']['mission_s'] for r in runs])),
        'agent': {'cpu_s_mission_mean': float(np.mean([a['cpu_s_mission'] for a in agents])),
                  'cpu_share_of_one_core': float(np.mean([a['cpu_s_mission'] / a['wall_s_mission'] for a in agents])),
                  'poses_per_s': float(np.mean([a['poses_per_s'] for a in agents])),
                  'images_per_s': float(np.mean([a['images_per_s'] for a in agents])),
                  'packets_per_s': float(np.mean([a['packets_per_s'] for a in agents])),
                  'images_dropped_in_flight_per_measurement': float(np.mean(
                      [a['images_in_flight'] / max(a['measurements'], 1) for a in agents])),
                  'decision_latency_ms': {'p50': float(1e3 * np.percentile(latencies, 50)),
                                          'p99': float(1e3 * np.percentile(latencies, 99)),
                                          'max': float(1e3 * latencies.max()), 'samples': int(latencies.size)}},
        'quality': {'drivers_roi_entropy': float(np.mean([r['global']['roi_entropy'] for r in runs])),
                    'drivers_f1': float(np.mean([r['global']['f1'] for r in runs])),
                    'lockstep_roi_entropy': float(np.mean(lockstep.final('roi_entropy'))),
                    'lockstep_f1': float(np.mean(lockstep.final('f1')))},
    }
    a, q = figures['agent'], figures['quality']
    print(f'drivers mode, {config.n_agents} UAVs, budget {config.budget}, {args.planner}, real-time factor '
          f'{args.real_time_factor:g} (achieved {figures["achieved_real_time_factor"]:.2f}): mission '
          f'{figures["mission_wall_s"]:.1f} s wall ({figures["sim_time_s"]:.1f} s sim), start-up '
          f'{figures["startup_s"]:.1f} s; per agent CPU {a["cpu_s_mission_mean"]:.1f} s '
          f'({100 * a["cpu_share_of_one_core"]:.0f} % of a core), {a["poses_per_s"]:.0f} poses/s, '
          f'{a["images_per_s"]:.0f} images/s, {a["packets_per_s"]:.1f} packets/s handled; decision latency p50 '
          f'{a["decision_latency_ms"]["p50"]:.1f} ms p99 {a["decision_latency_ms"]["p99"]:.1f} ms; ROI entropy / F1 '
          f'drivers {q["drivers_roi_entropy"]:.3f} / {q["drivers_f1"]:.3f} vs lock-step '
          f'{q["lockstep_roi_entropy"]:.3f} / {q["lockstep_f1"]:.3f}', flush=True)
    write_report('drivers', figures)
    return 0


if __name__ == '__main__':
    sys.exit(main())
