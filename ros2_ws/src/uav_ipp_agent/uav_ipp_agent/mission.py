"""Typed, validated mission configuration shared by every node and by training.

One YAML describes a whole mission. `load_mission` accepts
  * a plain mapping of the mission fields (``{'area_size': 50.0, 'camera': {...}, ...}``),
  * the same wrapped as ``{'mission': {...}}``,
  * the ROS 2 parameter-file form ``{'/**': {'ros__parameters': {'mission': {...}}}}``,
  * ROS-flattened dotted names (``{'mission.camera.fov_deg': 60.0, ...}``),
or a path to a YAML file holding any of these. Every invalid value raises `MissionConfigError`
whose message starts with the dotted key, e.g. ``camera.accuracy[1]: 0.4 is not in (0.5, 1]``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Mapping

import yaml

SCENARIO_NAMES = ('random_field', 'strip', 'corner', 'middle_strip', 'image')
PLACEMENTS = ('random', 'fixed')
START_POLICIES = ('random', 'fixed')


class MissionConfigError(ValueError):
    """An invalid mission configuration; the message names the offending key."""


@dataclass(frozen=True)
class CameraConfig:
    """Nadir camera: square field of view, square image, accuracy per altitude level."""

    fov_deg: float = 60.0
    pixels: int = 57
    # P(correct classification) at each entry of MissionConfig.altitudes (the ADR paper's values).
    accuracy: tuple[float, ...] = (0.98, 0.75, 0.625)


@dataclass(frozen=True)
class CommsConfig:
    """Radio model: links exist within `range` metres (3D distance), each fails with `failure_rate`."""

    range: float = 25.0
    failure_rate: float = 0.0


@dataclass(frozen=True)
class RewardConfig:
    """Paper Eq. 1: reward = alpha * relative weighted-entropy reduction + beta."""

    alpha: float = 0.2
    beta: float = 0.5


@dataclass(frozen=True)
class BeliefConfig:
    """Belief map prior and the log-odds clip (|l| <= clip; 9.21 ~ p in [1e-4, 1 - 1e-4])."""

    prior: float = 0.5
    logodds_clip: float = 9.21


@dataclass(frozen=True)
class ScenarioConfig:
    """Terrain scenario; which fields matter depends on `name` (see uav_ipp_sim.terrain)."""

    name: str = 'strip'
    # Target area share [min, max]; sampled uniformly per episode, equal values fix it.
    target_share: tuple[float, float] = (0.3, 0.6)
    # Gaussian random field cluster radius in metres (random_field, boundary roughness).
    cluster_radius: float = 5.0
    # Amplitude (m) of random-field roughness added to the region boundaries of the shape scenarios.
    boundary_noise: float = 0.0
    # 'random': side/corner/orientation drawn per episode; 'fixed': west strip, SW corner, vertical.
    placement: str = 'random'
    n_secondary: int = 0
    secondary_radius: float = 4.0
    secondary_interest: float = 0.5
    # image scenario: PNG path (red channel = interest) and interest threshold for the target map.
    image_path: str = ''
    image_threshold: float = 0.5


@dataclass(frozen=True)
class MissionConfig:
    """Everything a mission needs; see docs/conventions.md for frames and grids."""

    seed: int = 0
    area_size: float = 50.0
    grid_size: int = 493
    lattice_spacing: float = 5.0
    altitudes: tuple[float, ...] = (5.0, 10.0, 15.0)
    budget: int = 14
    n_agents: int = 4
    # 'random': distinct random lattice nodes (seeded); 'fixed': `start_nodes`, flat [ix, iy, iz, ...].
    start_policy: str = 'random'
    start_nodes: tuple[int, ...] = ()
    camera: CameraConfig = field(default_factory=CameraConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)

    def __post_init__(self):
        _validate(self)

    # ---- derived quantities -------------------------------------------------------------
    @property
    def cell_size(self) -> float:
        """Side of one map cell in metres."""
        return self.area_size / self.grid_size

    @property
    def lattice_shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz) lattice nodes along x, y and altitude."""
        n_xy = int(round(self.area_size / self.lattice_spacing)) + 1
        return n_xy, n_xy, len(self.altitudes)

    @property
    def n_lattice_nodes(self) -> int:
        nx, ny, nz = self.lattice_shape
        return nx * ny * nz

    def accuracy_at_level(self, level: int) -> float:
        return self.camera.accuracy[level]

    def footprint_side(self, altitude: float) -> float:
        """Ground side length (m) of the square camera footprint at `altitude`."""
        return 2.0 * altitude * math.tan(math.radians(self.camera.fov_deg) / 2.0)

    def start_nodes_array(self) -> tuple[tuple[int, int, int], ...]:
        """`start_nodes` regrouped as (ix, iy, iz) triples."""
        s = self.start_nodes
        return tuple(tuple(s[i:i + 3]) for i in range(0, len(s), 3))

    # ---- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Nested plain dict (lists, not tuples) that `load_mission` reads back."""
        return _to_plain(self)

    def to_ros_parameters(self) -> dict:
        """The ROS 2 parameter-file form ``{'/**': {'ros__parameters': {'mission': ...}}}``."""
        return {'/**': {'ros__parameters': {'mission': self.to_dict()}}}

    def to_flat_dict(self, prefix: str = 'mission') -> dict:
        """Dotted parameter names -> values, as rclpy declares nested parameters."""
        flat: dict = {}

        def walk(value, name):
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(v, f'{name}.{k}' if name else k)
            else:
                flat[name] = value

        walk(self.to_dict(), prefix)
        return flat

    def replace(self, **changes) -> 'MissionConfig':
        """A validated copy with top-level fields replaced."""
        return dataclasses.replace(self, **changes)


# ---- loading ----------------------------------------------------------------------------------

def load_mission(source: str | os.PathLike | Mapping | None = None) -> MissionConfig:
    """Read a MissionConfig from a YAML path or an already-parsed mapping (forms: module doc)."""
    if source is None:
        return MissionConfig()
    if isinstance(source, (str, os.PathLike)):
        try:
            with open(source, encoding='utf-8') as f:
                data = yaml.safe_load(f)
        except OSError as e:
            raise MissionConfigError(f'mission file {os.fspath(source)!r}: {e.strerror}') from e
        except yaml.YAMLError as e:
            raise MissionConfigError(f'mission file {os.fspath(source)!r}: invalid YAML: {e}') from e
        data = {} if data is None else data
    else:
        data = source
    if not isinstance(data, Mapping):
        raise MissionConfigError(f'mission: expected a mapping, got {type(data).__name__}')
    return _build(MissionConfig, _unwrap(data), '')


def _unwrap(data: Mapping) -> Mapping:
    """Strip the ROS parameter-file / 'mission' wrappers and unflatten dotted names."""
    node_sections = {k: v for k, v in data.items()
                     if isinstance(v, Mapping) and 'ros__parameters' in v}
    if node_sections:
        section = node_sections.get('/**') or next(iter(node_sections.values()))
        data = section['ros__parameters']
        if not isinstance(data, Mapping):
            raise MissionConfigError('ros__parameters: expected a mapping')
    if any('.' in str(k) for k in data):
        data = _unflatten(data)
    if set(data) == {'mission'}:
        data = data['mission']
        if not isinstance(data, Mapping):
            raise MissionConfigError('mission: expected a mapping')
    elif 'mission' in data and isinstance(data['mission'], Mapping):
        # A ROS section may carry other nodes' parameters next to 'mission': only 'mission' is ours.
        data = data['mission']
    return data


def _unflatten(flat: Mapping) -> dict:
    nested: dict = {}
    for key, value in flat.items():
        parts = str(key).split('.')
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise MissionConfigError(f'{key}: conflicts with a scalar parameter of the same prefix')
        node[parts[-1]] = value
    return nested


def _build(cls, data: Mapping, path: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise MissionConfigError(f'{path}{key}: unknown key (known: {", ".join(sorted(names))})')
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(hints[f.name], data[f.name], f'{path}{f.name}')
    return cls(**kwargs)  # MissionConfig.__post_init__ validates the whole tree with full keys


def _coerce(hint, value, key: str):
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise MissionConfigError(f'{key}: expected a mapping, got {value!r}')
        return _build(hint, value, key + '.')
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise MissionConfigError(f'{key}: expected a list, got {value!r}')
        args = typing.get_args(hint)
        item = args[0]
        if args[-1] is not Ellipsis and len(value) != len(args):
            raise MissionConfigError(f'{key}: expected {len(args)} values, got {len(value)}')
        return tuple(_coerce(item, v, f'{key}[{i}]') for i, v in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise MissionConfigError(f'{key}: expected true/false, got {value!r}')
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise MissionConfigError(f'{key}: expected an integer, got {value!r}')
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MissionConfigError(f'{key}: expected a number, got {value!r}')
        if not math.isfinite(value):
            raise MissionConfigError(f'{key}: expected a finite number, got {value!r}')
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise MissionConfigError(f'{key}: expected a string, got {value!r}')
        return value
    raise TypeError(f'{key}: unsupported field type {hint!r}')  # programming error, not user input


def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


# ---- validation -------------------------------------------------------------------------------

def _require(ok: bool, key: str, message: str):
    if not ok:
        raise MissionConfigError(f'{key}: {message}')


# Bounds set by what the nodes and messages carry: the seed is a uint64 (MissionState), budgets and steps
# travel as uint16 (AgentStatus.remaining_budget, CommsPacket.remaining_budget), UAV ids as uint16; a map
# must give every planning block at least one cell, and stay within what a UAV's memory holds.
MAX_SEED = 2 ** 64 - 1
MAX_BUDGET = 2 ** 16 - 1
MAX_AGENTS = 2 ** 16 - 1
MAX_GRID_SIZE = 4096
MAX_IMAGE_BYTES = 64 * 2 ** 20


def _validate(c: MissionConfig):
    _require(0 <= c.seed <= MAX_SEED, 'seed', f'{c.seed} must be in 0 .. 2^64 - 1 (MissionState.seed is a uint64)')
    _require(c.area_size > 0, 'area_size', f'{c.area_size} must be > 0')
    _require(1 <= c.grid_size <= MAX_GRID_SIZE, 'grid_size', f'{c.grid_size} must be in 1 .. {MAX_GRID_SIZE}')
    _require(c.lattice_spacing > 0, 'lattice_spacing', f'{c.lattice_spacing} must be > 0')
    steps = c.area_size / c.lattice_spacing
    _require(abs(steps - round(steps)) < 1e-9 and round(steps) >= 1, 'lattice_spacing',
             f'{c.lattice_spacing} must divide area_size {c.area_size} into whole steps')
    _require(len(c.altitudes) >= 1, 'altitudes', 'needs at least one altitude')
    for i, h in enumerate(c.altitudes):
        key = f'altitudes[{i}]'
        _require(h > 0, key, f'{h} must be > 0')
        levels = h / c.lattice_spacing
        _require(abs(levels - round(levels)) < 1e-9, key,
                 f'{h} is not on the lattice (a multiple of lattice_spacing {c.lattice_spacing})')
        if i:
            _require(h > c.altitudes[i - 1], key, f'{h} must be above altitudes[{i - 1}]')
    _require(1 <= c.budget <= MAX_BUDGET, 'budget', f'{c.budget} must be in 1 .. {MAX_BUDGET} '
             '(budgets travel as uint16)')
    _require(1 <= c.n_agents <= MAX_AGENTS, 'n_agents', f'{c.n_agents} must be in 1 .. {MAX_AGENTS}')
    blocks = max(c.lattice_shape[:2])
    _require(c.grid_size >= blocks, 'grid_size', f'{c.grid_size} cells cannot hold the {blocks} x {blocks} planning '
             f'blocks of the lattice (at least one cell each)')
    _require(c.n_agents <= c.n_lattice_nodes, 'n_agents',
             f'{c.n_agents} exceeds the {c.n_lattice_nodes} lattice nodes')
    _require(c.start_policy in START_POLICIES, 'start_policy',
             f'{c.start_policy!r} is not one of {START_POLICIES}')
    if c.start_policy == 'fixed':
        _require(len(c.start_nodes) == 3 * c.n_agents, 'start_nodes',
                 f'needs 3 * n_agents = {3 * c.n_agents} integers (ix, iy, iz per agent), '
                 f'got {len(c.start_nodes)}')
        shape = c.lattice_shape
        triples = c.start_nodes_array()
        for a, node in enumerate(triples):
            _require(all(0 <= v < n for v, n in zip(node, shape)), f'start_nodes[{a}]',
                     f'{list(node)} is outside the lattice {list(shape)}')
        _require(len(set(triples)) == len(triples), 'start_nodes', 'two agents share a start node')

    cam = c.camera
    _require(0 < cam.fov_deg < 180, 'camera.fov_deg', f'{cam.fov_deg} must be in (0, 180)')
    _require(cam.pixels >= 1, 'camera.pixels', f'{cam.pixels} must be >= 1')
    _require(len(cam.accuracy) == len(c.altitudes), 'camera.accuracy',
             f'has {len(cam.accuracy)} values but altitudes has {len(c.altitudes)}')
    for i, a in enumerate(cam.accuracy):
        _require(0.5 < a <= 1.0, f'camera.accuracy[{i}]', f'{a} is not in (0.5, 1]')

    _require(c.comms.range >= 0, 'comms.range', f'{c.comms.range} must be >= 0')
    _require(0 <= c.comms.failure_rate <= 1, 'comms.failure_rate',
             f'{c.comms.failure_rate} is not in [0, 1]')

    _require(0 < c.belief.prior < 1, 'belief.prior', f'{c.belief.prior} is not in (0, 1)')
    _require(c.belief.logodds_clip > 0, 'belief.logodds_clip',
             f'{c.belief.logodds_clip} must be > 0')
    prior_logodds = math.log(c.belief.prior / (1 - c.belief.prior))
    _require(abs(prior_logodds) < c.belief.logodds_clip, 'belief.prior',
             f'{c.belief.prior} lies outside the log-odds clip {c.belief.logodds_clip}')

    s = c.scenario
    _require(s.name in SCENARIO_NAMES, 'scenario.name', f'{s.name!r} is not one of {SCENARIO_NAMES}')
    lo, hi = s.target_share
    _require(0 < lo <= hi < 1, 'scenario.target_share', f'{list(s.target_share)} needs 0 < min <= max < 1')
    _require(s.cluster_radius > 0, 'scenario.cluster_radius', f'{s.cluster_radius} must be > 0')
    _require(s.boundary_noise >= 0, 'scenario.boundary_noise', f'{s.boundary_noise} must be >= 0')
    _require(s.placement in PLACEMENTS, 'scenario.placement', f'{s.placement!r} is not one of {PLACEMENTS}')
    _require(s.n_secondary >= 0, 'scenario.n_secondary', f'{s.n_secondary} must be >= 0')
    _require(s.secondary_radius > 0, 'scenario.secondary_radius', f'{s.secondary_radius} must be > 0')
    _require(0 <= s.secondary_interest <= 1, 'scenario.secondary_interest',
             f'{s.secondary_interest} is not in [0, 1]')
    _require(0 < s.image_threshold <= 1, 'scenario.image_threshold',
             f'{s.image_threshold} is not in (0, 1]')
    if s.name == 'image':
        _require(bool(s.image_path), 'scenario.image_path', "required when scenario.name is 'image'")
        _require(os.path.isfile(s.image_path), 'scenario.image_path', f'no such file {s.image_path!r}')
        size = os.path.getsize(s.image_path)
        _require(0 < size <= MAX_IMAGE_BYTES, 'scenario.image_path',
                 f'{s.image_path!r} has {size} bytes (an image of 1 .. {MAX_IMAGE_BYTES} bytes expected)')


def apply_overrides(config: MissionConfig, overrides=()) -> MissionConfig:
    """`config` with KEY=VALUE overrides (``budget=4``, ``scenario.image_path=t.png``; values parsed as
    YAML), validated again; MissionConfigError names an unknown key or a bad value."""
    data = config.to_dict()
    for text in overrides:
        if '=' not in text:
            raise MissionConfigError(f'--set {text!r}: expected KEY=VALUE (e.g. budget=4, scenario.name=corner)')
        key, value = text.split('=', 1)
        key = key.strip().removeprefix('mission.')
        node = data
        parts = key.split('.')
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise MissionConfigError(f'{key}: unknown mission key')
            node = node[part]
        if parts[-1] not in node:
            raise MissionConfigError(f'{key}: unknown mission key')
        node[parts[-1]] = yaml.safe_load(value)
    return load_mission(data)
