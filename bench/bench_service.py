"""Service benchmark: a real sequence (frames resized to 640x480 JPEG) streamed through real
service processes over WebSocket and REST, with the memory and the Redis store.

Prints, per transport x store x durability, p50/p95 of the per-frame latency split the service
reports (queue / decode / track / state I/O (+ codec) / server total), the client-side round trip,
and the service overhead: total minus tracking, and the round trip minus the library's own update
time on the same frames (timed in this process, in the same rounds) minus the JPEG decode. With
Redis, the bytes Redis received per frame (its INFO total_net_input_bytes). Then the throughput
of 1, 2 and 4 concurrent sessions (WebSocket, lossless, one frame in flight per session).

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_service.py [--frames 120] [--sequence bag]
        [--preset full] [--pool-size 2] [--redis-url redis://127.0.0.1:6379/0] [--json out.json]
        [--durability every_frame --durability checkpoint] [--no-throughput] [--path ws/redis]

It starts its own `python -m api` processes on free ports and stops them afterwards.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.worker import THREAD_ENV, tune_allocator  # noqa: E402  (standard library only)

# The library's update is timed in this process: with the thread limits and malloc thresholds a
# worker has, before numpy and OpenCV load, so both run on one core (otherwise BLAS may take
# two) with the same allocator.
os.environ.update(THREAD_ENV)
tune_allocator()

import cv2  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402

from service.framing import encode_message  # noqa: E402
from tools.ports import free_port  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "sequences"
WARMUP_FRAMES = 5  # first frames of a session are excluded from latency statistics


def load_frames(name: str, n: int, size=(640, 480), quality=90):
    seq_dir = DATA / name
    paths = sorted((seq_dir / "img").glob("*.jpg"))[:n]
    x, y, w, h = (
        float(v)
        for v in (seq_dir / "groundtruth_rect.txt")
        .read_text()
        .splitlines()[0]
        .replace("\t", ",")
        .split(",")[:4]
    )
    first = cv2.imread(str(paths[0]))
    sx, sy = size[0] / first.shape[1], size[1] / first.shape[0]
    box = ((x - 1) * sx, (y - 1) * sy, w * sx, h * sy)
    frames = []
    for p in paths:
        img = cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA)
        frames.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes())
    return frames, box


class Service:
    def __init__(self, env: dict, cwd: Path = REPO):
        """`python -m api` of the checkout at `cwd` (this one by default) on a free port."""
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full = {**os.environ, "OMP_NUM_THREADS": "1", **env}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "api", "--port", str(self.port), "--log-level", "warning"],
            cwd=cwd,
            env=full,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 180  # a tree without a numba cache compiles first
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        self.stop()
        raise RuntimeError("service did not become ready")

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def create(url, jpeg, box, config, durability="every_frame"):
    r = httpx.post(
        f"{url}/v1/sessions",
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data={
            "box": ",".join(f"{v:.3f}" for v in box),
            "config": json.dumps(config),
            "durability": durability,
        },
        timeout=120,
    )
    r.raise_for_status()
    return r.json()["session_id"]


async def stream_rest(url, frames, box, config, durability) -> list[dict]:
    sid = create(url, frames[0], box, config, durability)
    rows = []
    async with httpx.AsyncClient(timeout=120) as client:
        for i in range(1, len(frames)):
            t0 = time.perf_counter()
            r = await client.post(
                f"{url}/v1/sessions/{sid}/frames",
                params={"seq": i},
                content=frames[i],
                headers={"content-type": "image/jpeg"},
            )
            rtt = (time.perf_counter() - t0) * 1000
            r.raise_for_status()
            rows.append({**r.json()["latency_ms"], "rtt": rtt, "frame": i})
    return rows[WARMUP_FRAMES:]


async def stream_ws(url, frames, box, config, durability, pause_s: float = 0.0) -> list[dict]:
    """One session's frames over a lossless WebSocket, one in flight (`pause_s` before each):
    per frame the service's latency_ms, the client's round trip `rtt` and the frame number."""
    from websockets.asyncio.client import connect

    sid = create(url, frames[0], box, config, durability)
    ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream?mode=lossless"
    rows = []
    async with connect(ws_url, compression=None, max_size=2**23) as ws:
        json.loads(await ws.recv())  # hello
        for i in range(1, len(frames)):
            if pause_s:
                await asyncio.sleep(pause_s)
            t0 = time.perf_counter()
            await ws.send(encode_message({"type": "frame", "seq": i}, frames[i]))
            msg = json.loads(await ws.recv())
            rtt = (time.perf_counter() - t0) * 1000
            if msg["type"] != "result":
                raise RuntimeError(f"unexpected message {msg}")
            rows.append({**msg["latency_ms"], "rtt": rtt, "frame": i})
    return rows[WARMUP_FRAMES:]


def library_update_ms(frames, box, config) -> list[float]:
    """The library's own Tracker.update time per frame (index = frame number; decode untimed),
    in this process on one thread, as a worker runs it (OpenCV too): what a user of the library
    pays without the service."""
    from core import Tracker, TrackerConfig

    images = [cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_COLOR) for f in frames]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        tracker = Tracker(TrackerConfig(**config))
        tracker.init(images[0], box)
        times = [0.0]
        for image in images[1:]:
            t0 = time.perf_counter()
            tracker.update(image)
            times.append((time.perf_counter() - t0) * 1000)
    finally:
        cv2.setNumThreads(threads)
    return times


def redis_input_bytes(url: str) -> int:
    import redis

    return int(redis.Redis.from_url(url).info("stats")["total_net_input_bytes"])


def _proc_cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _tree(pid: int) -> list[int]:
    out = [pid]
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            for child in (task / "children").read_text().split():
                out += _tree(int(child))
        except OSError:
            pass
    return out


def _machine_busy_s() -> float:
    cpu = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    values = [int(v) for v in cpu]
    idle = values[3] + values[4]  # idle + iowait
    return (sum(values[:8]) - idle) / os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """Cores used during a measurement: by the service's processes, by this client, by the rest
    of the machine (other jobs on the shared cores)."""

    def __init__(self, service_pid: int):
        self.pids = _tree(service_pid)

    def __enter__(self):
        self.t0 = time.perf_counter()
        self.svc0 = sum(_proc_cpu_s(p) for p in self.pids)
        self.me0 = sum(os.times()[:2])
        self.all0 = _machine_busy_s()
        return self

    def __exit__(self, *exc):
        wall = time.perf_counter() - self.t0
        self.service = (sum(_proc_cpu_s(p) for p in self.pids) - self.svc0) / wall
        self.client = (sum(os.times()[:2]) - self.me0) / wall
        self.others = max(0.0, (_machine_busy_s() - self.all0) / wall - self.service - self.client)


def pct(values, q):
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def summarise(rows, library_ms=None):
    col = lambda k: [r[k] for r in rows]  # noqa: E731
    stats = {}
    for r in rows:  # time in the service that no stage accounts for (event loop, scheduling)
        r["other"] = r["total"] - sum(
            r.get(k, 0.0)
            for k in ("queue", "decode", "track", "state_codec", "return", "lease_wait", "state_io")
        )
    for key in (
        "queue",
        "decode",
        "track",
        "state_codec",
        "return",
        "lease_wait",
        "state_io",
        "other",
        "total",
        "rtt",
    ):
        stats[key] = (pct(col(key), 50), pct(col(key), 95))
    over = [r["total"] - r["track"] for r in rows]
    over_rtt = [r["rtt"] - r["track"] for r in rows]
    stats["overhead"] = (pct(over, 50), pct(over, 95))
    stats["overhead_rtt"] = (pct(over_rtt, 50), pct(over_rtt, 95))
    if library_ms is not None:  # per frame: the round trip less the library's update and the decode
        over_lib = [r["rtt"] - library_ms[r["frame"]] - r["decode"] for r in rows]
        stats["overhead_lib"] = (pct(over_lib, 50), pct(over_lib, 95))
        # the worker's update against the library's on the same frame: the part of overhead_lib
        # that is the tracker running slower (or faster) inside the service
        track_vs_lib = [r["track"] - library_ms[r["frame"]] for r in rows]
        stats["track_vs_lib"] = (pct(track_vs_lib, 50), pct(track_vs_lib, 95))
    else:
        stats["overhead_lib"] = (float("nan"), float("nan"))
        stats["track_vs_lib"] = (float("nan"), float("nan"))
    stats["frames"] = len(rows)
    return stats


async def throughput(url, frames, box, config, sessions: int) -> float:
    """Frames per second over all sessions, each streaming all frames (one in flight)."""
    sids = [create(url, frames[0], box, config) for _ in range(sessions)]
    from websockets.asyncio.client import connect

    async def one(sid):
        ws_url = url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream?mode=lossless"
        async with connect(ws_url, compression=None, max_size=2**23) as ws:
            json.loads(await ws.recv())
            for i in range(1, len(frames)):
                await ws.send(encode_message({"type": "frame", "seq": i}, frames[i]))
                msg = json.loads(await ws.recv())
                assert msg["type"] == "result", msg

    t0 = time.perf_counter()
    await asyncio.gather(*(one(s) for s in sids))
    elapsed = time.perf_counter() - t0
    return sessions * (len(frames) - 1) / elapsed


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sequence", default="bag")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--throughput-frames", type=int, default=60)
    ap.add_argument("--preset", default="full")
    ap.add_argument("--pool-size", type=int, default=2)
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    ap.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="rounds: latency rows are pooled over rounds, throughput is the median",
    )
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--durability",
        action="append",
        choices=("every_frame", "checkpoint"),
        help="session durability to measure (repeatable; default both)",
    )
    ap.add_argument("--no-throughput", action="store_true", help="latency rows only")
    ap.add_argument(
        "--path",
        action="append",
        metavar="TRANSPORT/STORE",
        choices=("ws/memory", "ws/redis", "rest/memory", "rest/redis"),
        help="latency paths to measure (repeatable; default all): fewer paths keep each round's "
        "library pass closer to the service's",
    )
    args = ap.parse_args(argv)
    durabilities = args.durability or ["every_frame", "checkpoint"]
    wanted = set(args.path or ("ws/memory", "ws/redis", "rest/memory", "rest/redis"))
    config = {"preset": args.preset}
    frames, box = load_frames(args.sequence, args.frames)
    print(f"# load average at start: {os.getloadavg()[0]:.1f}")
    print(
        f"# {args.sequence}: {len(frames)} frames at 640x480, "
        f"{np.mean([len(f) for f in frames]) / 1024:.0f} KiB JPEG avg, preset {args.preset}, "
        f"pool {args.pool_size}, cpus {os.cpu_count()}"
    )
    prefix = f"bench-{secrets.token_hex(3)}"
    stores = {
        "memory": {"TRACKER_REDIS_URL": ""},
        "redis": {"TRACKER_REDIS_URL": args.redis_url, "TRACKER_REDIS_PREFIX": prefix},
    }
    base_env = {"TRACKER_POOL_SIZE": str(args.pool_size), "TRACKER_MAX_SESSIONS": "64"}
    report = {"latency": {}, "throughput": {}, "args": vars(args) | {"json": str(args.json)}}
    # Both services run side by side (an idle one costs no CPU), so the rounds below can
    # interleave stores as well as session counts: a burst of load from other jobs on the
    # shared cores then hits every configuration alike. The median round is reported.
    services = {}
    try:
        for store, env in stores.items():
            services[store] = Service({**base_env, **env})
        library: list[list[float]] = []
        redis_bytes: dict[str, list[float]] = {}
        by_round: dict[str, list[list[dict]]] = {}
        for _ in range(args.repeat):
            library.append(library_update_ms(frames, box, config))
            for store, service in services.items():
                for durability in durabilities:
                    for transport, fn in (("ws", stream_ws), ("rest", stream_rest)):
                        if f"{transport}/{store}" not in wanted:
                            continue
                        path = f"{transport}/{store}/{durability}"
                        before = redis_input_bytes(args.redis_url) if store == "redis" else 0
                        rows = asyncio.run(fn(service.url, frames, box, config, durability))
                        if store == "redis":  # every frame of the stream, the create's too
                            sent = redis_input_bytes(args.redis_url) - before
                            redis_bytes.setdefault(path, []).append(sent / len(frames))
                        report["latency"].setdefault(path, []).extend(rows)
                        by_round.setdefault(path, []).append(rows)
        library.append(library_update_ms(frames, box, config))  # closes the last round
        # Per round, overhead_lib against the library passes just before and after it (their
        # mean per frame): this VM's speed can move by half within a minute, which pooling the
        # rounds against one library time per frame would count as overhead.
        report["overhead_lib_rounds"] = {
            path: [
                pct(
                    [
                        r["rtt"] - (library[k][r["frame"]] + library[k + 1][r["frame"]]) / 2 - r["decode"]
                        for r in rows
                    ],
                    50,
                )
                for k, rows in enumerate(rounds)
            ]
            for path, rounds in by_round.items()
        }
        library = library[:-1]
        # per frame, the median over rounds of the library's update time
        library_ms = [statistics.median(times) for times in zip(*library)]
        report["library_update_ms_p50"] = statistics.median(library_ms[1:])
        report["latency"] = {path: summarise(rows, library_ms) for path, rows in report["latency"].items()}
        report["redis_bytes_per_frame"] = {p: statistics.median(v) for p, v in redis_bytes.items()}
        rounds = {store: {1: [], 2: [], 4: []} for store in services}
        others = {store: {1: [], 2: [], 4: []} for store in services}
        for _ in range(0 if args.no_throughput else args.repeat):
            for store, service in services.items():
                for n in (1, 2, 4):
                    with CpuMeter(service.proc.pid) as meter:
                        fps = asyncio.run(
                            throughput(service.url, frames[: args.throughput_frames], box, config, n)
                        )
                    rounds[store][n].append(fps)
                    others[store][n].append(meter.others)
        report["throughput"] = {
            store: {n: statistics.median(v) for n, v in r.items()}
            for store, r in rounds.items()
            if not args.no_throughput
        }
        report["throughput_rounds"] = rounds
        report["other_jobs_cores"] = others
    finally:
        for service in services.values():
            service.stop()
    if args.redis_url:
        import redis

        client = redis.Redis.from_url(args.redis_url)
        keys = list(client.scan_iter(match=f"{prefix}:*"))
        if keys:
            client.delete(*keys)

    cols = (
        "queue",
        "decode",
        "track",
        "state_codec",
        "return",
        "lease_wait",
        "state_io",
        "other",
        "total",
        "rtt",
        "overhead",
        "overhead_rtt",
        "overhead_lib",
        "track_vs_lib",
    )
    print(
        f"\nper-frame latency, ms, p50 / p95 over {args.repeat} rounds (server-reported stages;"
        " rtt = client round trip;"
        " overhead = total - track; overhead_rtt = rtt - track;"
        " overhead_lib = rtt - the library's own update time - decode;"
        " track_vs_lib = the worker's update - the library's, same frame)"
    )
    print(f"library update time, p50 over frames: {report['library_update_ms_p50']:.1f} ms")
    print("| path | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for path, st in report["latency"].items():
        cells = [f"{st[c][0]:.1f} / {st[c][1]:.1f}" for c in cols]
        print(f"| {path} | " + " | ".join(cells) + " |")
    print(
        "\noverhead_lib per round (rtt - the mean of the library passes just before and after that"
        " round - decode), p50 of each round"
    )
    print("| path | rounds | median of rounds | min / max | rounds <= 2 ms |")
    print("|---|---|---|---|---|")
    for path, values in report["overhead_lib_rounds"].items():
        print(
            f"| {path} | {' '.join(f'{v:.1f}' for v in values)} | {statistics.median(values):.1f} | "
            f"{min(values):.1f} / {max(values):.1f} | {sum(v <= 2.0 for v in values)} of {len(values)} |"
        )
    if report["redis_bytes_per_frame"]:
        print(
            "\nbytes Redis received per frame (INFO total_net_input_bytes, create included; median of rounds)"
        )
        print("| path | bytes/frame |")
        print("|---|---|")
        for path, n in report["redis_bytes_per_frame"].items():
            print(f"| {path} | {n:,.0f} |")
    if report["throughput"]:
        print(
            "\nthroughput, frames/s over all sessions (WebSocket lossless, one frame in flight each;"
            f" median of {args.repeat} interleaved rounds)"
        )
        print(
            "| store | 1 session | 2 sessions | 4 sessions | 4 vs 1 | cores taken by other jobs "
            "(median, per session count) |"
        )
        print("|---|---|---|---|---|---|")
    for store, tp in report["throughput"].items():
        busy = " / ".join(f"{statistics.median(v):.2f}" for v in report["other_jobs_cores"][store].values())
        print(f"| {store} | {tp[1]:.1f} | {tp[2]:.1f} | {tp[4]:.1f} | {tp[4] / tp[1]:.2f}x | {busy} |")
    print(f"\n# load average at end: {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
