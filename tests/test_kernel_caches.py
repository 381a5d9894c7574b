"""scripts/clear_stale_kernel_caches.py: numba's on-disk cache does not notice a change in another module that a
cached kernel inlines, and setup removes the caches when the packages' sources change (the script's doc)."""
import os
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / 'scripts' / 'clear_stale_kernel_caches.py'

HELPER = """
import numba


@numba.njit(cache=True, inline='always')
def helper():
    return {value}
"""
KERNEL = """
import numba

from .helper import helper


@numba.njit(cache=True)
def kernel():
    return helper()
"""


def fake_repo(root: pathlib.Path) -> pathlib.Path:
    """A repository layout with both packages; uav_ipp_agent holds a cached kernel that inlines another module."""
    for name in ('uav_ipp_agent', 'uav_ipp_sim'):
        package = root / 'ros2_ws' / 'src' / name / name
        package.mkdir(parents=True)
        (package / '__init__.py').write_text('')
    agent = root / 'ros2_ws' / 'src' / 'uav_ipp_agent' / 'uav_ipp_agent'
    (agent / 'helper.py').write_text(HELPER.format(value=1))
    (agent / 'kernel.py').write_text(KERNEL)
    return agent


def run_kernel(root: pathlib.Path) -> int:
    code = 'from uav_ipp_agent.kernel import kernel; print(kernel())'
    env = {k: v for k, v in os.environ.items() if k != 'NUMBA_CACHE_DIR'}   # the caches beside the sources
    env['PYTHONPATH'] = str(root / 'ros2_ws' / 'src' / 'uav_ipp_agent')
    result = subprocess.run([sys.executable, '-c', code], cwd=root, capture_output=True, text=True, timeout=120,
                            env=env)
    assert result.returncode == 0, result.stderr
    return int(result.stdout.split()[-1])


def clear(root: pathlib.Path) -> str:
    result = subprocess.run([sys.executable, str(SCRIPT), str(root)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_a_changed_inlined_helper_runs_stale_until_setup_clears_the_caches(tmp_path):
    agent = fake_repo(tmp_path)
    assert clear(tmp_path) == ''                      # nothing cached yet: only the digest is kept
    assert run_kernel(tmp_path) == 1
    assert list((agent / '__pycache__').glob('kernel.*.nbi'))
    (agent / 'helper.py').write_text(HELPER.format(value=2))
    assert run_kernel(tmp_path) == 1                  # numba's limitation: kernel.py did not change, its cache is used
    assert 'cache files removed' in clear(tmp_path)
    assert run_kernel(tmp_path) == 2                  # recompiled from the sources
    assert clear(tmp_path) == ''                      # unchanged sources: the fresh caches stay
    assert list((agent / '__pycache__').glob('kernel.*.nbc'))


def test_caches_kept_before_any_digest_are_removed_and_a_sim_change_clears_both_packages(tmp_path):
    agent = fake_repo(tmp_path)
    sim_cache = tmp_path / 'ros2_ws' / 'src' / 'uav_ipp_sim' / 'uav_ipp_sim' / '__pycache__'
    for cache in (agent / '__pycache__', sim_cache):
        cache.mkdir()
        (cache / 'old.kernel-1.py311.nbi').write_bytes(b'')
        (cache / 'old.kernel-1.py311.1.nbc').write_bytes(b'')
    assert 'setup: 4 numba kernel cache files removed' in clear(tmp_path)
    for cache in (agent / '__pycache__', sim_cache):
        (cache / 'kept.kernel-1.py311.nbi').write_bytes(b'')
    assert clear(tmp_path) == ''
    (sim_cache.parent / 'metrics.py').write_text('X = 1\n')
    assert 'setup: 2 numba kernel cache files removed' in clear(tmp_path)
    assert not list(agent.glob('__pycache__/*.nbi')) and not list(sim_cache.glob('*.nbi'))
