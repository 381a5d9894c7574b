"""Where a number was computed: the CPU description that artifacts, checkpoints and benchmark reports record.

Kept free of torch and numba so that any process (a benchmark, a node) can name its machine cheaply."""
from __future__ import annotations

import platform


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
