"""Bursts and overload against real replicas (issue 13): a fleet of cameras reconnecting at once
is served, not refused; a sustained overload is refused quickly and boundedly, and the service
recovers as soon as the load drops.

- burst: 64 concurrent creates (720x400 JPEGs, default tracker config) on one replica with 2
  workers and default admission settings, with the project's async client at default settings,
  then one frame each: all succeed within 10 s (or, on a machine slower than the one the issue
  was measured on, within 4x the pure tracking work of the burst, timed here), and every 503 the
  server sent was retried.
- FIFO: requests of different sessions queued behind a busy worker are served in arrival order,
  and their `latency_ms.queue` and the Prometheus queue-wait histogram show the wait.
- overload: 3x the capacity of a 1-worker replica for 8 s: 503 + Retry-After within the
  admission wait plus a margin, the queue never above its bound, API memory flat; right after
  the load stops a frame is tracked at once.

The numbers the issue judges (48 creates, 30 s at 3x) come from bench/bench_burst.py.
"""

from __future__ import annotations

import asyncio
import statistics
import time

import cv2
import httpx
import numpy as np
import pytest

from client import AsyncTrackerClient, RetryNotice, RetryPolicy
from core import Tracker, TrackerConfig

from helpers.data import load_jpeg_sequence
from helpers.processes import Replica, one_slot_env
from helpers.rest import FAST_CONFIG, create_sid, frame, parse_metrics

pytestmark = pytest.mark.slow

BURST = 64


@pytest.fixture(scope="module")
def frames_720x400():
    return load_jpeg_sequence("bag", n=2, size=(720, 400))


@pytest.fixture(scope="module")
def burst_replica():
    replica = Replica({"TRACKER_REDIS_URL": "", "TRACKER_POOL_SIZE": 2, "TRACKER_MAX_SESSIONS": 2 * BURST})
    yield replica
    replica.stop()


OVERLOAD_WAIT_S = 2.0  # the default wait; 5 queued 250 ms steps fit in it even on a loaded machine
OVERLOAD_QUEUE = 8
STEP_DELAY_MS = 250  # one worker: at most 4 frames per second
OVERLOAD_RATE = 12.0  # requests per second: 3x capacity


@pytest.fixture(scope="module")
def small_replica():
    env = one_slot_env(
        STEP_DELAY_MS, OVERLOAD_WAIT_S, TRACKER_ADMISSION_QUEUE=OVERLOAD_QUEUE, TRACKER_MAX_SESSIONS=128
    )
    replica = Replica(env)
    yield replica
    replica.stop()


def _overloaded(metrics: dict) -> float:
    return metrics.get('tracker_errors_total{code="overloaded"}', 0.0)


def _server_errors(metrics: dict) -> float:
    return sum(v for k, v in metrics.items() if k.startswith("tracker_errors_total") and "internal" in k)


BURST_LIMIT_S = 10.0  # the bound, on its 2-core machine
# service time allowed per unit of pure tracking work (decode, HTTP, the queue, retries): an idle
# run takes about 2x; 4x leaves room for a machine whose cores other jobs share
WORK_FACTOR = 4.0


def _burst_work_s(seq, workers: int) -> float:
    """The burst's pure tracking work on this machine: median of 3 in-process init + update with
    the default config, times the burst, over the workers. On a slower or loaded machine the
    10 s bound scales with it, so the test checks the service (no stall, no serialisation), not
    the speed of the CPU it happens to run on."""
    images = [cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) for jpeg in seq.frames[:2]]
    Tracker(TrackerConfig()).init(images[0], seq.first_box)  # untimed: numba's one-off load
    times = []
    for _ in range(3):
        tracker = Tracker(TrackerConfig())
        t0 = time.process_time()
        tracker.init(images[0], seq.first_box)
        tracker.update(images[1])
        times.append(time.process_time() - t0)
    return BURST * statistics.median(times) / workers


async def test_burst_of_64_creates_then_a_frame_each_all_succeed(burst_replica, frames_720x400):
    seq = frames_720x400
    replica = burst_replica
    limit = max(BURST_LIMIT_S, WORK_FACTOR * _burst_work_s(seq, workers=2))
    before = replica.metrics()
    notices: list[RetryNotice] = []
    first_try: list[bool] = []

    async def camera() -> None:
        mine: list[RetryNotice] = []
        async with AsyncTrackerClient(replica.url, retry=RetryPolicy(on_retry=mine.append)) as client:
            created = await client.create_session(seq.frames[0], seq.first_box)
            first_try.append(not mine)
            tracked = await client.track(seq.frames[1])
        assert created.state == "initialized" and tracked.seq == 1
        notices.extend(mine)

    t0 = time.monotonic()
    await asyncio.gather(*(camera() for _ in range(BURST)))
    elapsed = time.monotonic() - t0
    after = replica.metrics()

    print(f"{BURST} creates + frames in {elapsed:.2f} s (limit {limit:.1f} s), {sum(first_try)} first try")
    assert elapsed < limit, (elapsed, limit)
    refused = _overloaded(after) - _overloaded(before)
    # Every 503 the server sent was retried by the client (none reached a caller), and there
    # was no other server error.
    assert refused == sum(1 for n in notices if getattr(n.error, "status", None) == 503), notices
    assert _server_errors(after) == _server_errors(before)
    assert after["tracker_sessions_created_total"] - before["tracker_sessions_created_total"] == BURST


async def test_queued_requests_are_served_in_arrival_order_across_sessions(small_replica, jpeg_sequence):
    seq = jpeg_sequence
    replica = small_replica
    sids = [create_sid(replica.url, seq.frames[0], seq.first_box, FAST_CONFIG) for _ in range(5)]
    before = replica.metrics()
    finished: list[int] = []

    async def push(client, i):
        r = await client.post(
            f"/v1/sessions/{sids[i]}/frames",
            params={"seq": 1},
            content=seq.frames[1],
            headers={"content-type": "image/jpeg"},
        )
        assert r.status_code == 200, r.text
        finished.append(i)
        return r.json()["latency_ms"]["queue"]

    async def until_server_took(client, n: int) -> None:
        # The arrival order is the server's, not the client's: request i is sent only once the
        # server has taken the i before it (done, in the slot or queued). Client-side sleeps
        # alone let a loaded machine deliver them out of order.
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            m = parse_metrics((await client.get("/metrics")).text)
            if len(finished) + m["tracker_pool_inflight"] + m["tracker_pool_queued"] >= n:
                return
            await asyncio.sleep(0.005)
        raise AssertionError(f"the server never took {n} requests")

    async with httpx.AsyncClient(base_url=replica.url, timeout=30) as client:
        tasks = []
        for i in range(5):
            tasks.append(asyncio.create_task(push(client, i)))
            await until_server_took(client, i + 1)
        queue_ms = await asyncio.gather(*tasks)
    assert finished == [0, 1, 2, 3, 4]
    # Request i >= 1 arrived while 1..i-1 were queued, so it waited at least their whole steps
    # (each STEP_DELAY_MS plus tracking).
    for i in range(2, 5):
        assert queue_ms[i] >= (i - 1) * STEP_DELAY_MS, queue_ms
    after = replica.metrics()
    admitted = 'tracker_queue_wait_ms_count{outcome="admitted"}'
    assert after[admitted] - before.get(admitted, 0.0) >= 5
    waited_long = 'tracker_queue_wait_ms_bucket{le="100.0",outcome="admitted"}'
    assert after[admitted] - after[waited_long] >= before.get(admitted, 0) - before.get(waited_long, 0) + 2


async def test_sustained_overload_is_refused_quickly_boundedly_and_recovers(small_replica, jpeg_sequence):
    seq = jpeg_sequence
    replica = small_replica
    sids = [create_sid(replica.url, seq.frames[0], seq.first_box, FAST_CONFIG) for _ in range(24)]
    next_seq = dict.fromkeys(sids, 0)
    idle = list(sids)  # sessions without a request in flight (one request per session at once)
    refusals: list[float] = []
    statuses: list[int] = []
    queued_seen: list[float] = []

    async def one(client, sid):
        next_seq[sid] += 1
        t0 = time.perf_counter()
        try:
            r = await client.post(
                f"/v1/sessions/{sid}/frames",
                params={"seq": next_seq[sid]},
                content=seq.frames[next_seq[sid] % len(seq.frames)],
                headers={"content-type": "image/jpeg"},
            )
        finally:
            idle.append(sid)
        statuses.append(r.status_code)
        if r.status_code == 503:
            assert r.json()["code"] == "overloaded" and int(r.headers["retry-after"]) >= 1
            refusals.append(time.perf_counter() - t0)
        else:
            assert r.status_code == 200, r.text

    async def load(client, seconds: float, rate: float):
        tasks = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if idle:
                tasks.append(asyncio.create_task(one(client, idle.pop(0))))
            await asyncio.sleep(1.0 / rate)
        await asyncio.gather(*tasks)

    async def watch_queue(stop: asyncio.Event):
        async with httpx.AsyncClient(base_url=replica.url, timeout=10) as probe:
            while not stop.is_set():
                metrics = parse_metrics((await probe.get("/metrics")).text)
                queued_seen.append(metrics["tracker_pool_queued"])
                await asyncio.sleep(0.25)

    limits = httpx.Limits(max_connections=100, max_keepalive_connections=100)
    async with httpx.AsyncClient(base_url=replica.url, timeout=30, limits=limits) as client:
        await load(client, 2.0, OVERLOAD_RATE)  # warm-up: connections, allocator
        rss_start = replica.process_rss_kib()["api"]
        refusals.clear()
        statuses.clear()
        stop = asyncio.Event()
        watcher = asyncio.create_task(watch_queue(stop))
        await load(client, 8.0, OVERLOAD_RATE)
        stop.set()
        await watcher
        rss_end = replica.process_rss_kib()["api"]

    ok, refused = statuses.count(200), statuses.count(503)
    p99 = sorted(refusals)[int(0.99 * (len(refusals) - 1))]
    print(
        f"overload: {ok} tracked, {refused} refused; 503 latency p50 {statistics.median(refusals):.3f} s "
        f"p99 {p99:.3f} s (wait {OVERLOAD_WAIT_S} s); queue max {max(queued_seen):.0f}; "
        f"API RSS {rss_start} -> {rss_end} KiB"
    )
    assert refused > ok > 0  # well above capacity, and still working at capacity
    assert p99 <= OVERLOAD_WAIT_S + 0.4, p99  # refused within the wait (bench: the 100 ms claim)
    assert max(queued_seen) <= OVERLOAD_QUEUE
    assert rss_end < 1.10 * rss_start, (rss_start, rss_end)

    # The load is gone: the queue drains within one wait, and the next frame goes straight through.
    await asyncio.sleep(OVERLOAD_WAIT_S)
    sid = sids[0]
    t0 = time.perf_counter()
    r = frame(replica.url, sid, next_seq[sid] + 1, seq.frames[0])
    # one step (250 ms of injected delay) plus a loaded machine's overheads, and no queueing
    assert r.status_code == 200 and time.perf_counter() - t0 < STEP_DELAY_MS / 1000 + 1.0, r.text
    assert r.json()["latency_ms"]["queue"] < 50
    assert httpx.get(replica.url + "/readyz").status_code == 200
