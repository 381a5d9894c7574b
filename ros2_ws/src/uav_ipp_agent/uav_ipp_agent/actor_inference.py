"""The actor network's forward pass for deciding, in numba: no torch, no autograd, no per-operator overhead.

A one-UAV decision through torch costs ~0.9 ms of per-operator dispatch for ~0.5 M multiply-adds; these
kernels and BLAS do the same arithmetic in ~0.1 ms (bench/bench_training.py, `decision_parts_ms`). `actor.ActorPolicy`
decides through them (the agent node, the in-process env and training's collection alike); the learner's
gradients go through `actor.ActorNetwork.forward`. `test_actor_inputs.py` checks both give the same logits to
float32 rounding for every input kind, and the same bounded policy.

Layout: activations are channels-last ``(B, H, W, C)``; a conv is numba im2col then one BLAS product with
its weights as ``(k * k * C_in, C_out)``, a linear layer a BLAS product with ``(D_in, D_out)``.
`actor._InferenceLayout` builds these from the torch parameters.
"""
from __future__ import annotations

import numba
import numpy as np

POSITION_PLANE = 2          # features.ACTOR_PLANES.index('position')
MAP_PLANES = (3, 7)         # features.MAP_PLANES as (start, stop)


@numba.njit(cache=True, nogil=True)
def trunk_input(spatial, egocentric):
    """``(B, H, W, C [+ 4])`` float32: the conv trunk's input from its planes ``(B, C, H, W)``, with the map
    planes 3-6 re-centred on the UAV appended when ``egocentric`` (`actor.with_egocentric_maps`)."""
    b_n, c_n, bh, bw = spatial.shape
    n_maps = MAP_PLANES[1] - MAP_PLANES[0]
    out = np.zeros((b_n, bh, bw, c_n + n_maps * egocentric), dtype=np.float32)
    cy, cx = bh // 2, bw // 2
    for b in range(b_n):
        for r in range(bh):
            for c in range(bw):
                for ch in range(c_n):
                    out[b, r, c, ch] = spatial[b, ch, r, c]
        if not egocentric:
            continue
        # `actor.grid_position`: the off-area cells (-1) on the window's centre row / column
        row, col = cy, cx
        for r in range(bh):
            if spatial[b, POSITION_PLANE, r, cx] < -0.5:
                row += -1 if r < cy else (1 if r > cy else 0)
        for c in range(bw):
            if spatial[b, POSITION_PLANE, cy, c] < -0.5:
                col += -1 if c < cx else (1 if c > cx else 0)
        for r in range(bh):
            src_r = row - cy + r
            if src_r < 0 or src_r >= bh:
                continue
            for c in range(bw):
                src_c = col - cx + c
                if src_c < 0 or src_c >= bw:
                    continue
                for m in range(n_maps):
                    out[b, r, c, c_n + m] = spatial[b, MAP_PLANES[0] + m, src_r, src_c]
    return out


@numba.njit(cache=True, nogil=True)
def im2col_nhwc(x, k, stride, pad):
    """The zero-padded ``k x k`` windows of ``x (B, H, W, C)`` at ``stride``, one row per output cell:
    ``(B * Ho * Wo, k * k * C)`` float32, ordered (kernel row, kernel column, channel)."""
    b_n, h, w, c_n = x.shape
    ho_n, wo_n = (h + 2 * pad - k) // stride + 1, (w + 2 * pad - k) // stride + 1
    out = np.zeros((b_n * ho_n * wo_n, k * k * c_n), dtype=np.float32)
    row = 0
    for b in range(b_n):
        for oh in range(ho_n):
            for ow in range(wo_n):
                for ki in range(k):
                    ih = oh * stride - pad + ki
                    if ih < 0 or ih >= h:
                        continue
                    for kj in range(k):
                        iw = ow * stride - pad + kj
                        if iw < 0 or iw >= w:
                            continue
                        base = (ki * k + kj) * c_n
                        for c in range(c_n):
                            out[row, base + c] = x[b, ih, iw, c]
                row += 1
    return out


@numba.njit(cache=True, nogil=True)
def add_bias(x, bias, relu):
    """``x (R, D) += bias``, then max(., 0) when ``relu``, in place; returns x."""
    for r in range(x.shape[0]):
        for d in range(x.shape[1]):
            y = x[r, d] + bias[d]
            x[r, d] = max(y, np.float32(0.0)) if relu else y
    return x


def conv2d_nhwc(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, k: int, stride: int, pad: int,
                relu: bool) -> np.ndarray:
    """Zero-padded cross-correlation (nn.Conv2d) of ``x (B, H, W, C_in)`` with ``weight (k * k * C_in, C_out)``
    (rows ordered as `im2col_nhwc`'s columns), plus ``bias``, then max(., 0) when ``relu``: ``(B, Ho, Wo, C_out)``."""
    b_n, h, w, _ = x.shape
    ho_n, wo_n = (h + 2 * pad - k) // stride + 1, (w + 2 * pad - k) // stride + 1
    out = add_bias(im2col_nhwc(x, k, stride, pad) @ weight, bias, relu)
    return out.reshape(b_n, ho_n, wo_n, weight.shape[1])


def linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, relu: bool) -> np.ndarray:
    """``x (B, D_in) @ weight (D_in, D_out) + bias``, then max(., 0) when ``relu``: ``(B, D_out)`` float32."""
    return add_bias(x @ weight, bias, relu)


@numba.njit(cache=True, nogil=True)
def relative_gains(lookahead):
    """``lookahead / max(max over moves, 1e-6)`` per row, float32 (`actor.ActorNetwork.forward`)."""
    b_n, a_n = lookahead.shape
    out = np.empty((b_n, a_n), dtype=np.float32)
    for b in range(b_n):
        top = lookahead[b, 0]
        for a in range(1, a_n):
            top = max(top, lookahead[b, a])
        top = max(top, np.float32(1e-6))
        for a in range(a_n):
            out[b, a] = lookahead[b, a] / top
    return out


@numba.njit(cache=True, nogil=True)
def bounded_policy(logits, masks, eps):
    """`actor.bounded_policy` per row in float32: ``(1 - eps) * masked softmax + eps / |A_valid|``; a row with
    no allowed action counts as all-allowed. Returns ``(B, A)`` float64 (rows sum to 1)."""
    b_n, a_n = logits.shape
    out = np.zeros((b_n, a_n), dtype=np.float64)
    keep = np.float32(1.0 - eps)
    share = np.float32(eps)
    for b in range(b_n):
        any_allowed = False
        for a in range(a_n):
            any_allowed |= masks[b, a]
        top = np.float32(-np.inf)
        n_allowed = 0
        for a in range(a_n):
            if masks[b, a] or not any_allowed:
                top = max(top, logits[b, a])
                n_allowed += 1
        total = np.float32(0.0)
        exps = np.zeros(a_n, dtype=np.float32)
        for a in range(a_n):
            if masks[b, a] or not any_allowed:
                exps[a] = np.exp(logits[b, a] - top)
                total += exps[a]
        uniform = np.float32(1.0) / np.float32(n_allowed)
        for a in range(a_n):
            if masks[b, a] or not any_allowed:
                out[b, a] = keep * (exps[a] / total) + share * uniform
    return out
