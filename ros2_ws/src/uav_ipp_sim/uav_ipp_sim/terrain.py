"""Seeded terrain scenarios: a binary ground-truth target map and an interest (weight) heat map.

Maps are ``grid_size x grid_size`` arrays indexed [row, col] = [y, x] (docs/conventions.md);
`target` is uint8 (1 = target present), `interest` float32 in [0, 1].

Scenarios (`ScenarioConfig.name`):
* ``random_field``: a Gaussian random field thresholded at the quantile that gives the target share.
  The field is white noise smoothed by a Gaussian kernel of std ``s = cluster_radius * sqrt(2) / pi``,
  chosen so that (Rice's formula) the mean chord of the target clusters at a 50 % share is
  ``2 * cluster_radius``: the cluster radius is the typical cluster radius.
* ``strip``: a strip along one side of the area covering the target share (the paper's scenario 1).
* ``corner``: a square in one corner covering the target share (scenario 2).
* ``middle_strip``: a strip through the middle covering the target share (scenario 3).
* ``image``: a PNG whose red channel (or grey level) is the interest, target = interest >= threshold.
The primary region has interest 1. ``n_secondary`` discs of ``secondary_radius`` outside it are
secondary regions of interest (targets with interest ``secondary_interest``). ``boundary_noise``
roughens shape boundaries by that many metres of the same random field.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from uav_ipp_agent.mission import SCENARIO_NAMES, MissionConfig, MissionConfigError

_SAMPLES_PER_SIGMA = 3.0  # coarse-grid resolution of the field before upsampling
_MARGIN_SIGMAS = 4.0      # noise margin so the smoothing kernel sees no edge


@dataclass(frozen=True)
class Terrain:
    """Ground truth of one episode."""

    target: np.ndarray    # (G, G) uint8
    interest: np.ndarray  # (G, G) float32 in [0, 1]
    scenario: str
    info: dict = field(default_factory=dict)  # the episode's drawn parameters (share, side, ...)


def field_sigma(cluster_radius: float) -> float:
    """Smoothing kernel std (m) that gives clusters of mean radius `cluster_radius`."""
    return cluster_radius * math.sqrt(2.0) / math.pi


def gaussian_random_field(grid_size: int, area_size: float, cluster_radius: float,
                          rng: np.random.Generator) -> np.ndarray:
    """(G, G) float32 zero-mean, unit-std smooth random field with the given cluster radius.

    Generated on a coarse grid (3 samples per kernel std, never finer than the map) and linearly
    upsampled, so cost does not grow with the map resolution."""
    sigma = field_sigma(cluster_radius)
    step = max(sigma / _SAMPLES_PER_SIGMA, area_size / grid_size)
    n_coarse = int(math.ceil(area_size / step))
    step = area_size / n_coarse
    margin = int(math.ceil(_MARGIN_SIGMAS * sigma / step))
    noise = rng.standard_normal((n_coarse + 2 * margin,) * 2)
    smooth = gaussian_filter(noise, sigma / step, mode='wrap')[margin:margin + n_coarse,
                                                               margin:margin + n_coarse]
    if n_coarse != grid_size:
        smooth = cv2.resize(smooth.astype(np.float32), (grid_size, grid_size),
                            interpolation=cv2.INTER_LINEAR)
    smooth = smooth.astype(np.float32)
    smooth -= smooth.mean()
    std = float(smooth.std())
    return smooth / std if std > 0 else smooth


def _share(config: MissionConfig, rng: np.random.Generator) -> float:
    lo, hi = config.scenario.target_share
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def _cell_centres(config: MissionConfig):
    c = (np.arange(config.grid_size, dtype=np.float32) + 0.5) * np.float32(config.cell_size)
    return c[None, :], c[:, None]  # x (1, G), y (G, 1)


def _roughness(config: MissionConfig, rng: np.random.Generator) -> np.ndarray | float:
    s = config.scenario
    if s.boundary_noise <= 0:
        return 0.0
    return s.boundary_noise * gaussian_random_field(config.grid_size, config.area_size,
                                                    s.cluster_radius, rng)


def _finish(config: MissionConfig, rng: np.random.Generator, primary: np.ndarray,
            roughness, info: dict) -> Terrain:
    """Add secondary regions outside `primary` and build the Terrain."""
    s = config.scenario
    primary = np.broadcast_to(primary, (config.grid_size, config.grid_size))  # 1-D strips broadcast
    target = primary.astype(np.uint8)
    interest = primary.astype(np.float32)
    x, y = _cell_centres(config)
    cell, size = config.cell_size, config.grid_size
    reach = s.secondary_radius + (s.boundary_noise * 5 if s.boundary_noise else 0.0)
    placed = 0
    for _ in range(50 * s.n_secondary):
        if placed == s.n_secondary:
            break
        cx, cy = rng.uniform(0, config.area_size, size=2)
        if primary[min(int(cy / cell), size - 1), min(int(cx / cell), size - 1)]:
            continue
        # Only the disc's bounding box (plus room for roughness) is evaluated.
        r0, r1 = max(int((cy - reach) / cell), 0), min(int((cy + reach) / cell) + 1, size)
        c0, c1 = max(int((cx - reach) / cell), 0), min(int((cx + reach) / cell) + 1, size)
        rough = roughness[r0:r1, c0:c1] if isinstance(roughness, np.ndarray) else roughness
        box = np.s_[r0:r1, c0:c1]
        disc = (s.secondary_radius - np.hypot(x[:, c0:c1] - cx, y[r0:r1] - cy) + rough) > 0
        disc &= ~primary[box]
        target[box][disc] = 1
        interest[box][disc] = np.maximum(interest[box][disc], s.secondary_interest)
        placed += 1
    info = dict(info, n_secondary=placed)
    return Terrain(target=target, interest=interest, scenario=s.name, info=info)


def _random_field(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    share = _share(config, rng)
    values = gaussian_random_field(config.grid_size, config.area_size,
                                   config.scenario.cluster_radius, rng)
    flat = values.ravel()
    k = min(int(round((1.0 - share) * flat.size)), flat.size - 1)
    threshold = np.partition(flat, k)[k]
    return _finish(config, rng, values >= threshold, 0.0, {'share': share})


def _strip(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    share = _share(config, rng)
    side = 'west' if config.scenario.placement == 'fixed' else \
        ('west', 'east', 'south', 'north')[rng.integers(4)]
    x, y = _cell_centres(config)
    width, a = share * config.area_size, config.area_size
    distance = {'west': width - x, 'east': x - (a - width),
                'south': width - y, 'north': y - (a - width)}[side]
    rough = _roughness(config, rng)
    return _finish(config, rng, (distance + rough) > 0, rough, {'share': share, 'side': side})


def _corner(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    share = _share(config, rng)
    corner = 'south_west' if config.scenario.placement == 'fixed' else \
        ('south_west', 'south_east', 'north_west', 'north_east')[rng.integers(4)]
    x, y = _cell_centres(config)
    w, a = math.sqrt(share) * config.area_size, config.area_size
    dx = w - x if corner.endswith('west') else x - (a - w)
    dy = w - y if corner.startswith('south') else y - (a - w)
    rough = _roughness(config, rng)
    return _finish(config, rng, (np.minimum(dx, dy) + rough) > 0, rough,
                   {'share': share, 'corner': corner})


def _middle_strip(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    share = _share(config, rng)
    orientation = 'vertical' if config.scenario.placement == 'fixed' else \
        ('vertical', 'horizontal')[rng.integers(2)]
    x, y = _cell_centres(config)
    across = x if orientation == 'vertical' else y
    half_width = share * config.area_size / 2
    distance = half_width - np.abs(across - config.area_size / 2)
    rough = _roughness(config, rng)
    return _finish(config, rng, (distance + rough) > 0, rough,
                   {'share': share, 'orientation': orientation})


def load_interest_image(path: str, grid_size: int) -> np.ndarray:
    """(G, G) float32 interest in [0, 1] from a PNG's red channel (grey level for grey images).

    Image row 0 is the north edge, so the image is flipped into map rows (row 0 = south).
    Raises MissionConfigError naming the key and the path."""
    key = 'scenario.image_path'
    if not os.path.isfile(path):
        raise MissionConfigError(f'{key}: no such file {path!r}')
    stamp = os.stat(path)
    return _load_interest_cached(os.path.abspath(path), stamp.st_mtime_ns, stamp.st_size,
                                 grid_size).copy()


@lru_cache(maxsize=4)
def _load_interest_cached(path: str, _mtime: int, _size: int, grid_size: int) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise MissionConfigError(f'scenario.image_path: {path!r} is not a readable image')
    if image.ndim == 3:
        if image.shape[2] < 3:
            raise MissionConfigError(f'scenario.image_path: {path!r} has {image.shape[2]} channels')
        image = image[:, :, 2]  # OpenCV channel order is BGR(A)
    scale = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else 1.0
    interest = image.astype(np.float32) / scale
    interest = cv2.resize(interest, (grid_size, grid_size), interpolation=cv2.INTER_AREA)
    interest = np.clip(np.flipud(interest), 0.0, 1.0).astype(np.float32)
    interest.setflags(write=False)
    return interest


def _image(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    s = config.scenario
    interest = load_interest_image(s.image_path, config.grid_size)
    target = (interest >= s.image_threshold).astype(np.uint8)
    return Terrain(target=target, interest=interest, scenario=s.name, info={'path': s.image_path})


SCENARIOS: dict[str, Callable[[MissionConfig, np.random.Generator], Terrain]] = {
    'random_field': _random_field,
    'strip': _strip,
    'corner': _corner,
    'middle_strip': _middle_strip,
    'image': _image,
}
assert set(SCENARIOS) == set(SCENARIO_NAMES), 'terrain registry out of sync with mission.SCENARIO_NAMES'
# The paper's three evaluation scenarios: the default of training, evaluation and the experiments.
PAPER_SCENARIOS = ('strip', 'corner', 'middle_strip')
# Scenarios drawn from the seed alone ('image' needs scenario.image_path): the default of map collection.
GENERATED_SCENARIOS = ('strip', 'corner', 'middle_strip', 'random_field')
assert set(PAPER_SCENARIOS) <= set(GENERATED_SCENARIOS) <= set(SCENARIOS)


def make_terrain(config: MissionConfig, rng: np.random.Generator) -> Terrain:
    """The ground truth of one episode for `config.scenario`, drawn with `rng`."""
    try:
        generator = SCENARIOS[config.scenario.name]
    except KeyError:
        raise MissionConfigError(f'scenario.name: unknown {config.scenario.name!r}') from None
    return generator(config, rng)
