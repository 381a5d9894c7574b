"""Append-able, crash-safe, memory-mapped dataset of map images for fitting ADR encoders.

Layout of a dataset directory::

    metadata.json        format_version, map_shape (C, H, W), dtype, count, chunk_size, chunk file names,
                         one scenario label per stored image, seed, free-form info
    chunk-00000.npy      preallocated ``(chunk_size, C, H, W)`` .npy memmap
    chunk-00001.npy      ...

Crash safety: ``metadata.json`` is the commit record. ``append`` first writes the new rows into the chunk
memmaps (only rows at or after the committed ``count``, which no reader trusts), flushes and fsyncs them,
and only then replaces ``metadata.json`` atomically (temp file + fsync + ``os.replace``) with the larger
count. A crash anywhere leaves the previous metadata, whose rows were never touched again; leftover rows
past ``count`` (or a new chunk file not yet listed) are ignored and overwritten by the next append.

Fitting reads through ``iter_batches`` (one batch in RAM at a time). ``collect_maps`` fills a dataset from
any iterable of ``(maps, scenario_label)``; ``collect_maps_cli`` feeds it from environment rollouts.
``synthetic_scenario_maps`` is a synthetic source (the paper's three scenarios as 3-channel belief-map
snapshots) for small unit tests of the fitting code.
"""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from uav_ipp_agent.atomic_files import atomic_write

DATASET_FORMAT_VERSION = 1
METADATA_FILE = 'metadata.json'
SUPPORTED_DTYPES = ('float32', 'float16')


class MapDataset:
    """On-disk map images ``(N, C, H, W)`` with one scenario label each; open with ``create`` or ``open``."""

    def __init__(self, path: Path, metadata: dict[str, Any], writable: bool):
        self.path, self._metadata, self.writable = path, metadata, writable
        self._chunks: list[np.memmap] = [self._open_chunk(name) for name in metadata['chunks']]

    # ---- construction ---------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike, map_shape: Sequence[int], *, dtype: str = 'float32',
               chunk_size: int = 256, seed: int | None = None, info: dict[str, Any] | None = None) -> MapDataset:
        """Create an empty dataset directory (refuses to overwrite an existing dataset)."""
        path = Path(path)
        if (path / METADATA_FILE).exists():
            raise FileExistsError(f'a map dataset already exists at {path}')
        if dtype not in SUPPORTED_DTYPES:
            raise ValueError(f'dtype must be one of {SUPPORTED_DTYPES}, got {dtype!r}')
        if len(map_shape) != 3:
            raise ValueError(f'map_shape must be (C, H, W), got {tuple(map_shape)}')
        if int(chunk_size) < 1:
            raise ValueError(f'chunk_size must be >= 1, got {chunk_size}')
        path.mkdir(parents=True, exist_ok=True)
        metadata = {'format_version': DATASET_FORMAT_VERSION, 'map_shape': [int(n) for n in map_shape],
                    'dtype': dtype, 'count': 0, 'chunk_size': int(chunk_size), 'chunks': [], 'labels': [],
                    'seed': seed, 'info': info or {}}
        dataset = cls(path, metadata, writable=True)
        dataset._commit(metadata)
        return dataset

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = 'r') -> MapDataset:
        """Open an existing dataset, read-only (``"r"``) or for appending (``"a"``)."""
        if mode not in ('r', 'a'):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        path = Path(path)
        with open(path / METADATA_FILE) as f:
            metadata = json.load(f)
        if metadata.get('format_version') != DATASET_FORMAT_VERSION:
            raise ValueError(f"{path}: dataset format {metadata.get('format_version')}, "
                             f"expected {DATASET_FORMAT_VERSION}")
        return cls(path, metadata, writable=(mode == 'a'))

    # ---- properties -----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._metadata['count']

    @property
    def map_shape(self) -> tuple[int, int, int]:
        return tuple(self._metadata['map_shape'])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self), *self.map_shape)

    @property
    def labels(self) -> list[str]:
        """Scenario label of every stored image."""
        return list(self._metadata['labels'])

    @property
    def seed(self) -> int | None:
        return self._metadata['seed']

    @property
    def metadata(self) -> dict[str, Any]:
        return json.loads(json.dumps(self._metadata))

    def scenario_counts(self) -> dict[str, int]:
        return dict(collections.Counter(self._metadata['labels']))

    # ---- writing --------------------------------------------------------------------------------------------
    def append(self, maps: np.ndarray, labels: str | Sequence[str], *, info: dict[str, Any] | None = None) -> None:
        """Store ``(N, C, H, W)`` (or one ``(C, H, W)``) maps with their scenario labels, then commit.

        ``info`` (optional) replaces the free-form info in the same commit as the maps."""
        if not self.writable:
            raise PermissionError(f"{self.path} was opened read-only; open it with mode='a' to append")
        maps = np.asarray(maps)
        if maps.ndim == 3:
            maps = maps[None]
        if maps.shape[1:] != self.map_shape:
            raise ValueError(f'maps of shape {maps.shape[1:]} do not fit dataset maps {self.map_shape}')
        labels = [labels] * len(maps) if isinstance(labels, str) else list(labels)
        if len(labels) != len(maps):
            raise ValueError(f'{len(maps)} maps but {len(labels)} labels')
        if not np.all(np.isfinite(maps)):
            raise ValueError('maps contain NaN or infinite values')

        if len(maps) == 0:
            return
        metadata = self.metadata
        start, chunk_size = metadata['count'], metadata['chunk_size']
        first_chunk, last_chunk = start // chunk_size, (start + len(maps) - 1) // chunk_size
        while last_chunk >= len(self._chunks):
            name = f'chunk-{len(self._chunks):05d}.npy'
            self._chunks.append(self._open_chunk(name, create=True))
            metadata['chunks'].append(name)
        # Copy contiguous runs per chunk (one slice assignment each).
        position = 0
        while position < len(maps):
            chunk_index, row = divmod(start + position, chunk_size)
            n = min(chunk_size - row, len(maps) - position)
            self._chunks[chunk_index][row:row + n] = maps[position:position + n]
            position += n
        for chunk_index in range(first_chunk, last_chunk + 1):
            self._chunks[chunk_index].flush()
            with open(self.path / metadata['chunks'][chunk_index], 'rb+') as f:
                os.fsync(f.fileno())
        metadata['count'] = start + len(maps)
        metadata['labels'].extend(str(label) for label in labels)
        if info is not None:
            metadata['info'] = json.loads(json.dumps(info))
        self._commit(metadata)

    def _commit(self, metadata: dict[str, Any]) -> None:
        with atomic_write(self.path / METADATA_FILE, 'w') as f:
            json.dump(metadata, f)
        self._metadata = metadata

    def _open_chunk(self, name: str, create: bool = False) -> np.memmap:
        file = self.path / name
        if create:  # overwrites an unlisted leftover of a crashed append: it holds no committed rows
            return np.lib.format.open_memmap(file, mode='w+', dtype=self._metadata['dtype'],
                                             shape=(self._metadata['chunk_size'], *self.map_shape))
        return np.load(file, mmap_mode='r+' if self.writable else 'r')

    # ---- reading --------------------------------------------------------------------------------------------
    def read(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """Copy the maps at ``indices`` into a float32 ``(len(indices), C, H, W)`` array."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= len(self)):
            raise IndexError(f'indices out of range for a dataset of {len(self)} maps')
        out = np.empty((len(indices), *self.map_shape), dtype=np.float32)
        chunk_of, row_of = np.divmod(indices, self._metadata['chunk_size'])
        for chunk_index in np.unique(chunk_of):
            selected = np.flatnonzero(chunk_of == chunk_index)
            rows = row_of[selected]
            order = np.argsort(rows)  # sorted rows read the memmap sequentially
            out[selected[order]] = self._chunks[chunk_index][rows[order]]
        return out

    def iter_batches(self, batch_size: int, *, indices: Sequence[int] | None = None, shuffle: bool = False,
                     rng: np.random.Generator | None = None) -> Iterator[np.ndarray]:
        """Yield float32 batches ``(<=batch_size, C, H, W)`` over ``indices`` (default: all maps)."""
        order = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        if shuffle:
            order = (rng or np.random.default_rng()).permutation(order)
        for start in range(0, len(order), batch_size):
            yield self.read(order[start:start + batch_size])


def collect_maps(source: Iterable[tuple[np.ndarray, str]], dataset_path: str | os.PathLike, *,
                 max_maps: int | None = None, dtype: str = 'float32', chunk_size: int = 256,
                 seed: int | None = None, commit_every: int = 64, progress: bool = True,
                 info: dict[str, Any] | None = None) -> MapDataset:
    """Store ``(maps, scenario_label)`` items (maps ``(C, H, W)`` or ``(N, C, H, W)``) into a dataset.

    Creates the dataset from the first item's shape (with ``info`` as its free-form info), or appends to an
    existing one (``max_maps`` counts the maps stored by this call; a given ``info`` replaces the dataset's in
    the commit of this call's first maps). Maps are committed every ``commit_every`` images, so a crash loses
    at most the uncommitted tail.
    """
    if commit_every < 1:
        raise ValueError(f'commit_every must be >= 1, got {commit_every}')
    if chunk_size < 1:
        raise ValueError(f'chunk_size must be >= 1, got {chunk_size}')
    dataset_path = Path(dataset_path)
    dataset = MapDataset.open(dataset_path, 'a') if (dataset_path / METADATA_FILE).exists() else None
    new_info = info if dataset is not None else None   # a new dataset gets info at creation
    pending_maps: list[np.ndarray] = []
    pending_labels: list[str] = []
    n_pending = n_stored = 0

    def flush() -> None:
        nonlocal n_pending, n_stored, new_info
        if pending_maps:
            dataset.append(np.concatenate(pending_maps), pending_labels, info=new_info)
            new_info = None
            n_stored += n_pending
            pending_maps.clear(), pending_labels.clear()
            n_pending = 0

    with tqdm(total=max_maps, desc='collect maps', unit='map', disable=not progress) as bar:
        for maps, label in source:
            maps = np.asarray(maps)
            maps = maps[None] if maps.ndim == 3 else maps
            if max_maps is not None:
                maps = maps[:max_maps - n_stored - n_pending]
            if dataset is None:
                dataset = MapDataset.create(dataset_path, maps.shape[1:], dtype=dtype, chunk_size=chunk_size,
                                            seed=seed, info=info)
            pending_maps.append(maps)
            pending_labels.extend([label] * len(maps))
            n_pending += len(maps)
            bar.update(len(maps))
            if n_pending >= commit_every:
                flush()
            if max_maps is not None and n_stored + n_pending >= max_maps:
                break
    if dataset is None:
        raise ValueError('the map source yielded nothing and no dataset exists yet')
    flush()
    return dataset


# ------------------------------------------------------------------------------------------------------------
# Synthetic source (unit tests of the fitting code; real datasets come from collect_maps_cli)
# ------------------------------------------------------------------------------------------------------------
SYNTHETIC_SCENARIOS = ('strip', 'corner', 'middle_strip', 'clusters')
AREA_SIZE_M = 50.0
FOOTPRINT_SIDES_M = (5.77, 11.55, 17.32)  # at 5, 10, 15 m altitude (60 deg FOV)
CLASSIFIER_ACCURACY = (0.98, 0.75, 0.625)  # the paper's P(correct) at those altitudes


def synthetic_truth_map(rng: np.random.Generator, scenario: str, grid_size: int) -> np.ndarray:
    """Binary target map of one synthetic scenario (the paper's three, plus random clusters)."""
    cells = np.arange(grid_size) / grid_size
    rows, cols = cells[:, None], cells[None, :]
    if scenario == 'strip':  # a strip along one border occupying 30-60 % of the area
        share = rng.uniform(0.3, 0.6)
        axis = rows if rng.random() < 0.5 else cols
        truth = axis < share if rng.random() < 0.5 else axis >= 1 - share
    elif scenario == 'corner':  # a rectangle in a random corner
        height, width = rng.uniform(0.3, 0.6, size=2)
        flip_rows, flip_cols = rng.random(2) < 0.5
        truth = ((1 - rows if flip_rows else rows) < height) & ((1 - cols if flip_cols else cols) < width)
    elif scenario == 'middle_strip':  # a strip through the middle, 20-40 % wide
        width, centre = rng.uniform(0.2, 0.4), rng.uniform(0.4, 0.6)
        axis = rows if rng.random() < 0.5 else cols
        truth = np.abs(axis - centre) < width / 2
    elif scenario == 'clusters':  # smooth random field thresholded: clusters of ~5 m radius on 50 m
        noise = torch.from_numpy(rng.standard_normal((1, 1, 10, 10)).astype(np.float32))
        field = F.interpolate(noise, size=(grid_size, grid_size), mode='bicubic', align_corners=False)[0, 0].numpy()
        truth = field > np.quantile(field, 1 - rng.uniform(0.3, 0.5))
    else:
        raise ValueError(f'unknown synthetic scenario {scenario!r}; known: {SYNTHETIC_SCENARIOS}')
    return np.broadcast_to(truth, (grid_size, grid_size)).astype(np.float32)


def synthetic_scenario_maps(rng: np.random.Generator, scenario: str, grid_size: int = 493,
                            n_footprints: tuple[int, int] = (4, 40)) -> np.ndarray:
    """One ``(3, grid_size, grid_size)`` float32 belief snapshot: probability, normalised entropy, footprints.

    Prior 0.5 everywhere; a random number of square camera footprints (5.77-17.3 m sides on a 50 m area) pull
    the belief towards the truth with altitude-dependent confidence. Values in [0, 1].
    """
    truth = synthetic_truth_map(rng, scenario, grid_size)
    probability = np.full((grid_size, grid_size), 0.5, dtype=np.float32)
    footprints = np.zeros_like(probability)
    for _ in range(rng.integers(*n_footprints, endpoint=True)):
        altitude = rng.integers(len(FOOTPRINT_SIDES_M))
        side = int(grid_size * FOOTPRINT_SIDES_M[altitude] / AREA_SIZE_M)
        accuracy = CLASSIFIER_ACCURACY[altitude]
        top, left = rng.integers(0, grid_size - side, size=2, endpoint=True)
        window = (slice(top, top + side), slice(left, left + side))
        likelihood = np.where(truth[window] > 0.5, accuracy, 1 - accuracy)
        prior = probability[window]
        probability[window] = prior * likelihood / (prior * likelihood + (1 - prior) * (1 - likelihood))
        footprints[window] = 1.0
    p = np.clip(probability, 1e-6, 1 - 1e-6)
    entropy = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    return np.stack([probability, entropy.astype(np.float32), footprints])


def synthetic_map_source(rng: np.random.Generator, n_maps: int, scenarios: Sequence[str] = SYNTHETIC_SCENARIOS,
                         grid_size: int = 493) -> Iterator[tuple[np.ndarray, str]]:
    """Yield ``n_maps`` ``(maps, scenario_label)`` items cycling through ``scenarios`` (for ``collect_maps``)."""
    for i in range(n_maps):
        scenario = scenarios[i % len(scenarios)]
        yield synthetic_scenario_maps(rng, scenario, grid_size), scenario
