"""Bursts and overload on one replica, the numbers issue 13 is judged by.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_burst.py [--rounds 3] [--overload-s 30]
        [--redis-url redis://127.0.0.1:6379/0] [--json out.json]

Part A, a fleet reconnecting: one replica with 2 workers and room for 64 sessions (every other
setting at its default), 48 concurrent creates (720x400 JPEGs of the shared `bag` sequence,
default tracker config), then one frame each, `--rounds` times:
  - by a client written against the wire contract alone (plain httpx: a 503 is sent again after
    its Retry-After): first-call success rate, 503s, total time;
  - by the project's AsyncTrackerClient at default settings: errors that reached the caller,
    retries it made, total time.
Part B, sustained overload: a replica with room for 1024 sessions; its capacity C (frames/s,
closed loop, 16 sessions) is measured, then frames arrive open-loop at 3 C for `--overload-s`
seconds, spread over enough sessions that each has one request in flight at most. Reported: the
latency of the 503 answers (p50 / p99 / max) against the configured admission wait, how the
server refused (queue full / timed out), the longest queue seen, the RSS of the API process and
each worker after a 5 s warm-up and at the end, and the time to the first prompt 200 after the
load stops.

It starts its own `python -m api` processes (tools/soak.py's Service) on free loopback ports.
The load runs on uvloop: on the default asyncio loop this client, CPU-starved next to two busy
workers, lagged by up to 0.7 s itself and reported 503s taking 4-10 s that the server had
answered in 2.0-2.1 s (measured with a timing middleware, 2026-12-16, load average 6).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from pathlib import Path

import httpx
import uvloop

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tools"), str(REPO / "bench")]

from bench_service import load_frames  # noqa: E402
from soak import Service, _metric, percentile  # noqa: E402

from client import AsyncTrackerClient, RetryPolicy  # noqa: E402

FLEET = 48
SIZE = (720, 400)


# ---------------------------------------------------------------- part A: a fleet reconnecting


async def contract_camera(client: httpx.AsyncClient, frames, box) -> dict:
    """What a client written against API.md does: create, then one frame; a 503 is sent again
    after its Retry-After (integer seconds)."""
    attempts, refused = 0, 0

    async def send(make):
        nonlocal attempts, refused
        while True:
            attempts += 1
            r = await make()
            if r.status_code != 503:
                r.raise_for_status()
                return r
            refused += 1
            await asyncio.sleep(float(r.headers.get("retry-after", "1")))

    t0 = time.perf_counter()
    r = await send(
        lambda: client.post(
            "/v1/sessions",
            data={"box": ",".join(f"{v:.2f}" for v in box)},
            files={"image": ("f.jpg", frames[0], "image/jpeg")},
        )
    )
    first_try = attempts == 1
    sid = r.json()["session_id"]
    await send(
        lambda: client.post(
            f"/v1/sessions/{sid}/frames",
            params={"seq": 1},
            content=frames[1],
            headers={"content-type": "image/jpeg"},
        )
    )
    await client.delete(f"/v1/sessions/{sid}")
    return {"first_try": first_try, "refused": refused, "s": time.perf_counter() - t0}


async def project_camera(client: AsyncTrackerClient, retries: list, frames, box) -> dict:
    t0 = time.perf_counter()
    try:
        await client.create_session(frames[0], box)
        await client.track(frames[1])
        await client.delete()
        error = None
    except Exception as exc:  # counted: an error that reached the caller
        error = f"{type(exc).__name__}: {exc}"
    finally:
        await client.close()
    return {"retries": len(retries), "error": error, "s": time.perf_counter() - t0}


async def fleet_round(url: str, frames, box, kind: str) -> dict:
    limits = httpx.Limits(max_connections=FLEET + 8, max_keepalive_connections=FLEET + 8)
    if kind == "contract":
        async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
            t0 = time.perf_counter()
            rows = await asyncio.gather(*(contract_camera(client, frames, box) for _ in range(FLEET)))
    else:
        # one client per camera, built before the clock starts (cameras are separate machines)
        retries: list[list] = [[] for _ in range(FLEET)]
        clients = [AsyncTrackerClient(url, retry=RetryPolicy(on_retry=r.append)) for r in retries]
        t0 = time.perf_counter()
        rows = await asyncio.gather(*(project_camera(c, r, frames, box) for c, r in zip(clients, retries)))
    total = time.perf_counter() - t0
    out = {"kind": kind, "total_s": round(total, 2), "slowest_camera_s": round(max(r["s"] for r in rows), 2)}
    if kind == "contract":
        out["first_try_ok"] = sum(r["first_try"] for r in rows)
        out["first_try_rate"] = round(out["first_try_ok"] / FLEET, 3)
        out["refused_503"] = sum(r["refused"] for r in rows)
    else:
        out["errors_to_caller"] = [r["error"] for r in rows if r["error"]]
        out["retries"] = sum(r["retries"] for r in rows)
    return out


# ---------------------------------------------------------------- part B: sustained overload


async def make_sessions(client: httpx.AsyncClient, frames, box, n: int) -> list[str]:
    gate = asyncio.Semaphore(8)

    async def one() -> str:
        async with gate:
            r = await client.post(
                "/v1/sessions",
                data={"box": ",".join(f"{v:.2f}" for v in box)},
                files={"image": ("f.jpg", frames[0], "image/jpeg")},
            )
            r.raise_for_status()
            return r.json()["session_id"]

    return list(await asyncio.gather(*(one() for _ in range(n))))


SESSIONS_PER_HTTP_CLIENT = 16


class FrameLoad:
    """Frames on a set of sessions, one request in flight per session at most. Sessions share
    an httpx client 16 at a time: one pool of a few hundred connections cost this client so
    much CPU (httpcore walks its pool on every request) that its own delays swamped the
    server's answer times."""

    def __init__(self, base_url: str, sids: list[str], frames):
        self.base_url, self.frames = base_url, frames
        self.clients: list[httpx.AsyncClient] = []
        self.client_of: dict[str, httpx.AsyncClient] = {}
        self.idle: list[str] = []
        self.seq: dict[str, int] = {}
        self.add(sids)
        self.ok_s: list[float] = []
        self.refused_s: list[float] = []
        self.other: dict[str, int] = {}
        self.skipped = 0  # arrivals with no idle session: the generator could not keep up

    def add(self, sids: list[str]) -> None:
        for sid in sids:
            if len(self.client_of) % SESSIONS_PER_HTTP_CLIENT == 0:
                self.clients.append(httpx.AsyncClient(base_url=self.base_url, timeout=60))
            self.client_of[sid] = self.clients[-1]
            self.seq[sid] = 0
            self.idle.append(sid)

    async def close(self) -> None:
        for client in self.clients:
            await client.aclose()

    def reset(self) -> None:
        self.ok_s.clear()
        self.refused_s.clear()
        self.other.clear()
        self.skipped = 0

    async def one(self, sid: str) -> None:
        self.seq[sid] += 1
        t0 = time.perf_counter()
        try:
            r = await self.client_of[sid].post(
                f"/v1/sessions/{sid}/frames",
                params={"seq": self.seq[sid]},
                content=self.frames[self.seq[sid] % len(self.frames)],
                headers={"content-type": "image/jpeg"},
            )
            code = r.status_code
        except httpx.HTTPError as exc:
            code = type(exc).__name__
        finally:
            self.idle.append(sid)
        elapsed = time.perf_counter() - t0
        if code == 200:
            self.ok_s.append(elapsed)
        elif code == 503:
            self.refused_s.append(elapsed)
        else:
            self.other[str(code)] = self.other.get(str(code), 0) + 1

    async def closed_loop(self, seconds: float, sessions: int) -> float:
        """Frames per second with `sessions` clients each sending its next frame at once."""
        t_end = time.perf_counter() + seconds

        async def loop(sid):
            while time.perf_counter() < t_end:
                await self.one(sid)

        mine = list(self.seq)[:sessions]
        t0 = time.perf_counter()
        await asyncio.gather(*(loop(sid) for sid in mine))
        self.idle = list(self.seq)  # nothing is in flight now
        return len(self.ok_s) / (time.perf_counter() - t0)

    async def open_loop(self, seconds: float, rate: float) -> None:
        """Arrivals at `rate` per second for `seconds`, then wait for the last answers."""
        tasks: set[asyncio.Task] = set()
        t_next = time.perf_counter()
        t_end = t_next + seconds
        while t_next < t_end:
            await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
            t_next += 1.0 / rate
            if not self.idle:
                self.skipped += 1
                continue
            task = asyncio.create_task(self.one(self.idle.pop(0)))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        await asyncio.gather(*tasks)


async def watch(client: httpx.AsyncClient, stop: asyncio.Event, seen: list[float]) -> None:
    while not stop.is_set():
        seen.append(_metric((await client.get("/metrics")).text, "tracker_pool_queued"))
        await asyncio.sleep(0.5)


async def own_lag(stop: asyncio.Event, lags: list[float]) -> None:
    """How late this client's own event loop wakes up: what it adds to every latency it reports."""
    while not stop.is_set():
        t0 = time.perf_counter()
        await asyncio.sleep(0.01)
        lags.append(time.perf_counter() - t0 - 0.01)


async def overload(service: Service, frames, box, seconds: float) -> dict:
    limits = httpx.Limits(max_connections=2048, max_keepalive_connections=2048)
    async with httpx.AsyncClient(base_url=service.url, timeout=60, limits=limits) as client:
        info = (await client.get("/v1/info")).json()["limits"]
        wait_s = float(info["admission_wait_s"])
        load = FrameLoad(service.url, await make_sessions(client, frames, box, 16), frames)
        capacity = await load.closed_loop(5.0, 16)
        rate = 3.0 * capacity
        # enough sessions that every arrival finds one idle: rate x the longest answer, + margin
        need = math.ceil(rate * (wait_s + 0.5)) + 16
        load.add(await make_sessions(client, frames, box, max(0, min(1000, need) - 16)))
        load.reset()
        await load.open_loop(5.0, rate)  # warm-up: connections, allocator, queues at their size
        rss_start = service.rss_kib()
        before = (await client.get("/metrics")).text
        load.reset()
        stop, queued, lags = asyncio.Event(), [], []
        watcher = asyncio.create_task(watch(client, stop, queued))
        lag_watcher = asyncio.create_task(own_lag(stop, lags))
        await load.open_loop(seconds, rate)
        measured = seconds
        stop.set()
        await watcher
        await lag_watcher
        rss_end = service.rss_kib()
        after = (await client.get("/metrics")).text
        # recovery: the first frame answered 200 with under 50 ms in the queue
        t_stop = time.perf_counter()
        sid = load.idle[0]
        while True:
            load.seq[sid] += 1
            r = await client.post(
                f"/v1/sessions/{sid}/frames",
                params={"seq": load.seq[sid]},
                content=frames[1],
                headers={"content-type": "image/jpeg"},
            )
            if r.status_code == 200 and r.json()["latency_ms"]["queue"] < 50:
                break
            await asyncio.sleep(0.05)
        recovered_s = time.perf_counter() - t_stop
        await load.close()

    def reason(name):
        key = f'tracker_admission_refused_total{{reason="{name}"}}'
        return int(_metric(after, key) - _metric(before, key))

    refused = load.refused_s
    return {
        "capacity_fps": round(capacity, 1),
        "offered_rps": round(rate, 1),
        "sessions": len(load.seq),
        "measured_s": round(measured, 1),
        "admission_wait_s": wait_s,
        "ok": len(load.ok_s),
        "ok_fps": round(len(load.ok_s) / measured, 1),
        "refused_503": len(refused),
        "refused_by": {r: reason(r) for r in ("queue_full", "timed_out", "busy")},
        "other": load.other,
        "skipped_arrivals": load.skipped,
        "latency_503_s": {
            "p50": round(percentile(refused, 0.50), 3),
            "p99": round(percentile(refused, 0.99), 3),
            "max": round(max(refused), 3) if refused else None,
        },
        "p99_503_beyond_wait_ms": round(1000 * (percentile(refused, 0.99) - wait_s), 1),
        "latency_200_s": {
            "p50": round(percentile(load.ok_s, 0.5), 3),
            "p99": round(percentile(load.ok_s, 0.99), 3),
        },
        "queue_max_seen": max(queued) if queued else None,
        "client_lag_ms": {"p99": round(1000 * percentile(lags, 0.99), 1), "max": round(1000 * max(lags), 1)},
        "rss_kib_start": rss_start,
        "rss_kib_end": rss_end,
        "rss_growth_pct": {k: round(100 * (rss_end.get(k, 0) - v) / v, 2) for k, v in rss_start.items() if v},
        "recovered_s": round(recovered_s, 3),
    }


# ---------------------------------------------------------------- the run


def report(fleet: list[dict], over: dict, load_avg: str) -> str:
    lines = [
        f"load average at start: {load_avg}",
        f"part A: {FLEET} concurrent creates + one frame each, 2 workers, room for 64",
    ]
    for r in fleet:
        if r["kind"] == "contract":
            lines.append(
                f"  contract client: first try {r['first_try_ok']}/{FLEET} ({100 * r['first_try_rate']:.0f} %), "
                f"503s {r['refused_503']}, all done in {r['total_s']} s"
            )
        else:
            lines.append(
                f"  project client:  errors to caller {len(r['errors_to_caller'])}, retries {r['retries']}, "
                f"all done in {r['total_s']} s"
            )
    o = over
    lines += [
        f"part B: capacity {o['capacity_fps']} frames/s; offered {o['offered_rps']} req/s (3x) for "
        f"{o['measured_s']} s over {o['sessions']} sessions, admission wait {o['admission_wait_s']} s",
        f"  200: {o['ok']} ({o['ok_fps']}/s, p50 {o['latency_200_s']['p50']} s)  503: {o['refused_503']} "
        f"{o['refused_by']}  other: {o['other'] or 0}  skipped arrivals: {o['skipped_arrivals']}",
        f"  503 latency p50 {o['latency_503_s']['p50']} s  p99 {o['latency_503_s']['p99']} s  "
        f"max {o['latency_503_s']['max']} s  (p99 - wait = {o['p99_503_beyond_wait_ms']} ms)",
        f"  queue max seen {o['queue_max_seen']}; recovered {o['recovered_s']} s after the load stopped; "
        f"this client's own loop lag p99 {o['client_lag_ms']['p99']} ms, max {o['client_lag_ms']['max']} ms",
        "  process   RSS start KiB   RSS end KiB   growth",
    ]
    for name, start in o["rss_kib_start"].items():
        lines.append(
            f"  {name:<9} {start:>13} {o['rss_kib_end'].get(name, 0):>13}   {o['rss_growth_pct'].get(name, float('nan')):+.2f} %"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="fleet bursts per client kind")
    parser.add_argument("--overload-s", type=float, default=30.0)
    parser.add_argument("--sequence", default="bag")
    parser.add_argument("--redis-url", default="", help="default: the embedded memory store")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    load_avg = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    frames, box = load_frames(args.sequence, 12, size=SIZE)
    base = {"TRACKER_REDIS_URL": args.redis_url, "TRACKER_POOL_SIZE": "2", "OMP_NUM_THREADS": "1"}
    if args.redis_url:
        base["TRACKER_REDIS_PREFIX"] = f"bench-burst-{os.getpid()}"

    service = Service({**base, "TRACKER_MAX_SESSIONS": "64"})
    try:
        service.wait_ready()
        fleet = []
        for _ in range(args.rounds):
            for kind in ("contract", "project"):
                fleet.append(uvloop.run(fleet_round(service.url, frames, box, kind)))
                print(fleet[-1], file=sys.stderr)
    finally:
        service.stop()

    service = Service({**base, "TRACKER_MAX_SESSIONS": "1024"})
    try:
        service.wait_ready()
        over = uvloop.run(overload(service, frames, box, args.overload_s))
    finally:
        service.stop()
    print(report(fleet, over, load_avg))
    if args.json:
        args.json.write_text(json.dumps({"load_avg": load_avg, "fleet": fleet, "overload": over}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
