"""Adaptive encoder selection: measure a scenario's map complexity from data, then pick none / pca / ae / uae.

The paper picks the encoder from a predefined scenario label. Here the choice follows measured numbers,
all computed at the encoders' common downsampled resolution S (32 x 32 by default) on maps of one scenario:

- ``explained_variance_at_k``: variance fraction of the held-out maps that k principal components explain;
- ``none_heldout_mse``: error of the ``none`` encoder, i.e. of 11 x 11 area interpolation upsampled back
  to S x S (bilinear): how much the planning-grid summary loses;
- ``pca_heldout_mse``: held-out error of a k-component PCA fitted on the fit maps;
- ``ae_heldout_mse`` / ``uae_heldout_mse`` and ``*_heldout_erased_mse``: held-out errors of given fitted
  autoencoders, clean and under the same fixed random erasures;
- ``boundary_density``: fraction of neighbouring cells of the thresholded probability map that differ
  (``uav_ipp_agent.encoders.boundary_density``, cheap enough to compute on board);
- ``heldout_mse_per_channel``: the held-out errors above split by map channel (on env maps the footprint
  channel's error is the same in every scenario; the scenario shows in the probability / entropy channels).

Rule (``select_encoder``), in order of encoder cost none < pca < ae < uae:

1. Among the measured candidates, pick the cheapest whose held-out error is within
   ``best * (1 + tolerance) + absolute_tolerance`` of the best one: a more expensive encoder has to earn its
   cost by a relative margin, and when every error is negligible (below ``absolute_tolerance``) the
   planning-grid summary ``none`` wins.
2. Step 1 did not pick ``none``, no autoencoder was measured, and PCA explains less than
   ``min_explained_variance`` of the held-out variance at k: ``ae`` (the structure is not linear enough for
   PCA), flagged in the reason as a recommendation to fit one.
3. ``ae`` vs ``uae`` (when both are measured and ``expect_missing_regions``): the one with the lower
   held-out *erased* error, under the same tolerance in favour of ``ae``.

Every number is held out, so the rule is validated on maps it never fitted; ``ScenarioComplexity`` and
``EncoderChoice`` serialise to JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch
from torch.nn import functional as F

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import PLANNING_GRID_SIZE, AutoEncoderMapEncoder, PCAEncoder, area_resize, boundary_density
from uav_ipp_train.adr.encoder_fitting import (
    FitPreset,
    MapSource,
    downsample_maps,
    erase_regions,
    fit_pca,
    heldout_erasure_masks,
    resolve_preset,
)

# ENCODER_KINDS, cheapest first: the rule picks the first kind whose held-out error is within the threshold.
ENCODER_COST_ORDER = ('none', 'pca', 'ae', 'uae')


@dataclass
class ScenarioComplexity:
    """Measured complexity numbers of one scenario's maps (see module doc)."""

    scenario: str
    n_fit_maps: int
    n_heldout_maps: int
    downsample_size: int
    k_components: int
    explained_variance_at_k: float
    boundary_density: float
    none_heldout_mse: float
    pca_heldout_mse: float
    ae_heldout_mse: float | None = None
    uae_heldout_mse: float | None = None
    ae_heldout_erased_mse: float | None = None
    uae_heldout_erased_mse: float | None = None
    heldout_mse_per_channel: dict[str, list[float]] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SelectionRule:
    """Thresholds of ``select_encoder``."""

    tolerance: float = 0.15
    absolute_tolerance: float = 2e-4
    min_explained_variance: float = 0.9
    expect_missing_regions: bool = False


@dataclass
class EncoderChoice:
    kind: str
    reason: str
    complexity: ScenarioComplexity
    rule: SelectionRule

    def to_dict(self) -> dict[str, Any]:
        return {'kind': self.kind, 'reason': self.reason, 'complexity': self.complexity.to_dict(),
                'rule': dataclasses.asdict(self.rule)}


def none_reconstruction(maps: torch.Tensor, grid_size: int = PLANNING_GRID_SIZE) -> torch.Tensor:
    """What the ``none`` encoder keeps, shown at the maps' resolution: area-down to the grid, bilinear up."""
    return F.interpolate(area_resize(maps, grid_size), size=maps.shape[-2:], mode='bilinear', align_corners=False)


def _mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b) ** 2).mean())


def _channel_mse(a: torch.Tensor, b: torch.Tensor) -> list[float]:
    return ((a - b) ** 2).mean(dim=(0, 2, 3)).tolist()


def heldout_explained_variance(reconstruction: torch.Tensor, maps: torch.Tensor) -> float:
    """``1 - residual / total`` sum of squares on ``maps`` (total around their own mean image); 1 if constant."""
    total = float(((maps - maps.mean(dim=0)) ** 2).sum())
    return 1.0 - float(((reconstruction - maps) ** 2).sum()) / total if total > 0 else 1.0


def measure_complexity(heldout_maps: MapSource, *, fit_maps: MapSource | None = None, pca: PCAEncoder | None = None,
                       scenario: str = '', k_components: int = 121, planning_grid_size: int = PLANNING_GRID_SIZE,
                       preset: str | FitPreset = 'cpu', seed: int = 0,
                       autoencoders: Mapping[str, AutoEncoderMapEncoder] | None = None) -> ScenarioComplexity:
    """Measure ``ScenarioComplexity`` of one scenario's held-out maps.

    ``pca`` is a fitted PCA (e.g. on all scenarios); without it one with ``k_components`` is fitted on
    ``fit_maps``. Keep ``k_components == planning_grid_size**2`` (121 = 11 x 11) so that none and PCA get the
    same feature budget. ``autoencoders`` maps "ae" / "uae" to fitted encoders to score as well.
    """
    # The held-out set is given, so the fit uses every fit map (no inner hold-out, no subsampling).
    preset = dataclasses.replace(resolve_preset(preset), pca_components=k_components, heldout_fraction=0.0,
                                 max_images=None)
    if pca is None:
        if fit_maps is None:
            raise ValueError('give either a fitted pca or fit_maps to fit one')
        pca = fit_pca(downsample_maps(fit_maps, preset.downsample_size)[0], preset=preset, seed=seed,
                      progress=False)
    size = pca.downsample_size
    heldout_small, _ = downsample_maps(heldout_maps, size)
    heldout = torch.from_numpy(heldout_small)
    none_maps, pca_maps = none_reconstruction(heldout, planning_grid_size), pca.reconstruct(heldout)
    numbers: dict[str, Any] = {
        'n_fit_maps': pca.fit_info.get('n_fit_maps', 0),
        'explained_variance_at_k': heldout_explained_variance(pca_maps, heldout),
        'boundary_density': float(boundary_density(heldout_small[:, 0]).mean()),
        'none_heldout_mse': _mse(none_maps, heldout),
        'pca_heldout_mse': _mse(pca_maps, heldout),
        'heldout_mse_per_channel': {'none': _channel_mse(none_maps, heldout),
                                    'pca': _channel_mse(pca_maps, heldout)},
    }
    masks = heldout_erasure_masks(len(heldout), size, preset, seed)
    erased = erase_regions(heldout, masks, preset.uae_erase_value)
    for kind, encoder in (autoencoders or {}).items():
        if encoder.downsample_size != size:
            raise ValueError(f'{kind} works at {encoder.downsample_size}x{encoder.downsample_size}, '
                             f'complexity is measured at {size}x{size}')
        reconstruction = encoder.reconstruct(heldout)
        numbers[f'{kind}_heldout_mse'] = _mse(reconstruction, heldout)
        numbers['heldout_mse_per_channel'][kind] = _channel_mse(reconstruction, heldout)
        numbers[f'{kind}_heldout_erased_mse'] = _mse(encoder.reconstruct(erased), heldout)
    return ScenarioComplexity(scenario=scenario, n_heldout_maps=len(heldout_small), downsample_size=size,
                              k_components=pca.n_components, **numbers)


def select_encoder(complexity: ScenarioComplexity, rule: SelectionRule = SelectionRule()) -> EncoderChoice:
    """Apply the documented rule (module doc) to measured numbers."""
    errors = {kind: getattr(complexity, f'{kind}_heldout_mse') for kind in ('none', 'pca', 'ae')}
    errors = {kind: error for kind, error in errors.items() if error is not None}

    best = min(errors.values())
    threshold = best * (1 + rule.tolerance) + rule.absolute_tolerance
    kind = next(k for k in ENCODER_COST_ORDER if k in errors and errors[k] <= threshold)
    reason = (f"cheapest encoder within {rule.tolerance:.0%} + {rule.absolute_tolerance:g} of the best "
              f"held-out error "
              f"({', '.join(f'{k} {v:.4g}' for k, v in errors.items())})")
    if 'ae' not in errors and complexity.explained_variance_at_k < rule.min_explained_variance and kind != 'none':
        kind = 'ae'
        reason = (f'PCA explains only {complexity.explained_variance_at_k:.1%} at k={complexity.k_components} '
                  f'(< {rule.min_explained_variance:.0%}): fit a nonlinear autoencoder (not yet measured)')
    if (kind == 'ae' and rule.expect_missing_regions and complexity.uae_heldout_erased_mse is not None
            and complexity.ae_heldout_erased_mse is not None
            and complexity.ae_heldout_erased_mse > (1 + rule.tolerance) * complexity.uae_heldout_erased_mse):
        kind = 'uae'
        reason += (f"; missing regions expected and uae's erased error {complexity.uae_heldout_erased_mse:.4g} "
                   f"beats ae's {complexity.ae_heldout_erased_mse:.4g}")
    return EncoderChoice(kind, reason, complexity, rule)


def split_by_scenario(labels: list[str], heldout_fraction: float,
                      seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per scenario label, seeded ``(fit_indices, heldout_indices)`` into a dataset with those labels."""
    rng = np.random.default_rng(seed)
    labels_array = np.asarray(labels)
    splits = {}
    for scenario in sorted(set(labels)):
        indices = rng.permutation(np.flatnonzero(labels_array == scenario))
        n_heldout = max(1, int(round(len(indices) * heldout_fraction)))
        splits[scenario] = (np.sort(indices[n_heldout:]), np.sort(indices[:n_heldout]))
    return splits


def write_choices_json(choices: Mapping[str, EncoderChoice], path: str | os.PathLike) -> None:
    """Write ``{scenario: choice}`` (kind, reason, measured numbers, rule) to a JSON file atomically."""
    with atomic_write(path, 'w') as f:
        json.dump({scenario: choice.to_dict() for scenario, choice in choices.items()}, f, indent=2)
