"""Simulated noisy nadir camera, built on the UAV's own camera model (uav_ipp_agent.camera).

Each pixel's truth is the majority of the ground-truth cells it covers (ties: the cell under the
pixel centre). The pixel is classified correctly with the altitude's accuracy a, and the image
reports the classifier's likelihood: a where it says "target", 1 - a where it says "no target"
(docs/conventions.md). Pixels that see no map cell (outside the area) read 0.5 = no information.

`measure` is `noise` (the generator's draws, one per pixel) + `classify` (one numba kernel over any
number of footprints, on one truth map or a stack of them with a truth index: the batched env) +
the likelihood of each class. Same generator state, same images, whichever way it is called.
"""

from __future__ import annotations

import numba
import numpy as np

from uav_ipp_agent.belief import footprints_fit, run_kernel, serial_and_parallel
from uav_ipp_agent.camera import CameraModel, Footprints
from uav_ipp_agent.mission import MissionConfig

OUTSIDE = -1  # pixel truth code for pixels that see no map cell
# What the classifier reports per pixel (`classify`): the likelihood is 1 - a, a or 0.5 respectively.
SAYS_BACKGROUND, SAYS_TARGET, SAYS_NOTHING = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def _footprint_pixel_truth(truth, row0, col0, n_rows, n_cols, pixel_rows, pixel_cols, center_rows,
                           center_cols, out, counts_row, counts_col, positives, column_sums):
    """out[pr, pc] = truth (0/1, OUTSIDE) of one footprint's pixels by majority of covered cells.

    The footprint is separable: a pixel's cell count is (its cell rows) x (its cell columns), and
    the positives are summed first down the rows of one pixel row (contiguous, vectorized), then
    across the columns of each pixel column."""
    n_pixels = out.shape[0]
    counts_row[:] = 0
    counts_col[:] = 0
    positives[:] = 0
    for j in range(n_cols):
        counts_col[pixel_cols[j]] += 1
    i = 0
    while i < n_rows:
        pr = pixel_rows[i]
        column_sums[:n_cols] = 0
        while i < n_rows and pixel_rows[i] == pr:
            cells = truth[row0 + i, col0:col0 + n_cols]
            for j in range(n_cols):
                column_sums[j] += cells[j]
            counts_row[pr] += 1
            i += 1
        # columns of one pixel column are adjacent: sum each run, store once (no store chains)
        target_row = positives[pr]
        run_sum = column_sums[0]
        for j in range(1, n_cols):
            if pixel_cols[j] != pixel_cols[j - 1]:
                target_row[pixel_cols[j - 1]] += run_sum
                run_sum = 0
            run_sum += column_sums[j]
        if n_cols > 0:
            target_row[pixel_cols[n_cols - 1]] += run_sum
    for pr in range(n_pixels):
        positives_row = positives[pr]
        out_row = out[pr]
        n_row = counts_row[pr]
        for pc in range(n_pixels):  # the majority, branch-free
            out_row[pc] = np.int8(2 * positives_row[pc] > n_row * counts_col[pc])
        for pc in range(n_pixels):  # ties and pixels that cover no cell centre are rare
            n = n_row * counts_col[pc]
            if n == 0 or 2 * positives_row[pc] == n:
                cr = center_rows[pr]
                cc = center_cols[pc]
                out_row[pc] = truth[cr, cc] if cr >= 0 and cc >= 0 else OUTSIDE


def _pixel_truth_impl(truth, truth_index, row0, col0, n_rows, n_cols, pixel_rows, pixel_cols,
                      center_rows, center_cols, out):
    """out[k] = pixel truth of footprint k on truth[truth_index[k]]."""
    n_pixels = out.shape[1]
    for k in numba.prange(row0.shape[0]):
        _footprint_pixel_truth(truth[truth_index[k]], row0[k], col0[k], n_rows[k], n_cols[k],
                               pixel_rows[k], pixel_cols[k], center_rows[k], center_cols[k], out[k],
                               np.empty(n_pixels, np.int32), np.empty(n_pixels, np.int32),
                               np.empty((n_pixels, n_pixels), np.int32),
                               np.empty(max(n_cols[k], 1), np.int32))


def _classify_impl(truth, truth_index, row0, col0, n_rows, n_cols, pixel_rows, pixel_cols,
                   center_rows, center_cols, accuracy, noise, out):
    """out[k] = SAYS_* per pixel: correct (noise < accuracy) pixels report their truth."""
    n_pixels = out.shape[1]
    for k in numba.prange(row0.shape[0]):
        pixel_truth = np.empty((n_pixels, n_pixels), np.int8)
        _footprint_pixel_truth(truth[truth_index[k]], row0[k], col0[k], n_rows[k], n_cols[k],
                               pixel_rows[k], pixel_cols[k], center_rows[k], center_cols[k],
                               pixel_truth, np.empty(n_pixels, np.int32),
                               np.empty(n_pixels, np.int32),
                               np.empty((n_pixels, n_pixels), np.int32),
                               np.empty(max(n_cols[k], 1), np.int32))
        a = accuracy[k]
        for pr in range(n_pixels):
            truth_row = pixel_truth[pr]
            noise_row = noise[k, pr]
            out_row = out[k, pr]
            for pc in range(n_pixels):  # branch-free: the noise test is a coin flip
                t = truth_row[pc]
                wrong = np.int8(noise_row[pc] >= a)  # float32 noise widened to float64, as numpy does
                out_row[pc] = SAYS_NOTHING if t == OUTSIDE else t ^ wrong


_pixel_truth_serial, _pixel_truth_parallel = serial_and_parallel(_pixel_truth_impl)
_classify_serial, _classify_parallel = serial_and_parallel(_classify_impl)


# Footprints per call below which the kernels run on one thread (a footprint is ~10 us of work).
PARALLEL_MIN_FOOTPRINTS = 16




def class_likelihoods(accuracy) -> np.ndarray:
    """(..., 3) float32 likelihood reported for SAYS_BACKGROUND, SAYS_TARGET, SAYS_NOTHING at
    per-footprint `accuracy` (...): 1 - a, a, 0.5 (a and 1 - a rounded once to float32)."""
    a = np.asarray(accuracy, dtype=np.float64)
    return np.stack([(1.0 - a).astype(np.float32), a.astype(np.float32),
                     np.full(a.shape, 0.5, np.float32)], axis=-1)


class CameraSensor:
    """Noisy measurements of a ground-truth target map through the mission's camera."""

    def __init__(self, config: MissionConfig):
        self.camera = CameraModel(config)
        self.pixels = config.camera.pixels

    def pixel_truth(self, truth: np.ndarray, footprints: Footprints, truth_index=None) -> np.ndarray:
        """(n, P, P) int8 pixel truth (1 target, 0 background, OUTSIDE) for each footprint.

        truth: (H, W), or a stack (T, H, W) with truth_index (n,) naming each footprint's map."""
        truth, truth_index = self._truth_stack(truth, footprints, truth_index)
        out = np.empty((len(footprints), self.pixels, self.pixels), dtype=np.int8)
        f = footprints
        run_kernel(_pixel_truth_serial, _pixel_truth_parallel, len(f) >= PARALLEL_MIN_FOOTPRINTS,
                   truth, truth_index, f.row0, f.col0, f.n_rows, f.n_cols, f.pixel_rows, f.pixel_cols,
                   f.center_rows, f.center_cols, out)
        return out

    def noise(self, n: int, rng: np.random.Generator, out=None) -> np.ndarray:
        """(n, P, P) float32 uniform draws of n measurements (what `classify` compares to accuracy)."""
        if out is None:
            return rng.random((n, self.pixels, self.pixels), dtype=np.float32)
        return rng.random(dtype=np.float32, out=out)

    def classify(self, truth: np.ndarray, footprints: Footprints, accuracy, noise,
                 truth_index=None) -> np.ndarray:
        """(n, P, P) int8 classifier output SAYS_* per pixel: a pixel is classified correctly when
        its noise draw is below the footprint's accuracy (n,). truth as in `pixel_truth`."""
        truth, truth_index = self._truth_stack(truth, footprints, truth_index)
        n = len(footprints)
        accuracy = np.ascontiguousarray(np.broadcast_to(np.asarray(accuracy, dtype=np.float64), (n,)))
        noise = np.ascontiguousarray(noise, dtype=np.float32)
        if noise.shape != (n, self.pixels, self.pixels):
            raise ValueError(f'classify: noise of shape {noise.shape}, expected {(n, self.pixels, self.pixels)}')
        out = np.empty((n, self.pixels, self.pixels), dtype=np.int8)
        f = footprints
        run_kernel(_classify_serial, _classify_parallel, n >= PARALLEL_MIN_FOOTPRINTS,
                   truth, truth_index, f.row0, f.col0, f.n_rows, f.n_cols, f.pixel_rows, f.pixel_cols,
                   f.center_rows, f.center_cols, accuracy, noise, out)
        return out

    def measure(self, truth: np.ndarray, footprints: Footprints, accuracy,
                rng: np.random.Generator) -> np.ndarray:
        """(n, P, P) float32 likelihood images for footprints with per-footprint `accuracy` (n,)."""
        n = len(footprints)
        accuracy = np.broadcast_to(np.asarray(accuracy, dtype=np.float64), (n,))
        classes = self.classify(truth, footprints, accuracy, self.noise(n, rng))
        return np.take_along_axis(class_likelihoods(accuracy), classes.reshape(n, -1).astype(np.intp),
                                  axis=1).reshape(classes.shape)

    def measure_poses(self, truth: np.ndarray, poses, rng: np.random.Generator):
        """Footprints and likelihood images for metric poses (n, 3) = (x, y, altitude)."""
        poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        footprints = self.camera.footprints(poses)
        return footprints, self.measure(truth, footprints, self.camera.accuracy(poses[:, 2]), rng)

    def _truth_stack(self, truth, footprints, truth_index):
        truth = np.ascontiguousarray(truth, dtype=np.uint8)
        if truth.ndim == 2:
            truth = truth[None]
            if truth_index is not None:
                raise ValueError('truth_index needs a truth stack (T, H, W)')
        n = len(footprints)
        truth_index = (np.zeros(n, np.int64) if truth_index is None
                       else np.ascontiguousarray(truth_index, dtype=np.int64))
        if truth_index.shape != (n,) or (n and (truth_index.min() < 0 or truth_index.max() >= truth.shape[0])):
            raise ValueError(f'truth_index must be ({n},) indices into {truth.shape[0]} truth maps')
        f, (height, width) = footprints, truth.shape[1:]
        if n and not (footprints_fit(f, height, width, self.pixels, self.pixels)  # kernels do not check
                      and f.center_rows.max() < height and f.center_cols.max() < width
                      and f.center_rows.shape[1] == self.pixels):
            raise ValueError(f'footprints do not fit the {height} x {width} truth or the camera')
        return truth, truth_index
