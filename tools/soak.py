"""Bounded soak test of the tracking service: N sessions streaming real JPEG frames for a while.

    python tools/soak.py                       # 8 sessions, 120 s, half WebSocket, half REST
    python tools/soak.py --duration 30 --sessions 4 --fps 2 --json soak.json
    python tools/soak.py --sessions 48 --burst-every 30   # a fleet reconnecting every 30 s

It starts its own `python -m api` on a free loopback port (memory store, or --redis-url), so it
knows every process: the API process and each worker. After a warm-up it samples the resident
memory of each, streams for --duration seconds, samples again, and reports errors, dropped
frames, p50/p99 client-side latency (send -> result) and RSS growth per process.

Bursty phase (`--burst-every S`, default 30; 0 = off): every S seconds of the measured period
every session reconnects at once, the way a fleet of cameras does after a network blip or a
replica restart: it drops its connection and its session, creates a new one with the project's
client (default retry settings) and streams on. Reported per burst: how long until every session
had its first result again, and how many create calls the client retried.

The exit status is 1 when there were errors, a session did not come back after a burst, or any
process grew by 10 % or more, else 0.

This is a tool, not a unit test: it prints numbers, and a person (or CI job) reads them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tools.ports import free_port  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "sequences"
RSS_GROWTH_LIMIT = 0.10
BURST_SETTLE_S = 10.0


# ---------------------------------------------------------------- the service under test


class Service:
    def __init__(self, env: dict[str, str]):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = tempfile.NamedTemporaryFile(prefix="soak-service-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "api",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            cwd=REPO,
            env={**os.environ, **env},
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"service exited:\n{Path(self.log.name).read_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise SystemExit("service not ready")

    def processes(self) -> dict[str, int]:
        """{"api": pid, "worker0": pid, ...}: the API process and its pool workers."""
        procs = {"api": self.proc.pid}
        children = []
        for task in Path(f"/proc/{self.proc.pid}/task").glob("*"):
            try:
                children += [int(p) for p in (task / "children").read_text().split()]
            except OSError:
                pass
        workers = [p for p in sorted(set(children)) if b"spawn_main" in _cmdline(p)]
        procs.update({f"worker{i}": pid for i, pid in enumerate(workers)})
        return procs

    def rss_kib(self) -> dict[str, int]:
        return {name: _rss_kib(pid) for name, pid in self.processes().items()}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.log.close()


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


# ---------------------------------------------------------------- frames


def load_sequence(name: str) -> tuple[list[bytes], tuple[float, float, float, float]]:
    seq_dir = DATA / name
    if not seq_dir.is_dir():
        raise SystemExit(f"sequence {name!r} not found under {DATA}")
    frames = [p.read_bytes() for p in sorted((seq_dir / "img").glob("*.jpg"))]
    line = (seq_dir / "groundtruth_rect.txt").read_text().splitlines()[0]
    x, y, w, h = (float(v) for v in line.replace("\t", ",").replace(" ", ",").split(",")[:4])
    return frames, (x - 1.0, y - 1.0, w, h)  # OTB boxes are 1-based


# ---------------------------------------------------------------- one streaming session


@dataclass
class SessionStats:
    transport: str
    sent: int = 0
    results: int = 0
    dropped: int = 0
    errors: dict = field(default_factory=dict)
    latencies_ms: list = field(default_factory=list)
    recreated: int = 0

    def error(self, code: str) -> None:
        self.errors[code] = self.errors.get(code, 0) + 1


class Bursts:
    """The bursty phase: `fire()` makes every session reconnect at once (a new generation);
    each session reports when its first result after that came back."""

    def __init__(self):
        self.generation = 0
        self.fired_at: dict[int, float] = {}
        self.back_after_s: dict[int, list[float]] = {}
        self.create_retries: dict[int, int] = {0: 0}

    def fire(self) -> None:
        self.generation += 1
        self.fired_at[self.generation] = time.perf_counter()
        self.back_after_s[self.generation] = []
        self.create_retries[self.generation] = 0

    def session_back(self, generation: int) -> None:
        if generation in self.fired_at:
            self.back_after_s[generation].append(time.perf_counter() - self.fired_at[generation])


async def create_session(client: httpx.AsyncClient, frames, box, preset, bursts: Bursts, gen: int) -> str:
    """Create a session with the project's client at its default retry settings (all sessions
    start at once, at the beginning and in every burst); its retries are counted."""
    from client import AsyncTrackerClient, RetryPolicy

    def count(_notice) -> None:
        bursts.create_retries[gen] = bursts.create_retries.get(gen, 0) + 1

    async with AsyncTrackerClient(str(client.base_url), retry=RetryPolicy(on_retry=count)) as creator:
        await creator.create_session(frames[0], box, {"preset": preset})
        return str(creator.session_id)


async def camera(
    stream,
    client,
    frames,
    box,
    args,
    stop: asyncio.Event,
    measure: asyncio.Event,
    stats: SessionStats,
    bursts,
) -> None:
    """One camera: a session that `stream` (rest_frames or ws_frames) feeds until the soak stops
    or a burst makes it drop the session and start over with a new one."""
    while not stop.is_set():
        gen = bursts.generation
        sid = await create_session(client, frames, box, args.preset, bursts, gen)
        await stream(client, sid, frames, args, stop, measure, stats, bursts, gen)
        await client.delete(f"/v1/sessions/{sid}")


async def rest_frames(client, sid, frames, args, stop, measure, stats: SessionStats, bursts, gen) -> None:
    """Frames at --fps until the soak stops or a burst makes this session reconnect."""
    period, seq, back = 1.0 / args.fps, 0, False
    while not stop.is_set() and bursts.generation == gen:
        t_next = time.perf_counter() + period
        seq += 1
        jpeg = frames[seq % len(frames)]
        t0 = time.perf_counter()
        try:
            r = await client.post(
                f"/v1/sessions/{sid}/frames",
                params={"seq": seq},
                content=jpeg,
                headers={"content-type": "image/jpeg"},
            )
            code = None if r.status_code == 200 else r.json().get("code", str(r.status_code))
        except httpx.HTTPError as exc:
            code = type(exc).__name__
        if code is None and not back:
            back = True
            bursts.session_back(gen)
        if measure.is_set():
            stats.sent += 1
            if code is None:
                stats.results += 1
                stats.latencies_ms.append((time.perf_counter() - t0) * 1000.0)
            elif code == "overloaded":
                stats.dropped += 1  # a realtime client skips the frame, as the WS mailbox does
            else:
                stats.error(code)
        await asyncio.sleep(max(0.0, t_next - time.perf_counter()))


async def ws_frames(client, sid, frames, args, stop, measure, stats: SessionStats, bursts, gen) -> None:
    """One realtime stream at --fps until the soak stops or a burst makes this session reconnect."""
    from websockets.asyncio.client import connect

    from service.framing import encode_message

    url = client.base_url.copy_with(scheme="ws", path=f"/v1/sessions/{sid}/stream")
    sent_at: dict[int, tuple[float, bool]] = {}  # seq -> (send time, sent while measuring)
    async with connect(str(url), compression=None, max_size=None) as ws:
        hello = json.loads(await ws.recv())
        assert hello["type"] == "hello", hello

        async def reader():
            async for raw in ws:
                msg = json.loads(raw)
                t_sent, measured = sent_at.pop(msg.get("seq"), (None, False))
                if msg["type"] == "result" and not back:
                    back.append(True)
                    bursts.session_back(gen)
                if not measured:
                    continue  # answers to warm-up frames (or to unknown seqs) are not counted
                if msg["type"] == "result":
                    stats.results += 1
                    stats.latencies_ms.append((time.perf_counter() - t_sent) * 1000.0)
                elif msg["type"] == "dropped":
                    stats.dropped += 1
                elif msg["type"] == "error":
                    stats.error(msg.get("code", "unknown"))

        back: list[bool] = []  # the first result of this connection has come
        read_task = asyncio.create_task(reader())
        period, seq = 1.0 / args.fps, 0
        try:
            while not stop.is_set() and bursts.generation == gen:
                t_next = time.perf_counter() + period
                seq += 1
                sent_at[seq] = (time.perf_counter(), measure.is_set())
                if len(sent_at) > 1000:  # bounded: forget frames never answered
                    sent_at.pop(next(iter(sent_at)))
                await ws.send(encode_message({"type": "frame", "seq": seq}, frames[seq % len(frames)]))
                if measure.is_set():
                    stats.sent += 1
                await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
            await asyncio.sleep(2.0 if stop.is_set() else 0.2)  # let the last results arrive
        finally:
            read_task.cancel()


async def guarded(coro, stats: SessionStats) -> None:
    try:
        await coro
    except Exception as exc:
        stats.error(f"{type(exc).__name__}: {str(exc)[:80]}")


# ---------------------------------------------------------------- the run


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


async def soak(args, service: Service) -> dict:
    frames, box = load_sequence(args.sequence)
    stop, measure = asyncio.Event(), asyncio.Event()
    stats, tasks = [], []
    bursts = Bursts()
    async with httpx.AsyncClient(base_url=service.url, timeout=60) as client:
        for i in range(args.sessions):
            transport = args.transport if args.transport != "mixed" else ("ws", "rest")[i % 2]
            s = SessionStats(transport)
            stats.append(s)
            stream = ws_frames if transport == "ws" else rest_frames
            session = camera(stream, client, frames, box, args, stop, measure, s, bursts)
            tasks.append(asyncio.create_task(guarded(session, s)))
        await asyncio.sleep(args.warmup)
        rss_start = service.rss_kib()
        measure.set()
        t0 = time.monotonic()
        next_burst = args.burst_every or float("inf")
        while time.monotonic() - t0 < args.duration:
            await asyncio.sleep(min(1.0, args.duration))
            elapsed = time.monotonic() - t0
            # a burst leaves at least BURST_SETTLE_S of the run for the sessions to come back
            if elapsed >= next_burst and elapsed <= args.duration - BURST_SETTLE_S:
                bursts.fire()
                next_burst += args.burst_every
            if service.proc.poll() is not None:
                break
        rss_end = service.rss_kib()
        measured_s = time.monotonic() - t0
        stop.set()
        await asyncio.gather(*tasks)
        metrics = (await client.get("/metrics")).text
    latencies = [v for s in stats for v in s.latencies_ms]
    errors: dict[str, int] = {}
    for s in stats:
        for code, n in s.errors.items():
            errors[code] = errors.get(code, 0) + n
    growth = {name: (rss_end.get(name, 0) - kib) / kib for name, kib in rss_start.items() if kib}
    return {
        "sessions": args.sessions,
        "transport": args.transport,
        "fps_per_session": args.fps,
        "preset": args.preset,
        "sequence": args.sequence,
        "pool_size": args.pool_size,
        "warmup_s": args.warmup,
        "measured_s": round(measured_s, 1),
        "frames_sent": sum(s.sent for s in stats),
        "results": sum(s.results for s in stats),
        "dropped": sum(s.dropped for s in stats),
        "errors": errors,
        "latency_ms": {
            "p50": round(percentile(latencies, 0.50), 1),
            "p99": round(percentile(latencies, 0.99), 1),
            "max": round(max(latencies), 1) if latencies else None,
        },
        "rss_kib_start": rss_start,
        "rss_kib_end": rss_end,
        "rss_growth_pct": {k: round(100 * v, 2) for k, v in growth.items()},
        "bursts": [
            {
                "sessions_back": len(bursts.back_after_s[g]),
                "all_back_s": round(max(bursts.back_after_s[g]), 2) if bursts.back_after_s[g] else None,
                "p50_back_s": round(percentile(bursts.back_after_s[g], 0.5), 2),
                "create_retries": bursts.create_retries[g],
            }
            for g in sorted(bursts.fired_at)
        ],
        "server_pool_restarts": _metric(metrics, "tracker_pool_restarts"),
        "server_errors_internal": _metric(metrics, 'tracker_errors_total{code="internal"}'),
        "service_alive": service.proc.poll() is None,
    }


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return 0.0


def report(r: dict) -> str:
    lines = [
        f"soak: {r['sessions']} sessions ({r['transport']}), {r['fps_per_session']} fps each, "
        f"preset {r['preset']}, pool {r['pool_size']}, {r['measured_s']} s measured "
        f"after {r['warmup_s']} s warm-up",
        f"frames sent {r['frames_sent']}  results {r['results']}  dropped {r['dropped']}  "
        f"errors {sum(r['errors'].values())} {r['errors'] or ''}",
        f"latency ms (send -> result): p50 {r['latency_ms']['p50']}  p99 {r['latency_ms']['p99']}"
        f"  max {r['latency_ms']['max']}",
        "process   RSS start KiB   RSS end KiB   growth",
    ]
    for name, start in r["rss_kib_start"].items():
        lines.append(
            f"{name:<9} {start:>13} {r['rss_kib_end'].get(name, 0):>13}   "
            f"{r['rss_growth_pct'].get(name, float('nan')):+.2f} %"
        )
    for i, b in enumerate(r["bursts"], 1):
        lines.append(
            f"burst {i}: {b['sessions_back']}/{r['sessions']} sessions back, all within {b['all_back_s']} s "
            f"(p50 {b['p50_back_s']} s), create retries {b['create_retries']}"
        )
    lines.append(
        f"pool restarts {r['server_pool_restarts']:.0f}, internal errors "
        f"{r['server_errors_internal']:.0f}, service alive: {r['service_alive']}"
    )
    lines.append(
        f"verdict: {'PASS' if passed(r) else 'FAIL'} (needs: no errors, service alive, every "
        f"session back after each burst, every process grew < {100 * RSS_GROWTH_LIMIT:.0f} %)"
    )
    return "\n".join(lines)


def passed(r: dict) -> bool:
    return (
        not r["errors"]
        and r["service_alive"]
        and r["server_errors_internal"] == 0
        and all(b["sessions_back"] == r["sessions"] for b in r["bursts"])
        and all(g < 100 * RSS_GROWTH_LIMIT for g in r["rss_growth_pct"].values())
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=8)
    parser.add_argument("--duration", type=float, default=120.0, help="measured seconds")
    parser.add_argument("--warmup", type=float, default=15.0, help="seconds before the RSS start")
    parser.add_argument("--fps", type=float, default=3.0, help="frames per second per session")
    parser.add_argument("--transport", choices=("mixed", "ws", "rest"), default="mixed")
    parser.add_argument("--preset", default="full")
    parser.add_argument("--sequence", default="Crossing")
    parser.add_argument("--pool-size", type=int, default=2)
    parser.add_argument(
        "--burst-every",
        type=float,
        default=30.0,
        help="every this many measured seconds all sessions reconnect at once (0 = never)",
    )
    parser.add_argument("--redis-url", default="", help="default: the embedded memory store")
    parser.add_argument("--json", type=Path, help="also write the report as JSON here")
    args = parser.parse_args(argv)
    env = {
        "TRACKER_REDIS_URL": args.redis_url,
        "TRACKER_POOL_SIZE": str(args.pool_size),
        "TRACKER_MAX_SESSIONS": str(max(64, 2 * args.sessions)),
        "OMP_NUM_THREADS": "1",
    }
    if args.redis_url:
        env["TRACKER_REDIS_PREFIX"] = f"soak-{os.getpid()}"
    service = Service(env)
    try:
        service.wait_ready()
        result = asyncio.run(soak(args, service))
    finally:
        service.stop()
    print(report(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0 if passed(result) else 1


if __name__ == "__main__":
    sys.exit(main())
