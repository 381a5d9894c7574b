"""Benchmark the ADR encoders on real environment maps, 1 CPU thread.

Maps: two datasets collected by ``collect_maps_cli.collect_env_maps`` (baseline planners random /
lawnmower / greedy mixed, scenarios strip / corner / middle_strip / random_field, the full-resolution
``(4, 493, 493)`` ``features.MAP_CHANNELS`` of random UAVs at random steps): a fit set and a held-out set
flown with another seed, i.e. other missions. Pass ``--dataset`` / ``--heldout`` to reuse collected ones.

Figures:
- fit time and peak RSS per encoder: each fitted by the ``fit_encoder`` CLI in its own spawned process;
- encode latency per decision (one map set) and per batch of 256, on 1 thread, target <= 2 ms per
  decision; next to it, the cost of building one UAV's full-resolution map channels (``map_channels``),
  which a learned encoder needs first;
- per scenario, on the held-out maps: reconstruction MSE and explained variance of every encoder at the
  encoders' 32 x 32 input resolution (``none`` = its 11 x 11 output upsampled), MSE under erasure for ae/uae;
- the adaptive choice per scenario (``select_encoder_cli.select_per_scenario``: measured on one half of each
  scenario's held-out maps, validated on the other half).

    bash scripts/run_benchmarks.sh     # or: source scripts/env.sh && python bench/bench_encoders.py

Writes ``bench-results/encoders.json`` (benchlib.write_report: machine info, CPU count, library versions).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import multiprocessing
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from benchlib import time_call, write_report  # noqa: E402

from uav_ipp_agent.encoders import ENCODER_KINDS, load_map_encoder  # noqa: E402
from uav_ipp_agent.mission import load_mission  # noqa: E402
from uav_ipp_sim.batched_world import BatchedMissions  # noqa: E402
from uav_ipp_train.adr.encoder_fitting import downsample_maps, erase_regions, heldout_erasure_masks, resolve_preset  # noqa: E402
from uav_ipp_train.adr.encoder_selection import heldout_explained_variance, none_reconstruction  # noqa: E402
from uav_ipp_train.adr.map_collection import collect_env_maps  # noqa: E402
from uav_ipp_train.adr.map_dataset import MapDataset  # noqa: E402
from uav_ipp_train.adr.select_encoder_cli import format_table, select_per_scenario  # noqa: E402


def proc_status_mib(field: str) -> float:
    """``VmRSS`` (resident now) or ``VmHWM`` (resident peak of this process image) in MiB."""
    with open('/proc/self/status') as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ':')) / 1024


class PeakSampler(threading.Thread):
    """Samples a /proc/self/status field every ``interval`` s and keeps its maximum (MiB)."""

    def __init__(self, field: str, interval: float = 0.01):
        super().__init__(daemon=True)
        self.field, self.interval, self.peak = field, interval, proc_status_mib(field)
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.interval):
            self.peak = max(self.peak, proc_status_mib(self.field))

    def stop(self) -> float:
        self._stop_event.set()
        self.join()
        return max(self.peak, proc_status_mib(self.field))


def fit_worker(cli_args: list[str], queue) -> None:
    """Runs in a spawned process: the fit_encoder CLI on 1 thread; reports its time and peak memory.

    ``peak_rss_mib`` (VmHWM) counts the dataset's memory-mapped pages that the fit touched (clean file
    pages the kernel can drop); ``peak_anon_rss_mib`` (sampled RssAnon) is the memory the fit allocated.
    """
    from uav_ipp_train.adr.fit_encoder_cli import main as fit_encoder_main

    rss_before, anon_before = proc_status_mib('VmRSS'), proc_status_mib('RssAnon')
    sampler = PeakSampler('RssAnon')
    sampler.start()
    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        status = fit_encoder_main([*cli_args, '--threads', '1', '--no-progress'])
    fit_seconds = time.perf_counter() - started
    # VmHWM, not getrusage's ru_maxrss: the latter keeps the spawning parent's peak across exec.
    queue.put({'status': status, 'fit_seconds': fit_seconds, 'rss_before_fit_mib': rss_before,
               'peak_rss_mib': proc_status_mib('VmHWM'), 'anon_rss_before_fit_mib': anon_before,
               'peak_anon_rss_mib': sampler.stop()})


def fit_in_subprocess(cli_args: list[str]) -> dict:
    spawn = multiprocessing.get_context('spawn')
    queue = spawn.Queue()
    worker = spawn.Process(target=fit_worker, args=(cli_args, queue))
    worker.start()
    try:
        stats = queue.get(timeout=1800)
    finally:
        worker.join()
    if stats['status'] != 0 or worker.exitcode != 0:
        raise RuntimeError(f"fit_encoder {' '.join(cli_args)} failed (status {stats['status']})")
    return stats


def interleaved_latency(functions: dict, rounds: int, calls_per_round: int) -> dict:
    """Per-call seconds of each function, timed in interleaved rounds so that load from other processes on
    a shared machine hits every function alike: ``{name: {median_s, p90_s, min_s}}``."""
    samples: dict = {name: [] for name in functions}
    for function in functions.values():
        function()  # warm-up (lazy allocations, area matrices)
    for _ in range(rounds):
        for name, function in functions.items():
            for _ in range(calls_per_round):
                t0 = time.perf_counter()
                function()
                samples[name].append(time.perf_counter() - t0)
    return {name: {'median_s': float(np.median(s)), 'p90_s': float(np.percentile(s, 90)), 'min_s': float(min(s))}
            for name, s in samples.items()}


def collect(path: Path, n_missions: int, seed: int, maps_per_mission: int) -> MapDataset:
    return collect_env_maps(path, load_mission(), n_missions, maps_per_mission=maps_per_mission, seed=seed,
                            progress=False)


def map_channels_latency(repeats: int, seed: int) -> dict:
    """Seconds to build one UAV's (4, 493, 493) map channels in a mission halfway through its budget."""
    missions = BatchedMissions(load_mission(), n_envs=1)
    missions.reset([seed])
    rng = np.random.default_rng(seed)
    for _ in range(missions.budget // 2):
        masks = missions.action_masks()[0]
        missions.step(np.array([[rng.choice(np.flatnonzero(m)) for m in masks]]))
    return time_call(lambda: missions.map_channels(0, 1), repeats)


def per_scenario_reconstruction(encoders: dict, heldout_small: np.ndarray, labels: list[str]) -> dict:
    """Held-out MSE / explained variance per scenario (and all pooled) of every encoder at 32 x 32."""
    preset = resolve_preset('cpu')
    labels_array = np.asarray(labels)
    groups = {label: np.flatnonzero(labels_array == label) for label in sorted(set(labels))}
    groups['all'] = np.arange(len(labels))
    out = {}
    for label, idx in groups.items():
        maps = torch.from_numpy(heldout_small[idx])
        erased = erase_regions(maps, heldout_erasure_masks(len(maps), maps.shape[-1], preset, 0),
                               preset.uae_erase_value)
        entry = {'n_maps': int(len(idx))}
        for kind, encoder in encoders.items():
            recon = none_reconstruction(maps) if kind == 'none' else encoder.reconstruct(maps)
            entry[kind] = {'mse': float(((recon - maps) ** 2).mean()),
                           'explained_variance': heldout_explained_variance(recon, maps),
                           'mse_per_channel': ((recon - maps) ** 2).mean(dim=(0, 2, 3)).tolist()}
            if kind in ('ae', 'uae'):
                entry[kind]['erased_mse'] = float(((encoder.reconstruct(erased) - maps) ** 2).mean())
        out[label] = entry
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--dataset', help='reuse this fit dataset instead of collecting one')
    parser.add_argument('--heldout', help='reuse this held-out dataset instead of collecting one')
    parser.add_argument('--fit-missions', type=int, default=160, help='missions of the fit set (x4 maps)')
    parser.add_argument('--heldout-missions', type=int, default=48, help='missions of the held-out set (x4 maps)')
    parser.add_argument('--epochs', type=int, default=25, help='ae / uae epochs (cpu preset otherwise)')
    parser.add_argument('--decision-repeats', type=int, default=200)
    parser.add_argument('--batch-repeats', type=int, default=3)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    started = time.perf_counter()
    figures: dict = {'config': vars(args), 'torch_threads': torch.get_num_threads(), 'encoders': {}}

    with tempfile.TemporaryDirectory(prefix='bench-encoders-') as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        fit_set = MapDataset.open(args.dataset) if args.dataset else collect(tmp / 'fit', args.fit_missions,
                                                                             args.seed, 4)
        heldout_set = MapDataset.open(args.heldout) if args.heldout else collect(
            tmp / 'heldout', args.heldout_missions, args.seed + 1, 4)
        figures['collect_seconds'] = time.perf_counter() - t0
        figures['datasets'] = {name: {'n_maps': len(d), 'map_shape': list(d.map_shape),
                                      'scenario_counts': d.scenario_counts(), 'dtype': d.metadata['dtype']}
                               for name, d in (('fit', fit_set), ('heldout', heldout_set))}
        print(f"datasets: {len(fit_set)} fit + {len(heldout_set)} held-out map sets of {fit_set.map_shape} "
              f"({figures['collect_seconds']:.1f} s to collect)")

        encoders = {}
        grid_size = fit_set.map_shape[-1]
        for kind in ENCODER_KINDS:
            artifact = tmp / f'{kind}.npz'
            stats = fit_in_subprocess(['--kind', kind, '--dataset', str(fit_set.path), '--out', str(artifact),
                                       '--seed', str(args.seed), '--epochs', str(args.epochs)])
            encoders[kind] = load_map_encoder(artifact, grid_size, expected_kind=kind)  # the actor's contract
            figures['encoders'][kind] = {'output_shape': list(encoders[kind].output_shape),
                                         'artifact_bytes': artifact.stat().st_size, **stats}
            print(f"fit {kind:4s}: {stats['fit_seconds']:6.1f} s, peak anonymous RSS {stats['peak_anon_rss_mib']:.0f}"
                  f" MiB (before fit {stats['anon_rss_before_fit_mib']:.0f}), peak RSS with mapped dataset pages "
                  f"{stats['peak_rss_mib']:.0f} MiB")

        one_decision = heldout_set.read([0])[0]
        batch = heldout_set.read(np.arange(256) % len(heldout_set))
        rounds = 10
        decisions = interleaved_latency({k: functools.partial(e.encode, one_decision) for k, e in encoders.items()},
                                        rounds, max(1, args.decision_repeats // rounds))
        batches = interleaved_latency({k: functools.partial(e.encode, batch) for k, e in encoders.items()},
                                      args.batch_repeats, 1)
        for kind in encoders:
            decision, per_batch = decisions[kind], batches[kind]
            figures['encoders'][kind].update({
                'decision_ms_median': decision['median_s'] * 1e3, 'decision_ms_p90': decision['p90_s'] * 1e3,
                'decision_ms_min': decision['min_s'] * 1e3, 'batch256_ms_median': per_batch['median_s'] * 1e3,
                'batch256_ms_per_map': per_batch['median_s'] * 1e3 / 256,
                'meets_2ms_target': decision['median_s'] * 1e3 <= 2.0})
        del batch
        channels = map_channels_latency(args.decision_repeats // 4, args.seed)
        figures['map_channels_ms_median'] = channels['median_s'] * 1e3

        size = encoders['pca'].downsample_size
        heldout_small, _ = downsample_maps(heldout_set, size)
        figures['heldout_reconstruction'] = per_scenario_reconstruction(encoders, heldout_small, heldout_set.labels)
        figures['selection'] = select_per_scenario(heldout_small, heldout_set.labels, encoders['pca'],
                                                   autoencoders={'ae': encoders['ae'], 'uae': encoders['uae']},
                                                   seed=args.seed,
                                                   block=heldout_set.metadata['info'].get('maps_per_mission', 1))

    figures['total_seconds'] = time.perf_counter() - started
    print(f"\n{'encoder':8s} {'out shape':>12s} {'decision ms':>12s} {'p90':>6s} {'batch256 ms':>12s} "
          f"{'fit s':>7s} {'anon MiB':>9s}")
    for kind, entry in figures['encoders'].items():
        print(f"{kind:8s} {str(tuple(entry['output_shape'])):>12s} {entry['decision_ms_median']:12.3f} "
              f"{entry['decision_ms_p90']:6.3f} {entry['batch256_ms_median']:12.1f} {entry['fit_seconds']:7.1f} "
              f"{entry['peak_anon_rss_mib']:9.0f}")
    print(f"(building one UAV's map channels: {figures['map_channels_ms_median']:.2f} ms)")
    print(f'\nheld-out MSE / explained variance at {size}x{size}:')
    print(f"{'scenario':22s} " + ' '.join(f'{kind:>15s}' for kind in ENCODER_KINDS))
    for label, entry in figures['heldout_reconstruction'].items():
        print(f'{label:22s} ' + ' '.join(f"{entry[k]['mse']:8.5f} {entry[k]['explained_variance']:6.3f}"
                                         for k in ENCODER_KINDS))
    print('\nadaptive choice (selection half; validated on the other half):')
    print(format_table(figures['selection']))
    print(f"\ntotal {figures['total_seconds']:.0f} s")
    write_report('encoders', figures)
    return 0


if __name__ == '__main__':
    sys.exit(main())
