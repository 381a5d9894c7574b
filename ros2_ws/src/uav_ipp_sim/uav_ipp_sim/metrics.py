"""Mission quality metrics on a belief map against the ground truth (evaluation only: uses the truth).

All take full-resolution (H, W) arrays: log-odds of the belief, the binary truth, the interest map.
`mission_metrics` computes all of them in one pass of a numba kernel (`_map_sums_impl`): evaluation reads them
for every mission at every step, and the four numpy passes below (exp and log over float64 copies of the map) were
~85 % of an evaluation's time. The numpy functions stay as the definitions the kernel is tested against
(uav_ipp_sim/test/test_metrics.py): the kernel sums in row order, not numpy's pairwise order, so the sums agree
to ~1e-13, the counts exactly; rows are summed in the same order on any number of threads.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from uav_ipp_agent.belief import entropy_bits, probability, run_kernel, serial_and_parallel

METRIC_NAMES = ('roi_entropy', 'f1', 'rmse', 'covered_area')


def roi_entropy(logodds: np.ndarray, interest: np.ndarray) -> float:
    """Interest-weighted mean binary entropy (bits, 0..1): 1 = nothing known in the ROI, 0 = all known."""
    weights = interest.astype(np.float64)
    total = weights.sum()
    if total <= 0:
        return float(entropy_bits(logodds).mean())
    return float((weights * entropy_bits(logodds)).sum() / total)


def f1_score(logodds: np.ndarray, truth: np.ndarray, threshold: float = 0.5) -> float:
    """F1 of the target class, predicting target where P(target) > threshold (prior cells: not target)."""
    predicted = probability(logodds) > threshold
    actual = truth.astype(bool)
    true_positive = np.count_nonzero(predicted & actual)
    denominator = np.count_nonzero(predicted) + np.count_nonzero(actual)
    return 1.0 if denominator == 0 else float(2.0 * true_positive / denominator)


def rmse(logodds: np.ndarray, truth: np.ndarray) -> float:
    """Root-mean-square error between P(target) and the binary truth over all cells."""
    return float(np.sqrt(np.mean((probability(logodds) - truth.astype(np.float64)) ** 2)))


def covered_area(seen: np.ndarray) -> float:
    """Fraction of cells under at least one camera footprint so far (`seen`: boolean (H, W))."""
    return float(np.count_nonzero(seen) / seen.size)


_SUMS = ('weighted_entropy', 'weight', 'entropy', 'squared_error', 'true_positive', 'predicted', 'actual', 'seen')
_LN2 = math.log(2.0)
# Rows per prange iteration, and the direct-mapped table of (p, H) by log-odds value each iteration keeps.
_CHUNK_ROWS = 32
_CACHE_BITS = 12
_CACHE_SLOTS = 1 << _CACHE_BITS
_HASH = np.uint64(0x9E3779B97F4A7C15)   # Fibonacci hashing: the top bits of bits * 2^64 / golden ratio


@numba.njit(cache=True, inline='always')
def _probability_and_entropy(l):
    """(sigmoid(l), binary entropy in bits) of a nonzero float64 log-odds, from one exp: e = exp(-|l|)."""
    a = abs(l)
    e = math.exp(-a)
    p = 1.0 / (1.0 + e) if l > 0.0 else e / (1.0 + e)
    return p, (math.log1p(e) + a * e / (1.0 + e)) / _LN2


def _map_sums_impl(logodds, bits, truth, interest, seen, out):
    """out[r] = the _SUMS of row r, each summed along its row: they never depend on the threads.

    bits: logodds viewed as unsigned integers of its width. A flown map holds a few hundred distinct log-odds
    values (544 in a global map after a whole mission), so each block of rows keeps the (p, H) of the values it
    met in a direct-mapped table keyed by their bits: most cells are a lookup, not an exp and a log1p (a flown
    global map 4.3x faster), and a value's p and H are the same bits computed or looked up."""
    n_rows = logodds.shape[0]
    for block in numba.prange((n_rows + _CHUNK_ROWS - 1) // _CHUNK_ROWS):
        keys = np.zeros(_CACHE_SLOTS, bits.dtype)   # key 0 is +0.0, never looked up: a prior cell has its branch
        cached_p = np.empty(_CACHE_SLOTS)
        cached_h = np.empty(_CACHE_SLOTS)
        for r in range(block * _CHUNK_ROWS, min((block + 1) * _CHUNK_ROWS, n_rows)):
            weighted, weight, entropy, squared = 0.0, 0.0, 0.0, 0.0
            true_positive, predicted, actual, covered = 0, 0, 0, 0
            for c in range(logodds.shape[1]):
                l = np.float64(logodds[r, c])
                w = np.float64(interest[r, c])
                target = truth[r, c] != 0
                if l == 0.0:        # a prior cell: p = 0.5 and H = 1 bit exactly, nothing predicted
                    p, h = 0.5, 1.0
                else:
                    key = bits[r, c]
                    slot = (np.uint64(key) * _HASH) >> np.uint64(64 - _CACHE_BITS)
                    if keys[slot] == key:
                        p, h = cached_p[slot], cached_h[slot]
                    else:
                        p, h = _probability_and_entropy(l)
                        keys[slot], cached_p[slot], cached_h[slot] = key, p, h
                weighted += w * h
                weight += w
                entropy += h
                error = p - (1.0 if target else 0.0)
                squared += error * error
                if p > 0.5:
                    predicted += 1
                    if target:
                        true_positive += 1
                if target:
                    actual += 1
                if seen[r, c]:
                    covered += 1
            out[r, 0], out[r, 1], out[r, 2], out[r, 3] = weighted, weight, entropy, squared
            out[r, 4], out[r, 5], out[r, 6], out[r, 7] = true_positive, predicted, actual, covered


_map_sums_serial, _map_sums_parallel = serial_and_parallel(_map_sums_impl)


def map_row_sums(logodds: np.ndarray, truth: np.ndarray, interest: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(H, len(_SUMS)) float64 per-row sums of `mission_metrics` (contiguous (H, W) arrays of one shape)."""
    if logodds.dtype not in (np.float32, np.float64):
        logodds = logodds.astype(np.float64)
    bits = logodds.view(np.uint32 if logodds.dtype == np.float32 else np.uint64)
    rows = np.zeros((logodds.shape[0], len(_SUMS)), np.float64)
    run_kernel(_map_sums_serial, _map_sums_parallel, True, logodds, bits, truth, interest, seen, rows)
    return rows


def mission_metrics(logodds: np.ndarray, truth: np.ndarray, interest: np.ndarray, seen: np.ndarray) -> dict:
    """All metrics of METRIC_NAMES for one map, in one pass (module doc): the functions above, to ~1e-13."""
    logodds, truth, interest, seen = (np.ascontiguousarray(a) for a in (logodds, truth, interest, seen))
    if not (logodds.ndim == 2 and logodds.shape == truth.shape == interest.shape == seen.shape):
        raise ValueError(f'mission_metrics: maps of different shapes {logodds.shape}, {truth.shape}, '
                         f'{interest.shape}, {seen.shape}')
    sums = dict(zip(_SUMS, map_row_sums(logodds, truth, interest, seen).sum(axis=0)))   # rows in order (axis 0)
    cells = logodds.size
    roi = sums['weighted_entropy'] / sums['weight'] if sums['weight'] > 0 else sums['entropy'] / cells
    denominator = sums['predicted'] + sums['actual']
    return {'roi_entropy': float(roi),
            'f1': 1.0 if denominator == 0 else float(2.0 * sums['true_positive'] / denominator),
            'rmse': float(math.sqrt(sums['squared_error'] / cells)), 'covered_area': float(sums['seen'] / cells)}

