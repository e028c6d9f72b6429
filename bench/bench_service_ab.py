"""Paired A/B of the service's per-frame overhead between source trees (two commits, say).

Each tree runs its own `python -m api` (Redis store, durability `checkpoint`, pool of 2) side by
side; the rounds alternate between them (the order rotates each round), each round streaming the
same frames of a sequence over one WebSocket (lossless, one frame in flight). An idle service costs
no CPU, so a burst of load from other jobs on this VM's shared cores hits both trees alike, which
separate bench_service.py runs cannot promise: on this VM the same code's overhead moves by
0.5 ms between two quarter-hours.

Per round and pooled over rounds it prints, p50 in ms:
- `round trip` (pooled only): what the client waits for a frame's result;
- `rtt - track - decode`: the client's round trip less the worker's update and its JPEG decode;
- `server`: the service's `total` less the same two (what the replica adds);
- `state_io`: the store's share.
and, per round, which tree was lower.

    git worktree add /tmp/before <commit>       # the other tree (numba compiles on first start)
    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_service_ab.py --tree before=/tmp/before \\
        --tree now=. [--rounds 8] [--frames 60] [--sequence bag] [--preset full] [--pause-ms 0]

`--pause-ms`: a pause before each frame (a paced stream, whose processes wake up cold). The
trees must share this checkout's .venv (each service runs from its own directory, so its own
packages are the ones imported) and each needs `models/` for presets with a deep block.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_service import REPO, Service, load_frames, stream_ws


async def stream(url: str, frames, box, config, pause_s: float) -> list[dict]:
    """bench_service's WebSocket stream (durability `checkpoint`), each frame's row reduced to
    what this bench compares."""
    rows = []
    for r in await stream_ws(url, frames, box, config, "checkpoint", pause_s):
        worker = r["track"] + r["decode"]
        rows.append(
            {
                "rtt": r["rtt"] - worker,
                "server": r["total"] - worker,
                "state_io": r.get("state_io", 0.0),
                "round_trip": r["rtt"],
            }
        )
    return rows


def p50(rows: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tree", action="append", required=True, help="NAME=PATH, two or more")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sequence", default="bag")
    ap.add_argument("--preset", default="full")
    ap.add_argument("--pause-ms", type=float, default=0.0)
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    args = ap.parse_args(argv)
    trees = {}
    for spec in args.tree:
        name, sep, path = spec.partition("=")
        if not sep or not (Path(path) / "api" / "__main__.py").exists():
            ap.error(f"--tree {spec!r}: want NAME=PATH of a checkout of this project")
        trees[name] = Path(path).resolve()
    if len(trees) < 2:
        ap.error("give two or more --tree")
    frames, box = load_frames(args.sequence, args.frames)
    config = {"preset": args.preset}
    print(
        f"# load average at start: {os.getloadavg()[0]:.1f}; {args.sequence}, {len(frames)} frames, {config}"
    )
    services: dict[str, Service] = {}
    prefixes = {name: f"bench-ab-{name}-{secrets.token_hex(3)}" for name in trees}
    pooled: dict[str, list[dict]] = {name: [] for name in trees}
    try:
        for name, path in trees.items():
            env = {
                "TRACKER_POOL_SIZE": "2",
                "TRACKER_MAX_SESSIONS": "64",
                "TRACKER_REDIS_URL": args.redis_url,
                "TRACKER_REDIS_PREFIX": prefixes[name],
            }
            services[name] = Service(env, cwd=path)
        names = list(trees)
        for r in range(args.rounds):
            order = names[r % len(names) :] + names[: r % len(names)]
            got = {}
            for name in order:
                rows = asyncio.run(stream(services[name].url, frames, box, config, args.pause_ms / 1000))
                pooled[name] += rows
                got[name] = rows
            lowest = min(got, key=lambda n: p50(got[n], "rtt"))
            cells = "  ".join(
                f"{n} {p50(got[n], 'rtt'):.2f} (server {p50(got[n], 'server'):.2f}, io {p50(got[n], 'state_io'):.2f})"
                for n in order
            )
            print(f"round {r}: {cells}  lowest: {lowest}", flush=True)
    finally:
        for service in services.values():
            service.stop()
        import redis

        client = redis.Redis.from_url(args.redis_url)
        for prefix in prefixes.values():
            keys = list(client.scan_iter(match=f"{prefix}:*"))
            if keys:
                client.delete(*keys)
    print("\n| tree | round trip p50 | rtt - track - decode p50 | p90 | server p50 | state_io p50 | frames |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in pooled.items():
        xs = sorted(r["rtt"] for r in rows)
        print(
            f"| {name} | {p50(rows, 'round_trip'):.2f} | {p50(rows, 'rtt'):.2f} | {xs[int(0.9 * len(xs))]:.2f} | "
            f"{p50(rows, 'server'):.2f} | {p50(rows, 'state_io'):.2f} | {len(rows)} |"
        )
    print(f"\n(this checkout: {REPO})")


if __name__ == "__main__":
    main()
