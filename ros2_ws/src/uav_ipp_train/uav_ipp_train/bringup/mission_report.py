"""The report of one graph mission's run folder (see bringup/launcher.py): metrics.json and report.png.

Metrics (uav_ipp_sim.metrics) of the fused global map (every UAV's measurements, as the in-process
env's global map) and of each UAV's own belief, against the ground truth in the sim's record; the
ROI entropy after every step; wall times (start-up, mission), per-step latency (step published -> all
goal poses received), comms volume, and CPU / RSS of every process.

In lock-step the sim fuses the global map itself. In drivers mode the sim streams frames and cannot know
which of them the agents measured, so the global map is rebuilt here from every agent's own measurement
patches (its record's `own_patch_*`, the packets it sent), fused step by step with the agents' own fusion
(`uav_ipp_agent.packets.fuse_patches`); for two-valued accuracy images that quantization is exact.
"""
from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.belief import TOTAL_INTEREST_ENTROPY, BeliefStack, probability
from uav_ipp_agent.lattice import Lattice
from uav_ipp_agent.mission import MissionConfigError, load_mission
from uav_ipp_agent.packets import fuse_patches, unpack_patches
from uav_ipp_sim.metrics import mission_metrics

AGENT_COUNTERS = ('rejected_images', 'rejected_poses', 'rejected_packets', 'fused_packets', 'duplicate_packets',
                  'conflicting_packets', 'unauthenticated_messages', 'publisher_alarms', 'authenticated')


def _load_npz(path: pathlib.Path) -> dict:
    with np.load(path, allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


def load_run(run_dir) -> dict:
    """The records of a run folder: 'mission' (sim), 'agents' {uav: record}, 'comms', 'processes'."""
    run_dir = pathlib.Path(run_dir)
    run = {'mission': _load_npz(run_dir / 'mission_record.npz'), 'agents': {}, 'comms': {}, 'processes': {}}
    for path in sorted((run_dir / 'agents').glob('uav*.npz')):
        record = _load_npz(path)
        run['agents'][int(record['uav_id'])] = record
    for key, name in (('comms', 'comms.json'), ('processes', 'processes.json')):
        if (run_dir / name).is_file():
            run[key] = json.loads((run_dir / name).read_text())
    if str(run['mission'].get('mode', 'lockstep')) == 'drivers':
        try:
            config = load_mission(run_dir / 'mission.yaml')
        except MissionConfigError:
            config = load_mission(None).replace(grid_size=int(run['mission']['truth'].shape[0]))
        run['mission'].update(team_map_from_agents(run['mission'], run['agents'], config))
    return run


def team_map_from_agents(mission: dict, agents: dict, config) -> dict:
    """Drivers mode: the global map, covered cells, ROI entropy per step and measurement positions
    (T + 1, N, 3) from the agents' own measurement patches (module doc)."""
    stack = BeliefStack(config, 1, pool_shape=None, n_interest_slots=1)
    stack.map_interest[0] = 0
    stack.set_interest(0, mission['interest'], refresh=False)
    stack.reset()
    seen = np.zeros(mission['truth'].shape, dtype=bool)
    by_step: dict[int, list] = {}
    for record in agents.values():
        steps = np.asarray(record.get('own_patch_step', np.zeros(0)), np.int64)
        for step, patch in zip(steps, unpack_patches(record, 'own_patch_')):
            by_step.setdefault(int(step), []).append(patch)
    interest_entropy = []
    for step in range(max(by_step, default=-1) + 1):
        for patch in by_step.get(step, []):
            fuse_patches(stack, 0, [patch])
            seen[patch.row0:patch.row0 + patch.codes.shape[0], patch.col0:patch.col0 + patch.codes.shape[1]] = True
        interest_entropy.append(float(stack.totals[0, TOTAL_INTEREST_ENTROPY]))
    lattice = Lattice.from_config(config)
    n = int(mission['n_agents'])
    length = max([len(r['nodes']) for r in agents.values()] + [1])
    positions = np.repeat(np.asarray(mission['start_positions'], np.float64)[None], length, axis=0)
    for uav, record in agents.items():
        nodes = np.asarray(record['nodes'], np.int64).reshape(-1, 3)
        if len(nodes) and uav < n:
            path = lattice.position(nodes)
            positions[:len(path), uav] = path
            positions[len(path):, uav] = path[-1]
    return {'global_logodds': stack.logodds[0].copy(), 'seen': seen,
            'interest_entropy': np.asarray(interest_entropy, np.float64), 'rewards': np.zeros(0),
            'positions': positions}


def _percentiles(values) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if not values.size:
        return {}
    return {'p50_s': float(np.percentile(values, 50)), 'p99_s': float(np.percentile(values, 99)),
            'mean_s': float(values.mean()), 'max_s': float(values.max()), 'n': int(values.size)}


def summarize(run: dict) -> dict:
    """Everything metrics.json holds (module doc)."""
    m = run['mission']
    truth, interest, seen = m['truth'], m['interest'], m['seen']
    interest_sum = float(interest.astype(np.float64).sum())
    agents = {}
    for uav, record in sorted(run['agents'].items()):
        own_seen = record['logodds'] != 0.0
        agents[f'uav{uav}'] = {**mission_metrics(record['logodds'], truth, interest, own_seen),
                               'steps': int(record['steps']),
                               **{name: record[name].item() for name in AGENT_COUNTERS if name in record}}
    times = run['processes'].get('times', {})
    timing = {'mission_s': float(m['wall_end'] - m['wall_start'])}
    if 'spawn' in times:
        timing['startup_s'] = float(m['wall_start'] - times['spawn'])
        if 'stopped' in times:
            timing['total_s'] = float(times['stopped'] - times['spawn'])
    timing['step_latency'] = _percentiles(m['step_latency_s'])
    processes = {label: {k: v for k, v in info.items() if k in ('cpu_s', 'peak_rss_mib', 'exit_code')}
                 for label, info in run['processes'].get('processes', {}).items()}
    roi = (m['interest_entropy'] / interest_sum).tolist() if interest_sum > 0 else []
    return {
        'mission': {'seed': int(m['seed']), 'scenario': str(m['scenario']), 'n_agents': int(m['n_agents']),
                    'budget': int(m['budget']), 'steps': int(m['steps']), 'phase': str(m['phase']),
                    'failed_agents': m['failed_agents'].tolist(), 'invalid_goals': m['invalid_goals'].tolist(),
                    'publisher_alarms': int(m.get('publisher_alarms', 0)),
                    'authenticated': bool(m.get('authenticated', False)),
                    'unauthenticated_messages': int(m.get('unauthenticated_messages', 0)),
                    'rejected_goals': [int(v) for v in m.get('rejected_goals', [])]},
        'global': mission_metrics(m['global_logodds'], truth, interest, seen),
        'agents': agents,
        'roi_entropy_per_step': roi,
        'rewards': m['rewards'].tolist(),
        'timing': timing,
        'comms': run['comms'],
        'processes': processes,
    }


def plot_report(run: dict, summary: dict, path) -> None:
    """report.png: ground truth, fused map with every UAV's path, entropy over the steps, metrics."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt

    m = run['mission']
    area = float(m['area_size'])
    extent = (0.0, area, 0.0, area)
    positions = m['positions']                                  # (T + 1, N, 3)
    colours = plt.get_cmap('tab10')
    fig, axes = plt.subplots(2, 2, figsize=(11, 10))
    ax = axes[0, 0]
    ax.imshow(m['truth'], origin='lower', extent=extent, cmap='Greens', vmin=0, vmax=1.4)
    ax.set_title(f'ground truth ({summary["mission"]["scenario"]}, seed {summary["mission"]["seed"]})')
    ax = axes[0, 1]
    image = ax.imshow(probability(m['global_logodds']), origin='lower', extent=extent, cmap='viridis', vmin=0, vmax=1)
    fig.colorbar(image, ax=ax, fraction=0.046, label='P(target)')
    for i in range(positions.shape[1]):
        xy = positions[:, i, :2]
        colour = colours(i % 10)
        ax.plot(xy[:, 0], xy[:, 1], '-', color=colour, lw=2, label=f'uav{i}')
        ax.scatter(xy[:, 0], xy[:, 1], s=12 + 6 * positions[:, i, 2], color=colour, edgecolor='white', zorder=3)
        ax.plot(*xy[0], marker='s', color=colour, ms=9, mec='black')
    for i in summary['mission']['failed_agents']:
        ax.plot(*positions[-1, i, :2], marker='x', color='red', ms=14, mew=3)
    ax.set_xlim(-1, area + 1)
    ax.set_ylim(-1, area + 1)
    ax.legend(loc='upper right', fontsize=8)
    ax.set_title('fused map and paths (square: start, dot size: altitude)')
    for a in axes[0]:
        a.set_xlabel('x east (m)')
        a.set_ylabel('y north (m)')
    ax = axes[1, 0]
    ax.plot(summary['roi_entropy_per_step'], 'k-o', lw=2, label='fused map, ROI entropy')
    for uav, record in sorted(run['agents'].items()):
        ax.plot(np.asarray(record['map_entropy']) / math.log(2.0), '--', color=colours(uav % 10),
                label=f'uav{uav} own map, mean entropy')
    ax.set_xlabel('mission step')
    ax.set_ylabel('entropy (bits per cell)')
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title('entropy over the steps')
    ax = axes[1, 1]
    ax.axis('off')
    g, t = summary['global'], summary['timing']
    lines = [f'UAVs {summary["mission"]["n_agents"]}, budget {summary["mission"]["budget"]}, '
             f'steps {summary["mission"]["steps"]} ({summary["mission"]["phase"]})',
             f'failed UAVs: {summary["mission"]["failed_agents"] or "none"}', '',
             'fused map: ' + ', '.join(f'{k} {v:.3f}' for k, v in g.items()), '']
    for name, a in summary['agents'].items():
        lines.append(f'{name}: ROI entropy {a["roi_entropy"]:.3f}, F1 {a["f1"]:.3f}, '
                     f'fused {a.get("fused_packets", 0)}, '
                     f'rejected {a.get("rejected_images", 0)}/{a.get("rejected_poses", 0)}/'
                     f'{a.get("rejected_packets", 0)}')
    lines.append('')
    if 'startup_s' in t:
        lines.append(f'start-up {t["startup_s"]:.1f} s, mission {t["mission_s"]:.2f} s')
    if t.get('step_latency'):
        lines.append(f'step latency p50 {1e3 * t["step_latency"]["p50_s"]:.1f} ms, '
                     f'p99 {1e3 * t["step_latency"]["p99_s"]:.1f} ms')
    if summary['comms']:
        c = summary['comms']
        lines.append(f'comms: {c["packet_bytes_mean"]:.0f} B per packet vs {c["full_map_bytes_int8"]} B '
                     'for a full map (int8)')
    ax.text(0, 1, '\n'.join(lines), va='top', family='monospace', fontsize=8)
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, format='png', dpi=90)
    plt.close(fig)


def write_report(run_dir) -> dict:
    """Write metrics.json and report.png into a run folder; returns the summary."""
    run_dir = pathlib.Path(run_dir)
    run = load_run(run_dir)
    summary = summarize(run)
    with atomic_write(run_dir / 'metrics.json', 'w') as f:
        json.dump(summary, f, indent=2)
    plot_report(run, summary, run_dir / 'report.png')
    return summary
