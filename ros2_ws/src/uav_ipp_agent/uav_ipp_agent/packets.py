"""The radio's one patch format and its one fusion function, free of ROS and of the decision core.

A UAV tells its teammates about a measurement with a `TeamPacket` (uav_ipp_msgs/CommsPacket
without ROS) carrying dense per-cell `CellPatch`es (uav_ipp_msgs/MeasurementPatch without ROS):
cells ``[row0 : row0 + rows, col0 : col0 + cols]`` of the receiver's map receive ``codes * scale``
log-odds, codes int8. The codes and scale are `belief.quantize_increments` of the measurement's
per-pixel increments, expanded to the footprint's cells (`encode_patch`), so a receiver needs no
model of the sender's camera. `fuse_patches` adds patches to a map of a `BeliefStack`: the agent
core, bag analysis and transition rebuilding all fuse radio data through it. The batched in-process
world skips building patches and feeds the same quantized increments to the same kernel
(`BeliefStack.apply`), which the graph-parity test proves bit-identical.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .belief import BeliefStack
from .camera import Footprints

RELAY_SENDER_ID = 0xFFFF        # sender_id of the relay's round-end marker (no UAV has this id)


@dataclass(frozen=True)
class CellPatch:
    """One measurement on the radio: cells [row0 : row0 + rows, col0 : col0 + cols] receive
    ``codes * scale`` log-odds (codes (rows, cols) int8)."""

    row0: int
    col0: int
    codes: np.ndarray
    scale: float

    @property
    def n_bytes(self) -> int:
        return int(self.codes.size)


@dataclass(frozen=True)
class TeamPacket:
    """What a UAV tells its teammates about step `step` (uav_ipp_msgs/CommsPacket without ROS)."""

    sender: int
    sequence: int
    step: int
    position: np.ndarray            # (3,) sender pose in `map` (m)
    remaining: int
    patches: tuple[CellPatch, ...] = ()


def encode_patch(footprints: Footprints, codes: np.ndarray, scale: float, index: int = 0) -> CellPatch:
    """The dense radio patch of one quantized measurement (codes (P, P) int8) under footprint `index`."""
    n_r, n_c = int(footprints.n_rows[index]), int(footprints.n_cols[index])
    rows = footprints.pixel_rows[index, :n_r]
    cols = footprints.pixel_cols[index, :n_c]
    return CellPatch(int(footprints.row0[index]), int(footprints.col0[index]),
                     np.ascontiguousarray(codes[np.ix_(rows, cols)], dtype=np.int8), float(scale))


def patch_update(patch: CellPatch) -> tuple[Footprints, np.ndarray]:
    """A one-entry Footprints and (rows, cols) float32 increments for `BeliefStack.apply`."""
    n_r, n_c = patch.codes.shape
    length = max(n_r, n_c, 1)
    rows = np.zeros((1, length), np.int32)  # cell i of the patch is "pixel" i; padding stays 0
    cols = np.zeros((1, length), np.int32)
    rows[0, :n_r] = np.arange(n_r)
    cols[0, :n_c] = np.arange(n_c)
    fp = Footprints(np.array([patch.row0], np.int32), np.array([patch.col0], np.int32),
                    np.array([n_r], np.int32), np.array([n_c], np.int32), rows, cols,
                    np.full((1, 1), -1, np.int32), np.full((1, 1), -1, np.int32), np.zeros(1))
    return fp, patch.codes.astype(np.float32) * np.float32(patch.scale)


def patch_problem(patch: CellPatch, grid_size: int, max_side: int | None = None,
                  max_scale: float | None = None) -> str:
    """Why `patch` cannot be fused into a grid_size^2 map ('' when it can). `max_scale`: the largest scale a
    real measurement can have (`max_patch_scale`)."""
    rows, cols = patch.codes.shape
    if max_side is not None and (rows > max_side or cols > max_side):
        return f'oversized patch: {rows}x{cols} cells (a footprint has at most {max_side})'
    if patch.row0 < 0 or patch.col0 < 0 or patch.row0 + rows > grid_size or patch.col0 + cols > grid_size:
        return f'patch at ({patch.row0}, {patch.col0}) size {rows}x{cols} leaves the {grid_size}x{grid_size} map'
    if not np.isfinite(patch.scale) or patch.scale < 0:
        return f'patch has scale {patch.scale}'
    if max_scale is not None and patch.scale > max_scale:
        return f'patch has scale {patch.scale:g}, a measurement gives at most {max_scale:g}'
    return ''


def step_problem(step: int, budget: int) -> str:
    """Why a packet's mission step cannot be one of the mission's steps 0 .. budget ('' when it can): the window
    both the agents (`onboard.OnboardAgent.receive`) and the comms relay apply to every packet."""
    if not 0 <= step <= budget:
        return f'outside the mission (steps 0 .. {budget})'
    return ''


def max_patch_scale(logodds_clip: float) -> float:
    """The largest `CellPatch.scale` a measurement can produce: increments are clipped to +-logodds_clip
    (camera.likelihood_to_logodds) and quantized to 127 codes (belief.quantize_increments)."""
    return float(np.float32(logodds_clip) / np.float32(127.0)) * (1.0 + 1e-6)


def packet_digest(packet: TeamPacket) -> bytes:
    """A digest of everything a packet says, to tell a re-delivery (same digest) from a conflicting
    second packet under the same (sender, sequence) (an impostor or a duplicate agent)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray([packet.sender, packet.sequence, packet.step, packet.remaining], np.int64).tobytes())
    h.update(np.asarray(packet.position, np.float64).tobytes())
    for p in packet.patches:
        h.update(np.asarray([p.row0, p.col0, *p.codes.shape], np.int64).tobytes())
        h.update(np.float32(p.scale).tobytes())
        h.update(np.ascontiguousarray(p.codes, np.int8).tobytes())
    return h.digest()


def fuse_patches(stack: BeliefStack, map_index: int, patches: Iterable[CellPatch]) -> int:
    """Add radio patches to map `map_index` of `stack`, in the order given; returns how many.
    Patches must have passed `patch_problem` (the caller decides how to count a bad one)."""
    fused = 0
    for patch in patches:
        fp, increments = patch_update(patch)
        stack.apply(np.array([map_index]), fp, increments[None])
        fused += 1
    return fused


def pack_patches(patches: Iterable[CellPatch], prefix: str = 'patch_') -> dict[str, np.ndarray]:
    """Flat arrays of a list of patches, for an .npz record (`unpack_patches` is the inverse)."""
    patches = list(patches)
    return {f'{prefix}origin': np.asarray([(p.row0, p.col0) for p in patches], np.int64).reshape(-1, 2),
            f'{prefix}shape': np.asarray([p.codes.shape for p in patches], np.int64).reshape(-1, 2),
            f'{prefix}scale': np.asarray([p.scale for p in patches], np.float64),
            f'{prefix}codes': (np.concatenate([p.codes.reshape(-1) for p in patches]).astype(np.int8)
                               if patches else np.zeros(0, np.int8))}


def unpack_patches(record, prefix: str = 'patch_') -> list[CellPatch]:
    """The patches `pack_patches` stored in `record` (a mapping of arrays); [] when it has none."""
    if f'{prefix}codes' not in record:
        return []
    codes, patches, offset = np.asarray(record[f'{prefix}codes'], np.int8), [], 0
    for (row0, col0), (rows, cols), scale in zip(record[f'{prefix}origin'], record[f'{prefix}shape'],
                                                 record[f'{prefix}scale']):
        size = int(rows) * int(cols)
        patches.append(CellPatch(int(row0), int(col0), codes[offset:offset + size].reshape(int(rows), int(cols)),
                                 float(scale)))
        offset += size
    return patches
