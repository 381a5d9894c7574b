"""Maps, paths, metric curves and evaluation metrics of a mission, from its bag alone (`analyze BAG`).

What is read (the topics of the README's node graph; decoded with the definitions stored in the bag):
* ground truth: the last `/ground_truth/map` (OccupancyGrid, target where value >= 50); the interest
  weights of the ROI entropy from the last `/ground_truth/interest` (OccupancyGrid, interest x 100)
  when recorded, else the truth itself (target cells weight 1, the rest 0);
* per UAV N: the last `/uavN/map` (OccupancyGrid of P(target) in percent, -1 = unknown = prior),
  its path (the last `/uavN/path`, else the distinct `/uavN/pose` positions, else the sender poses of
  its comms packets), its last `/uavN/status`;
* the fused team map, rebuilt from the radio patches: every CommsPacket on `/uavN/comms/out` and
  `/uavN/comms/in` that carries patches (the relay's round-end markers carry none), de-duplicated by
  (sender, sequence), added in mission-step order (then sender, sequence) to a prior log-odds map
  clipped at the mission's `belief.logodds_clip`. These are all
  measurements of all UAVs (each packet carries its sender's own measurements), i.e. the global map
  of the in-process environment (identical where the radio quantization is exact, which it is for
  two-valued accuracy images). Metric curves are computed after each mission step. Without radio
  patches the fused map is the most confident agent map per cell (largest |log-odds|), final only;
  `fused_map_source` in the JSON says which.
* `/mission/state` (seed, scenario, steps, failed agents).

Metrics (uav_ipp_sim.metrics, need the ground truth): ROI entropy, F1, RMSE, covered area.
Writes `<out>/report.png`, `<out>/metrics.json` and `<out>/maps.npz` (fused log-odds, truth,
interest, covered cells, per-UAV log-odds), each atomically. Works on unfinalized bags too.
No rclpy: runs anywhere the bag can be copied to.
"""
from __future__ import annotations

import io
import json
import pathlib
import re
from dataclasses import dataclass, field

import numpy as np

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.belief import BeliefStack, probability
from uav_ipp_agent.mission import BeliefConfig, MissionConfig, load_mission
from uav_ipp_agent.packets import CellPatch, fuse_patches, patch_problem
from uav_ipp_sim.metrics import METRIC_NAMES, mission_metrics
from uav_ipp_train.data.bag_io import BagReader

_UAV_TOPIC = re.compile(r'^/uav(\d+)/(.+)$')
TRUTH_TOPIC, INTEREST_TOPIC, STATE_TOPIC = '/ground_truth/map', '/ground_truth/interest', '/mission/state'


@dataclass
class GridInfo:
    """Geometry of an OccupancyGrid: cells per side, cell size (m), origin (m) in frame map."""

    width: int
    height: int
    resolution: float
    origin: tuple[float, float]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        x0, y0 = self.origin
        return x0, x0 + self.width * self.resolution, y0, y0 + self.height * self.resolution


@dataclass
class MissionRecording:
    """Everything `analyze` needs, extracted from one bag."""

    bag: str
    complete: bool
    truncated_bytes: int
    topic_counts: dict
    grid: GridInfo | None = None
    truth: np.ndarray | None = None          # (H, W) uint8
    interest: np.ndarray | None = None       # (H, W) float32 in [0, 1]
    interest_source: str = ''
    agent_maps: dict = field(default_factory=dict)     # uav -> (H, W) uint8-coded OccupancyGrid values
    paths: dict = field(default_factory=dict)          # uav -> (K, 3) positions, m
    path_sources: dict = field(default_factory=dict)
    statuses: dict = field(default_factory=dict)       # uav -> dict of the last AgentStatus
    packets: list = field(default_factory=list)        # (mission_step, sender, sequence, pose, patches)
    duplicate_packets: int = 0
    empty_packets: int = 0
    states: list = field(default_factory=list)         # dicts of MissionState
    mistyped: dict = field(default_factory=dict)       # topic -> (type in the bag, expected type): skipped


def _grid_info(msg) -> GridInfo:
    info = msg.info
    return GridInfo(int(info.width), int(info.height), float(info.resolution),
                    (float(info.origin.position.x), float(info.origin.position.y)))


def _grid_values(msg) -> np.ndarray:
    """OccupancyGrid data as (height, width) int8 (row-major, row = y: docs/conventions.md)."""
    data = np.asarray(msg.data, dtype=np.int8)
    height, width = int(msg.info.height), int(msg.info.width)
    if data.size != height * width:
        raise ValueError(f'OccupancyGrid of {data.size} cells, info says {height} x {width}')
    return data.reshape(height, width)


def occupancy_to_logodds(values: np.ndarray, clip: float) -> np.ndarray:
    """Log-odds of an OccupancyGrid of P(target) in percent; -1 (unknown) is the prior 0."""
    p = np.clip(values.astype(np.float64) / 100.0, 0.0, 1.0)
    with np.errstate(divide='ignore'):
        logodds = np.log(p) - np.log1p(-p)
    logodds = np.clip(logodds, -clip, clip)
    logodds[values < 0] = 0.0
    return logodds.astype(np.float32)


def _position(point) -> tuple[float, float, float]:
    return float(point.x), float(point.y), float(point.z)


def _distinct(points: list) -> np.ndarray:
    """Consecutive duplicates removed (a pose re-published while hovering is one path point)."""
    out = []
    for p in points:
        if not out or not np.allclose(out[-1], p, atol=1e-6):
            out.append(p)
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def load_recording(path) -> MissionRecording:
    """Read a mission bag (finalized or not) into a MissionRecording."""
    reader = BagReader(path)
    rec = MissionRecording(str(path), reader.complete, reader.truncated_bytes,
                           {name: t.count for name, t in reader.topics.items()}, mistyped=reader.mistyped)
    poses, path_msgs, seen_packets = {}, {}, set()
    wanted = [t for t in reader.topics if t in (TRUTH_TOPIC, INTEREST_TOPIC, STATE_TOPIC) or _UAV_TOPIC.match(t)]
    with reader:
        for message, msg in reader.decoded(wanted):
            topic = message.topic
            if topic == TRUTH_TOPIC:
                rec.grid = _grid_info(msg)
                rec.truth = (_grid_values(msg) >= 50).astype(np.uint8)
            elif topic == INTEREST_TOPIC:
                rec.interest = np.clip(_grid_values(msg).astype(np.float32) / 100.0, 0.0, 1.0)
                rec.interest_source = INTEREST_TOPIC
            elif topic == STATE_TOPIC:
                rec.states.append({'step': int(msg.step), 'phase': int(msg.phase), 'n_agents': int(msg.n_agents),
                                   'live_agents': [int(a) for a in msg.live_agents],
                                   'failed_agents': [int(a) for a in msg.failed_agents],
                                   'remaining_budget': [int(b) for b in msg.remaining_budget],
                                   'seed': int(msg.seed), 'scenario': str(msg.scenario)})
            else:
                match = _UAV_TOPIC.match(topic)
                uav, name = int(match.group(1)), match.group(2)
                if name == 'map' and message.msgtype == 'nav_msgs/msg/OccupancyGrid':
                    rec.agent_maps[uav] = _grid_values(msg)
                    rec.grid = rec.grid or _grid_info(msg)
                elif name == 'pose' and message.msgtype == 'geometry_msgs/msg/PoseStamped':
                    poses.setdefault(uav, []).append(_position(msg.pose.position))
                elif name == 'path' and message.msgtype == 'nav_msgs/msg/Path':
                    path_msgs[uav] = [_position(p.pose.position) for p in msg.poses]
                elif name == 'status' and message.msgtype == 'uav_ipp_msgs/msg/AgentStatus':
                    rec.statuses[uav] = {k: (v if isinstance(v, (int, float, str)) else str(v))
                                         for k, v in vars(msg).items() if k != 'header'}
                elif name in ('comms/out', 'comms/in') and message.msgtype == 'uav_ipp_msgs/msg/CommsPacket':
                    if not len(msg.patches):
                        rec.empty_packets += 1  # e.g. the relay's round-end markers
                        continue
                    key = (int(msg.sender_id), int(msg.sequence))
                    if key in seen_packets:
                        rec.duplicate_packets += 1
                        continue
                    seen_packets.add(key)
                    rec.packets.append((int(msg.mission_step), key[0], key[1],
                                        _position(msg.sender_pose.position), list(msg.patches)))
    rec.packets.sort(key=lambda p: p[:3])
    for uav in sorted(set(poses) | set(path_msgs) | {p[1] for p in rec.packets}):
        if path_msgs.get(uav):
            rec.paths[uav], rec.path_sources[uav] = np.asarray(path_msgs[uav]).reshape(-1, 3), 'path'
        elif poses.get(uav):
            rec.paths[uav], rec.path_sources[uav] = _distinct(poses[uav]), 'pose'
        else:
            rec.paths[uav] = _distinct([p[3] for p in rec.packets if p[1] == uav])
            rec.path_sources[uav] = 'comms'
    return rec


class PatchFusion:
    """The fused team map built from radio patches, one mission step at a time, through the agent's
    own fusion (`uav_ipp_agent.packets.fuse_patches`) into a one-map `BeliefStack`."""

    def __init__(self, shape: tuple[int, int], clip: float):
        if shape[0] != shape[1]:
            raise ValueError(f'maps are square; got {shape}')
        config = MissionConfig(grid_size=int(shape[0]), belief=BeliefConfig(logodds_clip=float(clip)))
        self.stack = BeliefStack(config, 1, pool_shape=None)
        self.seen = np.zeros(shape, dtype=bool)
        self.fused = 0
        self.rejected: list[str] = []

    @property
    def logodds(self) -> np.ndarray:
        return self.stack.logodds[0]

    def add(self, patch) -> bool:
        """Add one uav_ipp_msgs/MeasurementPatch; a malformed one is rejected (counted, with the reason)."""
        rows, cols = int(patch.rows), int(patch.cols)
        data = np.asarray(patch.data, dtype=np.int8)
        if data.size != rows * cols:
            self.rejected.append(f'{data.size} values for {rows} x {cols} cells')
            return False
        cell_patch = CellPatch(int(patch.origin_row), int(patch.origin_col), data.reshape(rows, cols),
                               float(patch.scale))
        problem = patch_problem(cell_patch, self.stack.config.grid_size)
        if problem:
            self.rejected.append(problem)
            return False
        fuse_patches(self.stack, 0, [cell_patch])
        self.seen[cell_patch.row0:cell_patch.row0 + rows, cell_patch.col0:cell_patch.col0 + cols] = True
        self.fused += 1
        return True


def most_confident(maps: list[np.ndarray]) -> np.ndarray:
    """Per cell, the log-odds of largest magnitude among the maps."""
    stack = np.stack(maps)
    index = np.abs(stack).argmax(axis=0)
    return np.take_along_axis(stack, index[None], axis=0)[0]


def analyze(rec: MissionRecording, clip: float) -> tuple[dict, dict]:
    """(metrics JSON dict, arrays for maps.npz and the report) of a recording."""
    shape = None
    if rec.truth is not None:
        shape = rec.truth.shape
    elif rec.agent_maps:
        shape = next(iter(rec.agent_maps.values())).shape
    interest = rec.interest
    interest_source = rec.interest_source
    if interest is None and rec.truth is not None:
        interest, interest_source = rec.truth.astype(np.float32), TRUTH_TOPIC
    agent_logodds = {uav: occupancy_to_logodds(v, clip) for uav, v in sorted(rec.agent_maps.items())}
    result = {
        'bag': rec.bag, 'bag_complete': rec.complete, 'truncated_bytes': rec.truncated_bytes,
        'skipped_topics': {t: {'type': found, 'expected': expected} for t, (found, expected) in rec.mistyped.items()},
        'topics': rec.topic_counts, 'has_ground_truth': rec.truth is not None, 'interest_source': interest_source,
        'logodds_clip': clip, 'grid': None if rec.grid is None else vars(rec.grid) | {'origin': list(rec.grid.origin)},
    }
    if rec.states:
        last = rec.states[-1]
        result['mission'] = {'seed': last['seed'], 'scenario': last['scenario'], 'n_agents': last['n_agents'],
                             'last_step': max(s['step'] for s in rec.states), 'phase': last['phase'],
                             'failed_agents': last['failed_agents']}
    have_truth = rec.truth is not None and shape is not None and rec.truth.shape == shape
    curves = {'step': [], **{name: [] for name in METRIC_NAMES}}
    fused, seen, source = None, None, None
    if rec.packets and shape is not None:
        fusion = PatchFusion(shape, clip)
        steps = sorted({p[0] for p in rec.packets})
        by_step = {s: [p for p in rec.packets if p[0] == s] for s in steps}
        for step in steps:
            for packet in by_step[step]:
                for patch in packet[4]:
                    fusion.add(patch)
            if have_truth:
                curves['step'].append(step)
                for name, value in mission_metrics(fusion.logodds, rec.truth, interest, fusion.seen).items():
                    curves[name].append(value)
        fused, seen, source = fusion.logodds, fusion.seen, 'comms_patches'
        result['patches'] = {'packets': len(rec.packets), 'duplicate_packets': rec.duplicate_packets,
                             'packets_without_patches': rec.empty_packets,
                             'fused': fusion.fused, 'rejected': len(fusion.rejected),
                             'rejections': sorted(set(fusion.rejected))[:10]}
    elif agent_logodds:
        fused = most_confident(list(agent_logodds.values()))
        seen, source = fused != 0, 'agent_maps'
    result['fused_map_source'] = source
    result['curves'] = curves if curves['step'] else {}
    result['final'] = (mission_metrics(fused, rec.truth, interest, seen)
                       if have_truth and fused is not None else {})
    agents = {}
    for uav in sorted(set(rec.paths) | set(agent_logodds) | set(rec.statuses)):
        entry = {'path': rec.paths.get(uav, np.zeros((0, 3))).tolist(), 'path_source': rec.path_sources.get(uav)}
        if uav in agent_logodds and have_truth:
            entry['final'] = mission_metrics(agent_logodds[uav], rec.truth, interest, agent_logodds[uav] != 0)
        if uav in rec.statuses:
            entry['status'] = rec.statuses[uav]
        agents[f'uav{uav}'] = entry
    result['agents'] = agents
    arrays = {'fused_logodds': fused, 'truth': rec.truth if have_truth else None, 'interest': interest,
              'covered': seen, **{f'uav{uav}_logodds': m for uav, m in agent_logodds.items()}}
    return result, {k: v for k, v in arrays.items() if v is not None}


def plot_report(rec: MissionRecording, result: dict, arrays: dict, path) -> pathlib.Path:
    """Ground truth and fused map with every UAV's path, per-UAV maps, metric curves."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from uav_ipp_train.plots import METRIC_LABELS, save_figure

    uavs = sorted(int(k[3:-8]) for k in arrays if k.startswith('uav') and k.endswith('_logodds'))
    fig = plt.figure(figsize=(13, 12))
    rows = fig.add_gridspec(3, 1, height_ratios=[1.25, 1.0, 0.8])
    extent = rec.grid.extent if rec.grid else None
    colors = plt.cm.tab10(np.arange(10))
    top = [fig.add_subplot(cell) for cell in rows[0].subgridspec(1, 3)]

    def draw_paths(ax, uavs_to_draw):
        for uav in uavs_to_draw:
            points = rec.paths.get(uav, np.zeros((0, 3)))
            if len(points):
                ax.plot(points[:, 0], points[:, 1], '-', color=colors[uav % 10], lw=1.5, label=f'uav{uav}')
                ax.scatter(points[:, 0], points[:, 1], s=4 + 1.5 * points[:, 2], color=colors[uav % 10], zorder=3)
                ax.plot(points[0, 0], points[0, 1], 'o', mfc='none', mec=colors[uav % 10], ms=9)
        if extent:
            ax.set_xlim(extent[0], extent[1])
            ax.set_ylim(extent[2], extent[3])

    panels = [('truth', 'ground truth (target)', 'Greens'), ('fused_logodds', f'fused P(target) '
              f'[{result.get("fused_map_source")}]', 'viridis'), ('covered', 'covered cells (blue)', 'Blues')]
    for ax, (key, title, cmap) in zip(top, panels):
        if key in arrays:
            image = probability(arrays[key]) if key == 'fused_logodds' else arrays[key]
            ax.imshow(image, origin='lower', extent=extent, cmap=cmap, vmin=0, vmax=1)
        else:
            ax.text(0.5, 0.5, 'not recorded', ha='center', va='center', transform=ax.transAxes)
        draw_paths(ax, sorted(rec.paths))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('x (m, east)', fontsize=8)
        ax.tick_params(labelsize=7)
    top[0].set_ylabel('y (m, north)', fontsize=8)
    if rec.paths:
        top[0].legend(loc='upper right', fontsize=7)
    for uav, cell in zip(uavs, rows[1].subgridspec(1, max(len(uavs), 3))):
        ax = fig.add_subplot(cell)
        ax.imshow(probability(arrays[f'uav{uav}_logodds']), origin='lower', extent=extent, cmap='viridis',
                  vmin=0, vmax=1)
        draw_paths(ax, [uav])
        final = result['agents'].get(f'uav{uav}', {}).get('final', {})
        ax.set_title(f'uav{uav} own map' + (f"  F1 {final['f1']:.2f}" if final else ''), fontsize=9)
        ax.tick_params(labelsize=7)
    curves = result.get('curves') or {}
    for name, cell in zip(METRIC_NAMES, rows[2].subgridspec(1, len(METRIC_NAMES))):
        ax = fig.add_subplot(cell)
        if curves:
            ax.plot(curves['step'], curves[name], 'o-', ms=3)
        else:
            ax.text(0.5, 0.5, 'no per-step data', ha='center', va='center', transform=ax.transAxes)
        ax.set_xlabel('mission step', fontsize=8)
        ax.set_title(METRIC_LABELS[name], fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    mission = result.get('mission', {})
    final = result.get('final', {})
    fig.suptitle(f"{pathlib.Path(rec.bag).name}: scenario {mission.get('scenario', '?')}, seed "
                 f"{mission.get('seed', '?')}, {len(rec.paths)} UAVs" + (
                     f" - final ROI entropy {final['roi_entropy']:.3f}, F1 {final['f1']:.3f}" if final else ''))
    fig.tight_layout()
    return save_figure(fig, path)


def analyze_bag(bag, out_dir, mission=None) -> dict:
    """Analyze a bag; write report.png, metrics.json and maps.npz into out_dir; return the metrics dict.

    mission: a mission YAML path (or None for the defaults); only its `belief.logodds_clip` is used."""
    clip = float(load_mission(mission).belief.logodds_clip)
    rec = load_recording(bag)
    result, arrays = analyze(rec, clip)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result['report_png'] = str(plot_report(rec, result, arrays, out / 'report.png'))
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    with atomic_write(out / 'maps.npz') as f:
        f.write(buffer.getvalue())
    result['maps_npz'] = str(out / 'maps.npz')
    with atomic_write(out / 'metrics.json', 'w') as f:
        json.dump(result, f, indent=1)
    return result
