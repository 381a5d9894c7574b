"""What every benchmark shares: timing helpers and one JSON report per benchmark under bench-results/."""
import importlib.metadata
import json
import os
import pathlib
import platform
import statistics
import time

from uav_ipp_agent.atomic_files import atomic_write

RESULTS_DIR = pathlib.Path(os.environ.get('UAV_IPP_BENCH_DIR',
                                          pathlib.Path(__file__).resolve().parents[1] / 'bench-results'))
LIBRARIES = ['numpy', 'numba', 'torch', 'scikit-learn', 'opencv-python-headless', 'rclpy', 'ros-jazzy-rclpy',
             'pettingzoo']


def machine_info() -> dict:
    """CPU count, platform and the versions of the libraries the figures depend on."""
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    from uav_ipp_agent.provenance import cpu_description, source_revision
    return {'cpu_count': os.cpu_count(), 'cpu_affinity': len(os.sched_getaffinity(0)), 'cpu': cpu_description(),
            'source': source_revision(),
            'platform': platform.platform(), 'python': platform.python_version(), 'libraries': versions}


def time_call(fn, repeats: int, warmup: int = 1) -> dict:
    """Run fn repeatedly; return per-call seconds as median / p10 / p90 / mean / min (the least disturbed)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    samples.sort()
    return {'median_s': statistics.median(samples), 'p10_s': samples[len(samples) // 10],
            'p90_s': samples[min(len(samples) - 1, (9 * len(samples)) // 10)], 'mean_s': statistics.fmean(samples),
            'min_s': samples[0], 'repeats': repeats}


def write_report(name: str, figures: dict) -> pathlib.Path:
    """Write bench-results/<name>.json atomically (figures + machine info) and return its path."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    report = {'benchmark': name, 'time_utc': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()),
              'machine': machine_info(), 'figures': figures}
    path = RESULTS_DIR / f'{name}.json'
    with atomic_write(path, 'w') as handle:
        json.dump(report, handle, indent=2, sort_keys=True)
    print(f'bench: wrote {path}')
    return path
