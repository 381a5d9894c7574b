"""Mission quality metrics on a belief map against the ground truth (evaluation only: uses the truth).

All take full-resolution (H, W) arrays: log-odds of the belief, the binary truth, the interest map.
"""
from __future__ import annotations

import numpy as np

from uav_ipp_agent.belief import entropy_bits, probability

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


def mission_metrics(logodds: np.ndarray, truth: np.ndarray, interest: np.ndarray, seen: np.ndarray) -> dict:
    """All metrics of METRIC_NAMES for one map."""
    return {'roi_entropy': roi_entropy(logodds, interest), 'f1': f1_score(logodds, truth),
            'rmse': rmse(logodds, truth), 'covered_area': covered_area(seen)}
