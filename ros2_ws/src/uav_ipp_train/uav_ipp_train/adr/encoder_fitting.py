"""Fitting of the ADR encoders: IncrementalPCA, convolutional AE, and adversarial-erasing AE (UAE).

Every fit streams the raw maps once (``downsample_maps``), area-downsampling them to the encoder's fixed input
resolution (``preset.downsample_size``, 32 by default): 6000 maps of 3 x 32 x 32 float32 are 74 MB, while
the raw 3 x 493 x 493 maps would be 17 GB, so only the downsampled copy is held in RAM. A seeded
``heldout_fraction`` of it is kept out of the fit to record a held-out reconstruction error in the artifact.

Autoencoder losses (paper Eqs. 8-14): ``mse`` = mean squared error of ``sigmoid(logits)``, ``bce`` = binary
cross-entropy on the logits; optional tied decoder weights (W' = W^T) and weight decay as an L2 penalty
(``Adam(weight_decay=lambda)`` adds ``lambda * W`` to the gradient, i.e. ``lambda/2 ||W||^2`` to the loss).

UAE, two objectives (``uae_objective``):

``gan`` (the default; paper Eq. 15 as stated, ``min_G max_D E[log D(x) + log(1 - D(G(x~)))]``): the autoencoder
is the generator G, reconstructing maps x~ with random rectangles erased (all channels set to
``uae_erase_value`` over ``uae_erase_fraction`` of the area); a small convolutional discriminator D
(`MapDiscriminator`) learns to tell real maps from reconstructions (binary cross-entropy, its own Adam at
``uae_discriminator_lr``), and G's loss is ``uae_clean_weight * L(x, G(x)) + L(x, G(x~)) +
uae_adversarial_weight * BCE(D(G(x~)), real)`` (`generator_loss`): reconstruction plus the non-saturating
adversarial term. One D step, then one G step, per batch.

``worst_erasure`` (the variant this project had before): no discriminator; the adversary plays a sampled best
response over erasures: for every image ``uae_candidates`` random rectangles, the one the current AE
reconstructs worst is kept, and the AE steps on ``uae_clean_weight * L(x, AE(x)) + L(x, AE(worst))``.
docs/adr.md compares the two on held-out erased maps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time
from dataclasses import dataclass
from typing import Any, Union

import numpy as np
import torch
from sklearn.decomposition import IncrementalPCA
from threadpoolctl import threadpool_limits
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from uav_ipp_agent.encoders import (
    AutoEncoderMapEncoder,
    ConvAutoEncoder,
    InterpolationEncoder,
    MapEncoder,
    PCAEncoder,
    area_resize,
)
from uav_ipp_train.adr.map_dataset import MapDataset

MapSource = Union[MapDataset, np.ndarray]


@dataclass(frozen=True)
class FitPreset:
    """All fitting settings; ``PRESETS`` holds the named ones, ``dataclasses.replace`` overrides fields."""

    name: str
    downsample_size: int = 32
    max_images: int | None = None  # a seeded random subset of the dataset when it holds more
    heldout_fraction: float = 0.1
    pca_components: int = 121
    pca_batch_size: int = 4096  # scaled down to the data when fewer maps are available
    pca_whiten: bool = True  # unit-variance scores: unscaled ones made the actor collapse (docs/adr.md)
    ae_latent_dim: int = 64
    ae_epochs: int = 100
    ae_batch_size: int = 128
    ae_learning_rate: float = 1e-3
    ae_loss: str = 'mse'  # "mse" or "bce"
    ae_tied_weights: bool = False
    ae_weight_decay: float = 0.0
    uae_candidates: int = 4
    uae_erase_fraction: tuple[float, float] = (0.1, 0.4)
    uae_erase_value: float = 0.5  # "no information" for a probability map
    uae_clean_weight: float = 1.0
    uae_objective: str = 'gan'  # "gan" (Eq. 15: a discriminator) or "worst_erasure" (sampled best-response eraser)
    uae_adversarial_weight: float = 0.01  # weight of the generator's adversarial term (gan)
    uae_discriminator_lr: float = 2e-4
    # CPU threads of the fit (torch and BLAS). Part of the recipe: a fit's bits depend on its thread count
    # (IncrementalPCA's SVDs, the autoencoders' gradients), so it is pinned and recorded with the fit.
    threads: int = 1


POSITIVE_FIELDS = ('downsample_size', 'max_images', 'pca_components', 'pca_batch_size', 'ae_latent_dim', 'ae_epochs',
                   'ae_batch_size', 'uae_candidates', 'threads')

PRESETS = {
    'paper': FitPreset(name='paper', max_images=6000, pca_batch_size=4096, ae_epochs=100, ae_batch_size=128),
    'cpu': FitPreset(name='cpu', max_images=2000, pca_batch_size=512, ae_epochs=15, ae_batch_size=32),
}


def resolve_preset(preset: str | FitPreset, **overrides: Any) -> FitPreset:
    """A named or given preset with the non-None ``overrides`` applied (ValueError on an unknown name or a
    count below 1: zero epochs would silently give an untrained encoder, a zero batch size a crash)."""
    if isinstance(preset, str) and preset not in PRESETS:
        raise ValueError(f'unknown fit preset {preset!r}; known: {", ".join(sorted(PRESETS))}')
    base = PRESETS[preset] if isinstance(preset, str) else preset
    resolved = dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})
    for name in POSITIVE_FIELDS:
        value = getattr(resolved, name)
        if value is not None and value < 1:
            raise ValueError(f'fit preset {resolved.name!r}: {name} must be >= 1, got {value}')
    return resolved


@contextlib.contextmanager
def fit_threads(n: int):
    """Run the enclosed fit on ``n`` CPU threads, torch's and BLAS's alike, whatever the caller's settings
    (OMP_NUM_THREADS, torch.set_num_threads); the caller's torch thread count is restored afterwards."""
    if n < 1:
        raise ValueError(f'threads must be >= 1, got {n}')
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        torch.set_num_threads(before)


# --------------------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------------------
def downsample_maps(maps: MapSource, size: int, *, max_images: int | None = None, seed: int = 0,
                    batch_size: int = 32, progress: bool = False) -> tuple[np.ndarray, str]:
    """Stream ``maps`` once and area-downsample them: ``(N, C, size, size)`` float32 and its sha256.

    With ``max_images`` below the map count, a seeded random subset (in index order) is used. The digest
    covers the downsampled arrays (exactly what the fit sees) and their shape.
    """
    n_total = len(maps)
    indices = np.arange(n_total)
    if max_images is not None and max_images < n_total:
        indices = np.sort(np.random.default_rng(seed).choice(n_total, size=max_images, replace=False))
    out = np.empty((len(indices), maps.shape[1], size, size), dtype=np.float32)
    for start in tqdm(range(0, len(indices), batch_size), desc='downsample maps', disable=not progress):
        batch_indices = indices[start:start + batch_size]
        batch = maps.read(batch_indices) if isinstance(maps, MapDataset) else maps[batch_indices]
        out[start:start + len(batch_indices)] = area_resize(torch.from_numpy(np.asarray(batch, np.float32)), size)
    digest = hashlib.sha256(repr(out.shape).encode())
    digest.update(out.tobytes())
    return out, digest.hexdigest()


def split_heldout(n: int, heldout_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded ``(fit_indices, heldout_indices)``; at least one held-out map when ``heldout_fraction > 0``."""
    order = np.random.default_rng(seed).permutation(n)
    n_heldout = 0 if heldout_fraction <= 0 else max(1, int(round(n * heldout_fraction)))
    return np.sort(order[n_heldout:]), np.sort(order[:n_heldout])


def _fit_info(preset: FitPreset, seed: int, data_sha256: str, n_fit: int, n_heldout: int) -> dict[str, Any]:
    return {'preset': dataclasses.asdict(preset), 'seed': seed, 'data_sha256': data_sha256,
            'n_fit_maps': n_fit, 'n_heldout_maps': n_heldout}


def _summary_writer(log_dir: str | None):
    if log_dir is None:
        return None
    from torch.utils.tensorboard import SummaryWriter  # imported lazily: tensorboard is only needed to log

    return SummaryWriter(log_dir)


def _mse(reconstruction: torch.Tensor, target: np.ndarray | torch.Tensor) -> float:
    return float(((reconstruction - torch.as_tensor(target)) ** 2).mean()) if len(reconstruction) else float('nan')


# --------------------------------------------------------------------------------------------------------------
# PCA
# --------------------------------------------------------------------------------------------------------------
def fit_pca(maps: MapSource, *, preset: str | FitPreset = 'cpu', n_components: int | None = None, seed: int = 0,
            log_dir: str | None = None, progress: bool = True) -> PCAEncoder:
    """Fit one IncrementalPCA per channel, batch by batch, on the downsampled maps (on ``preset.threads``)."""
    preset = resolve_preset(preset, pca_components=n_components)
    with fit_threads(preset.threads):
        return _fit_pca(maps, preset, seed, log_dir, progress)


def _fit_pca(maps: MapSource, preset: FitPreset, seed: int, log_dir: str | None, progress: bool) -> PCAEncoder:
    started = time.perf_counter()
    data, data_sha256 = downsample_maps(maps, preset.downsample_size, max_images=preset.max_images, seed=seed,
                                        progress=progress)
    fit_idx, heldout_idx = split_heldout(len(data), preset.heldout_fraction, seed)
    n_channels, n_features = data.shape[1], preset.downsample_size ** 2
    k = preset.pca_components
    if k > n_features or k > len(fit_idx):
        raise ValueError(f'{k} components need at least {k} fit maps and {k} features per channel; have '
                         f'{len(fit_idx)} maps of {n_features} features (lower pca_components or add maps)')
    batch_size = max(k, min(preset.pca_batch_size, len(fit_idx)))
    # Equal-size batches of >= batch_size maps: IncrementalPCA needs every batch to hold >= k samples.
    batches = np.array_split(np.random.default_rng(seed).permutation(fit_idx), max(1, len(fit_idx) // batch_size))
    pcas = [IncrementalPCA(n_components=k) for _ in range(n_channels)]
    writer = _summary_writer(log_dir)
    for step, batch_idx in enumerate(tqdm(batches, desc='fit pca', unit='batch', disable=not progress)):
        flat = data[batch_idx].reshape(len(batch_idx), n_channels, n_features)
        for channel, pca in enumerate(pcas):
            pca.partial_fit(flat[:, channel])
            if writer:
                writer.add_scalar(f'pca/explained_variance_ratio_ch{channel}', pca.explained_variance_ratio_.sum(),
                                  step)
    explained = np.stack([pca.explained_variance_ratio_ for pca in pcas])
    score_scale = None
    if preset.pca_whiten:
        # A score's variance on the fit maps is its component's eigenvalue. The floor (1/1000 of the channel's
        # largest std, and > 0) keeps a near-constant component from amplifying noise on new maps.
        std = np.sqrt(np.maximum(np.stack([pca.explained_variance_ for pca in pcas]), 0.0))
        score_scale = np.maximum(std, np.maximum(1e-3 * std.max(axis=1, keepdims=True), 1e-6))
    encoder = PCAEncoder(maps.shape[1:], np.stack([pca.components_ for pca in pcas]),
                         np.stack([pca.mean_ for pca in pcas]), preset.downsample_size, explained,
                         score_scale=score_scale)
    heldout_mse = _mse(encoder.reconstruct(data[heldout_idx]), data[heldout_idx])
    encoder.fit_info = {**_fit_info(preset, seed, data_sha256, len(fit_idx), len(heldout_idx)),
                        'explained_variance_ratio_per_channel': explained.sum(axis=1).tolist(),
                        'heldout_recon_mse': heldout_mse, 'fit_seconds': time.perf_counter() - started}
    if writer:
        writer.add_scalar('pca/heldout_recon_mse', heldout_mse, len(batches))
        writer.close()
    return encoder


# --------------------------------------------------------------------------------------------------------------
# Autoencoders
# --------------------------------------------------------------------------------------------------------------
def reconstruction_loss(logits: torch.Tensor, target: torch.Tensor, loss: str) -> torch.Tensor:
    """Per-image reconstruction loss ``(B,)``: ``mse`` of sigmoid(logits) or ``bce`` on the logits."""
    if loss == 'mse':
        per_cell = (torch.sigmoid(logits) - target) ** 2
    elif loss == 'bce':
        per_cell = F.binary_cross_entropy_with_logits(logits, target, reduction='none')
    else:
        raise ValueError(f"loss must be 'mse' or 'bce', got {loss!r}")
    return per_cell.flatten(1).mean(dim=1)


def erase_regions(maps: torch.Tensor, masks: torch.Tensor, fill_value: float) -> torch.Tensor:
    """Replace every channel of ``maps`` by ``fill_value`` where ``masks`` (broadcast over channels) is 1."""
    return maps * (1 - masks) + fill_value * masks


class AdversarialEraser:
    """The adversary of Eq. 15 as a sampled best response over random rectangular erasures (see module doc)."""

    def __init__(self, n_candidates: int, erase_fraction: tuple[float, float], erase_value: float,
                 generator: torch.Generator):
        self.n_candidates, self.erase_fraction, self.erase_value = n_candidates, erase_fraction, erase_value
        self.generator = generator

    def random_masks(self, n: int, size: int) -> torch.Tensor:
        """``(n, 1, size, size)`` float masks, 1 inside one random rectangle per image."""
        g = self.generator
        low, high = self.erase_fraction
        area = low + (high - low) * torch.rand(n, generator=g)
        aspect = torch.exp((torch.rand(n, generator=g) - 0.5) * 2 * np.log(2.0))  # height / width in [1/2, 2]
        height = (torch.sqrt(area * aspect) * size).round().clamp(1, size)
        width = (torch.sqrt(area / aspect) * size).round().clamp(1, size)
        top = (torch.rand(n, generator=g) * (size - height + 1)).floor()
        left = (torch.rand(n, generator=g) * (size - width + 1)).floor()
        cells = torch.arange(size, dtype=torch.float32)
        rows = (cells[None] >= top[:, None]) & (cells[None] < (top + height)[:, None])
        cols = (cells[None] >= left[:, None]) & (cells[None] < (left + width)[:, None])
        return (rows[:, :, None] & cols[:, None, :]).float()[:, None]

    def worst_case(self, network: ConvAutoEncoder, maps: torch.Tensor, loss: str) -> torch.Tensor:
        """``maps`` erased by, per image, the candidate rectangle the current network reconstructs worst."""
        n, size = maps.shape[0], maps.shape[-1]
        masks = self.random_masks(self.n_candidates * n, size).view(self.n_candidates, n, 1, size, size)
        candidates = erase_regions(maps[None], masks, self.erase_value)  # (K, n, C, S, S)
        with torch.no_grad():
            losses = reconstruction_loss(network(candidates.flatten(0, 1)), maps.repeat(self.n_candidates, 1, 1, 1),
                                         loss).view(self.n_candidates, n)
        return candidates[losses.argmax(dim=0), torch.arange(n)]


class MapDiscriminator(nn.Module):
    """D of Eq. 15: real map sets ``(B, C, S, S)`` in [0, 1] vs reconstructions; one logit per set (real > 0)."""

    def __init__(self, in_channels: int, input_size: int, width: int = 16):
        super().__init__()
        side = input_size // 4
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, width, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(width, 2 * width, 4, stride=2, padding=1), nn.LeakyReLU(0.2))
        self.head = nn.Linear(2 * width * side * side, 1)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(maps).flatten(1)).squeeze(1)


def discriminator_loss(discriminator: MapDiscriminator, real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """D's side of Eq. 15: -E[log D(x)] - E[log(1 - D(G(x~)))] (fake detached: only D learns here)."""
    real_logits, fake_logits = discriminator(real), discriminator(fake.detach())
    return (F.binary_cross_entropy_with_logits(real_logits, torch.ones_like(real_logits))
            + F.binary_cross_entropy_with_logits(fake_logits, torch.zeros_like(fake_logits)))


def generator_loss(network: ConvAutoEncoder, discriminator: MapDiscriminator, clean: torch.Tensor,
                   erased: torch.Tensor, preset: FitPreset) -> dict[str, torch.Tensor]:
    """G's side: reconstruction of the clean maps from clean and from erased inputs, plus the (non-saturating)
    adversarial term that rewards reconstructions D takes for real. Returns the total and both parts."""
    logits = network(erased)
    reconstruction = (preset.uae_clean_weight * reconstruction_loss(network(clean), clean, preset.ae_loss).mean()
                      + reconstruction_loss(logits, clean, preset.ae_loss).mean())
    fake_logits = discriminator(torch.sigmoid(logits))
    adversarial = F.binary_cross_entropy_with_logits(fake_logits, torch.ones_like(fake_logits))
    return {'total': reconstruction + preset.uae_adversarial_weight * adversarial,
            'reconstruction': reconstruction, 'adversarial': adversarial, 'fake': torch.sigmoid(logits)}


def heldout_erasure_masks(n: int, size: int, preset: FitPreset, seed: int) -> torch.Tensor:
    """Fixed seeded random erasures used to score every autoencoder (and PCA) on the same occlusions."""
    eraser = AdversarialEraser(1, preset.uae_erase_fraction, preset.uae_erase_value,
                               torch.Generator().manual_seed(seed + 7919))
    return eraser.random_masks(n, size)


def train_autoencoder(maps: MapSource, *, adversarial: bool = False, preset: str | FitPreset = 'cpu',
                      seed: int = 0, log_dir: str | None = None, progress: bool = True) -> AutoEncoderMapEncoder:
    """Train the ``ae`` (or, with ``adversarial``, the ``uae``) on the downsampled maps (on ``preset.threads``);
    returns the encoder."""
    preset = resolve_preset(preset)
    with fit_threads(preset.threads):
        return _train_autoencoder(maps, adversarial, preset, seed, log_dir, progress)


def _train_autoencoder(maps: MapSource, adversarial: bool, preset: FitPreset, seed: int, log_dir: str | None,
                       progress: bool) -> AutoEncoderMapEncoder:
    kind = 'uae' if adversarial else 'ae'
    started = time.perf_counter()
    data, data_sha256 = downsample_maps(maps, preset.downsample_size, max_images=preset.max_images, seed=seed,
                                        progress=progress)
    fit_idx, heldout_idx = split_heldout(len(data), preset.heldout_fraction, seed)
    fit_maps, heldout_maps = torch.from_numpy(data[fit_idx]), torch.from_numpy(data[heldout_idx])
    heldout_masks = heldout_erasure_masks(len(heldout_maps), preset.downsample_size, preset, seed)
    writer = _summary_writer(log_dir)
    history: dict[str, list[float]] = {'train_loss': [], 'heldout_recon_mse': [], 'heldout_erased_recon_mse': []}

    with torch.random.fork_rng():  # seeds weight init without leaving the caller's global RNG changed
        torch.manual_seed(seed)
        network = ConvAutoEncoder(data.shape[1], preset.downsample_size, preset.ae_latent_dim,
                                  tied_weights=preset.ae_tied_weights)
    generator = torch.Generator().manual_seed(seed)
    if adversarial and preset.uae_objective not in ('gan', 'worst_erasure'):
        raise ValueError(f"uae_objective must be 'gan' or 'worst_erasure', got {preset.uae_objective!r}")
    eraser = AdversarialEraser(preset.uae_candidates, preset.uae_erase_fraction, preset.uae_erase_value,
                               generator) if adversarial else None
    gan = adversarial and preset.uae_objective == 'gan'
    optimizer = torch.optim.Adam(network.parameters(), lr=preset.ae_learning_rate,
                                 weight_decay=preset.ae_weight_decay)
    discriminator = d_optimizer = None
    if gan:
        with torch.random.fork_rng():
            torch.manual_seed(seed + 1)
            discriminator = MapDiscriminator(data.shape[1], preset.downsample_size)
        d_optimizer = torch.optim.Adam(discriminator.parameters(), lr=preset.uae_discriminator_lr, betas=(0.5, 0.999))
        history.update(discriminator_loss=[], discriminator_accuracy=[], generator_adversarial_loss=[])

    for epoch in tqdm(range(preset.ae_epochs), desc=f'train {kind}', unit='epoch', disable=not progress):
        network.train()
        epoch_loss, n_seen = 0.0, 0
        d_sums = np.zeros(3)
        for batch_idx in torch.randperm(len(fit_maps), generator=generator).split(preset.ae_batch_size):
            batch = fit_maps[batch_idx]
            if gan:
                erased = erase_regions(batch, eraser.random_masks(len(batch), batch.shape[-1]), preset.uae_erase_value)
                with torch.no_grad():
                    fake = torch.sigmoid(network(erased))
                d_loss = discriminator_loss(discriminator, batch, fake)       # 1. D: real vs reconstructed
                d_optimizer.zero_grad()
                d_loss.backward()
                d_optimizer.step()
                with torch.no_grad():
                    accuracy = 0.5 * ((discriminator(batch) > 0).float().mean()
                                      + (discriminator(fake) < 0).float().mean())
                parts = generator_loss(network, discriminator, batch, erased, preset)   # 2. G
                loss = parts['total']
                d_sums += np.array([d_loss.item(), accuracy.item(), parts['adversarial'].item()]) * len(batch_idx)
            else:
                loss = reconstruction_loss(network(batch), batch, preset.ae_loss).mean()
                if eraser is not None:
                    erased = eraser.worst_case(network, batch, preset.ae_loss)
                    loss = (preset.uae_clean_weight * loss
                            + reconstruction_loss(network(erased), batch, preset.ae_loss).mean())
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            epoch_loss += loss.item() * len(batch_idx)
            n_seen += len(batch_idx)
        network.eval()
        with torch.no_grad():
            clean_mse = _mse(torch.sigmoid(network(heldout_maps)), heldout_maps)
            erased_input = erase_regions(heldout_maps, heldout_masks, preset.uae_erase_value)
            erased_mse = _mse(torch.sigmoid(network(erased_input)), heldout_maps)
        rows = [('train_loss', epoch_loss / n_seen), ('heldout_recon_mse', clean_mse),
                ('heldout_erased_recon_mse', erased_mse)]
        if gan:
            rows += list(zip(('discriminator_loss', 'discriminator_accuracy', 'generator_adversarial_loss'),
                             (d_sums / n_seen).tolist()))
        for name, value in rows:
            history[name].append(value)
            if writer:
                writer.add_scalar(f'{kind}/{name}', value, epoch)
    if writer:
        writer.close()

    fit_info = {**_fit_info(preset, seed, data_sha256, len(fit_idx), len(heldout_idx)),
                'heldout_recon_mse': history['heldout_recon_mse'][-1] if history['heldout_recon_mse'] else None,
                'heldout_erased_recon_mse': (history['heldout_erased_recon_mse'][-1]
                                             if history['heldout_erased_recon_mse'] else None),
                'history': history, 'fit_seconds': time.perf_counter() - started}
    return AutoEncoderMapEncoder(kind, maps.shape[1:], network, fit_info)


def fit_encoder(kind: str, maps: MapSource, *, preset: str | FitPreset = 'cpu', seed: int = 0,
                log_dir: str | None = None, progress: bool = True) -> MapEncoder:
    """Fit an encoder of ``kind`` (none / pca / ae / uae) on ``maps`` with ``preset``."""
    preset = resolve_preset(preset)
    if kind == 'none':
        return InterpolationEncoder(maps.shape[1:], fit_info={'preset': dataclasses.asdict(preset)})
    if kind == 'pca':
        return fit_pca(maps, preset=preset, seed=seed, log_dir=log_dir, progress=progress)
    if kind in ('ae', 'uae'):
        return train_autoencoder(maps, adversarial=(kind == 'uae'), preset=preset, seed=seed, log_dir=log_dir,
                                 progress=progress)
    raise ValueError(f'unknown encoder kind {kind!r}; choose none, pca, ae or uae')
