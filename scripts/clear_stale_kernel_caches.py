"""Remove the numba kernel caches of the packages when any of their sources changed since the caches were kept.

Numba's on-disk cache is invalidated only when the cached function's own file changes. A kernel that inlines a
function, or freezes a global (a constant array, say) from another module, keeps running the old code when only
that module changes: numba's "Notes on Caching" list this among the cache's limitations (invalidation does not
see changes to symbols defined in a different file). For example, planners' footprint sums inline
`belief.table_index` and `belief.prefetch_row`, and read `lattice.ACTION_DELTAS`.

So setup keeps a digest of every source file of the packages with cached kernels beside their caches. When the
digest differs (or was never kept), it removes those packages' caches (*.nbi, *.nbc), and the next run compiles
them once. This covers the caches numba keeps beside the sources (the workspace's case). A NUMBA_CACHE_DIR
elsewhere is not touched.

    python scripts/clear_stale_kernel_caches.py [REPO]      # run by scripts/setup.sh
"""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

PACKAGES = ('uav_ipp_agent', 'uav_ipp_sim')   # the packages whose modules hold cached numba kernels
STAMP = 'uav_ipp_kernel_sources.sha256'


def package_dirs(repo: Path) -> list[Path]:
    return [repo / 'ros2_ws' / 'src' / name / name for name in PACKAGES]


def sources_digest(repo: Path) -> str:
    """sha256 over every .py file of the packages (relative path and bytes, in sorted order)."""
    h = hashlib.sha256()
    for directory in package_dirs(repo):
        for path in sorted(directory.glob('*.py')):
            h.update(str(path.relative_to(repo)).encode() + b'\0' + path.read_bytes() + b'\0')
    return h.hexdigest()


def clear_stale(repo: Path) -> int:
    """Remove the kernel caches of every package whose kept digest is not the sources' digest; keep the new one.
    Returns the number of cache files removed. A directory that cannot be written is left as it is."""
    digest = sources_digest(repo)
    removed = 0
    for directory in package_dirs(repo):
        cache = directory / '__pycache__'
        stamp = cache / STAMP
        if stamp.is_file() and stamp.read_text().strip() == digest:
            continue
        try:
            for path in [*cache.glob('*.nbi'), *cache.glob('*.nbc')]:
                path.unlink(missing_ok=True)
                removed += 1
            cache.mkdir(exist_ok=True)
            partial = cache / f'{STAMP}.{os.getpid()}.tmp'
            partial.write_text(digest + '\n')
            os.replace(partial, stamp)
        except OSError as error:
            print(f'clear_stale_kernel_caches: left {cache} as it is ({error})', file=sys.stderr)
    return removed


def main(argv: list[str]) -> int:
    repo = Path(argv[0]).resolve() if argv else Path(__file__).resolve().parents[1]
    removed = clear_stale(repo)
    if removed:
        print(f'setup: {removed} numba kernel cache files removed (the packages\' sources changed)')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
