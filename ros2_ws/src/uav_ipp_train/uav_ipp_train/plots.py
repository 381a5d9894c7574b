"""Figures of missions: metric curves over the budget, final maps with the UAVs' paths."""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from uav_ipp_agent.atomic_files import atomic_write  # noqa: E402
from uav_ipp_agent.belief import probability  # noqa: E402

METRIC_LABELS = {'roi_entropy': 'ROI weighted entropy (bits)', 'f1': 'F1 (target, p > 0.5)',
                 'rmse': 'RMSE of P(target)', 'covered_area': 'covered area (share)'}


def save_figure(fig, path) -> pathlib.Path:
    """Write a figure as PNG atomically (`atomic_files.atomic_write`)."""
    path = pathlib.Path(path)
    with atomic_write(path) as handle:
        fig.savefig(handle, format='png', dpi=110, bbox_inches='tight')
    plt.close(fig)
    return path


def plot_metric_curves(curves_by_policy: dict, title: str, path) -> pathlib.Path:
    """Mean +- std of each metric vs step, one line per policy."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (name, label) in zip(axes.ravel(), METRIC_LABELS.items()):
        for policy, curves in curves_by_policy.items():
            values = curves.metrics[name]
            steps = np.arange(values.shape[1])
            mean, std = values.mean(axis=0), values.std(axis=0)
            ax.plot(steps, mean, label=policy)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_xlabel('step (actions taken)')
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_map_with_paths(truth: np.ndarray, logodds: np.ndarray, paths: np.ndarray, spacing: float,
                        area_size: float, title: str, path) -> pathlib.Path:
    """Ground truth and fused P(target) side by side, each UAV's lattice path drawn on both.

    paths: (T + 1, N, 3) lattice nodes; markers grow with altitude level."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    extent = (0, area_size, 0, area_size)
    axes[0].imshow(truth, origin='lower', extent=extent, cmap='Greens', vmin=0, vmax=1)
    axes[0].set_title('ground truth (target)')
    image = axes[1].imshow(probability(logodds), origin='lower', extent=extent, cmap='viridis', vmin=0, vmax=1)
    axes[1].set_title('fused belief P(target)')
    fig.colorbar(image, ax=axes[1], fraction=0.046)
    colors = plt.cm.tab10(np.arange(paths.shape[1]) % 10)
    for ax in axes:
        for uav in range(paths.shape[1]):
            xy = paths[:, uav, :2] * spacing
            ax.plot(xy[:, 0], xy[:, 1], '-', color=colors[uav], lw=1.5, label=f'uav{uav}')
            ax.scatter(xy[:, 0], xy[:, 1], s=12 + 18 * paths[:, uav, 2], color=colors[uav], zorder=3)
            ax.plot(*xy[0], 'o', mfc='none', mec=colors[uav], ms=10)
        ax.set_xlabel('x (m, east)')
        ax.set_ylabel('y (m, north)')
    axes[0].legend(loc='upper right', fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, path)
