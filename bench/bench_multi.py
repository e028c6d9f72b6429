"""Several targets in one session: 8 targets on one 640x480 stream against the library and against
eight single-target sessions fed the same frames.

Per round, in one run:
1. library and multi, in lockstep frame by frame (so both see the same load from the rest of
   the machine): 8 `core.Tracker`s in this process, one thread, the sum of their 8 `update`
   times on the decoded frame; then the same frame to one session holding the 8 targets on a
   service with `--pool-size` workers (REST, one frame in flight): the service's own
   `latency_ms.total` (body received -> reply) and the client's round trip.
2. singles: eight one-target sessions on the same service, each fed every frame by its own
   client thread at once (REST, one frame in flight per session).

Prints, over the rounds (first frames of each session left out), the mean per frame and the two
checks of issue 10:
- service time per frame <= 1.15 x (library sum / cores used), cores used = min(pool, 8);
- multi target-updates/s >= 1.5 x the eight singles' target-updates/s.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_multi.py [--frames 60] [--rounds 2]
        [--preset full] [--pool-size 2] [--redis-url redis://127.0.0.1:6379/0] [--json out.json]

It starts its own `python -m api` process on a free port and stops it afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# The library runs as a worker does: one thread per numeric library (numba would use every core
# otherwise, and the comparison with the pool's one-thread workers would be off by that), and
# the worker's malloc thresholds. Set before numpy, OpenCV or numba load.
from service.worker import THREAD_ENV, tune_allocator  # noqa: E402

os.environ.update(THREAD_ENV)
tune_allocator()

import cv2  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)  # as the workers set it (service.step.warm_worker)

from bench.bench_service import Service, load_frames  # noqa: E402

WARMUP_FRAMES = 3
N_TARGETS = 8


def target_boxes(first_box, width: int, height: int) -> list[tuple[float, float, float, float]]:
    """The sequence's own box and 7 more of its size on a grid over the frame (inside it)."""
    _, _, w, h = first_box
    boxes = [tuple(first_box)]
    for i in range(N_TARGETS - 1):
        cx = (i % 4 + 0.5) * width / 4
        cy = (i // 4 + 0.5) * height / 2
        x = min(max(cx - w / 2, 0.0), width - w - 1)
        y = min(max(cy - h / 2, 0.0), height - h - 1)
        boxes.append((x, y, w, h))
    return boxes


def _spin(seconds: float) -> int:
    """Iterations of a pure-Python loop in `seconds` of wall time (a CPU share probe)."""
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        n += 1
    return n


def parallel_share(processes: int, seconds: float = 2.0) -> float:
    """How many cores `processes` busy processes of ours really get now, in units of one alone
    (2.0 on an idle 2-core machine; less when the rest of the machine takes its share)."""
    import multiprocessing

    alone = _spin(seconds)
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        together = sum(pool.map(_spin, [seconds] * processes))
    return together / alone


def lockstep_round(
    url: str, frames: list[bytes], boxes, config: dict, durability: str
) -> tuple[list[float], list[dict], float]:
    """(library sum of the targets' `update` ms per frame, the multi session's rows per frame,
    its target-updates/s counting only the service's frames), frames 1.. alternating."""
    from core import Tracker, TrackerConfig

    decoded = [cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_COLOR) for f in frames]
    trackers = [Tracker(TrackerConfig(**config)) for _ in boxes]
    for tracker, box in zip(trackers, boxes):
        tracker.init(decoded[0], box)
    sums, rows, service_s = [], [], 0.0
    with httpx.Client() as client:
        sid = _create(client, url, frames[0], boxes, config, durability)
        for i in range(1, len(frames)):
            total = 0.0
            for tracker in trackers:
                t0 = time.perf_counter()
                tracker.update(decoded[i])
                total += time.perf_counter() - t0
            sums.append(total * 1000.0)
            t0 = time.perf_counter()
            rows.append(_push(client, url, sid, i, frames[i]))
            service_s += time.perf_counter() - t0
        client.delete(f"{url}/v1/sessions/{sid}")
    return sums, rows, len(boxes) * (len(frames) - 1) / service_s


def _create(client: httpx.Client, url: str, jpeg: bytes, boxes, config: dict, durability: str) -> str:
    r = client.post(
        f"{url}/v1/sessions",
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data={
            "box": [",".join(f"{v:.3f}" for v in b) for b in boxes],
            "config": json.dumps(config),
            "durability": durability,
        },
        timeout=120,
    )
    r.raise_for_status()
    return r.json()["session_id"]


def _push(client: httpx.Client, url: str, sid: str, seq: int, jpeg: bytes) -> dict:
    """One frame; the server's total and the client's round trip."""
    t0 = time.perf_counter()
    r = client.post(
        f"{url}/v1/sessions/{sid}/frames",
        params={"seq": seq},
        content=jpeg,
        headers={"content-type": "image/jpeg"},
        timeout=120,
    )
    rtt = (time.perf_counter() - t0) * 1000.0
    r.raise_for_status()
    return {"total": r.json()["latency_ms"]["total"], "rtt": rtt}


def _stream(client: httpx.Client, url: str, sid: str, frames: list[bytes]) -> list[dict]:
    """Frames 1.. one at a time."""
    return [_push(client, url, sid, i, frames[i]) for i in range(1, len(frames))]


def singles_round(url: str, frames, boxes, config, durability: str) -> float:
    """Target-updates/s of one single-target session per box, all streaming at once."""
    clients = [httpx.Client() for _ in boxes]
    try:
        sids = [_create(c, url, frames[0], [b], config, durability) for c, b in zip(clients, boxes)]
        t0 = time.perf_counter()
        with ThreadPoolExecutor(len(boxes)) as ex:
            list(ex.map(lambda cs: _stream(cs[0], url, cs[1], frames), zip(clients, sids)))
        wall = time.perf_counter() - t0
        for c, sid in zip(clients, sids):
            c.delete(f"{url}/v1/sessions/{sid}")
    finally:
        for c in clients:
            c.close()
    return len(boxes) * (len(frames) - 1) / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", default="Crossing")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--preset", default="full")
    ap.add_argument("--pool-size", type=int, default=2)
    ap.add_argument("--redis-url", default="", help="empty: the embedded memory store")
    ap.add_argument("--json", default="")
    ap.add_argument(
        "--durability",
        default="every_frame",
        choices=("every_frame", "checkpoint"),
        help="the sessions' durability (docs/api.md); checkpoint skips the state on most frames",
    )
    args = ap.parse_args()
    load_start = os.getloadavg()[0]

    frames, box = load_frames(args.sequence, args.frames)
    boxes = target_boxes(box, 640, 480)
    config = {"preset": args.preset}
    cores = min(args.pool_size, N_TARGETS)
    env = {
        "TRACKER_POOL_SIZE": str(args.pool_size),
        "TRACKER_REDIS_URL": args.redis_url,
        "TRACKER_REDIS_PREFIX": "bench-multi",
        "TRACKER_MAX_SESSIONS": "64",
    }
    share = parallel_share(cores)
    service = Service(env)
    lib, totals, rtts, multi_rate, single_rate = [], [], [], [], []
    try:
        for _ in range(args.rounds):
            sums, rows, rate = lockstep_round(service.url, frames, boxes, config, args.durability)
            lib += sums[WARMUP_FRAMES:]
            totals += [r["total"] for r in rows[WARMUP_FRAMES:]]
            rtts += [r["rtt"] for r in rows[WARMUP_FRAMES:]]
            multi_rate.append(rate)
            single_rate.append(singles_round(service.url, frames, boxes, config, args.durability))
    finally:
        service.stop()

    lib_sum = statistics.mean(lib)
    bound = 1.15 * lib_sum / cores
    total = statistics.mean(totals)
    multi, single = statistics.median(multi_rate), statistics.median(single_rate)
    store = "redis" if args.redis_url else "memory"
    print(f"load average: {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
    print(
        f"{N_TARGETS} targets, {args.sequence} 640x480, preset {args.preset}, pool {args.pool_size}, "
        f"store {store}, durability {args.durability}, {args.frames} frames x {args.rounds} rounds"
    )
    print(
        f"library: sum of {N_TARGETS} updates per frame   mean {lib_sum:7.1f} ms  (p50 {statistics.median(lib):.1f})"
    )
    print(
        f"multi session: service time per frame  mean {total:7.1f} ms  (p50 {statistics.median(totals):.1f})"
    )
    print(f"multi session: client round trip        mean {statistics.mean(rtts):7.1f} ms")
    ok1 = total <= bound
    print(
        f"check 1: service {total:.1f} ms <= 1.15 x {lib_sum:.1f} / {cores} = {bound:.1f} ms: "
        f"{'met' if ok1 else 'NOT met'} (ratio {total / (lib_sum / cores):.3f})"
    )
    ok2 = multi >= 1.5 * single
    print(
        f"CPU share probe: {cores} busy processes of ours got {share:.2f}x one alone "
        f"(an idle machine gives {cores}.00); against that share: ratio {total / (lib_sum / share):.3f}"
    )
    print(f"throughput: multi {multi:.1f} target-updates/s, eight singles {single:.1f} target-updates/s")
    print(
        f"check 2: {multi:.1f} >= 1.5 x {single:.1f} = {1.5 * single:.1f}: {'met' if ok2 else 'NOT met'} (x{multi / single:.2f})"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "library_sum_ms": lib_sum,
                    "service_total_ms": total,
                    "client_rtt_ms": statistics.mean(rtts),
                    "bound_ms": bound,
                    "parallel_share": share,
                    "multi_updates_per_s": multi_rate,
                    "singles_updates_per_s": single_rate,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
