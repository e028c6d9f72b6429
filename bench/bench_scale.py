"""Capacity: N replicas x M sessions on one private Redis, per durability mode.

Each configuration streams M sessions at `--fps` each (WebSocket, lossless, paced, one frame in
flight per session) through N replicas (`python -m api`, `--pool-size` workers each); a session
stays on one replica, as nginx's hash on the session id keeps it. Measured per configuration:

- CPU per frame: the CPU time of every replica's processes (API + workers) over the frames
  tracked, and Redis' own CPU (INFO used_cpu_user + used_cpu_sys) per frame;
- Redis bytes received per frame (INFO total_net_input_bytes) and Redis memory per session
  (INFO used_memory, sessions open against none);
- p50 / p99 of the client's round trip, and the frames per second achieved.

docs/SCALING.md derives its capacity table from these numbers.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_scale.py [--replicas 1 --replicas 2]
        [--sessions 2 --sessions 4] [--fps 10] [--frames 60] [--preset full] [--pool-size 2]
        [--json out.json]

It starts its own redis-server (a free port, nothing on disk) and replicas, and stops them after.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))

from bench_service import REPO, Service, _proc_cpu_s, _tree, create, load_frames, pct  # noqa: E402

sys.path.insert(0, str(REPO))
from service.framing import encode_message  # noqa: E402
from tools.redis_server import PrivateRedis  # noqa: E402


class BenchRedis(PrivateRedis):
    """The bench's own redis-server (tools.redis_server), with the INFO figures it reports."""

    def __init__(self):
        try:
            super().__init__()
        except FileNotFoundError as exc:
            raise SystemExit(str(exc)) from None
        import redis

        self.client = redis.Redis(port=self.port)

    def stats(self) -> dict[str, float]:
        info = self.client.info()
        return {
            "input_bytes": float(info["total_net_input_bytes"]),
            "cpu_s": float(info["used_cpu_user"]) + float(info["used_cpu_sys"]),
            "used_memory": float(info["used_memory"]),
        }


async def stream(url: str, sid: str, frames: list[bytes], fps: float, rtts: list[float]) -> None:
    """One session's frames at `fps` (one in flight; a late frame is sent at once, not skipped)."""
    from websockets.asyncio.client import connect

    ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream?mode=lossless"
    period = 1.0 / fps
    async with connect(ws_url, compression=None, max_size=2**23) as ws:
        json.loads(await ws.recv())  # hello
        start = time.perf_counter()
        for i in range(1, len(frames)):
            delay = start + (i - 1) * period - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            t0 = time.perf_counter()
            await ws.send(encode_message({"type": "frame", "seq": i}, frames[i]))
            msg = json.loads(await ws.recv())
            if msg["type"] != "result":
                raise RuntimeError(f"unexpected message {msg}")
            rtts.append((time.perf_counter() - t0) * 1000)


def measure(
    replicas: list[Service], redis: BenchRedis, sessions: int, durability: str, args, frames, box
) -> dict:
    config = {"preset": args.preset}
    base = redis.stats()
    sids = [
        (
            replicas[i % len(replicas)].url,
            create(replicas[i % len(replicas)].url, frames[0], box, config, durability),
        )
        for i in range(sessions)
    ]
    opened = redis.stats()
    pids = [pid for r in replicas for pid in _tree(r.proc.pid)]
    cpu0 = sum(_proc_cpu_s(p) for p in pids)
    rtts: list[float] = []
    t0 = time.perf_counter()

    async def all_streams():
        await asyncio.gather(*(stream(url, sid, frames, args.fps, rtts) for url, sid in sids))

    asyncio.run(all_streams())
    wall = time.perf_counter() - t0
    cpu = sum(_proc_cpu_s(p) for p in pids) - cpu0
    done = redis.stats()
    tracked = sessions * (len(frames) - 1)
    import httpx

    for url, sid in sids:  # the next configuration counts its own sessions only
        httpx.delete(f"{url}/v1/sessions/{sid}", timeout=30)
    return {
        "replicas": len(replicas),
        "sessions": sessions,
        "durability": durability,
        "frames": tracked,
        "fps_achieved": tracked / wall,
        "service_cpu_ms_per_frame": 1000 * cpu / tracked,
        "redis_cpu_ms_per_frame": 1000 * (done["cpu_s"] - opened["cpu_s"]) / tracked,
        "redis_bytes_per_frame": (done["input_bytes"] - opened["input_bytes"]) / tracked,
        "redis_memory_per_session": (opened["used_memory"] - base["used_memory"]) / sessions,
        "rtt_p50": pct(rtts, 50),
        "rtt_p99": pct(rtts, 99),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--replicas", type=int, action="append", help="replica counts (default 1 and 2)")
    ap.add_argument("--sessions", type=int, action="append", help="session counts (default 2 and 4)")
    ap.add_argument("--fps", type=float, default=10.0, help="frames per second per session (default 10)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sequence", default="bag")
    ap.add_argument("--preset", default="full")
    ap.add_argument("--pool-size", type=int, default=2)
    ap.add_argument("--durability", action="append", choices=("every_frame", "checkpoint"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    replica_counts = sorted(set(args.replicas or [1, 2]))
    session_counts = sorted(set(args.sessions or [2, 4]))
    durabilities = args.durability or ["every_frame", "checkpoint"]
    frames, box = load_frames(args.sequence, args.frames)
    print(f"# load average at start: {os.getloadavg()[0]:.1f}; cpus {os.cpu_count()}")
    print(
        f"# {args.sequence}: {len(frames)} frames at 640x480, preset {args.preset}, pool {args.pool_size} "
        f"per replica, {args.fps:g} fps per session"
    )
    redis = BenchRedis()
    services: list[Service] = []
    rows = []
    try:
        env = {
            "TRACKER_REDIS_URL": redis.url,
            "TRACKER_POOL_SIZE": str(args.pool_size),
            "TRACKER_MAX_SESSIONS": "256",
        }
        services = [Service(env) for _ in range(max(replica_counts))]
        for n in replica_counts:
            for m in session_counts:
                for durability in durabilities:
                    rows.append(measure(services[:n], redis, m, durability, args, frames, box))
                    r = rows[-1]
                    print(
                        f"  {n} replicas x {m} sessions, {durability}: {r['fps_achieved']:.1f} frames/s, "
                        f"p50 {r['rtt_p50']:.1f} ms",
                        flush=True,
                    )
    finally:
        for s in services:
            s.stop()
        redis.stop()
    print(
        "\n| replicas | sessions | durability | frames/s | service CPU ms/frame | Redis CPU ms/frame "
        "| Redis bytes/frame | Redis memory/session | rtt p50 / p99 ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['replicas']} | {r['sessions']} | {r['durability']} | {r['fps_achieved']:.1f} "
            f"| {r['service_cpu_ms_per_frame']:.1f} | {r['redis_cpu_ms_per_frame']:.3f} "
            f"| {r['redis_bytes_per_frame']:,.0f} | {r['redis_memory_per_session']:,.0f} "
            f"| {r['rtt_p50']:.1f} / {r['rtt_p99']:.1f} |"
        )
    for durability in durabilities:
        mine = [r for r in rows if r["durability"] == durability]
        print(
            f"# {durability}: median over configurations: service CPU "
            f"{statistics.median(r['service_cpu_ms_per_frame'] for r in mine):.1f} ms/frame, Redis "
            f"{statistics.median(r['redis_bytes_per_frame'] for r in mine):,.0f} B/frame and "
            f"{statistics.median(r['redis_cpu_ms_per_frame'] for r in mine):.3f} CPU-ms/frame, "
            f"{statistics.median(r['redis_memory_per_session'] for r in mine):,.0f} B/session"
        )
    print(f"# load average at end: {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(
            json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
