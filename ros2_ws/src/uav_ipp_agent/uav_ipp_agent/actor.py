"""The decentralized actor that flies: network, bounded masked policy, and the policy artifact.

Inputs of one UAV's decision (paper section 3.4.1):

* the actor planes ``(13, Bh, Bw)`` of `features.actor_planes` (agent id, budget, (a) positions,
  (b)-(e) map planes pooled on the planning grid, and the 6 lookahead planes), and
* optionally the features of a learned ADR encoder (`encoders.MapEncoder`) computed from the
  full-resolution `features.map_channels`; they replace the pooled map planes 3-6 (``MAP_PLANES``).

How the two are combined (`ActorInputSpec`): with the ``none`` encoder the 7 planes go to the conv
trunk as they are. An encoder whose output is spatial on the planning grid (PCA: ``(4, 11, 11)``)
replaces planes 3-6 channel-wise; a vector encoder (AE / UAE: ``(64,)``) leaves planes 0-2 to the conv
trunk and joins the flattened conv features before the MLP head. A ``lookahead`` policy also reads the
6 lookahead planes (the expected gain of each move, what greedy maximizes) as a vector: the gains and
the gains over their maximum join the head's input, and the relative gains, times one learned scale
(`ActorArchitecture.lookahead_init_scale` at initialization), are added to the logits: at 20 an untrained
actor already flies about as well as greedy_weighted, and learning starts from there. Policies without it
(trained before the planes existed, e.g. the format's first shipped policy) ignore planes 7-12.

Policy (`bounded_policy`): masked softmax over the allowed actions, mixed with a uniform distribution
over them, ``(1 - eps) softmax + eps / |A_valid|``; in flight ``eps = 0`` and the UAV takes the most
probable allowed action (``greedy``) or samples.

Deciding (`ActorPolicy.probabilities`: the agent node, the in-process env and training's collection) runs
the network through the `actor_inference` kernels on a channels-last copy of the parameters
(`inference_logits`): through torch a one-UAV forward costs ~0.9 ms of per-operator overhead for ~0.5 M
multiply-adds. Gradients (the learner) go through `ActorNetwork.forward`; `test_actor_inputs.py` checks the
two agree to float32 rounding on every input kind.

Artifact (`save_policy` / `ActorPolicy.load`): one ``.pt`` file holding only tensors and plain Python
values, loaded with ``torch.load(weights_only=True)`` (no pickled code runs); it records the network
architecture and input spec, a SHA-256 of the weights, and the encoder kind with the SHA-256 of the
encoder artifact it was trained with (kept next to it as ``<stem>.encoder.npz``; replacing the pair is
crash-safe, see `save_policy`). Anything corrupted, truncated or mismatching raises `PolicyArtifactError`
saying what is wrong.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from . import actor_inference
from .atomic_files import atomic_write, file_sha256, finish_companion, resolve_companion, stage_companion
from .encoders import MapEncoder, ParameterSnapshot, channels_last_rows, conv_layout, library_versions, load_encoder
from .features import ACTOR_PLANES, LOOKAHEAD_PLANES, MAP_PLANES
from .lattice import N_ACTIONS

POLICY_FORMAT = 'uav_ipp_actor'
POLICY_FORMAT_VERSION = 1
KEPT_PLANES = MAP_PLANES.start  # planes 0..2 (id, budget, positions) stay when an encoder replaces 3-6
BASE_PLANES = LOOKAHEAD_PLANES.start  # planes 0..6: the paper's actor planes, what the conv trunk sees
N_LOOKAHEAD = LOOKAHEAD_PLANES.stop - LOOKAHEAD_PLANES.start


class PolicyArtifactError(ValueError):
    """A policy artifact is unreadable, corrupted, or does not match what the caller expects."""


# ---- network -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class ActorArchitecture:
    """Conv trunk over the planning-grid planes, then an MLP head to one logit per action.

    ``egocentric`` (``none`` encoder only): the conv trunk also sees the map planes 3-6 re-centred on the
    UAV (`egocentric_window`), so "what lies next to me" is a local pattern at the window centre
    instead of something the head must work out from where the UAV is on the world-frame maps."""

    conv_channels: tuple[int, ...] = (16, 32)
    conv_strides: tuple[int, ...] = (1, 2)
    kernel_size: int = 3
    hidden: tuple[int, ...] = (128,)
    egocentric: bool = True
    lookahead_init_scale: float = 0.0   # initial weight of the relative move gains in the logits (lookahead only)

    def __post_init__(self):
        if len(self.conv_channels) != len(self.conv_strides):
            raise ValueError(f'conv_channels {self.conv_channels} and conv_strides {self.conv_strides} '
                             'must have the same length')
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f'kernel_size must be odd and >= 1, got {self.kernel_size}')

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'ActorArchitecture':
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@dataclass(frozen=True)
class ActorInputSpec:
    """What the network consumes: conv channels on the grid, plus an optional flat feature vector."""

    encoder_kind: str = 'none'
    encoder_output_shape: tuple[int, ...] = ()   # () for 'none': the pooled planes are used as they are
    grid_shape: tuple[int, int] = (11, 11)
    n_actions: int = N_ACTIONS
    lookahead: bool = False                      # reads the lookahead planes 7-12 (module doc)

    @property
    def spatial_encoder(self) -> bool:
        """Encoder output laid out on the planning grid (replaces planes 3-6 channel-wise)."""
        return len(self.encoder_output_shape) == 3 and tuple(self.encoder_output_shape[1:]) == self.grid_shape

    @property
    def spatial_channels(self) -> int:
        if self.encoder_kind == 'none':
            return BASE_PLANES
        if self.spatial_encoder:
            return KEPT_PLANES + self.encoder_output_shape[0]
        return KEPT_PLANES

    @property
    def vector_dim(self) -> int:
        if self.encoder_kind == 'none' or self.spatial_encoder:
            return 0
        return int(np.prod(self.encoder_output_shape))

    @classmethod
    def for_encoder(cls, encoder: MapEncoder | None, grid_shape=(11, 11), lookahead: bool = False) -> 'ActorInputSpec':
        if encoder is None or encoder.kind == 'none':
            return cls('none', (), tuple(grid_shape), lookahead=lookahead)
        return cls(encoder.kind, tuple(encoder.output_shape), tuple(grid_shape), lookahead=lookahead)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'ActorInputSpec':
        # artifacts written before the lookahead planes have no 'lookahead' entry: they do not read them
        return cls(data['encoder_kind'], tuple(data['encoder_output_shape']), tuple(data['grid_shape']),
                   int(data['n_actions']), bool(data.get('lookahead', False)))


def _conv_out(size: int, kernel: int, stride: int) -> int:
    return (size + 2 * (kernel // 2) - kernel) // stride + 1


def grid_position(position_plane):
    """(row, col) = (iy, ix) of each UAV on the planning grid from its egocentric position plane (a)
    ``(B, Bh, Bw)`` (torch or numpy): the window is centred on the UAV and is -1 off the area, so the
    off-area cells on the centre row / column tell how far the UAV is from each border."""
    bh, bw = position_plane.shape[-2:]
    cy, cx = bh // 2, bw // 2
    outside = position_plane < -0.5
    col = cx - outside[:, cy, :cx].sum(1) + outside[:, cy, cx + 1:].sum(1)
    row = cy - outside[:, :cy, cx].sum(1) + outside[:, cy + 1:, cx].sum(1)
    return row, col


def egocentric_window(maps: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
    """World-frame grid maps ``(B, C, Bh, Bw)`` cut to a same-size window centred on (row, col), 0 off the area."""
    b, _, bh, bw = maps.shape
    cy, cx = bh // 2, bw // 2
    padded = F.pad(maps, (cx, cx, cy, cy))
    rows = row[:, None] + torch.arange(bh)                          # padded index of window row r
    cols = col[:, None] + torch.arange(bw)
    window = padded[torch.arange(b)[:, None, None], :, rows[:, :, None], cols[:, None, :]]  # (B, Bh, Bw, C)
    return window.permute(0, 3, 1, 2)


def with_egocentric_maps(planes: torch.Tensor, world_maps: torch.Tensor) -> torch.Tensor:
    """``planes`` with ``world_maps`` re-centred on the UAV of each row appended (position = plane 2)."""
    row, col = grid_position(planes[:, ACTOR_PLANES.index('position')])
    return torch.cat([planes, egocentric_window(world_maps, row, col)], dim=1)


class ActorNetwork(nn.Module):
    """Logits ``(B, n_actions)`` from conv inputs ``(B, C, Bh, Bw)``, an optional vector ``(B, V)`` and,
    for a lookahead policy, the move gains ``(B, 6)`` (module doc)."""

    def __init__(self, spec: ActorInputSpec, architecture: ActorArchitecture = ActorArchitecture()):
        super().__init__()
        self.spec, self.architecture = spec, architecture
        self.egocentric = architecture.egocentric and spec.encoder_kind == 'none'
        layers, c_in = [], spec.spatial_channels + (MAP_PLANES.stop - MAP_PLANES.start) * self.egocentric
        h, w = spec.grid_shape
        for c_out, stride in zip(architecture.conv_channels, architecture.conv_strides):
            layers += [nn.Conv2d(c_in, c_out, architecture.kernel_size, stride, architecture.kernel_size // 2),
                       nn.ReLU()]
            c_in = c_out
            h, w = _conv_out(h, architecture.kernel_size, stride), _conv_out(w, architecture.kernel_size, stride)
        self.trunk = nn.Sequential(*layers, nn.Flatten())
        head, width = [], c_in * h * w + spec.vector_dim + 2 * N_LOOKAHEAD * spec.lookahead
        for hidden in architecture.hidden:
            head += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        head.append(nn.Linear(width, spec.n_actions))
        self.head = nn.Sequential(*head)
        if spec.lookahead:
            self.lookahead_scale = nn.Parameter(torch.tensor(float(architecture.lookahead_init_scale)))
        self.trunk_output_shape = (c_in, h, w)
        self.inference_layout = ParameterSnapshot(self, _inference_layout)

    def forward(self, spatial: torch.Tensor, vector: torch.Tensor | None = None,
                lookahead: torch.Tensor | None = None) -> torch.Tensor:
        if self.egocentric:
            spatial = with_egocentric_maps(spatial, spatial[:, MAP_PLANES])
        x = self.trunk(spatial)
        if vector is not None:
            x = torch.cat([x, vector.flatten(1)], dim=1)
        if not self.spec.lookahead:
            return self.head(x)
        if lookahead is None:
            raise ValueError('this policy reads the lookahead planes: pass the move gains')
        relative = lookahead / lookahead.amax(dim=1, keepdim=True).clamp_min(1e-6)
        return self.head(torch.cat([x, lookahead, relative], dim=1)) + self.lookahead_scale * relative


def actor_inputs(spec: ActorInputSpec, planes, map_features=None) -> tuple:
    """(spatial, vector, lookahead) network inputs (torch) from actor planes ``(B, 13, Bh, Bw)`` and encoder
    features ``(B, ...)``; vector and lookahead are None where the policy does not read them."""
    planes = torch.as_tensor(planes, dtype=torch.float32)
    features = None if map_features is None else torch.as_tensor(map_features, dtype=torch.float32)
    return _split_inputs(spec, planes, features, torch.cat)


def _split_inputs(spec: ActorInputSpec, planes, features, concatenate) -> tuple:
    """`actor_inputs` for float32 torch tensors or numpy arrays (``concatenate``: torch.cat / np.concatenate)."""
    if planes.ndim != 4 or planes.shape[1] != len(ACTOR_PLANES) or tuple(planes.shape[2:]) != spec.grid_shape:
        raise ValueError(f'actor planes must be (B, {len(ACTOR_PLANES)}, {spec.grid_shape[0]}, {spec.grid_shape[1]}),'
                         f' got {tuple(planes.shape)}')
    lookahead = planes[:, LOOKAHEAD_PLANES, 0, 0] if spec.lookahead else None
    if spec.encoder_kind == 'none':
        return planes[:, :BASE_PLANES], None, lookahead
    if features is None:
        raise ValueError(f'this policy uses the {spec.encoder_kind!r} encoder: pass its map features')
    if tuple(features.shape) != (planes.shape[0], *spec.encoder_output_shape):
        raise ValueError(f'map features must be (B={planes.shape[0]}, {", ".join(map(str, spec.encoder_output_shape))})'
                         f', got {tuple(features.shape)}')
    if spec.spatial_encoder:
        return concatenate([planes[:, :KEPT_PLANES], features], 1), None, lookahead
    return planes[:, :KEPT_PLANES], features.reshape(features.shape[0], -1), lookahead


# ---- inference without torch (module doc: why) ---------------------------------------------------

def _inference_layout(network: 'ActorNetwork') -> tuple:
    """(trunk convs, head linears, lookahead scale) laid out for the `actor_inference` kernels: each conv as
    `encoders.conv_layout` plus whether a ReLU follows, each linear as (W ``(D_in, D_out)``, bias, ReLU after)."""
    def relu_after(layers, i):
        return i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU)

    trunk, head = list(network.trunk), list(network.head)
    convs, linears = [], []
    for i, layer in enumerate(trunk):
        if isinstance(layer, nn.Conv2d):
            convs.append((*conv_layout(layer), relu_after(trunk, i)))
        elif not isinstance(layer, (nn.ReLU, nn.Flatten)):
            raise TypeError(f'no torch-free inference for trunk layer {type(layer).__name__}')
    for i, layer in enumerate(head):
        if isinstance(layer, nn.Linear):
            weight = layer.weight.detach().numpy().T
            if not linears:   # the kernels flatten channels-last; torch flattened (C, H, W)
                weight = channels_last_rows(weight, network.trunk_output_shape)
            bias = np.zeros(weight.shape[1], np.float32) if layer.bias is None else layer.bias.detach().numpy().copy()
            linears.append((np.ascontiguousarray(weight), bias, relu_after(head, i)))
        elif not isinstance(layer, nn.ReLU):
            raise TypeError(f'no torch-free inference for head layer {type(layer).__name__}')
    scale = np.float32(network.lookahead_scale.item()) if network.spec.lookahead else np.float32(0.0)
    return convs, linears, scale


def inference_logits(network: 'ActorNetwork', spatial, vector=None, lookahead=None) -> np.ndarray:
    """``network.forward`` without torch (`actor_inference` kernels): float32 logits ``(B, n_actions)``."""
    convs, linears, lookahead_scale = network.inference_layout.get()
    x = actor_inference.trunk_input(np.ascontiguousarray(spatial, dtype=np.float32), network.egocentric)
    for weight, bias, k, stride, pad, relu in convs:
        x = actor_inference.conv2d_nhwc(x, weight, bias, k, stride, pad, relu)
    parts = [x.reshape(x.shape[0], -1)]
    if vector is not None:
        parts.append(np.asarray(vector, dtype=np.float32).reshape(x.shape[0], -1))
    relative = None
    if network.spec.lookahead:
        if lookahead is None:
            raise ValueError('this policy reads the lookahead planes: pass the move gains')
        lookahead = np.ascontiguousarray(lookahead, dtype=np.float32)
        relative = actor_inference.relative_gains(lookahead)
        parts += [lookahead, relative]
    x = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    for weight, bias, relu in linears:
        x = actor_inference.linear(x, weight, bias, relu)
    if relative is not None:
        x += lookahead_scale * relative
    return x


# ---- the bounded masked policy -------------------------------------------------------------------

def bounded_policy(logits: torch.Tensor, masks, eps: float) -> torch.Tensor:
    """``(1 - eps) * masked softmax + eps / |A_valid|`` on allowed actions, 0 elsewhere: ``(B, A)``.

    A row with no allowed action (the env then holds the UAV) is treated as all-allowed, so every row
    is a proper distribution."""
    masks = torch.as_tensor(masks, dtype=torch.bool)
    masks = masks | ~masks.any(dim=-1, keepdim=True)
    probs = F.softmax(logits.masked_fill(~masks, float('-inf')), dim=-1)
    uniform = masks.to(probs.dtype) / masks.sum(dim=-1, keepdim=True)
    return (1.0 - eps) * probs + eps * uniform


def policy_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Entropy (nats) of each row of ``probs``, 0 log 0 = 0: ``(B,)``."""
    return -(probs * torch.log(probs.clamp_min(1e-12))).sum(dim=-1)


def sample_actions(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``probs (B, A)`` by inverse-CDF sampling with ``rng`` (reproducible)."""
    cdf = np.cumsum(probs, axis=-1)
    draws = rng.random(probs.shape[0]) * cdf[:, -1]
    actions = (cdf <= draws[:, None]).sum(axis=-1)
    return np.minimum(actions, probs.shape[-1] - 1).astype(np.int64)


# ---- the policy that decides ----------------------------------------------------------------------

class ActorPolicy:
    """Decides for a batch of UAVs: actor planes (+ encoder features) + masks -> actions."""

    def __init__(self, network: ActorNetwork, encoder: MapEncoder | None = None, info: Mapping[str, Any] | None = None):
        self.network = network
        self.spec = network.spec
        if self.spec.encoder_kind != 'none':
            if encoder is None or encoder.kind != self.spec.encoder_kind:
                raise ValueError(f'the network expects a {self.spec.encoder_kind!r} encoder, '
                                 f'got {None if encoder is None else encoder.kind!r}')
            if tuple(encoder.output_shape) != self.spec.encoder_output_shape:
                raise ValueError(f'encoder output {tuple(encoder.output_shape)} does not match the network input '
                                 f'{self.spec.encoder_output_shape}')
        self.encoder = encoder if self.spec.encoder_kind != 'none' else None
        self.info = dict(info or {})
        self.encoder_path: str | None = None   # the encoder artifact it was loaded with (ADR policies)

    @property
    def uses_map_channels(self) -> bool:
        """True when decisions need `encode_maps` of the full-resolution map channels."""
        return self.encoder is not None

    @property
    def encoder_input_size(self) -> int:
        """The side S of the area-resampled map channels its encoder reads (`encode_inputs`)."""
        if self.encoder is None:
            raise ValueError("the 'none' policy uses the pooled actor planes: it needs no map channels")
        return int(self.encoder.resample_size)

    def encode_inputs(self, resampled_channels) -> np.ndarray:
        """Encoder features ``(B, ...)`` of map channels already area-resampled to ``encoder_input_size``
        (``(B, 4, S, S)``: `BeliefStack.area_channels`, kept incrementally; one batched call)."""
        if self.encoder is None:
            raise ValueError("the 'none' policy uses the pooled actor planes: it needs no map channels")
        return self.encoder.encode_resampled(np.asarray(resampled_channels, dtype=np.float32))

    def encode_maps(self, map_channels) -> np.ndarray:
        """Encoder features ``(B, ...)`` of full-resolution map channels ``(B, 4, H, W)`` (one batched call)."""
        if self.encoder is None:
            raise ValueError("the 'none' policy uses the pooled actor planes: it needs no map channels")
        return self.encoder.encode(np.asarray(map_channels, dtype=np.float32))

    def probabilities(self, planes, masks, map_features=None, eps: float = 0.0) -> np.ndarray:
        """``(B, A)`` bounded masked policy (float64, rows sum to 1), computed in numpy (module doc)."""
        features = None if map_features is None else np.asarray(map_features, dtype=np.float32)
        inputs = _split_inputs(self.spec, np.asarray(planes, dtype=np.float32), features, np.concatenate)
        masks = np.ascontiguousarray(masks, dtype=np.bool_).reshape(-1, self.spec.n_actions)
        return actor_inference.bounded_policy(inference_logits(self.network, *inputs), masks, float(eps))

    def act(self, planes, masks, map_features=None, *, greedy: bool = True, rng: np.random.Generator | None = None,
            eps: float = 0.0) -> np.ndarray:
        """``(B,)`` int64 actions: the most probable allowed action, or a sample when ``greedy=False``."""
        probs = self.probabilities(planes, masks, map_features, eps)
        if greedy:
            return np.argmax(probs, axis=-1).astype(np.int64)
        if rng is None:
            raise ValueError('sampling actions needs an rng (seeded numpy Generator)')
        return sample_actions(probs, rng)

    def save(self, path: str | os.PathLike, encoder_path: str | os.PathLike | None = None) -> Path:
        """Write this policy as an artifact (see `save_policy`)."""
        return save_policy(path, self.network, encoder_path, self.info)

    @classmethod
    def load(cls, path: str | os.PathLike, encoder_path: str | os.PathLike | None = None, *,
             expected_grid_shape: Sequence[int] | None = None) -> 'ActorPolicy':
        """Load a policy artifact; its encoder from ``encoder_path`` or the file recorded next to it.

        Raises `PolicyArtifactError` on a missing, corrupted or mismatching policy or encoder."""
        path = Path(path)
        artifact = read_policy_artifact(path)
        try:
            spec = ActorInputSpec.from_dict(artifact['input'])
            architecture = ActorArchitecture.from_dict(artifact['architecture'])
            network = ActorNetwork(spec, architecture)
            network.load_state_dict(artifact['state_dict'])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise PolicyArtifactError(f'policy artifact {path} does not match its recorded architecture '
                                      f'({type(error).__name__}: {error})') from error
        network.eval()
        if expected_grid_shape is not None and tuple(expected_grid_shape) != spec.grid_shape:
            raise PolicyArtifactError(f'policy artifact {path} was trained on a {spec.grid_shape} planning grid, '
                                      f'this mission uses {tuple(expected_grid_shape)}')
        encoder = None
        if spec.encoder_kind != 'none':
            recorded = artifact['encoder']
            encoder_file = Path(encoder_path) if encoder_path is not None else path.parent / recorded['file']
            # the file beside the policy, or the new encoder of a save interrupted after its commit (save_policy)
            found = resolve_companion(encoder_file, recorded['sha256']) if encoder_path is None else None
            if found is not None:
                encoder_file = found
            elif not encoder_file.is_file():
                raise PolicyArtifactError(f'policy artifact {path} needs its {spec.encoder_kind!r} encoder artifact '
                                          f'{encoder_file}, which does not exist')
            else:
                digest = file_sha256(encoder_file)
                if digest != recorded['sha256']:
                    raise PolicyArtifactError(f'encoder artifact {encoder_file} is not the one policy {path} was '
                                              f'trained with (sha256 {digest[:12]}..., expected '
                                              f'{recorded["sha256"][:12]}...)')
            try:
                encoder = load_encoder(encoder_file, expected_kind=spec.encoder_kind)
            except ValueError as error:
                raise PolicyArtifactError(f'policy artifact {path}: {error}') from error
            if tuple(encoder.output_shape) != spec.encoder_output_shape:
                raise PolicyArtifactError(f'encoder artifact {encoder_file} outputs {encoder.output_shape}, policy '
                                          f'{path} expects {spec.encoder_output_shape}')
        policy = cls(network, encoder, artifact.get('info'))
        policy.encoder_path = str(encoder_file) if encoder is not None else None
        return policy


# ---- artifact ---------------------------------------------------------------------------------------

def state_dict_sha256(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of a state dict's tensors."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f'{name}|{tensor.dtype}|{tuple(tensor.shape)}|'.encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def encoder_file_for(policy_path: str | os.PathLike) -> Path:
    """Where a policy's encoder artifact lives: ``<stem>.encoder.npz`` next to the policy file."""
    policy_path = Path(policy_path)
    return policy_path.with_name(policy_path.stem + '.encoder.npz')


def save_policy(path: str | os.PathLike, network: ActorNetwork, encoder_path: str | os.PathLike | None = None,
                info: Mapping[str, Any] | None = None) -> Path:
    """Write an actor artifact atomically; a learned encoder's artifact is copied next to it.

    Replacing a policy and its encoder is crash-safe as a pair (atomic_files' module doc): the new encoder
    waits in a pending file, the policy (which records the encoder's SHA-256) is replaced atomically, then
    the pending file is renamed onto ``<stem>.encoder.npz``; `ActorPolicy.load` completes that last rename
    when a crash interrupted it. So a crash leaves the old pair or the new one, and either loads.

    ``info`` (training config, cycle, evaluation scores, ...) must hold plain Python values only."""
    path = Path(path)
    spec = network.spec
    encoder_record: dict[str, Any] = {'kind': spec.encoder_kind}
    staged = None
    if spec.encoder_kind != 'none':
        if encoder_path is None:
            raise ValueError(f'a {spec.encoder_kind!r} policy needs its encoder artifact (encoder_path)')
        target = encoder_file_for(path)
        sha256, pending = stage_companion(target, Path(encoder_path).read_bytes())   # the old pair stays whole
        staged = (target, sha256, pending)
        encoder_record.update(file=target.name, sha256=sha256, output_shape=list(spec.encoder_output_shape))
    state_dict = {k: v.detach().cpu().clone() for k, v in network.state_dict().items()}
    artifact = {'format': POLICY_FORMAT, 'format_version': POLICY_FORMAT_VERSION,
                'input': plain_values(dataclasses.asdict(spec)),
                'architecture': plain_values(dataclasses.asdict(network.architecture)),
                'encoder': encoder_record, 'state_dict': state_dict, 'weights_sha256': state_dict_sha256(state_dict),
                'library_versions': plain_values(library_versions()), 'info': plain_values(dict(info or {}))}
    buffer = io.BytesIO()
    torch.save(artifact, buffer)
    with atomic_write(path) as f:          # the commit: from here on the policy names the new encoder
        f.write(buffer.getvalue())
    if staged is not None:
        finish_companion(*staged)
    return path


def read_policy_artifact(path: str | os.PathLike) -> dict[str, Any]:
    """Read and integrity-check a policy artifact (``weights_only`` torch load); raises PolicyArtifactError."""
    path = Path(path)
    if not path.is_file():
        raise PolicyArtifactError(f'policy artifact {path} does not exist')
    try:
        artifact = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as error:  # zip, unpickling and weights_only refusals all mean "not a valid artifact"
        raise PolicyArtifactError(f'policy artifact {path} is corrupted or not a policy artifact '
                                  f'({type(error).__name__}: {_error_summary(error)})') from error
    if not isinstance(artifact, dict) or artifact.get('format') != POLICY_FORMAT:
        raise PolicyArtifactError(f'{path} is not a uav_ipp actor policy artifact')
    if artifact.get('format_version') != POLICY_FORMAT_VERSION:
        raise PolicyArtifactError(f'policy artifact {path} has format version {artifact.get("format_version")}, '
                                  f'this code reads version {POLICY_FORMAT_VERSION}')
    state_dict = artifact.get('state_dict')
    if not isinstance(state_dict, dict) or state_dict_sha256(state_dict) != artifact.get('weights_sha256'):
        raise PolicyArtifactError(f'policy artifact {path} is corrupted: its weights do not match the checksum '
                                  'recorded when it was saved')
    return artifact


def _error_summary(error: Exception) -> str:
    """The informative line of a torch.load error (weights_only errors put it after a long preamble)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    detail = [line for line in lines if 'WeightsUnpickler error' in line]
    return (detail or lines or [''])[0]


def plain_values(value, *, str_keys: bool = True):
    """Tuples -> lists, numpy scalars -> Python numbers, recursively; tensors and other values pass through.

    The result is what ``torch.load(weights_only=True)`` accepts and JSON can show. ``str_keys`` turns
    dict keys into strings (artifact metadata); checkpoints keep them (optimizer state is keyed by int)."""
    if isinstance(value, dict):
        return {(str(k) if str_keys else k): plain_values(v, str_keys=str_keys) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_values(v, str_keys=str_keys) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, str):
        return str(value)  # str subclasses (torch's TorchVersion) are not weights_only-loadable
    return value
