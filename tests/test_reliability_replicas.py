"""Several replicas on one Redis: a replica killed mid-frame, two replicas racing on one session,
sliding TTL kept alive by traffic, idle expiry, a Redis restart mid-stream, and one of two replicas
killed behind the shipped nginx config (docs/RELIABILITY.md).

Replica A injects a step delay (TRACKER_TEST_STEP_DELAY_MS) so a frame is reliably "in flight" when the
test acts; replica B runs at full speed. Both share the real Redis on 127.0.0.1:6379 under a key
prefix private to this module. The Redis-restart test runs its own redis-server on a free port.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from helpers.nginx import NginxProxy, SilentServer, nginx_or_skip
from helpers.processes import RedisServer, Replica
from helpers.rest import FAST_CONFIG, assert_problem, create, create_sid, frame, info

pytestmark = pytest.mark.slow

LEASE_MS = 1500
DELAY_MS = 1200
TTL_S = 4


@pytest.fixture(scope="module")
def replicas(redis_url, module_redis_prefix):
    common = {
        "TRACKER_REDIS_URL": redis_url,
        "TRACKER_REDIS_PREFIX": module_redis_prefix,
        "TRACKER_LEASE_MS": LEASE_MS,
        "TRACKER_LEASE_WAIT_MS": 300,
        "TRACKER_SESSION_TTL_S": TTL_S,
        "TRACKER_TOMBSTONE_GRACE_S": 600,
    }
    with ThreadPoolExecutor(2) as ex:  # start both at once: half the wait
        fa = ex.submit(Replica, {**common, "TRACKER_TEST_STEP_DELAY_MS": DELAY_MS})
        fb = ex.submit(Replica, common)
        a, b = fa.result(), fb.result()
    yield a, b
    a.stop()
    b.stop()


def _post_until_applied(url, sid, seq_no, jpeg, deadline_s=10.0):
    """What a client does with 409 session_busy / 503: wait Retry-After, send the same seq."""
    deadline = time.monotonic() + deadline_s
    answers = []
    while True:
        r = frame(url, sid, seq_no, jpeg)
        answers.append(r.status_code)
        if r.status_code == 200 or time.monotonic() > deadline:
            return r, answers
        assert r.status_code in (409, 503), r.text
        assert r.json()["code"] in ("session_busy", "overloaded"), r.text
        assert "retry-after" in r.headers
        time.sleep(0.2)


def test_two_replicas_racing_on_one_session(replicas, jpeg_sequence):
    """The same seq and then different seqs sent to both replicas at once: every frame is applied
    at most once, the version rises by exactly the number of frames applied, nothing is lost."""
    a, b = replicas
    seq = jpeg_sequence
    sid = create_sid(b.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    with ThreadPoolExecutor(2) as ex:
        fa = ex.submit(frame, a.url, sid, 1, seq.frames[1])
        time.sleep(0.2)  # A holds the lease now, its frame in the delayed step
        fb = ex.submit(frame, b.url, sid, 1, seq.frames[1])
        ra, rb = fa.result(), fb.result()
    assert ra.status_code == 200 and "x-replayed" not in ra.headers, ra.text
    # B either found the lease taken (409 busy) or, after A committed, replayed A's result
    assert rb.status_code in (200, 409), rb.text
    if rb.status_code == 409:
        assert rb.json()["code"] == "session_busy" and rb.headers["retry-after"]
    else:
        assert rb.headers.get("x-replayed") == "true" and rb.json()["box"] == ra.json()["box"]
    body = info(b.url, sid).json()
    assert (body["version"], body["last_seq"], body["counters"]["processed"]) == (2, 1, 2)

    # different seqs at once, many rounds: ver == 1 + frames applied, last_seq == max applied
    applied = {1}
    for round_no in range(3):
        s1, s2 = 2 + 2 * round_no, 3 + 2 * round_no
        with ThreadPoolExecutor(2) as ex:
            f1 = ex.submit(frame, b.url, sid, s1, seq.frames[s1])
            f2 = ex.submit(frame, b.url, sid, s2, seq.frames[s2])
            f3 = ex.submit(frame, a.url, sid, s2, seq.frames[s2])
            answers = [(s1, f1.result()), (s2, f2.result()), (s2, f3.result())]
        for s, r in answers:
            assert r.status_code in (200, 409), r.text
            if r.status_code == 200 and "x-replayed" not in r.headers:
                assert s not in applied, f"seq {s} applied twice"
                applied.add(s)
            elif r.status_code == 409:
                assert r.json()["code"] in ("session_busy", "stale_frame")
        body = info(b.url, sid).json()
        assert body["version"] == 1 + len(applied), (body, applied)
        assert body["last_seq"] == max(applied)


def test_ttl_slides_with_traffic_then_expires(replicas, jpeg_sequence):
    """Frames every second keep a 4 s-TTL session alive for 7 s; then 5 s idle -> 410 expired."""
    _a, b = replicas
    seq = jpeg_sequence
    sid = create_sid(b.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 7.0:
        n += 1
        r = frame(b.url, sid, n, seq.frames[n])
        assert r.status_code == 200, (time.monotonic() - t0, r.text)
        time.sleep(1.0)
    assert time.monotonic() - t0 > TTL_S + 2  # the session outlived its TTL thanks to traffic
    assert info(b.url, sid).json()["last_seq"] == n
    time.sleep(TTL_S + 1.0)
    body = assert_problem(frame(b.url, sid, n + 1, seq.frames[n + 1]), 410, "session_expired")
    assert body.get("reason") == "expired"
    assert_problem(info(b.url, sid), 410, "session_expired")


def test_replica_killed_mid_frame(replicas, jpeg_sequence):
    """kill -9 of replica A (API and workers) while it tracks seq 1. The client retries the same
    seq on B: applied exactly once (ver 1 -> 2), and a further retry is a replay (ver stays 2)."""
    a, b = replicas
    seq = jpeg_sequence
    sid = create_sid(b.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    outcome = {}

    def send_to_a():
        try:
            outcome["a"] = frame(a.url, sid, 1, seq.frames[1], timeout=20)
        except httpx.HTTPError as exc:
            outcome["a"] = exc

    sender = threading.Thread(target=send_to_a)
    sender.start()
    time.sleep(0.5)  # A has taken the lease and is inside its 1.2 s step
    a.kill9()
    sender.join(timeout=20)
    assert isinstance(outcome["a"], httpx.HTTPError), outcome  # the client saw the crash
    assert info(b.url, sid).json()["version"] == 1  # nothing was committed by A

    r, answers = _post_until_applied(b.url, sid, 1, seq.frames[1])
    assert r.status_code == 200 and "x-replayed" not in r.headers, (answers, r.text)
    body = info(b.url, sid).json()
    assert (body["version"], body["last_seq"]) == (2, 1)
    again = frame(b.url, sid, 1, seq.frames[1])
    assert again.status_code == 200 and again.headers.get("x-replayed") == "true"
    assert info(b.url, sid).json()["version"] == 2
    assert frame(b.url, sid, 2, seq.frames[2]).status_code == 200
    assert info(b.url, sid).json()["version"] == 3


def test_redis_restarted_mid_stream(jpeg_sequence):
    """Redis goes away under a streaming session: /readyz 503, requests 503
    state_store_unavailable (with Retry-After, fast), /healthz still 200. Redis comes back empty:
    the service recovers without a restart, the old session is 404, and the project's own client
    re-creates the session from its last box on the current frame."""
    from client import TrackerClient, UnavailableError

    seq = jpeg_sequence
    redis_server = RedisServer()
    replica = Replica({"TRACKER_REDIS_URL": redis_server.url, "TRACKER_REDIS_TIMEOUT_S": 0.5})
    sdk = TrackerClient(replica.url, timeout=30)
    try:
        url = replica.url
        sdk.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
        sid = sdk.session_id
        for n in (1, 2):
            sdk.track(seq.frames[n])

        redis_server.stop()
        deadline = time.monotonic() + 10
        while httpx.get(url + "/readyz").status_code != 503:
            assert time.monotonic() < deadline, "readiness never flipped"
            time.sleep(0.1)
        ready = httpx.get(url + "/readyz")
        assert ready.json()["checks"]["store"] is False and ready.headers["retry-after"]
        assert httpx.get(url + "/healthz").status_code == 200
        t0 = time.monotonic()
        r = frame(url, sid, 3, seq.frames[3])
        assert time.monotonic() - t0 < 5.0  # fails fast, does not hang
        assert_problem(r, 503, "state_store_unavailable")
        assert r.headers["retry-after"]
        assert_problem(info(url, sid), 503, "state_store_unavailable")
        assert_problem(create(url, seq.frames[3], seq.first_box, FAST_CONFIG), 503, "state_store_unavailable")
        with pytest.raises(UnavailableError):
            sdk.track(seq.frames[3])

        redis_server.start()  # same port, empty: every session is gone
        deadline = time.monotonic() + 15
        while httpx.get(url + "/readyz").status_code != 200:
            assert time.monotonic() < deadline, "service did not recover after Redis came back"
            time.sleep(0.2)
        assert replica.proc.poll() is None  # recovered in place, no restart
        assert_problem(frame(url, sid, 4, seq.frames[4]), 404, "session_not_found")
        result = sdk.track(seq.frames[4])
        assert result.recreated and sdk.session_id != sid
        after = sdk.track(seq.frames[5])
        assert not after.recreated
        assert info(url, sdk.session_id).json()["version"] == 2
    finally:
        sdk.close()
        replica.stop()
        redis_server.stop()


def test_replica_killed_mid_multi_target_frame(replicas, redis_url, module_redis_prefix, jpeg_sequence):
    """kill -9 of a replica while it tracks a frame of a three-target session (its targets split
    over two workers): no target is advanced (ver, seq and every blob as before), and the retry
    on B applies the frame once, each target equal to the library."""
    from helpers.reference import library_results

    _a, b = replicas
    seq = jpeg_sequence
    boxes = [seq.first_box, (100.0, 90.0, 40.0, 40.0), (280.0, 60.0, 30.0, 36.0)]
    # A replica of its own (the module's A is killed by another test), two workers, delayed steps
    victim = Replica(
        {
            "TRACKER_REDIS_URL": redis_url,
            "TRACKER_REDIS_PREFIX": module_redis_prefix,
            "TRACKER_LEASE_MS": LEASE_MS,
            "TRACKER_POOL_SIZE": 2,
            "TRACKER_TEST_STEP_DELAY_MS": DELAY_MS,
        }
    )
    try:
        r = httpx.post(
            f"{b.url}/v1/sessions",
            files={"image": ("f.jpg", seq.frames[0], "image/jpeg")},
            data={"box": [",".join(map(str, bx)) for bx in boxes], "config": '{"preset": "baseline"}'},
            timeout=60,
        )
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        import redis

        raw = redis.Redis.from_url(redis_url)
        before = raw.hgetall(f"{module_redis_prefix}:{{{sid}}}:s")
        outcome = {}

        def send_to_victim():
            try:
                outcome["a"] = frame(victim.url, sid, 1, seq.frames[1], timeout=20)
            except httpx.HTTPError as exc:
                outcome["a"] = exc

        sender = threading.Thread(target=send_to_victim)
        sender.start()
        time.sleep(0.6)  # the victim holds the lease; both workers are inside the delayed step
        victim.kill9()
        sender.join(timeout=20)
        assert isinstance(outcome["a"], httpx.HTTPError), outcome
        after = raw.hgetall(f"{module_redis_prefix}:{{{sid}}}:s")
        for field in (b"ver", b"seq", b"blobs", b"last"):
            assert after[field] == before[field], field  # not one target advanced
        raw.close()

        r, answers = _post_until_applied(b.url, sid, 1, seq.frames[1])
        assert r.status_code == 200 and "x-replayed" not in r.headers, (answers, r.text)
        assert frame(b.url, sid, 1, seq.frames[1]).headers.get("x-replayed") == "true"
        got = r.json()["targets"]
        for entry, box in zip(got, boxes):
            want = library_results(seq.frames[:2], box, FAST_CONFIG)[1]
            assert entry["box"] == pytest.approx(want["box"], abs=0.01) and entry["age"] == 1
        body = info(b.url, sid).json()
        assert (body["version"], body["last_seq"], body["counters"]["processed"]) == (2, 1, 2)
    finally:
        victim.stop()


def test_replica_killed_behind_nginx_no_request_waits_over_a_second(
    tmp_path, redis_url, module_redis_prefix, jpeg_sequence
):
    """docker/nginx.conf (real nginx) in front of two replicas and of an address gone silent (a
    container that is gone while its address is still listed: only a connect timeout ends a
    connect). Replica A is SIGKILLed between frames. Every request answers in under 1 s, with
    no error, and every session goes on from where it was on B: none is lost or restarted."""
    nginx_or_skip()
    env = {"TRACKER_REDIS_URL": redis_url, "TRACKER_REDIS_PREFIX": module_redis_prefix}
    with ThreadPoolExecutor(2) as ex:
        a, b = ex.map(Replica, [env, env])
    silent = SilentServer()
    proxy = NginxProxy(tmp_path, [f"127.0.0.1:{a.port}", f"127.0.0.1:{b.port}", silent.address])
    seq = jpeg_sequence
    waits: list[tuple[float, str]] = []

    def timed(what: str, call):
        started = time.perf_counter()
        r = call()
        waits.append((time.perf_counter() - started, what))
        assert r.status_code in (200, 201), (what, r.status_code, r.text)
        return r

    try:
        sids = [
            timed("create", lambda: create(proxy.url, seq.frames[0], seq.first_box, FAST_CONFIG)).json()[
                "session_id"
            ]
            for _ in range(8)
        ]
        for n in (1, 2):
            for sid in sids:
                timed(f"{sid} seq {n}", lambda sid=sid, n=n: frame(proxy.url, sid, n, seq.frames[n]))
        served_by_a = sum(v for k, v in a.metrics().items() if k.startswith("tracker_frames_processed_total"))
        a.kill9()
        for n in (3, 4, 5, 6):
            for sid in sids:
                r = timed(f"{sid} seq {n}", lambda sid=sid, n=n: frame(proxy.url, sid, n, seq.frames[n]))
                assert r.json()["seq"] == n and "x-replayed" not in r.headers
        for sid in sids:  # nothing lost: every frame applied once, in order, on the same session
            body = timed(f"{sid} info", lambda sid=sid: info(proxy.url, sid)).json()
            assert (body["version"], body["last_seq"]) == (7, 6), body
    finally:
        proxy.stop()
        silent.close()
        a.stop()
        b.stop()
    assert served_by_a > 0, "replica A served no session before the kill: the test proved nothing"
    worst = max(waits)
    assert worst[0] < 1.0, f"slowest request {worst[1]}: {worst[0]:.2f} s"
