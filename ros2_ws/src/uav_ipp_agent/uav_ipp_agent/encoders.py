"""Adaptive Dimensionality Reduction (ADR) map encoders: the inference side that flies on the UAV.

Contract
--------
Input: float32 map channels, shape ``(B, C, H, W)`` (or ``(C, H, W)`` for one decision), values in [0, 1],
numpy array or torch tensor. An actor's encoder takes the ``C = 4`` ``features.MAP_CHANNELS`` of one UAV at
the full map resolution ``(4, grid_size, grid_size)`` (``features.map_channels``,
``BatchedMissions.map_channels``): probability, class-weighted entropy (bits), weighted entropy under the
latest footprint, footprints of the UAV and the teammates it heard. ``load_map_encoder`` loads an artifact
for that use and refuses one fitted on anything else (other shape, or other recorded channel names).
Output: a fixed-shape feature array of the same library (numpy in -> numpy out, torch in -> torch out):

==========  ==========================  ==========================================================
kind        output_shape                what it is
==========  ==========================  ==========================================================
``none``    ``(C, 11, 11)``             area interpolation to the planning grid (reference choice)
``pca``     ``(C, 11, 11)``             121 principal components per channel, reshaped 11 x 11
``ae``      ``(64,)``                   latent of one convolutional autoencoder over all C channels
``uae``     ``(64,)``                   same network, trained against an adversarial eraser
==========  ==========================  ==========================================================

PCA and AE first apply a *fixed* area downsampling of every channel to ``downsample_size`` x
``downsample_size`` (default 32, recorded in the artifact). Why: a 493 x 493 map has 243k pixels, so a
full-resolution PCA would be a 243k x 121 product per channel (~30 ms), far over the 2 ms decision budget,
and a conv AE at 493 x 493 would be slower still. Area downsampling to 32 x 32 (1.56 m cells, still finer
than the smallest 5.77 m footprint) is two small matrix products (~0.4 ms for 3 channels on 1 thread), and
PCA inference is then one batched matrix product. The same resampling (``area_resize``, identical to
``cv2.INTER_AREA`` when shrinking) produces the ``none`` encoder's 11 x 11 output. In flight and in training
rollouts not even that runs: the belief kernels keep every map's channels area-resampled to the encoder's
input size as measurements land (``belief.BeliefStack.area_channels``), and ``encode_resampled`` takes those
directly (``resample_size`` x ``resample_size``); ``encode`` of full-resolution maps gives the same features.
Given numpy, ``encode_resampled`` of PCA and the autoencoders runs without torch (BLAS products and the
`actor_inference` conv kernels on a snapshot of the weights): a one-UAV encode through torch costs ~0.5 ms (PCA)
and ~1.5 ms (AE) of per-operator overhead; test_encoders.py checks both paths agree to float32 rounding.

Channels: PCA keeps one basis per channel (the channels have different statistics: a probability map, its
entropy, a binary footprint map), so its output keeps the channel axis for the actor's conv layers. The
autoencoders use ONE shared multi-channel network: the channels are co-registered views of the same belief
(entropy is a function of probability, footprints mark where both changed), so a joint 64-d latent can use
the cross-channel redundancy that per-channel AEs would encode C times, and one forward pass per decision
keeps the latency flat in C.

Artifacts are ``.npz`` files (no pickle: loaded with ``allow_pickle=False``) holding the weights plus a JSON
metadata blob, written atomically; ``load_encoder`` refuses a corrupted, truncated or mismatching artifact with
an ``EncoderArtifactError`` that says what is wrong.
"""

from __future__ import annotations

import abc
import datetime
import functools
import hashlib
import io
import json
import math
import os
import platform
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from . import actor_inference
from .atomic_files import atomic_write
from .belief import area_matrix
from .features import MAP_CHANNELS
from .provenance import cpu_description, source_revision

ARTIFACT_FORMAT_VERSION = 1
PLANNING_GRID_SIZE = 11
DEFAULT_DOWNSAMPLE_SIZE = 32
DEFAULT_LATENT_DIM = 64
ENCODER_KINDS = ('none', 'pca', 'ae', 'uae')
_METADATA_KEY = '__metadata__'
_WEIGHT_PREFIX = 'w/'


class EncoderArtifactError(ValueError):
    """An encoder artifact is unreadable, corrupted, or does not match what the caller expects."""


# --------------------------------------------------------------------------------------------------------------
# Small helpers shared with the training side (atomic writes, versions, resampling)
# --------------------------------------------------------------------------------------------------------------
def library_versions() -> dict[str, str]:
    """Versions of the libraries an artifact's numbers depend on, the CPU (`cpu_description`) and this code's
    own revision (`source_revision`: git commit and dirty flag, None outside a checkout)."""
    versions = {'python': platform.python_version(), 'numpy': np.__version__, 'torch': torch.__version__,
                'cpu': cpu_description(), 'source': source_revision()}
    try:
        import sklearn  # only present on the training side

        versions['sklearn'] = sklearn.__version__
    except ImportError:
        pass
    return versions


@functools.lru_cache(maxsize=32)
def _area_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) float32 `belief.area_matrix`: rows average the input cells overlapping each output cell."""
    return torch.from_numpy(area_matrix(n_in, n_out).astype(np.float32))


def area_resize(maps: torch.Tensor, size: int) -> torch.Tensor:
    """Area-average ``(..., H, W)`` maps down to ``(..., size, size)`` (same result as ``cv2.INTER_AREA``)."""
    rows = _area_matrix(maps.shape[-2], size)
    cols = _area_matrix(maps.shape[-1], size)
    return rows @ maps @ cols.T


def boundary_density(maps: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Fraction of 4-neighbour cell pairs whose thresholded values differ, per map of a ``(..., H, W)`` array.

    Cheap (one comparison per cell) so an agent can compute it on board; 0 for a uniform map.
    """
    binary = np.asarray(maps) > threshold
    vertical = binary[..., 1:, :] != binary[..., :-1, :]
    horizontal = binary[..., :, 1:] != binary[..., :, :-1]
    n_pairs = vertical.shape[-2] * vertical.shape[-1] + horizontal.shape[-2] * horizontal.shape[-1]
    return (vertical.sum(axis=(-2, -1)) + horizontal.sum(axis=(-2, -1))) / n_pairs


class ParameterSnapshot:
    """``build(module)``: numpy arrays derived from a torch module's parameters for torch-free inference,
    rebuilt whenever a parameter changes (optimizer steps and `load_state_dict` write in place and bump each
    tensor's version counter, so a snapshot is never stale)."""

    def __init__(self, module: nn.Module, build):
        self._module, self._build = module, build
        self._parameters = list(module.parameters())
        self._key, self._value = None, None

    def get(self):
        key = tuple(p._version for p in self._parameters)
        if key != self._key:
            with torch.no_grad():
                self._value = self._build(self._module)
            self._key = key
        return self._value


def conv_layout(conv: nn.Conv2d) -> tuple:
    """(weight ``(k * k * C_in, C_out)``, bias, k, stride, padding) of a square zero-padded conv for
    `actor_inference.conv2d_nhwc`."""
    weight = conv.weight.detach().numpy().transpose(2, 3, 1, 0)                  # (k, k, C_in, C_out)
    bias = np.zeros(weight.shape[3], np.float32) if conv.bias is None else conv.bias.detach().numpy().copy()
    return (np.ascontiguousarray(weight.reshape(-1, weight.shape[3])), bias, conv.kernel_size[0], conv.stride[0],
            conv.padding[0])


def channels_last_rows(weight_t: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """``weight_t (D_in, D_out)`` of a linear layer whose first ``prod(shape)`` inputs were flattened from
    ``shape = (C, H, W)``, reordered for inputs flattened channels-last ``(H, W, C)``."""
    n_flat = int(np.prod(shape))
    flat = weight_t[:n_flat].reshape(*shape, -1).transpose(1, 2, 0, 3).reshape(n_flat, -1)
    return np.ascontiguousarray(np.concatenate([flat, weight_t[n_flat:]]))


def _to_float_tensor(maps: np.ndarray | torch.Tensor) -> torch.Tensor:
    if isinstance(maps, torch.Tensor):
        return maps.float()
    return torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))  # shares memory when already float32


# --------------------------------------------------------------------------------------------------------------
# The convolutional autoencoder (shared by `ae` and `uae`)
# --------------------------------------------------------------------------------------------------------------
class ConvAutoEncoder(nn.Module):
    """Conv encoder-decoder ``(C, S, S) -> latent -> (C, S, S)`` logits; S divisible by 2**len(widths).

    Encoder: inputs centred to [-1, 1], stride-2 4x4 convs with ReLU (each halves S), then a linear map to a
    tanh-bounded latent (bounded so the actor's first layer sees a stable scale). Decoder mirrors it with
    transposed convs. With ``tied_weights`` the decoder reuses the encoder's weights transposed (W' = W^T, paper
    Eqs. 8-10) and only owns its biases; a transposed conv with the conv's own kernel is exactly its adjoint.
    """

    def __init__(self, in_channels: int, input_size: int = DEFAULT_DOWNSAMPLE_SIZE,
                 latent_dim: int = DEFAULT_LATENT_DIM, widths: Sequence[int] = (16, 32, 64),
                 tied_weights: bool = False):
        super().__init__()
        reduction = 2 ** len(widths)
        if input_size % reduction:
            raise ValueError(f'input_size {input_size} must be divisible by {reduction} for {len(widths)} convs')
        self.in_channels, self.input_size, self.latent_dim = in_channels, input_size, latent_dim
        self.widths, self.tied_weights = tuple(widths), tied_weights
        channels = (in_channels, *widths)
        self.bottleneck_shape = (widths[-1], input_size // reduction, input_size // reduction)
        bottleneck_features = math.prod(self.bottleneck_shape)

        self.convs = nn.ModuleList(nn.Conv2d(c_in, c_out, 4, stride=2, padding=1)
                                   for c_in, c_out in zip(channels[:-1], channels[1:]))
        self.to_latent = nn.Linear(bottleneck_features, latent_dim)
        self.from_latent_bias = nn.Parameter(torch.zeros(bottleneck_features))
        self.deconv_biases = nn.ParameterList(nn.Parameter(torch.zeros(c)) for c in reversed(channels[:-1]))
        if not tied_weights:
            self.from_latent = nn.Linear(latent_dim, bottleneck_features, bias=False)
            self.deconvs = nn.ModuleList(nn.ConvTranspose2d(c_out, c_in, 4, stride=2, padding=1, bias=False)
                                         for c_in, c_out in reversed(list(zip(channels[:-1], channels[1:]))))
        # He init: PyTorch's default init shrinks the signal layer by layer, and the AE then sits on the
        # mean-image plateau for many epochs (measured on synthetic belief maps).
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                nn.init.kaiming_normal_(module.weight, nonlinearity='relu')
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def config(self) -> dict[str, Any]:
        """Constructor arguments, for the artifact metadata."""
        return {'in_channels': self.in_channels, 'input_size': self.input_size, 'latent_dim': self.latent_dim,
                'widths': list(self.widths), 'tied_weights': self.tied_weights}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, S, S)`` maps in [0, 1] -> ``(B, latent_dim)`` in [-1, 1]."""
        x = 2.0 * x - 1.0  # centred inputs
        for conv in self.convs:
            x = F.relu(conv(x))
        return torch.tanh(self.to_latent(x.flatten(1)))

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, latent_dim)`` -> reconstruction logits ``(B, C, S, S)``; ``sigmoid`` gives the maps."""
        if self.tied_weights:
            linear_weight = self.to_latent.weight.T
            deconv_weights = [conv.weight for conv in reversed(self.convs)]
        else:
            linear_weight = self.from_latent.weight
            deconv_weights = [deconv.weight for deconv in self.deconvs]
        h = F.relu(F.linear(z, linear_weight, self.from_latent_bias)).view(-1, *self.bottleneck_shape)
        for i, (weight, bias) in enumerate(zip(deconv_weights, self.deconv_biases)):
            h = F.conv_transpose2d(h, weight, bias, stride=2, padding=1)
            if i < len(deconv_weights) - 1:
                h = F.relu(h)
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode_logits(self.encode(x))


# --------------------------------------------------------------------------------------------------------------
# The encoder interface and its implementations
# --------------------------------------------------------------------------------------------------------------
class MapEncoder(abc.ABC):
    """Map channels ``(B, C, H, W)`` in, fixed-shape features ``(B, *output_shape)`` out."""

    kind: str = ''

    def __init__(self, input_shape: Sequence[int], fit_info: Mapping[str, Any] | None = None):
        if len(input_shape) != 3:
            raise ValueError(f'input_shape must be (C, H, W), got {tuple(input_shape)}')
        self._input_shape = tuple(int(n) for n in input_shape)
        self.fit_info = dict(fit_info or {})

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of one map set."""
        return self._input_shape

    @property
    @abc.abstractmethod
    def output_shape(self) -> tuple[int, ...]:
        """Shape of the features of one map set (the actor sizes its first layer from it)."""

    @abc.abstractmethod
    def _encode(self, maps: torch.Tensor) -> torch.Tensor:
        """Encode a validated float32 ``(B, C, H, W)`` tensor."""

    @abc.abstractmethod
    def _config(self) -> dict[str, Any]:
        """Kind-specific constructor settings for the metadata."""

    @abc.abstractmethod
    def _weights(self) -> dict[str, np.ndarray]:
        """Arrays to store in the artifact."""

    @classmethod
    @abc.abstractmethod
    def _from_artifact(cls, metadata: Mapping[str, Any], weights: Mapping[str, np.ndarray]) -> MapEncoder:
        """Rebuild from a loaded artifact (raise EncoderArtifactError on inconsistent contents)."""

    def encode(self, maps: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Encode ``(B, C, H, W)`` (or one ``(C, H, W)`` set); returns the input's library, no gradient."""
        as_numpy = not isinstance(maps, torch.Tensor)
        x = _to_float_tensor(maps)
        single = x.dim() == 3
        if single:
            x = x.unsqueeze(0)
        if x.dim() != 4 or tuple(x.shape[1:]) != self.input_shape:
            raise ValueError(f"{self.kind} encoder expects maps of shape (B, {', '.join(map(str, self.input_shape))})"
                             f" or ({', '.join(map(str, self.input_shape))}), got {tuple(x.shape)}")
        with torch.no_grad():
            features = self._encode(x)
        if single:
            features = features[0]
        return features.numpy() if as_numpy else features

    @property
    def resample_size(self) -> int | None:
        """The side S its network reads after area-resampling the maps (`encode_resampled`); None for `none`."""
        return None

    def _encode_resampled(self, maps: torch.Tensor) -> torch.Tensor:
        raise ValueError(f'the {self.kind} encoder reads full-resolution maps only')

    def _encode_resampled_numpy(self, maps: np.ndarray) -> np.ndarray | None:
        """`_encode_resampled` without torch for a validated float32 numpy batch; None: use torch."""
        return None

    def encode_resampled(self, maps: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Encode map channels already area-resampled to ``resample_size`` (``(B, C, S, S)`` or one set), e.g.
        `BeliefStack.area_channels`, kept incrementally: the features `encode` gives for the full-resolution
        maps (up to float rounding), without the per-decision full-map resampling."""
        as_numpy = not isinstance(maps, torch.Tensor)
        x = np.ascontiguousarray(maps, dtype=np.float32) if as_numpy else maps.float()
        single = x.ndim == 3
        if single:
            x = x[None]
        shape = (self.input_shape[0], self.resample_size, self.resample_size)
        if self.resample_size is None or x.ndim != 4 or tuple(x.shape[1:]) != shape:
            raise ValueError(f'{self.kind} encoder expects resampled maps of shape (B, {shape}), got {tuple(x.shape)}')
        features = self._encode_resampled_numpy(x) if as_numpy else None
        if features is None:
            with torch.no_grad():
                features = self._encode_resampled(torch.from_numpy(x) if as_numpy else x)
            features = features.numpy() if as_numpy else features
        return features[0] if single else features

    @property
    def metadata(self) -> dict[str, Any]:
        """Everything but the weights: kind, shapes, config, fit info (data hash, preset, scores), versions."""
        return {'format_version': ARTIFACT_FORMAT_VERSION, 'kind': self.kind, 'input_shape': list(self.input_shape),
                'output_shape': list(self.output_shape), 'config': self._config(), 'fit': self.fit_info,
                'library_versions': library_versions()}

    def save(self, path: str | os.PathLike) -> Path:
        """Write weights + metadata to ``path`` (``.npz``) atomically; returns the path."""
        weights = self._weights()
        metadata = {**self.metadata, 'weights_sha256': _weights_digest(weights),
                    'saved_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}
        arrays = {_WEIGHT_PREFIX + name: array for name, array in weights.items()}
        arrays[_METADATA_KEY] = np.frombuffer(json.dumps(metadata, sort_keys=True).encode(), dtype=np.uint8)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        with atomic_write(path) as f:
            f.write(buffer.getvalue())
        return Path(path)


class InterpolationEncoder(MapEncoder):
    """``none``: area interpolation of every channel to the planning grid (the reference code's choice)."""

    kind = 'none'

    def __init__(self, input_shape: Sequence[int], grid_size: int = PLANNING_GRID_SIZE,
                 fit_info: Mapping[str, Any] | None = None):
        super().__init__(input_shape, fit_info)
        self.grid_size = int(grid_size)

    @property
    def output_shape(self) -> tuple[int, ...]:
        return (self.input_shape[0], self.grid_size, self.grid_size)

    def _encode(self, maps: torch.Tensor) -> torch.Tensor:
        return area_resize(maps, self.grid_size)

    def _config(self) -> dict[str, Any]:
        return {'grid_size': self.grid_size}

    def _weights(self) -> dict[str, np.ndarray]:
        return {}

    @classmethod
    def _from_artifact(cls, metadata, weights):
        return cls(metadata['input_shape'], metadata['config']['grid_size'], metadata.get('fit'))


class PCAEncoder(MapEncoder):
    """``pca``: area downsampling, then per-channel projection on K principal components (one matmul).

    ``components`` is ``(C, K, D)`` with orthonormal rows, ``mean`` is ``(C, D)``, ``D = downsample_size**2``.
    Output ``(C, k, k)`` when K is a perfect square k*k (121 -> 11 x 11), else ``(C, K)``.
    ``score_scale`` ``(C, K)``, when given, divides each score (whitening: the fit sets it to the score's
    standard deviation, so every output has unit variance on the fit maps, as the AE's bounded latents have a
    fixed scale). Raw scores span 20-40x between the first and the last components.
    """

    kind = 'pca'

    def __init__(self, input_shape: Sequence[int], components: np.ndarray, mean: np.ndarray,
                 downsample_size: int = DEFAULT_DOWNSAMPLE_SIZE, explained_variance_ratio: np.ndarray | None = None,
                 fit_info: Mapping[str, Any] | None = None, score_scale: np.ndarray | None = None):
        super().__init__(input_shape, fit_info)
        self.downsample_size = int(downsample_size)
        n_channels, n_features = self.input_shape[0], self.downsample_size ** 2
        components = np.ascontiguousarray(components, dtype=np.float32)
        mean = np.ascontiguousarray(mean, dtype=np.float32)
        if components.ndim != 3 or components.shape[0] != n_channels or components.shape[2] != n_features:
            raise ValueError(f'components must be (C={n_channels}, K, D={n_features}), got {components.shape}')
        if mean.shape != (n_channels, n_features):
            raise ValueError(f'mean must be ({n_channels}, {n_features}), got {mean.shape}')
        self.components = torch.from_numpy(components)
        self.mean = torch.from_numpy(mean)
        self.explained_variance_ratio = (None if explained_variance_ratio is None
                                         else np.asarray(explained_variance_ratio, dtype=np.float64))
        self.score_scale = None
        if score_scale is not None:
            score_scale = np.ascontiguousarray(score_scale, dtype=np.float32)
            if score_scale.shape != components.shape[:2] or not np.all(np.isfinite(score_scale) & (score_scale > 0)):
                raise ValueError(f'score_scale must be ({n_channels}, {components.shape[1]}) positive finite values')
            self.score_scale = torch.from_numpy(score_scale)
        self._components_t = np.ascontiguousarray(components.transpose(0, 2, 1))   # (C, D, K): torch-free encode

    @property
    def n_components(self) -> int:
        return self.components.shape[1]

    @property
    def output_shape(self) -> tuple[int, ...]:
        side = math.isqrt(self.n_components)
        if side * side == self.n_components:
            return (self.input_shape[0], side, side)
        return (self.input_shape[0], self.n_components)

    @property
    def resample_size(self) -> int:
        return self.downsample_size

    def _flat_centred(self, maps: torch.Tensor) -> torch.Tensor:
        return area_resize(maps, self.downsample_size).flatten(2) - self.mean

    def _encode(self, maps: torch.Tensor) -> torch.Tensor:
        return self._encode_resampled(area_resize(maps, self.downsample_size))

    def _encode_resampled(self, maps: torch.Tensor) -> torch.Tensor:
        # (B, C, D) x (C, K, D) -> (B, C, K): one batched product, a (D x K) matmul per channel.
        scores = torch.einsum('bcd,ckd->bck', maps.flatten(2) - self.mean, self.components)
        if self.score_scale is not None:
            scores = scores / self.score_scale
        return scores.reshape(maps.shape[0], *self.output_shape)

    def _encode_resampled_numpy(self, maps: np.ndarray) -> np.ndarray:
        b, c = maps.shape[:2]
        centred = maps.reshape(b, c, -1) - self.mean.numpy()
        scores = np.matmul(centred.transpose(1, 0, 2), self._components_t).transpose(1, 0, 2)   # (B, C, K)
        if self.score_scale is not None:
            scores = scores / self.score_scale.numpy()
        return np.ascontiguousarray(scores).reshape(b, *self.output_shape)

    def reconstruct(self, maps: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Project and back-project: ``(B, C, S, S)`` reconstruction at the downsampled resolution."""
        x = _to_float_tensor(maps)
        with torch.no_grad():
            scores = torch.einsum('bcd,ckd->bck', self._flat_centred(x), self.components)
            flat = torch.einsum('bck,ckd->bcd', scores, self.components) + self.mean
        return flat.view(x.shape[0], x.shape[1], self.downsample_size, self.downsample_size)

    def _config(self) -> dict[str, Any]:
        return {'downsample_size': self.downsample_size, 'n_components': self.n_components,
                'whitened': self.score_scale is not None}

    def _weights(self) -> dict[str, np.ndarray]:
        weights = {'components': self.components.numpy(), 'mean': self.mean.numpy()}
        if self.explained_variance_ratio is not None:
            weights['explained_variance_ratio'] = self.explained_variance_ratio
        if self.score_scale is not None:
            weights['score_scale'] = self.score_scale.numpy()
        return weights

    @classmethod
    def _from_artifact(cls, metadata, weights):
        config = metadata['config']
        if config.get('whitened', False) != ('score_scale' in weights):
            raise ValueError("pca artifact: 'whitened' in its metadata does not match its weights")
        encoder = cls(metadata['input_shape'], weights['components'], weights['mean'], config['downsample_size'],
                      weights.get('explained_variance_ratio'), metadata.get('fit'), weights.get('score_scale'))
        if encoder.n_components != config['n_components']:
            raise ValueError(f"{encoder.n_components} stored components, metadata says {config['n_components']}")
        return encoder


class AutoEncoderMapEncoder(MapEncoder):
    """``ae`` / ``uae``: area downsampling, then the latent of one multi-channel ``ConvAutoEncoder``."""

    def __init__(self, kind: str, input_shape: Sequence[int], network: ConvAutoEncoder,
                 fit_info: Mapping[str, Any] | None = None):
        if kind not in ('ae', 'uae'):
            raise ValueError(f"autoencoder kind must be 'ae' or 'uae', got {kind!r}")
        super().__init__(input_shape, fit_info)
        if network.in_channels != self.input_shape[0]:
            raise ValueError(f'network takes {network.in_channels} channels, maps have {self.input_shape[0]}')
        self.kind = kind
        self.network = network.eval()
        self._layout = ParameterSnapshot(network, _encoder_layout)

    @property
    def downsample_size(self) -> int:
        return self.network.input_size

    @property
    def output_shape(self) -> tuple[int, ...]:
        return (self.network.latent_dim,)

    @property
    def resample_size(self) -> int:
        return self.downsample_size

    def _encode(self, maps: torch.Tensor) -> torch.Tensor:
        return self.network.encode(area_resize(maps, self.downsample_size))

    def _encode_resampled(self, maps: torch.Tensor) -> torch.Tensor:
        return self.network.encode(maps)

    def _encode_resampled_numpy(self, maps: np.ndarray) -> np.ndarray:
        """`ConvAutoEncoder.encode` without torch: centring, the stride-2 convs + ReLU, the tanh latent."""
        convs, (weight, bias) = self._layout.get()
        x = np.ascontiguousarray((np.float32(2.0) * maps - np.float32(1.0)).transpose(0, 2, 3, 1))
        for layer in convs:
            x = actor_inference.conv2d_nhwc(x, *layer, True)
        return np.tanh(actor_inference.linear(x.reshape(x.shape[0], -1), weight, bias, False))

    def reconstruct(self, maps: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``(B, C, S, S)`` reconstruction in [0, 1] at the downsampled resolution."""
        x = _to_float_tensor(maps)
        with torch.no_grad():
            return torch.sigmoid(self.network(area_resize(x, self.downsample_size)))

    def _config(self) -> dict[str, Any]:
        return {'downsample_size': self.downsample_size, 'network': self.network.config()}

    def _weights(self) -> dict[str, np.ndarray]:
        return {name: tensor.detach().numpy() for name, tensor in self.network.state_dict().items()}

    @classmethod
    def _from_artifact(cls, metadata, weights):
        network = ConvAutoEncoder(**metadata['config']['network'])
        network.load_state_dict({name: torch.from_numpy(array) for name, array in weights.items()})
        return cls(metadata['kind'], metadata['input_shape'], network, metadata.get('fit'))


_ENCODER_CLASSES: dict[str, type[MapEncoder]] = {
    'none': InterpolationEncoder, 'pca': PCAEncoder, 'ae': AutoEncoderMapEncoder, 'uae': AutoEncoderMapEncoder}


# --------------------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------------------
def _weights_digest(weights: Mapping[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in sorted(weights):
        array = np.ascontiguousarray(weights[name])
        digest.update(f'{name}|{array.dtype.str}|{array.shape}|'.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def read_artifact(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read and integrity-check an artifact: ``(metadata, weights)``; raises EncoderArtifactError."""
    path = Path(path)
    if not path.is_file():
        raise EncoderArtifactError(f'encoder artifact {path} does not exist')
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}  # reads every member: zip CRCs checked here
        metadata = json.loads(arrays.pop(_METADATA_KEY).tobytes().decode())
    except Exception as error:  # zip, CRC, JSON and missing-key errors all mean the same thing to a caller
        raise EncoderArtifactError(f'encoder artifact {path} is corrupted or not an encoder artifact '
                                   f'({type(error).__name__}: {error})') from error
    weights = {name[len(_WEIGHT_PREFIX):]: array for name, array in arrays.items() if name.startswith(_WEIGHT_PREFIX)}
    if metadata.get('format_version') != ARTIFACT_FORMAT_VERSION:
        raise EncoderArtifactError(f"encoder artifact {path} has format version {metadata.get('format_version')}, "
                                   f"this code reads version {ARTIFACT_FORMAT_VERSION}")
    if _weights_digest(weights) != metadata.get('weights_sha256'):
        raise EncoderArtifactError(f'encoder artifact {path} is corrupted: its weights do not match the checksum '
                                   'recorded when it was saved')
    return metadata, weights


def load_encoder(path: str | os.PathLike, *, expected_kind: str | None = None,
                 expected_input_shape: Sequence[int] | None = None) -> MapEncoder:
    """Load an artifact saved by ``MapEncoder.save``, refusing one of the wrong kind or input shape."""
    metadata, weights = read_artifact(path)
    kind = metadata.get('kind')
    if kind not in _ENCODER_CLASSES:
        raise EncoderArtifactError(f'encoder artifact {path} has unknown kind {kind!r} (known: {ENCODER_KINDS})')
    if expected_kind is not None and kind != expected_kind:
        raise EncoderArtifactError(f'encoder artifact {path} is a {kind!r} encoder, expected {expected_kind!r}')
    input_shape = tuple(metadata.get('input_shape', ()))
    if expected_input_shape is not None and input_shape != tuple(expected_input_shape):
        raise EncoderArtifactError(f'encoder artifact {path} takes maps of shape {input_shape}, '
                                   f'expected {tuple(expected_input_shape)}')
    try:
        encoder = _ENCODER_CLASSES[kind]._from_artifact(metadata, weights)
    except (KeyError, ValueError, RuntimeError, TypeError) as error:
        raise EncoderArtifactError(f'encoder artifact {path} has inconsistent contents '
                                   f'({type(error).__name__}: {error})') from error
    if tuple(metadata.get('output_shape', ())) != encoder.output_shape:
        raise EncoderArtifactError(f"encoder artifact {path} declares output shape {metadata.get('output_shape')} "
                                   f"but its weights give {encoder.output_shape}")
    return encoder


def map_encoder_input_shape(grid_size: int) -> tuple[int, int, int]:
    """``(4, grid_size, grid_size)``: the input of an actor's encoder (``features.MAP_CHANNELS``, full resolution)."""
    return (len(MAP_CHANNELS), int(grid_size), int(grid_size))


def load_map_encoder(path: str | os.PathLike, grid_size: int, *, expected_kind: str | None = None) -> MapEncoder:
    """Load the ADR encoder an actor feeds with ``features.map_channels`` of a ``grid_size`` map.

    Refuses (EncoderArtifactError) an artifact of another input shape, or one whose fit recorded channel names
    (``fit.channels``, set when fitted on a collected dataset) other than ``features.MAP_CHANNELS``.
    """
    encoder = load_encoder(path, expected_kind=expected_kind, expected_input_shape=map_encoder_input_shape(grid_size))
    channels = encoder.fit_info.get('channels')
    if channels is not None and tuple(channels) != MAP_CHANNELS:
        raise EncoderArtifactError(f'encoder artifact {path} was fitted on channels {tuple(channels)}, '
                                   f'the actor feeds {MAP_CHANNELS}')
    return encoder


def _encoder_layout(network: ConvAutoEncoder) -> tuple:
    """The encoder half of a ConvAutoEncoder for `AutoEncoderMapEncoder._encode_resampled_numpy`."""
    convs = [conv_layout(conv) for conv in network.convs]
    linear = network.to_latent
    weight = channels_last_rows(linear.weight.detach().numpy().T, network.bottleneck_shape)
    return convs, (weight, linear.bias.detach().numpy().copy())
