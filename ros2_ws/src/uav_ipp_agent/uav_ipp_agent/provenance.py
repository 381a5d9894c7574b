"""Where a number was computed: the CPU and the source revision that artifacts, checkpoints, run records and
benchmark reports record.

Kept free of torch and numba so that any process (a benchmark, a node) can name its machine cheaply."""
from __future__ import annotations

import functools
import os
import platform
import subprocess


def cpu_description() -> str:
    """The CPU's model and vector extensions: numba compiles for the host and torch picks its CPU kernels at run
    time, so the same seed on another CPU can differ in the last bits (docs/experiments/README.md, strip at 160
    cycles)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                key, _, value = line.partition(':')
                if key.strip() == 'model name':
                    model = value.strip()
                elif key.strip() == 'flags':
                    flags = set(value.split())
                    break
    except OSError:
        pass
    simd = [name for name in ('sse4_2', 'avx', 'avx2', 'fma', 'avx512f', 'avx512_vnni', 'amx_tile') if name in flags]
    return ' '.join([model, *simd])


@functools.lru_cache(maxsize=1)
def source_revision() -> dict | None:
    """{'commit': the git commit of the checkout this code runs from, 'dirty': whether tracked files differ from
    it}; None when the code is not in a git checkout (an installed package) or git is missing."""
    here = os.path.dirname(os.path.realpath(__file__))
    try:
        head = subprocess.run(['git', '-C', here, 'rev-parse', 'HEAD'], capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        status = subprocess.run(['git', '-C', here, 'status', '--porcelain', '--untracked-files=no'],
                                capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return {'commit': head.stdout.strip(), 'dirty': status.returncode != 0 or bool(status.stdout.strip())}
