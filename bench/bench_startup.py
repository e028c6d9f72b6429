"""Seconds from process start to ready, with a cold and a warm numba cache (issue 11, item 5).

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_startup.py [--runs 3] [--pool-size 2]
        [--replicas 1] [--cache-dir DIR [--warm-only]] [--json out.json]

Each run starts `python -m api` (tools/soak.py's Service: memory store, every other setting at
its default) and polls `/readyz` every 20 ms until it answers 200; the time printed is from just
before the process was spawned to that answer, so it covers the interpreter, the imports, the
worker pool's warm-up (numba kernels, one tracker init + update, the full-deep backbone) and
uvicorn binding its port. The service answers nothing before it is ready (the pool warms up in the
lifespan, before uvicorn listens), so every poll before that is a refused connection.

- cold: NUMBA_CACHE_DIR is a fresh empty directory, so every kernel is compiled, as in a container
  started from an image without a shipped cache;
- warm: NUMBA_CACHE_DIR is the directory the cold run filled (`--cache-dir` to point at another
  one, e.g. the image's or `make run`'s `.cache/numba`).

`--replicas 2` starts two services at once on the same cores, as `docker compose up` does, and
reports the slower one. CPU seconds (user + system of the process and its workers, from /proc while they still run) are
summed over the replicas, are printed beside the wall time: on a machine with more cores than the pool, wall time alone would
hide what a replica on 2 cores pays.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tools")]

from soak import Service  # noqa: E402

POLL_S = 0.02


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU of these processes so far (their finished children excluded)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def start_once(cache_dir: str, pool_size: int, replicas: int, timeout_s: float = 300.0) -> dict[str, float]:
    """Start `replicas` services at once on one cache; the slowest one's time to ready and the
    CPU seconds of all of them."""
    t0 = time.perf_counter()
    env = {
        "TRACKER_REDIS_URL": "",
        "TRACKER_POOL_SIZE": str(pool_size),
        "NUMBA_CACHE_DIR": cache_dir,
        "OMP_NUM_THREADS": "1",
    }
    services = [Service(env) for _ in range(replicas)]
    pending, cpu_s, ready_s = list(services), 0.0, 0.0
    try:
        while pending:
            for service in list(pending):
                if service.proc.poll() is not None:
                    raise SystemExit(f"service exited:\n{Path(service.log.name).read_text()[-3000:]}")
                try:
                    if httpx.get(service.url + "/readyz", timeout=1).status_code == 200:
                        ready_s = time.perf_counter() - t0
                        cpu_s += cpu_seconds(list(service.processes().values()))
                        pending.remove(service)
                except httpx.HTTPError:
                    pass
            if time.perf_counter() - t0 > timeout_s:
                raise SystemExit(f"not ready after {timeout_s} s")
            time.sleep(POLL_S)
    finally:
        for service in services:
            service.stop()
    return {"ready_s": ready_s, "cpu_s": cpu_s}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", type=int, default=3, help="starts per cache state")
    parser.add_argument("--pool-size", type=int, default=2, help="TRACKER_POOL_SIZE (the default is 2)")
    parser.add_argument("--replicas", type=int, default=1, help="services started at once (compose starts 2)")
    parser.add_argument(
        "--cache-dir", default="", help="warm runs use this cache instead of the cold runs' one"
    )
    parser.add_argument("--warm-only", action="store_true", help="skip the cold starts (needs --cache-dir)")
    parser.add_argument("--json", default="", help="write the numbers here too")
    args = parser.parse_args()
    if args.warm_only and not args.cache_dir:
        parser.error("--warm-only needs --cache-dir (a cache that is already warm)")

    print(
        f"cores: {os.cpu_count()}  pool_size: {args.pool_size}  replicas: {args.replicas}"
        f"  load average: {os.getloadavg()[0]:.2f}"
    )
    runs: dict[str, list[dict[str, float]]] = {"cold": [], "warm": []}
    with tempfile.TemporaryDirectory(prefix="bench-numba-") as scratch:
        for i in range(0 if args.warm_only else args.runs):
            cold_dir = Path(scratch) / f"cold-{i}"  # empty for every cold start
            runs["cold"].append(start_once(str(cold_dir), args.pool_size, args.replicas))
            print(
                f"cold {i + 1}: {runs['cold'][-1]['ready_s']:.2f} s ({runs['cold'][-1]['cpu_s']:.1f} CPU-s)"
            )
        warm_dir = args.cache_dir or str(Path(scratch) / "cold-0")
        for i in range(args.runs):
            runs["warm"].append(start_once(warm_dir, args.pool_size, args.replicas))
            print(
                f"warm {i + 1}: {runs['warm'][-1]['ready_s']:.2f} s ({runs['warm'][-1]['cpu_s']:.1f} CPU-s)"
            )
    summary = {
        kind: {
            "ready_s_median": statistics.median(r["ready_s"] for r in rs),
            "ready_s_max": max(r["ready_s"] for r in rs),
            "cpu_s_median": statistics.median(r["cpu_s"] for r in rs),
        }
        for kind, rs in runs.items()
        if rs
    }
    for kind, s in summary.items():
        print(
            f"{kind}: ready in {s['ready_s_median']:.2f} s median, {s['ready_s_max']:.2f} s max,"
            f" {s['cpu_s_median']:.1f} CPU-s median"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
