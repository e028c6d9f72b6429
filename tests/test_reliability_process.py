"""Process-level faults on one replica: overload (REST 503 + Retry-After once the admission wait
runs out, WebSocket drops), a worker process crash (pool rebuilt, service goes on), and graceful
shutdown on SIGTERM (in-flight frames finish, streams closed with 1001/1012, clean exit).
docs/RELIABILITY.md.

The replica has one worker, one in-flight slot, a test-only step delay (TRACKER_TEST_STEP_DELAY_MS)
longer than its admission wait, so "the pool is busy for longer than a request may wait" is a fact
the test controls, not a race. (Bursts the queue absorbs: test_reliability_burst.py.)
"""

from __future__ import annotations

import json
import os
import signal
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.framing import encode_message

from helpers.processes import Replica, one_slot_env
from helpers.rest import FAST_CONFIG, assert_problem, create_sid, frame, in_background, info

pytestmark = pytest.mark.slow

DELAY_MS = 1000
WAIT_S = 0.4
ENV = one_slot_env(DELAY_MS, WAIT_S)


@pytest.fixture(scope="module")
def svc():
    replica = Replica(ENV)
    yield replica
    replica.stop()


def _recv_json(ws, timeout=30):
    return json.loads(ws.recv(timeout=timeout))


def test_overload_rest_503_with_retry_after(svc, jpeg_sequence):
    seq = jpeg_sequence
    busy, other = (create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG) for _ in range(2))
    running = in_background(frame, svc.url, busy, 1, seq.frames[1])
    time.sleep(0.3)  # the one slot is taken for another ~0.7 s
    create_while_busy = in_background(
        httpx.post,
        f"{svc.url}/v1/sessions",
        timeout=30,
        files={"image": ("f.jpg", seq.frames[0], "image/jpeg")},
        data={"box": ",".join(map(str, seq.first_box))},
    )
    t0 = time.monotonic()
    r = frame(svc.url, other, 1, seq.frames[1])
    waited = time.monotonic() - t0
    body = assert_problem(r, 503, "overloaded")
    assert int(r.headers["retry-after"]) >= 1 and f"{WAIT_S:g} s" in body["detail"]
    assert WAIT_S <= waited < WAIT_S + 0.5, waited  # it waited in the queue, then gave up
    r = create_while_busy.result(timeout=30)
    assert_problem(r, 503, "overloaded")
    assert int(r.headers["retry-after"]) >= 1
    assert info(svc.url, other).json()["version"] == 1  # refused: nothing changed
    assert running.result(timeout=30).status_code == 200
    # once the slot is free, the refused frame goes through as sent
    assert frame(svc.url, other, 1, seq.frames[1]).status_code == 200
    assert svc.metrics()['tracker_errors_total{code="overloaded"}'] >= 2


def test_overload_drops_realtime_ws_frames_and_lossless_waits_bounded(svc, jpeg_sequence):
    seq = jpeg_sequence
    busy, streamed = (create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG) for _ in range(2))
    with connect(f"{svc.ws_url}/v1/sessions/{streamed}/stream") as ws:
        assert _recv_json(ws)["type"] == "hello"
        running = in_background(frame, svc.url, busy, 1, seq.frames[1])
        time.sleep(0.3)
        ws.send(encode_message({"type": "frame", "seq": 1}, seq.frames[1]))
        msg = _recv_json(ws)
        assert msg == {"type": "dropped", "seq": 1, "reason": "overloaded"}, msg
        assert running.result(timeout=30).status_code == 200
        ws.send(encode_message({"type": "frame", "seq": 2}, seq.frames[2]))
        msg = _recv_json(ws)
        assert msg["type"] == "result" and msg["seq"] == 2
        assert msg["dropped_since_last"] == 1  # the overloaded frame is accounted for
    # lossless mode waits for the slot instead of dropping, as long as the admission wait
    # allows; then the frame is an `overloaded` error with retry_after_s, and resending the
    # same seq tracks it
    with connect(f"{svc.ws_url}/v1/sessions/{streamed}/stream?mode=lossless") as ws:
        assert _recv_json(ws)["type"] == "hello"
        running = in_background(frame, svc.url, busy, 2, seq.frames[2])
        time.sleep(0.3)
        ws.send(encode_message({"type": "frame", "seq": 3}, seq.frames[3]))
        msg = _recv_json(ws)
        assert msg["type"] == "error" and msg["code"] == "overloaded" and msg["seq"] == 3, msg
        assert msg["retry_after_s"] >= 1
        assert running.result(timeout=30).status_code == 200
        ws.send(encode_message({"type": "frame", "seq": 3}, seq.frames[3]))
        msg = _recv_json(ws)
        assert msg["type"] == "result" and msg["seq"] == 3, msg
    assert svc.metrics()['tracker_frames_dropped_total{reason="overloaded"}'] >= 1


def test_worker_crash_rebuilds_the_pool(svc, jpeg_sequence):
    """SIGKILL the worker process while it tracks a frame: that frame answers 503 (nothing is
    committed), the pool is rebuilt with a new process, and the same seq then goes through."""
    seq = jpeg_sequence
    sid = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    [old_worker] = svc.worker_pids()
    restarts = svc.metrics()["tracker_pool_restarts"]
    running = in_background(frame, svc.url, sid, 1, seq.frames[1])
    time.sleep(0.4)
    os.kill(old_worker, signal.SIGKILL)
    r = running.result(timeout=30)
    assert_problem(r, 503, "overloaded")
    assert r.headers["retry-after"]
    assert info(svc.url, sid).json()["version"] == 1
    deadline = time.monotonic() + 60
    while True:  # a client retrying as told by Retry-After
        r = frame(svc.url, sid, 1, seq.frames[1])
        if r.status_code == 200:
            break
        assert r.status_code == 503 and time.monotonic() < deadline, r.text
        time.sleep(0.5)
    assert "x-replayed" not in r.headers
    assert info(svc.url, sid).json()["version"] == 2
    new_workers = svc.worker_pids()
    assert len(new_workers) == 1 and new_workers[0] != old_worker
    assert svc.metrics()["tracker_pool_restarts"] == restarts + 1
    assert httpx.get(svc.url + "/readyz").status_code == 200
    assert svc.proc.poll() is None


def test_worker_crash_while_idle(svc, jpeg_sequence):
    """A worker that dies between frames: the next frames succeed within a few retries."""
    seq = jpeg_sequence
    sid = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    [worker] = svc.worker_pids()
    os.kill(worker, signal.SIGKILL)
    time.sleep(0.5)
    statuses = []
    deadline = time.monotonic() + 60
    while not statuses or statuses[-1] != 200:
        assert time.monotonic() < deadline, statuses
        r = frame(svc.url, sid, 1, seq.frames[1])
        statuses.append(r.status_code)
        if r.status_code != 200:
            assert_problem(r, 503, "overloaded")
            time.sleep(0.5)
    assert statuses.count(200) == 1 and set(statuses) <= {200, 503}
    assert frame(svc.url, sid, 2, seq.frames[2]).status_code == 200


def test_graceful_shutdown_on_sigterm(jpeg_sequence):
    """SIGTERM while a REST frame is being tracked and a WebSocket stream is open: the frame
    finishes with 200, the stream is closed with 1001/1012, new connections are refused, and
    the process exits cleanly after its lifespan shutdown."""
    seq = jpeg_sequence
    replica = Replica(ENV)
    try:
        rest_sid = create_sid(replica.url, seq.frames[0], seq.first_box, FAST_CONFIG)
        ws_sid = create_sid(replica.url, seq.frames[0], seq.first_box, FAST_CONFIG)
        with connect(f"{replica.ws_url}/v1/sessions/{ws_sid}/stream?mode=lossless") as ws:
            assert _recv_json(ws)["type"] == "hello"
            in_flight = in_background(frame, replica.url, rest_sid, 1, seq.frames[1])
            time.sleep(0.4)
            replica.proc.send_signal(signal.SIGTERM)
            r = in_flight.result(timeout=30)
            assert r.status_code == 200, r.text
            assert r.json()["seq"] == 1
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=20)
            assert closed.value.rcvd is not None and closed.value.rcvd.code in (1001, 1012), closed.value
        # uvicorn finishes its shutdown, then re-raises the signal it caught: -SIGTERM
        assert replica.proc.wait(timeout=30) in (0, -signal.SIGTERM)
        with pytest.raises(httpx.ConnectError):
            httpx.get(replica.url + "/healthz", timeout=2)
        log = replica.log_tail(20000)
        assert "Application shutdown complete" in log, log  # lifespan ran: pool and store closed
        assert "Traceback" not in log, log
    finally:
        replica.stop()
