"""The Redis store's per-frame commit, timed as the service makes it: one small-record commit
(durability `checkpoint` between two checkpoints: no blob, the result record and the counters)
every `--pause-ms`, through the lean RESP pipeline the store uses on a single Redis and through
redis-py's asyncio pipeline, which it used before (and still uses on a Cluster). Redis' own CPU
per commit comes from its INFO cpu counters (the whole server: run it on a quiet Redis).

A pause of 28 ms is what the API process waits for a worker between two commits; with no pause
the loop is tight and everything stays in the caches. Prints p50 / p90 per transport and pause.

    .venv/bin/python bench/bench_store_commit.py [--redis-url redis://127.0.0.1:6379/0]
        [--commits 150] [--rounds 2] [--pause-ms 0 --pause-ms 28]
"""

from __future__ import annotations

import argparse
import asyncio
import secrets
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.stores.redis import RedisStore

# A one-target result record as the service stores it (the values do not matter, the size does).
LAST = {
    "type": "result",
    "session_id": "x" * 22,
    "seq": 0,
    "targets": [
        {
            "target_id": "t0",
            "box": [301.25, 140.5, 72.125, 95.75],
            "confidence": 0.8734,
            "psr": 12.345,
            "state": "tracking",
            "scale": 1.0234,
            "model_updated": True,
            "age": 57,
        }
    ],
    "latency_ms": {"queue": 0.31, "decode": 1.01, "track": 26.2, "state_codec": 0.0, "return": 0.4},
}


def redis_cpu_s(url: str) -> float:
    """Redis' own CPU time so far (INFO cpu: user + system of the server process)."""
    import redis

    info = redis.Redis.from_url(url).info("cpu")
    return float(info["used_cpu_user"]) + float(info["used_cpu_sys"])


async def run(url: str, transport: str, pause_s: float, commits: int) -> tuple[list[float], float]:
    """(each commit's time in the API process, us; Redis' CPU per commit, us)."""
    store = RedisStore(
        url, prefix=f"bench-commit-{secrets.token_hex(3)}", socket_timeout_s=2.0, tombstone_grace_ms=1000
    )
    if transport == "redis-py":
        store._lean = None  # the store's own fallback path: redis-py's pipeline
    sid = secrets.token_hex(8)
    meta = {"targets": [{"target_id": "t0", "label": None, "init_box": [1, 2, 3, 4]}], "owner": "bench"}
    rec = await store.create(
        sid, meta=meta, states={"t0": b"\0" * 300_000}, last=LAST, seq=0, ttl_ms=60_000, max_sessions=1000
    )
    ver, times = rec.ver, []
    cpu0 = redis_cpu_s(url)
    try:
        for seq in range(1, commits + 1):
            if pause_s:
                await asyncio.sleep(pause_s)
            t0 = time.perf_counter()
            ver = await store.commit(
                sid, token=None, ver=ver, seq=seq, states={"t0": None}, last=LAST, ttl_ms=60_000
            )
            times.append((time.perf_counter() - t0) * 1e6)
        redis_us = (redis_cpu_s(url) - cpu0) * 1e6 / commits
    finally:
        await store.delete(sid)
        await store.close()
    return times, redis_us


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--commits", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--pause-ms", type=float, action="append")
    args = ap.parse_args(argv)
    pauses = args.pause_ms or [0.0, 28.0]
    import uvloop  # the service's event loop (uvicorn picks it)

    print("| transport | pause | round | commit p50 (us) | p90 | Redis CPU per commit (us) |")
    print("|---|---|---|---|---|---|")
    for r in range(args.rounds):
        for transport in ("lean", "redis-py"):
            for pause in pauses:
                times, redis_us = uvloop.run(run(args.redis_url, transport, pause / 1000, args.commits))
                p90 = sorted(times)[int(0.9 * len(times))]
                print(
                    f"| {transport} | {pause:g} ms | {r} | {statistics.median(times):.0f} | {p90:.0f} "
                    f"| {redis_us:.1f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
