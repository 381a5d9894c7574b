"""Log-odds belief maps with incrementally maintained entropy statistics.

Storage is a float32 stack ``logodds[n_maps, H, W]`` of log-odds of P(target); a single map is a
stack of one (`BeliefMap`). Every update goes through one numba kernel that touches only the cells
under the measured footprint and, on the way, keeps per map

* ``totals[m] = (sum H, sum w H, sum interest H)`` over the whole map, and
* ``pooled[m] = (sum p, sum H, sum w H)`` over the blocks of a coarse planning grid
  (default: the lattice's 11 x 11), divided by `block_cells` for block means,

so nobody has to recompute a full 493 x 493 map per step.

Entropy H is the binary Shannon entropy in bits. The *weighted entropy* follows the IROS 2023
reference code (dmar-bonn/ipp-marl, ``calculate_w_entropy``): each cell's entropy is weighted by the
map's own class estimate, w = 1 where p > 0.501 (believed target), 0 where p < 0.499 (believed
background) and 0.5 in between (still unknown, e.g. the prior). For evaluation the same sums are kept
with ground-truth interest weights (`set_interest`).

For speed, p(l) and H(l) are read from one table over [-16, 16] (`TABLE_LIMIT`; nearest entry, 1/512
log-odds steps: |error| < 5e-4 in p and in H bits); every total, pooled sum and full-map function here
uses the same table, so incremental and recomputed values agree to float rounding. Updates of different
maps run in parallel over numba's threads (`numba.set_num_threads`) with bit-identical results.

Radio: `quantize_increments` is the int8 quantization of a measurement that teammates receive; the
patch format and its fusion are `packets.py`.
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass
from functools import lru_cache
from types import FunctionType
from typing import NamedTuple

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from .camera import Footprints, likelihood_to_logodds
from .mission import MissionConfig

STAT_PROBABILITY, STAT_ENTROPY, STAT_WEIGHTED_ENTROPY = 0, 1, 2  # pooled channels
TOTAL_ENTROPY, TOTAL_WEIGHTED_ENTROPY, TOTAL_INTEREST_ENTROPY = 0, 1, 2  # totals columns

# Reference class-estimate weights: p > 0.501 -> 1, p < 0.499 -> 0, otherwise 0.5.
WEIGHT_LOGODDS_THRESHOLD = math.log(0.501 / 0.499)
# The same rule for float32 log-odds without widening them: the float32 threshold rounded down,
# so l > it exactly when l > the float64 threshold (for every float32 l).
_WEIGHT_THRESHOLD32 = np.float32(WEIGHT_LOGODDS_THRESHOLD)
if float(_WEIGHT_THRESHOLD32) > WEIGHT_LOGODDS_THRESHOLD:
    _WEIGHT_THRESHOLD32 = np.nextafter(_WEIGHT_THRESHOLD32, np.float32(-np.inf))

_ROW_P, _ROW_H = 0, 1  # rows of LogoddsTables.values
# Nearest-entry lookup (4 gathers per cell; interpolation was 3x slower): |error| <= 0.4 bit/unit
# * half a step = 4e-4 bit in H, 5e-4 in p.
_TABLE_STEPS_PER_UNIT = 512


# ---- exact scalar functions (reference for tests and for building tables) ---------------------

def probability(logodds) -> np.ndarray:
    """P(target) = sigmoid(logodds), float64."""
    return 1.0 / (1.0 + np.exp(-np.asarray(logodds, dtype=np.float64)))


def entropy_bits(logodds) -> np.ndarray:
    """Exact binary entropy (bits) of P = sigmoid(logodds): softplus(l) - l sigmoid(l), / ln 2."""
    l = np.abs(np.asarray(logodds, dtype=np.float64))
    return (np.log1p(np.exp(-l)) + l / (1.0 + np.exp(l))) / math.log(2.0)


def class_weights(logodds) -> np.ndarray:
    """Reference weights from the map's class estimate: 1 / 0.5 / 0 (see module doc)."""
    l = np.asarray(logodds)
    return np.where(l > WEIGHT_LOGODDS_THRESHOLD, 1.0,
                    np.where(l < -WEIGHT_LOGODDS_THRESHOLD, 0.0, 0.5))


@dataclass(frozen=True)
class LogoddsTables:
    """p(l) and H(l) sampled on [-clip, clip] for the kernels' table lookups; the entry of l is
    ``int((l + offset) * inv_step + 0.5)``."""

    clip: float
    offset: np.float32
    inv_step: np.float32
    values: np.ndarray  # (2, n) float32: probability, entropy (bits)


@lru_cache(maxsize=8)
def logodds_tables(clip: float) -> LogoddsTables:
    """Tables for log-odds clipped to +-clip (cached per clip)."""
    # Entry i holds l = (i - half) / steps, so l = 0 (the usual prior) is an exact entry.
    half = int(math.ceil(clip * _TABLE_STEPS_PER_UNIT))
    grid = table_grid(clip)
    values = np.stack([probability(grid), entropy_bits(grid)]).astype(np.float32)
    values.setflags(write=False)
    return LogoddsTables(clip=float(clip), offset=np.float32(half / _TABLE_STEPS_PER_UNIT),
                         inv_step=np.float32(_TABLE_STEPS_PER_UNIT), values=values)


def table_grid(clip: float) -> np.ndarray:
    """Log-odds of each table entry: (i - half) / steps for i = 0 .. 2 half + 1 (last = guard)."""
    half = int(math.ceil(clip * _TABLE_STEPS_PER_UNIT))
    return (np.arange(2 * half + 2) - half) / _TABLE_STEPS_PER_UNIT


def block_index(grid_size: int, n_blocks: int) -> np.ndarray:
    """Planning-grid block of each map row/column: ``(r * n_blocks) // grid_size`` (int32)."""
    return ((np.arange(grid_size, dtype=np.int64) * n_blocks) // grid_size).astype(np.int32)


# ---- numba threads ----------------------------------------------------------------------------
# numba's default OpenMP layer keeps its workers spinning after a parallel region; on a small shared
# machine that costs the caller more than the parallel kernels save (measured: 6x slower team steps
# at E = 1). The workqueue layer sleeps instead. An explicit NUMBA_THREADING_LAYER still wins.
if 'NUMBA_THREADING_LAYER' not in os.environ:
    numba.config.THREADING_LAYER = 'workqueue'
# workqueue must not be entered from two threads at once: parallel builds run under this lock, and a
# caller that finds it taken runs the serial build (same results) instead of waiting.
_PARALLEL_LOCK = threading.Lock()


def serial_and_parallel(impl):
    """(serial, parallel) numba builds of one kernel body, prange a plain range in the serial one.

    Each build is cached under its own name: numba's on-disk cache keys a function by its qualified name and
    first line, not by its compile flags, so two builds of one function object share one cache entry, and
    whichever compiled first is loaded for both (found 2026-12-17: the parallel belief update then ran on one
    thread, cpu/wall 1.00, in every process after the first)."""
    def renamed(suffix):
        function = FunctionType(impl.__code__, impl.__globals__, f'{impl.__name__}_{suffix}',
                                      impl.__defaults__, impl.__closure__)
        function.__qualname__ = f'{impl.__qualname__}_{suffix}'
        function.__doc__ = impl.__doc__
        return function

    return (numba.njit(cache=True, nogil=True)(renamed('serial')),
            numba.njit(cache=True, nogil=True, parallel=True)(renamed('parallel')))


def run_kernel(serial, parallel, use_parallel: bool, *args):
    """Call the parallel build of a kernel when asked, numba has > 1 thread and no other thread is
    in a parallel kernel; otherwise the serial build. Both give bit-identical results."""
    if use_parallel and numba.get_num_threads() > 1 and _PARALLEL_LOCK.acquire(blocking=False):
        try:
            return parallel(*args)
        finally:
            _PARALLEL_LOCK.release()
    return serial(*args)


# ---- area resampling ------------------------------------------------------------------------------

def area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float64 matrix whose rows average the input cells overlapping each output cell (by overlap
    length): area resampling, as cv2.INTER_AREA when shrinking. The ADR encoders' downsampling."""
    if not 0 < n_out <= n_in:
        raise ValueError(f'area resampling only shrinks: cannot map {n_in} cells to {n_out}')
    scale = n_in / n_out
    starts = np.arange(n_out)[:, None] * scale
    cells = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(starts + scale, cells + 1) - np.maximum(starts, cells), 0.0, None)
    return overlap / scale


class AreaWeights(NamedTuple):
    """`area_matrix` by input cell: each input cell overlaps at most two output cells."""

    index: np.ndarray     # (n_in, 2) int64 output cells (the second equals the first when unused)
    weight: np.ndarray    # (n_in, 2) float64 their weights (0 when unused)
    run_end: np.ndarray   # (n_in,) bool: the next input cell has other weights, or this is the last one


def area_weights(n_in: int, n_out: int) -> AreaWeights:
    matrix = area_matrix(n_in, n_out)
    index = np.zeros((n_in, 2), np.int64)
    weight = np.zeros((n_in, 2), np.float64)
    for k in range(n_in):
        outputs = np.flatnonzero(matrix[:, k] > 0)[:2]
        index[k, :] = outputs[0]
        index[k, :outputs.size] = outputs
        weight[k, :outputs.size] = matrix[outputs, k]
    run_end = np.ones(n_in, bool)
    run_end[:-1] = np.any(index[1:] != index[:-1], axis=1) | np.any(weight[1:] != weight[:-1], axis=1)
    return AreaWeights(index, weight, run_end)


# ---- numba kernels ----------------------------------------------------------------------------
# The kernels read p and H from one module-level table over [-TABLE_LIMIT, TABLE_LIMIT] (any clip up
# to the limit uses its middle part). numba freezes global arrays into the compiled code as constant
# data; LLVM then knows that stores cannot change them, which is what lets the per-cell loops
# vectorize (with table arguments they stay scalar: a store might alias the table).
TABLE_LIMIT = 16.0  # |log-odds| <= 16: p within 1.1e-7 of 0 / 1, beyond float32's resolution near 1
_TABLES = logodds_tables(TABLE_LIMIT)
_TABLE_P = np.ascontiguousarray(_TABLES.values[_ROW_P])
_TABLE_H = np.ascontiguousarray(_TABLES.values[_ROW_H])
_TABLE_OFFSET = _TABLES.offset
_TABLE_INV_STEP = _TABLES.inv_step
_PREFETCH_ROWS = 2  # map rows ahead of the one being updated
# Below this many cell updates a call runs on one thread: waking the others costs more than it saves
# (~1 ms of work; one team step of 4 UAVs is ~170k).
PARALLEL_MIN_CELLS = 500_000


def _prefetch_intrinsic(for_write: bool):
    """An intrinsic (array, index) -> None hinting the CPU to fetch array[index]'s cache line
    (llvm.prefetch; no effect on results)."""
    @intrinsic
    def prefetch(typingctx, array, index):
        def codegen(context, builder, signature, args):
            pointer = context.make_array(signature.args[0])(context, builder, args[0]).data
            address = builder.bitcast(builder.gep(pointer, [args[1]]), ir.IntType(8).as_pointer())
            i32 = ir.IntType(32)
            function = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), [address.type, i32, i32, i32]),
                'llvm.prefetch.p0')
            builder.call(function, [address, i32(int(for_write)), i32(3), i32(1)])  # locality 3, data
            return context.get_dummy_value()
        return types.void(array, types.intp), codegen
    return prefetch


# The maps are far larger than the caches and a footprint row (57 to 171 cells) is too short for the
# hardware prefetcher to ramp up, so the kernel asks for the rows it will update next.
prefetch_for_write = _prefetch_intrinsic(True)
prefetch_for_read = _prefetch_intrinsic(False)


@numba.njit(cache=True, inline='always')
def prefetch_row(prefetch, row):
    """Prefetch every 64-byte line of a 1-D float32 row."""
    for j in range(0, row.shape[0], 16):
        prefetch(row, j)
    prefetch(row, row.shape[0] - 1)


@numba.njit(cache=True, inline='always')
def table_index(l, offset, inv_step):
    """Nearest index of log-odds l in a table with this offset and step (see `LogoddsTables`).

    Unsigned: l + offset >= 0 for every clipped log-odds, and an unsigned index spares numba's negative-index
    wraparound on every lookup (measured: a footprint's gain sum 1.5x faster)."""
    return np.uint32((l + offset) * inv_step + np.float32(0.5))


@numba.njit(cache=True, inline='always')
def _table_index(l):
    """Nearest index of log-odds l (|l| <= TABLE_LIMIT) in the kernels' table."""
    return table_index(l, _TABLE_OFFSET, _TABLE_INV_STEP)


@numba.njit(cache=True, inline='always')
def _weight(l, threshold):
    # branch-free: the sign of l is data-dependent, a branch would mispredict half the time
    return (np.float32(0.5) + np.float32(0.5) * np.float32(l > threshold)
            - np.float32(0.5) * np.float32(l < -threshold))


@numba.njit(cache=True, nogil=True)
def _update_rows(logodds, pooled, totals, interest, map_interest, row_block, col_block, area, area_rows,
                 area_cols, clip, threshold, m, row0, col0, n_rows, n_cols, pixel_rows, pixel_cols, pixel_logodds,
                 cell_inc, acc_p, acc_h, acc_wh, acc_ih, acc_ap, acc_awh, area_acc):
    """Add pixel_logodds[pixel_rows[i], pixel_cols[j]] to cell (row0 + i, col0 + j) of map m.

    One pass per cell: add, clip, store, and the changes of p, H, w H (and interest H) go into
    per-column accumulators, reduced into the pooled blocks once per run of rows inside one
    planning-grid row block, and (with an area grid) into the area-resampled p and w H once per run of
    rows with the same area weights (`AreaWeights`). The cell loop has no reduction and no branch, so it
    vectorizes without fastmath: the results do not depend on how (or in which thread) it was compiled.
    """
    if n_rows <= 0 or n_cols <= 0:
        return
    prob = _TABLE_P
    ent = _TABLE_H
    slot = map_interest[m]
    track_area = area.shape[0] > 0
    acc_p[:n_cols] = 0.0
    acc_h[:n_cols] = 0.0
    acc_wh[:n_cols] = 0.0
    acc_ih[:n_cols] = 0.0
    acc_ap[:n_cols] = 0.0
    acc_awh[:n_cols] = 0.0
    previous_pixel_row = -1
    for i in range(n_rows):
        r = row0 + i
        pr = pixel_rows[i]
        if pr != previous_pixel_row:  # rows under one pixel row share their per-cell increments
            inc_row = pixel_logodds[pr]
            for j in range(n_cols):
                cell_inc[j] = inc_row[pixel_cols[j]]
            previous_pixel_row = pr
        row = logodds[m, r, col0:col0 + n_cols]
        if i + _PREFETCH_ROWS < n_rows:
            prefetch_row(prefetch_for_write, logodds[m, r + _PREFETCH_ROWS, col0:col0 + n_cols])
            if slot >= 0:
                prefetch_row(prefetch_for_read, interest[slot, r + _PREFETCH_ROWS, col0:col0 + n_cols])
        if slot >= 0:
            interest_row = interest[slot, r, col0:col0 + n_cols]
            for j in range(n_cols):
                old = row[j]
                new = min(max(old + cell_inc[j], -clip), clip)
                row[j] = new
                k_old = _table_index(old)
                k_new = _table_index(new)
                h_old = ent[k_old]
                h_new = ent[k_new]
                d_p = prob[k_new] - prob[k_old]
                d_wh = _weight(new, threshold) * h_new - _weight(old, threshold) * h_old
                acc_p[j] += d_p
                acc_h[j] += h_new - h_old
                acc_wh[j] += d_wh
                acc_ih[j] += interest_row[j] * (h_new - h_old)
                acc_ap[j] += d_p
                acc_awh[j] += d_wh
        else:
            for j in range(n_cols):
                old = row[j]
                new = min(max(old + cell_inc[j], -clip), clip)
                row[j] = new
                k_old = _table_index(old)
                k_new = _table_index(new)
                h_old = ent[k_old]
                h_new = ent[k_new]
                d_p = prob[k_new] - prob[k_old]
                d_wh = _weight(new, threshold) * h_new - _weight(old, threshold) * h_old
                acc_p[j] += d_p
                acc_h[j] += h_new - h_old
                acc_wh[j] += d_wh
                acc_ap[j] += d_p
                acc_awh[j] += d_wh
        if i == n_rows - 1 or row_block[r + 1] != row_block[r]:
            _flush_columns(pooled, totals, slot, col_block, m, row_block[r], col0, n_cols,
                           acc_p, acc_h, acc_wh, acc_ih)
        if track_area and (i == n_rows - 1 or area_rows.run_end[r]):
            _flush_area(area, area_rows, area_cols, m, r, col0, n_cols, acc_ap, acc_awh, area_acc)


@numba.njit(cache=True, nogil=True)
def _flush_columns(pooled, totals, slot, col_block, m, br, col0, n_cols, acc_p, acc_h, acc_wh,
                   acc_ih):
    """Add the per-column accumulators to pooled[m, :, br, :] and totals[m], then zero them.

    Sequential float64 sums: a fixed order, the same in every build and thread."""
    track_pool = pooled.shape[0] > 0
    t_h = 0.0
    t_wh = 0.0
    j = 0
    while j < n_cols:
        blk = col_block[col0 + j]
        s_p = 0.0
        s_h = 0.0
        s_wh = 0.0
        while j < n_cols and col_block[col0 + j] == blk:
            s_p += acc_p[j]
            s_h += acc_h[j]
            s_wh += acc_wh[j]
            j += 1
        if track_pool:
            pooled[m, STAT_PROBABILITY, br, blk] += s_p
            pooled[m, STAT_ENTROPY, br, blk] += s_h
            pooled[m, STAT_WEIGHTED_ENTROPY, br, blk] += s_wh
        t_h += s_h
        t_wh += s_wh
    totals[m, TOTAL_ENTROPY] += t_h
    totals[m, TOTAL_WEIGHTED_ENTROPY] += t_wh
    if slot >= 0:
        t_ih = 0.0
        for j in range(n_cols):
            t_ih += acc_ih[j]
        totals[m, TOTAL_INTEREST_ENTROPY] += t_ih
    acc_p[:n_cols] = 0.0
    acc_h[:n_cols] = 0.0
    acc_wh[:n_cols] = 0.0
    acc_ih[:n_cols] = 0.0


@numba.njit(cache=True, nogil=True)
def _flush_area(area, area_rows, area_cols, m, r, col0, n_cols, acc_ap, acc_awh, area_acc):
    """Add the per-column changes of p and w H, summed over a run of rows that ends at row r (rows with the
    same area weights), to area[m]: each column to its (at most two) area columns, the result times row r's
    weights to its (at most two) area rows; then zero the accumulators."""
    area_acc[:] = 0.0
    for j in range(n_cols):
        c = col0 + j
        for s in range(2):
            w = area_cols.weight[c, s]
            o = area_cols.index[c, s]
            area_acc[0, o] += w * acc_ap[j]
            area_acc[1, o] += w * acc_awh[j]
    for s in range(2):
        w = area_rows.weight[r, s]
        if w != 0.0:
            o = area_rows.index[r, s]
            for q in range(area_acc.shape[1]):
                area[m, 0, o, q] += w * area_acc[0, q]
                area[m, 1, o, q] += w * area_acc[1, q]
    acc_ap[:n_cols] = 0.0
    acc_awh[:n_cols] = 0.0


def _apply_grouped_impl(logodds, pooled, totals, interest, map_interest, row_block, col_block, area, area_rows,
                        area_cols, clip, threshold, group_map, group_start, update_order, update_footprint,
                        update_increment, fp_row0, fp_col0, fp_n_rows, fp_n_cols, fp_pixel_rows,
                        fp_pixel_cols, pixel_logodds):
    """Updates grouped by map: group g applies updates update_order[group_start[g]:group_start[g+1]],
    in that order, to map group_map[g]. Groups own disjoint maps, so they may run in parallel and
    each map ends up exactly as in a serial run."""
    width = logodds.shape[2]
    for g in numba.prange(group_map.shape[0]):
        m = group_map[g]
        cell_inc = np.empty(width, dtype=np.float32)
        acc_p = np.empty(width, dtype=np.float32)
        acc_h = np.empty(width, dtype=np.float32)
        acc_wh = np.empty(width, dtype=np.float32)
        acc_ih = np.empty(width, dtype=np.float32)
        acc_ap = np.empty(width, dtype=np.float32)
        acc_awh = np.empty(width, dtype=np.float32)
        area_acc = np.empty((2, area.shape[3]), dtype=np.float64)
        for q in range(group_start[g], group_start[g + 1]):
            u = update_order[q]
            k = update_footprint[u]
            _update_rows(logodds, pooled, totals, interest, map_interest, row_block, col_block, area, area_rows,
                         area_cols, clip, threshold, m, fp_row0[k], fp_col0[k], fp_n_rows[k], fp_n_cols[k],
                         fp_pixel_rows[k], fp_pixel_cols[k], pixel_logodds[update_increment[u]],
                         cell_inc, acc_p, acc_h, acc_wh, acc_ih, acc_ap, acc_awh, area_acc)


# One body, two builds: prange is a plain range in the serial one.
_apply_grouped_serial, _apply_grouped_parallel = serial_and_parallel(_apply_grouped_impl)


def group_by_map(maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(group_map, group_start, update_order) of updates to `maps` (n,): a stable sort, so every
    map keeps the order of its updates."""
    maps = np.asarray(maps, dtype=np.int64)
    order = np.argsort(maps, kind='stable')
    sorted_maps = maps[order]
    first = np.ones(maps.shape[0], dtype=bool)
    first[1:] = sorted_maps[1:] != sorted_maps[:-1]
    starts = np.flatnonzero(first)
    return sorted_maps[starts], np.append(starts, maps.shape[0]).astype(np.int64), order


@numba.njit(cache=True, nogil=True)
def _recompute(logodds, pooled, totals, interest, map_interest, row_block, col_block, threshold, m):
    """Totals and pooled sums of map m from scratch (same tables as the incremental path)."""
    n_r, n_c = logodds.shape[1], logodds.shape[2]
    prob = _TABLE_P
    ent = _TABLE_H
    slot = map_interest[m]
    track_pool = pooled.shape[0] > 0
    if track_pool:
        pooled[m] = 0.0
    t_h = 0.0
    t_wh = 0.0
    t_ih = 0.0
    for r in range(n_r):
        br = row_block[r]
        for c in range(n_c):
            l = logodds[m, r, c]
            k = _table_index(l)
            h = ent[k]
            wh = _weight(l, threshold) * h
            t_h += h
            t_wh += wh
            if slot >= 0:
                t_ih += interest[slot, r, c] * h
            if track_pool:
                bc = col_block[c]
                pooled[m, 0, br, bc] += prob[k]
                pooled[m, 1, br, bc] += h
                pooled[m, 2, br, bc] += wh
    totals[m, 0] = t_h
    totals[m, 1] = t_wh
    totals[m, 2] = t_ih


@numba.njit(cache=True, nogil=True)
def _map_stat(logodds, threshold, stat, out):
    """Per-cell probability (0), entropy (1) or weighted entropy (2) of a (H, W) log-odds map."""
    prob = _TABLE_P
    ent = _TABLE_H
    for r in range(logodds.shape[0]):
        row = logodds[r]
        out_row = out[r]
        if stat == STAT_PROBABILITY:
            for c in range(row.shape[0]):
                out_row[c] = prob[_table_index(row[c])]
        elif stat == STAT_ENTROPY:
            for c in range(row.shape[0]):
                out_row[c] = ent[_table_index(row[c])]
        else:
            for c in range(row.shape[0]):
                out_row[c] = _weight(row[c], threshold) * ent[_table_index(row[c])]


@numba.njit(cache=True, nogil=True)
def _footprint_area_channels(logodds, threshold, area, cumulative, rects, n_rects, out):
    """The area-resampled footprint channels of one map into out (2, S, S) float64 (zeroed here): [0] the
    weighted entropy of the cells under rects[0] (the UAV's own footprint), [1] the indicator of the union of
    rects[:n_rects] (rows r0, r1, cols c0, c1), by compressed coordinates: the union is a set of disjoint
    cells of the grid of all rectangle edges, each the outer product of its row and column weight sums
    (`cumulative[k] - cumulative[j]`: the area weights of cells j .. k - 1; rows and columns share them)."""
    ent = _TABLE_H
    size = out.shape[1]
    out[:] = 0.0
    r0, r1, c0, c1 = rects[0, 0], rects[0, 1], rects[0, 2], rects[0, 3]
    if r1 > r0 and c1 > c0:
        lo, hi = area.index[c0, 0], area.index[c1 - 1, 1] + 1     # the area columns the footprint touches
        n = c1 - c0
        values = np.empty(n, dtype=np.float32)
        run_acc = np.zeros(n)                                      # per cell, summed over a run of equal-weight rows
        row_acc = np.zeros(size)
        for r in range(r0, r1):
            if r + _PREFETCH_ROWS < r1:
                prefetch_row(prefetch_for_read, logodds[r + _PREFETCH_ROWS, c0:c1])
            row = logodds[r, c0:c1]
            for j in range(n):                                     # vectorizes: no scatter in this loop
                l = row[j]
                values[j] = _weight(l, threshold) * ent[_table_index(l)]
            for j in range(n):
                run_acc[j] += values[j]
            if r == r1 - 1 or area.run_end[r]:                     # flush the run: columns, then its rows
                row_acc[lo:hi] = 0.0
                for j in range(n):
                    c = c0 + j
                    row_acc[area.index[c, 0]] += area.weight[c, 0] * run_acc[j]
                    row_acc[area.index[c, 1]] += area.weight[c, 1] * run_acc[j]
                    run_acc[j] = 0.0
                for s in range(2):
                    w = area.weight[r, s]
                    if w != 0.0:
                        o = area.index[r, s]
                        for q in range(lo, hi):
                            out[0, o, q] += w * row_acc[q]
    edges_r = np.unique(np.concatenate((rects[:n_rects, 0], rects[:n_rects, 1])))
    edges_c = np.unique(np.concatenate((rects[:n_rects, 2], rects[:n_rects, 3])))
    for a in range(edges_r.shape[0] - 1):
        ra, rb = edges_r[a], edges_r[a + 1]
        i_lo, i_hi = area.index[ra, 0], area.index[rb - 1, 1] + 1
        for b in range(edges_c.shape[0] - 1):
            ca, cb = edges_c[b], edges_c[b + 1]
            covered = False
            for k in range(n_rects):
                if rects[k, 0] <= ra and rb <= rects[k, 1] and rects[k, 2] <= ca and cb <= rects[k, 3]:
                    covered = True
                    break
            if not covered:
                continue
            j_lo, j_hi = area.index[ca, 0], area.index[cb - 1, 1] + 1
            for i in range(i_lo, i_hi):
                w_row = cumulative[rb, i] - cumulative[ra, i]
                for j in range(j_lo, j_hi):
                    out[1, i, j] += w_row * (cumulative[cb, j] - cumulative[ca, j])


def _area_channels_batch_impl(logodds, threshold, area_grid, area, cumulative, maps, own_bounds, team_bounds,
                              team_known, out):
    """out[k] (4, S, S) float32 = the area channels of map maps[k] with its footprint rectangles: own_bounds[k]
    first, then the known teammates' team_bounds[k] in index order. P and w H from the kept area grid, the
    footprint channels computed here. Each k is independent, so the parallel build gives the same arrays."""
    for k in numba.prange(maps.shape[0]):
        m = maps[k]
        footprint = np.empty((2, out.shape[2], out.shape[3]))
        rects = np.empty((team_bounds.shape[1] + 1, 4), dtype=np.int64)
        rects[0] = own_bounds[k]
        n_rects = 1
        for j in range(team_bounds.shape[1]):
            if team_known[k, j]:
                rects[n_rects] = team_bounds[k, j]
                n_rects += 1
        _footprint_area_channels(logodds[m], threshold, area, cumulative, rects, n_rects, footprint)
        out[k, 0] = area_grid[m, 0]
        out[k, 1] = area_grid[m, 1]
        out[k, 2] = footprint[0]
        out[k, 3] = footprint[1]


_area_channels_batch_serial, _area_channels_batch_parallel = serial_and_parallel(_area_channels_batch_impl)
# Below this many UAVs a batch runs on one thread (an agent node decides for one).
_AREA_PARALLEL_MIN_MAPS = 8


def _fill_maps_impl(logodds, maps, value):
    """logodds[maps[q]] = value, one map per iteration (in parallel in the parallel build)."""
    for q in numba.prange(maps.shape[0]):
        logodds[maps[q]] = value


_fill_maps_serial, _fill_maps_parallel = serial_and_parallel(_fill_maps_impl)


@numba.njit(cache=True, nogil=True)
def _footprints_fit(row0, col0, n_rows, n_cols, pixel_rows, pixel_cols, height, width, pixels_r,
                    pixels_c):
    for k in range(row0.shape[0]):
        if (row0[k] < 0 or col0[k] < 0 or n_rows[k] < 0 or n_cols[k] < 0
                or row0[k] + n_rows[k] > height or col0[k] + n_cols[k] > width
                or n_rows[k] > pixel_rows.shape[1] or n_cols[k] > pixel_cols.shape[1]):
            return False
        for i in range(n_rows[k]):
            if pixel_rows[k, i] < 0 or pixel_rows[k, i] >= pixels_r:
                return False
        for j in range(n_cols[k]):
            if pixel_cols[k, j] < 0 or pixel_cols[k, j] >= pixels_c:
                return False
    return True


def footprints_fit(footprints: Footprints, height: int, width: int, pixels_r: int, pixels_c: int) -> bool:
    """Whether every footprint lies on a height x width grid and maps its cells to pixels of a
    pixels_r x pixels_c image (what the unchecked kernels need)."""
    f = footprints
    return bool(_footprints_fit(f.row0, f.col0, f.n_rows, f.n_cols, f.pixel_rows, f.pixel_cols,
                                height, width, pixels_r, pixels_c))


# ---- the stack --------------------------------------------------------------------------------

_NO_INTEREST = np.zeros((0, 1, 1), dtype=np.float32)


class BeliefStack:
    """n_maps belief maps of one mission geometry plus their incremental statistics.

    Arrays (public, read them freely, write only through the methods):
      logodds (n_maps, H, W) float32; totals (n_maps, 3) float64 [TOTAL_*];
      pooled (n_maps, 3, Bh, Bw) float64 [STAT_*] (shape (0, ...) when pool_shape is None);
      block_cells (Bh, Bw) cell counts per block; map_interest (n_maps,) interest slot or -1;
      area (n_maps, 2, S, S) float64: P and w H of every map area-resampled to S x S (`area_matrix`), kept
      up to date by the update kernel once `enable_area(S)` was called (shape (0, 2, 1, 1) before): the
      ADR encoders' input resolution, so no decision resamples a full map (`area_channels`).
    """

    def __init__(self, config: MissionConfig, n_maps: int, pool_shape=(-1, -1),
                 n_interest_slots: int = 0):
        size = config.grid_size
        self.config = config
        self.n_maps = n_maps
        # float32 like the maps, so a clipped cell compares equal to the clip on the next update
        self.clip = np.float32(config.belief.logodds_clip)
        self.prior_logodds = float(math.log(config.belief.prior / (1 - config.belief.prior)))
        if not 0 < self.clip <= TABLE_LIMIT:
            raise ValueError(f'belief.logodds_clip: {float(self.clip)} must be in (0, {TABLE_LIMIT}]')
        self.tables = _TABLES
        if pool_shape is not None and tuple(pool_shape) == (-1, -1):
            pool_shape = config.lattice_shape[1], config.lattice_shape[0]
        self.pool_shape = None if pool_shape is None else (int(pool_shape[0]), int(pool_shape[1]))
        bh, bw = self.pool_shape or (1, 1)
        self.row_block = block_index(size, bh)
        self.col_block = block_index(size, bw)
        self.block_cells = np.outer(np.bincount(self.row_block, minlength=bh),
                                    np.bincount(self.col_block, minlength=bw)).astype(np.float64)
        self.logodds = np.empty((n_maps, size, size), dtype=np.float32)
        self.totals = np.zeros((n_maps, 3), dtype=np.float64)
        self.pooled = np.zeros((n_maps if self.pool_shape else 0, 3, bh, bw), dtype=np.float64)
        self.interest = (np.zeros((n_interest_slots, size, size), dtype=np.float32)
                         if n_interest_slots else _NO_INTEREST)
        self._interest_sum = np.zeros(max(n_interest_slots, 1), dtype=np.float64)
        self.map_interest = np.full(n_maps, -1, dtype=np.int32)
        self.area_size = 0
        self.area = np.zeros((0, 2, 1, 1), dtype=np.float64)
        self.area_rows = self.area_cols = AreaWeights(np.zeros((size, 2), np.int64), np.zeros((size, 2)),
                                                      np.ones(size, bool))
        self.reset()

    def enable_area(self, size: int):
        """Keep every map's P and w H area-resampled to size x size from now on (`area`); no-op when already."""
        if self.area_size == size:
            return
        cells = self.logodds.shape[1]
        self.area_size = int(size)
        self.area_rows = self.area_cols = area_weights(cells, self.area_size)
        self.area_cumulative = np.concatenate([np.zeros((1, self.area_size)),
                                               np.cumsum(area_matrix(cells, self.area_size).T, axis=0)])
        self.area = np.zeros((self.n_maps, 2, self.area_size, self.area_size), dtype=np.float64)
        for m in range(self.n_maps):
            self._recompute_area(m)

    def _recompute_area(self, m: int):
        matrix = area_matrix(self.logodds.shape[1], self.area_size)
        for k, stat in enumerate((STAT_PROBABILITY, STAT_WEIGHTED_ENTROPY)):
            self.area[m, k] = matrix @ self.map_stat(m, stat).astype(np.float64) @ matrix.T

    # -- bookkeeping --
    def _kernel_state(self):
        return (self.logodds, self.pooled, self.totals, self.interest, self.map_interest,
                self.row_block, self.col_block)

    def reset(self, maps=None):
        """Set `maps` (default all) to the prior; statistics are set analytically (no map pass)."""
        maps = np.arange(self.n_maps) if maps is None else np.atleast_1d(maps)
        maps = np.arange(self.n_maps)[maps]  # also rejects out-of-range indices before the kernel
        l0 = self.prior_logodds
        k0 = _table_index(np.float32(l0))
        p0 = float(_TABLE_P[k0])
        h0 = float(_TABLE_H[k0])
        wh0 = float(_weight(np.float32(l0), _WEIGHT_THRESHOLD32)) * h0
        run_kernel(_fill_maps_serial, _fill_maps_parallel, maps.size * self.logodds[0].size >= PARALLEL_MIN_CELLS,
                   self.logodds, np.ascontiguousarray(maps, dtype=np.int64), np.float32(l0))
        n_cells = float(self.config.grid_size) ** 2
        self.totals[maps, TOTAL_ENTROPY] = n_cells * h0
        self.totals[maps, TOTAL_WEIGHTED_ENTROPY] = n_cells * wh0
        slots = self.map_interest[maps]
        self.totals[maps, TOTAL_INTEREST_ENTROPY] = np.where(
            slots >= 0, self._interest_sum[np.maximum(slots, 0)] * h0, 0.0)
        if self.pool_shape:
            self.pooled[maps] = np.stack([p0 * self.block_cells, h0 * self.block_cells,
                                          wh0 * self.block_cells])
        if self.area_size:
            matrix = area_matrix(self.logodds.shape[1], self.area_size)
            ones = np.outer(matrix.sum(axis=1), matrix.sum(axis=1))   # 1 up to rounding, as the full product
            self.area[maps] = np.stack([p0 * ones, wh0 * ones])

    def set_interest(self, slot: int, interest: np.ndarray, refresh: bool = True):
        """Store a ground-truth interest map (H, W) in [0, 1] in `slot` and refresh maps using it
        (refresh=False when those maps are reset right after, which sets their totals anyway)."""
        self.interest[slot] = interest
        self._interest_sum[slot] = float(self.interest[slot].sum(dtype=np.float64))
        if refresh:
            for m in np.flatnonzero(self.map_interest == slot):
                self.recompute(int(m))

    def assign_interest(self, maps, slot: int):
        """Weight the interest-entropy total of `maps` by interest slot `slot` (-1: none)."""
        maps = np.atleast_1d(maps)
        if not -1 <= slot < self.interest.shape[0]:
            raise ValueError(f'assign_interest: slot {slot} not in [-1, {self.interest.shape[0]})')
        self.map_interest[maps] = slot
        for m in maps:
            self.recompute(int(m))

    def recompute(self, m: int):
        """Recompute totals, pooled sums (and the area grid) of map m from its cells (O(H W))."""
        _recompute(*self._kernel_state(), _WEIGHT_THRESHOLD32, m)
        if self.area_size:
            self._recompute_area(m)

    # -- updates --
    def apply(self, maps, footprints: Footprints, pixel_logodds, footprint_index=None,
              increment_index=None):
        """Add per-pixel log-odds increments to the cells under footprints, in order.

        maps: (n,) map index per update; footprints: a `Footprints` table; footprint_index: (n,)
        row of `footprints` per update (default 0..n-1); pixel_logodds: (K, P, P) float32
        increments (`likelihood_to_logodds` of the images); increment_index: (n,) image of each
        update (default 0..n-1, then K = n). Statistics follow incrementally.

        Updates to one map are applied in the given order; different maps are independent, so
        with more than one numba thread they are updated in parallel, with bit-identical results.
        """
        maps = np.ascontiguousarray(np.atleast_1d(maps), dtype=np.int64)
        n = maps.shape[0]
        footprint_index = np.arange(n) if footprint_index is None else footprint_index
        footprint_index = np.ascontiguousarray(np.atleast_1d(footprint_index), dtype=np.int64)
        pixel_logodds = np.asarray(pixel_logodds, dtype=np.float32)
        pixel_logodds = np.ascontiguousarray(pixel_logodds.reshape(-1, *pixel_logodds.shape[-2:]))
        increment_index = np.arange(n) if increment_index is None else increment_index
        increment_index = np.ascontiguousarray(np.atleast_1d(increment_index), dtype=np.int64)
        if footprint_index.shape != (n,) or increment_index.shape != (n,):
            raise ValueError(f'apply: {n} maps but {footprint_index.shape[0]} footprint and '
                             f'{increment_index.shape[0]} increment indices')
        if n and (footprint_index.min() < 0 or footprint_index.max() >= len(footprints)
                  or increment_index.min() < 0 or increment_index.max() >= pixel_logodds.shape[0]
                  or maps.min() < 0 or maps.max() >= self.n_maps):
            raise IndexError('apply: map, footprint or increment index out of range')
        self._check_footprints(footprints, pixel_logodds.shape[1:])
        group_map, group_start, order = group_by_map(maps)
        f = footprints
        cells = int(np.sum(f.n_rows[footprint_index].astype(np.int64) * f.n_cols[footprint_index]))
        run_kernel(_apply_grouped_serial, _apply_grouped_parallel,
                   group_map.shape[0] > 1 and cells >= PARALLEL_MIN_CELLS,
                   *self._kernel_state(), self.area, self.area_rows, self.area_cols, self.clip, _WEIGHT_THRESHOLD32,
                   group_map, group_start, order,
                   footprint_index, increment_index, f.row0, f.col0, f.n_rows, f.n_cols,
                   f.pixel_rows, f.pixel_cols, pixel_logodds)

    def _check_footprints(self, f: Footprints, image_shape):
        """The kernels do not bounds-check: refuse footprints that leave the map or the image."""
        size = self.logodds.shape[1]
        if not footprints_fit(f, size, size, image_shape[0], image_shape[1]):
            raise ValueError(f'apply: footprint outside the {size} x {size} map or its pixel index '
                             f'outside the {tuple(image_shape)} increments')

    def apply_likelihood(self, maps, footprints: Footprints, likelihood, footprint_index=None):
        """As `apply`, from likelihood images (n, P, P) in [0, 1] (0.5 = no information)."""
        self.apply(maps, footprints, likelihood_to_logodds(likelihood, self.clip), footprint_index)

    # -- reading --
    def map_stat(self, m: int, stat: int) -> np.ndarray:
        """(H, W) float32 probability / entropy / weighted entropy (STAT_*) of map m."""
        out = np.empty(self.logodds.shape[1:], dtype=np.float32)
        _map_stat(self.logodds[m], _WEIGHT_THRESHOLD32, stat, out)
        return out

    def area_channels(self, m: int, own_bounds, team_bounds, team_known) -> np.ndarray:
        """(4, S, S) float32: `features.map_channels` of map m, area-resampled to the `enable_area` size, built
        from the maintained area grid and the footprint rectangles only (no full-map pass): equal to
        `area_matrix` @ map_channels @ `area_matrix`.T up to float rounding (uav_ipp_sim/test/test_encoder_inputs.py).
        own_bounds (4,); team_bounds (N, 4) with team_known (N,) bool, as `features.map_channels` takes them."""
        return self.area_channels_batch([m], np.asarray(own_bounds)[None], np.asarray(team_bounds)[None],
                                        np.asarray(team_known)[None])[0]

    def area_channels_batch(self, maps, own_bounds, team_bounds, team_known) -> np.ndarray:
        """`area_channels` of K maps in one call: maps (K,), own_bounds (K, 4), team_bounds (K, N, 4), team_known
        (K, N) -> (K, 4, S, S) float32."""
        if not self.area_size:
            raise ValueError('area_channels needs enable_area(size) first')
        maps = np.ascontiguousarray(np.atleast_1d(maps), dtype=np.int64)
        known = np.ascontiguousarray(team_known, dtype=np.bool_).reshape(maps.shape[0], -1)
        bounds = np.ascontiguousarray(team_bounds, dtype=np.int64).reshape(maps.shape[0], -1, 4)
        own = np.ascontiguousarray(own_bounds, dtype=np.int64).reshape(-1, 4)
        out = np.empty((maps.shape[0], 4, self.area_size, self.area_size), dtype=np.float32)
        run_kernel(_area_channels_batch_serial, _area_channels_batch_parallel,
                   maps.shape[0] >= _AREA_PARALLEL_MIN_MAPS, self.logodds, _WEIGHT_THRESHOLD32, self.area,
                   self.area_rows, self.area_cumulative, maps, own, bounds, known, out)
        return out

    def pooled_mean(self, m: int | None = None) -> np.ndarray:
        """Block means (3, Bh, Bw) of map m (or (n_maps, 3, Bh, Bw) for all)."""
        pooled = self.pooled if m is None else self.pooled[m]
        return pooled / self.block_cells


def interest_weighted_entropy(logodds: np.ndarray, interest: np.ndarray) -> float:
    """Sum over cells of interest * H(p) (bits) for a (H, W) map: the evaluation ROI metric."""
    return float(np.sum(interest.astype(np.float64) * entropy_bits(logodds)))


# ---- radio quantization -------------------------------------------------------------------

def quantize_increments(pixel_logodds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radio quantization of measurements (..., P, P): (int8 codes, float32 scale (...), dequantized).

    scale = max |increment| / 127 per measurement, so two-valued accuracy images (+-logit(a)) are
    exact. The in-process env fuses teammates' measurements through this same function, so its maps
    equal those of agent nodes that receive real patches."""
    inc = np.asarray(pixel_logodds, dtype=np.float32)
    peak = np.abs(inc).max(axis=(-2, -1)) if inc.size else np.zeros(inc.shape[:-2], np.float32)
    scale = np.where(peak > 0, peak / np.float32(127.0), np.float32(1.0)).astype(np.float32)
    codes = np.clip(np.rint(inc / scale[..., None, None]), -127, 127).astype(np.int8)
    return codes, scale, codes.astype(np.float32) * scale[..., None, None]


# ---- the single map the agent node keeps ------------------------------------------------------

class BeliefMap:
    """One UAV's belief: a one-map `BeliefStack` with named views."""

    def __init__(self, config: MissionConfig, pool_shape=(-1, -1), interest: np.ndarray | None = None):
        self.stack = BeliefStack(config, 1, pool_shape, n_interest_slots=1 if interest is not None else 0)
        if interest is not None:
            self.stack.set_interest(0, interest)
            self.stack.assign_interest(0, 0)

    @property
    def logodds(self) -> np.ndarray:
        """(H, W) float32 view of the log-odds."""
        return self.stack.logodds[0]

    @property
    def total_entropy(self) -> float:
        return float(self.stack.totals[0, TOTAL_ENTROPY])

    @property
    def total_weighted_entropy(self) -> float:
        return float(self.stack.totals[0, TOTAL_WEIGHTED_ENTROPY])

    @property
    def total_interest_entropy(self) -> float:
        return float(self.stack.totals[0, TOTAL_INTEREST_ENTROPY])

    @property
    def pooled(self) -> np.ndarray:
        """(3, Bh, Bw) block sums [STAT_*]; divide by `stack.block_cells` for means."""
        return self.stack.pooled[0]

    def reset(self):
        self.stack.reset()

    def update(self, footprints: Footprints, likelihood, index: int = 0) -> np.ndarray:
        """Fuse an own measurement (likelihood image (P, P)); returns its log-odds increments."""
        inc = likelihood_to_logodds(likelihood, self.stack.clip)
        self.stack.apply(np.array([0]), footprints, inc[None], np.array([index]))
        return inc

    def probability(self) -> np.ndarray:
        return self.stack.map_stat(0, STAT_PROBABILITY)

    def entropy(self) -> np.ndarray:
        return self.stack.map_stat(0, STAT_ENTROPY)

    def weighted_entropy(self) -> np.ndarray:
        return self.stack.map_stat(0, STAT_WEIGHTED_ENTROPY)
