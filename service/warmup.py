"""`python -m service.warmup`: fill numba's kernel cache ahead of time, the way a worker fills it.

It runs the worker's own warm-up (`service.step.warm_worker`: every numba kernel compiled, one init
+ update of the default tracker, the full-deep backbone opened) in the worker's environment, so
the kernels land in NUMBA_CACHE_DIR (or next to the sources without it) and a later worker only
loads them. The Dockerfile runs it at image build time into the cache the image ships, and
`make run` runs it once into `.numba_cache`; a fresh replica then starts in seconds instead of
spending about 50 CPU-seconds compiling (bench/bench_startup.py, docs/BENCHMARKS.md). numba keys
each cached kernel by the source file and the CPU it was compiled for: on another CPU model the
kernels are compiled again, once, into the same directory.
"""

from __future__ import annotations

import os
import time

from service.worker import THREAD_ENV


def main() -> None:
    os.environ.update(THREAD_ENV)  # before numpy / numba load, as in a worker
    started = time.perf_counter()
    from service.step import warm_worker

    warm_worker()
    where = os.environ.get("NUMBA_CACHE_DIR") or "next to the sources (__pycache__)"
    print(f"numba kernels cached in {where} ({time.perf_counter() - started:.1f} s)")


if __name__ == "__main__":
    main()
