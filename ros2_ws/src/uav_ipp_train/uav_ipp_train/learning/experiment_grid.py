"""The experiment grid: one cell = (scenario, encoder, seed) = one seeded COMA training run, run serially or as
one Ray task per cell.

Cells are independent: each trains in its own run folder (`experiments.train_run` resumes an unfinished folder
and reuses a finished one), so re-running a grid, serially or on Ray, after a crash or on another cluster,
does only the missing work, and the same seeds give the same policies on either path
(uav_ipp_train/test/test_experiment_grid.py runs a tiny grid both ways and compares the tables).

``ray='auto'`` starts a local Ray on this machine, bound to loopback, with as many CPUs as the machine has;
each cell asks for ``threads`` CPUs, so Ray runs as many cells at once as fit. ``ray=ADDRESS`` joins a running
cluster (``ray start --head`` on one machine, ``ray start --address HEAD:6379`` on the others); its workers need
this workspace set up at the same path (``make setup``), and the run folders must be on storage every node
sees (each task writes its cell's folder; the driver reads them back).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from uav_ipp_train.learning.training import TrainConfig


@dataclass(frozen=True)
class Cell:
    """One training run of the grid."""

    scenario: str
    encoder: str
    seed: int
    run_dir: Path
    config: TrainConfig

    @property
    def label(self) -> str:
        return f'{self.scenario}/{self.encoder}/seed{self.seed}'


def run_cell(cell: Cell) -> str:
    """Train (or resume, or reuse) one cell; the path of its best policy."""
    from uav_ipp_train.learning.experiments import train_run
    return str(train_run(cell.run_dir, cell.config, progress=False))


# Ray turns a node address of 127.0.0.1 into the machine's routable one and its servers listen on every
# interface. With its cluster mode off (the switch Ray keeps for laptops; read at import, and inherited by the
# GCS, raylet and workers it starts) the node's address is loopback and every server binds to it alone.
_RAY_CLUSTER_MODE = 'RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'


def start_ray(address: str, num_cpus: int | None = None):
    """Connect to Ray: 'auto' = a local instance on loopback (this machine's CPUs), else a cluster's address."""
    if address == 'auto':
        os.environ[_RAY_CLUSTER_MODE] = '0'
        os.environ['RAY_USAGE_STATS_ENABLED'] = '0'   # Ray's own default for ray.init; said, not assumed
    import ray
    if ray.is_initialized():
        return ray
    if address == 'auto':
        from ray._private import ray_constants
        ray_constants.ENABLE_RAY_CLUSTER = False   # where ray was imported before the switch was set
        ray.init(address='local', num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                 log_to_driver=False, configure_logging=False)   # 'local': never a cluster named by RAY_ADDRESS
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    return ray


def run_cells(cells: Sequence[Cell], ray_address: str = '', threads: int = 1) -> list[str]:
    """Every cell's policy path, in the order given: serially in this process, or one Ray task per cell."""
    if not ray_address:
        return [run_cell(cell) for cell in cells]
    ray = start_ray(ray_address)
    task = ray.remote(num_cpus=threads, max_retries=1)(run_cell)
    return ray.get([task.remote(cell) for cell in cells])
