"""Every problem code of docs/api.md, reached over a real socket against real service processes,
each answered as application/problem+json with its documented status."""

from __future__ import annotations

import threading
import time

import cv2
import httpx
import numpy as np
import pytest

from helpers.rest import FAST_CONFIG, assert_problem, create, frame


@pytest.fixture(scope="module")
def session(service_url, jpeg_sequence):
    r = create(service_url, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


# ------------------------------------------------------------------ 400 / 404 / 409 / 410


def test_bad_request(service_url, session, jpeg_frame):
    assert_problem(frame(service_url, session, "abc", jpeg_frame), 400, "bad_request")
    assert_problem(
        httpx.post(
            f"{service_url}/v1/sessions/{session}/frames",
            content=jpeg_frame,
            headers={"content-type": "image/jpeg"},
        ),
        400,
        "bad_request",
    )
    missing_box = httpx.post(
        f"{service_url}/v1/sessions", files={"image": ("f.jpg", jpeg_frame, "image/jpeg")}
    )
    assert_problem(missing_box, 400, "bad_request")


def test_not_found(service_url, jpeg_frame):
    assert_problem(frame(service_url, "s_nope", 1, jpeg_frame), 404, "session_not_found")
    assert_problem(httpx.get(f"{service_url}/v1/sessions/s_nope"), 404, "session_not_found")
    assert_problem(httpx.get(f"{service_url}/v2/whatever"), 404, "not_found")


@pytest.mark.parametrize(
    "method,path,allow",
    [
        ("TRACE", "/v1/sessions", "POST"),
        ("PATCH", "/v1/sessions", "POST"),
        ("PATCH", "/v1/sessions/s_any", "DELETE, GET"),
        ("GET", "/v1/sessions/s_any/frames", "POST"),
        ("POST", "/v1/sessions/s_any/target", "PUT"),
        ("PUT", "/healthz", "GET"),
        ("DELETE", "/metrics", "GET"),
        ("POST", "/", "GET, HEAD"),
    ],
)
def test_method_not_allowed_names_the_allowed_methods(service_url, method, path, allow):
    """A wrong method on a known path is 405 with every method that path does take in `Allow`
    (not the demo page's `GET, HEAD`), and an unknown path stays 404 whatever the method."""
    resp = httpx.request(method, service_url + path, timeout=10)
    assert_problem(resp, 405, "method_not_allowed")
    assert resp.headers["allow"] == allow
    assert_problem(httpx.request(method, f"{service_url}/v2{path}", timeout=10), 404, "not_found")


def test_demo_page_files_answer_get_and_head(service_url):
    for path in ("/", "/index.html", "/demo.js", "/demo.css"):
        got, head = httpx.get(service_url + path), httpx.head(service_url + path)
        assert got.status_code == head.status_code == 200, path
        assert head.headers["content-length"] == str(len(got.content)) and not head.content


def test_stale_frame_and_frame_size_mismatch(service_url, session, jpeg_sequence):
    assert frame(service_url, session, 5, jpeg_sequence.frames[1]).status_code == 200
    body = assert_problem(frame(service_url, session, 4, jpeg_sequence.frames[2]), 409, "stale_frame")
    assert body["last_seq"] == 5 and body["session_id"] == session
    small = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    body = assert_problem(frame(service_url, session, 6, small), 409, "frame_size_mismatch")
    assert body["session_id"] == session  # api.md: problems carry the session where it is known
    # a rejected frame consumes no seq and changes nothing
    info = httpx.get(f"{service_url}/v1/sessions/{session}").json()
    assert info["last_seq"] == 5


def test_deleted_session_is_gone(service_url, jpeg_sequence):
    sid = create(service_url, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG).json()[
        "session_id"
    ]
    assert httpx.delete(f"{service_url}/v1/sessions/{sid}").status_code == 204
    assert_problem(frame(service_url, sid, 1, jpeg_sequence.frames[1]), 410, "session_expired")


# ------------------------------------------------------------------ 413 / 415 / 422


def test_payload_too_large_with_and_without_content_length(service_url, session):
    limit = httpx.get(f"{service_url}/v1/info").json()["limits"]["max_image_bytes"]
    body = b"\xff\xd8" + b"\0" * (limit - 1)
    assert_problem(frame(service_url, session, 100, body), 413, "payload_too_large")

    def chunks():  # no Content-Length: chunked transfer, refused while streaming
        for i in range(0, len(body), 256 * 1024):
            yield body[i : i + 256 * 1024]

    resp = httpx.post(
        f"{service_url}/v1/sessions/{session}/frames",
        params={"seq": 100},
        content=chunks(),
        headers={"content-type": "image/jpeg"},
        timeout=60,
    )
    assert "content-length" not in resp.request.headers
    assert_problem(resp, 413, "payload_too_large")
    big_create = httpx.post(
        f"{service_url}/v1/sessions",
        data={"box": "1,1,5,5"},
        files={"image": ("f.jpg", body, "image/jpeg")},
        timeout=60,
    )
    assert_problem(big_create, 413, "payload_too_large")


def test_unsupported_media_type(service_url, session, jpeg_frame):
    r = frame(service_url, session, 100, jpeg_frame, content_type="text/plain")
    assert_problem(r, 415, "unsupported_media_type")
    assert r.headers["accept"] == "image/jpeg"
    png = cv2.imencode(".png", np.zeros((20, 20, 3), np.uint8))[1].tobytes()
    assert_problem(frame(service_url, session, 100, png), 415, "unsupported_media_type")
    assert_problem(create(service_url, png, "1,1,5,5"), 415, "unsupported_media_type")
    not_multipart = httpx.post(
        f"{service_url}/v1/sessions", content=jpeg_frame, headers={"content-type": "image/jpeg"}
    )
    assert_problem(not_multipart, 415, "unsupported_media_type")


def test_invalid_and_oversized_images(service_url, session, jpeg_frame):
    assert_problem(frame(service_url, session, 100, jpeg_frame[: len(jpeg_frame) // 2]), 422, "invalid_image")
    assert_problem(
        frame(service_url, session, 100, b"\xff\xd8" + bytes(range(256)) * 8), 422, "invalid_image"
    )
    bomb = cv2.imencode(".jpg", np.zeros((6000, 6000), np.uint8))[1].tobytes()
    assert_problem(frame(service_url, session, 100, bomb), 422, "image_too_large")
    assert_problem(create(service_url, bomb, "1,1,5,5"), 422, "image_too_large")
    info = httpx.get(f"{service_url}/v1/sessions/{session}").json()
    assert info["counters"]["processed"] <= 2  # none of these reached the tracker


@pytest.mark.parametrize(
    "box", ["0,0,0,10", "10,10,5,-3", "nan,1,5,5", "1,2,3", "a,b,c,d", "5000,5000,10,10", "-100,-100,50,50"]
)
def test_invalid_box(service_url, jpeg_frame, box):
    assert_problem(create(service_url, jpeg_frame, box), 422, "invalid_box")


@pytest.mark.parametrize(
    "config",
    [
        {"no_such_knob": 1},
        {"preset": "nope"},
        {"learning_rate": 7},
        "not json",
        "[1, 2]",
        {"early_frames": 2**70},  # past 64 bits: the workers' JSON cannot carry it
        {"admm_lambda": float("inf")},  # Python's json reads Infinity; JSON has none
    ],
)
def test_invalid_config(service_url, jpeg_sequence, config):
    r = create(service_url, jpeg_sequence.frames[0], jpeg_sequence.first_box, config)
    assert_problem(r, 422, "invalid_config")


def test_invalid_box_at_reinit(service_url, session, jpeg_sequence):
    r = httpx.put(
        f"{service_url}/v1/sessions/{session}/target",
        params={"seq": 50},
        files={"image": ("f.jpg", jpeg_sequence.frames[3], "image/jpeg")},
        data={"box": "1,1,0,0"},
    )
    assert_problem(r, 422, "invalid_box")


# ------------------------------------------------------------------ 401 / 403 / 429


@pytest.fixture(scope="module")
def keyed_url(service_factory):
    return service_factory({"TRACKER_API_KEYS": "key-a,key-b", "TRACKER_MAX_SESSIONS": "2"}).url


def test_auth_and_ownership(keyed_url, jpeg_sequence):
    seq = jpeg_sequence
    a, b = {"Authorization": "Bearer key-a"}, {"X-API-Key": "key-b"}
    r = assert_problem(create(keyed_url, seq.frames[0], seq.first_box), 401, "unauthenticated")
    assert_problem(
        create(keyed_url, seq.frames[0], seq.first_box, headers={"Authorization": "Bearer wrong"}),
        401,
        "unauthenticated",
    )
    assert r  # the problem body
    made = create(keyed_url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=a)
    assert made.status_code == 201, made.text
    sid = made.json()["session_id"]
    assert_problem(httpx.get(f"{keyed_url}/v1/sessions/{sid}", headers=b), 403, "forbidden")
    assert_problem(frame(keyed_url, sid, 1, seq.frames[1], headers=b), 403, "forbidden")
    assert_problem(httpx.delete(f"{keyed_url}/v1/sessions/{sid}", headers=b), 403, "forbidden")
    assert frame(keyed_url, sid, 1, seq.frames[1], headers=a).status_code == 200
    assert httpx.get(f"{keyed_url}/healthz").status_code == 200  # ops stay open
    assert httpx.delete(f"{keyed_url}/v1/sessions/{sid}", headers=a).status_code == 204


def test_too_many_sessions(keyed_url, jpeg_sequence):
    seq, a = jpeg_sequence, {"Authorization": "Bearer key-a"}
    made = [create(keyed_url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=a) for _ in range(2)]
    assert [m.status_code for m in made] == [201, 201]
    r = create(keyed_url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=a)
    assert_problem(r, 429, "too_many_sessions")
    assert int(r.headers["retry-after"]) >= 1
    for m in made:
        httpx.delete(f"{keyed_url}/v1/sessions/{m.json()['session_id']}", headers=a)
    assert create(keyed_url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=a).status_code == 201


# ------------------------------------------------------------------ 409 busy / 503


@pytest.fixture(scope="module")
def slow_url(service_factory):
    """Every step sleeps 1.5 s in the worker; one pool slot; no waiting for a busy lease; a
    request waits 0.5 s for the slot (less than a step) before 503."""
    return service_factory(
        {
            "TRACKER_TEST_STEP_DELAY_MS": "1500",
            "TRACKER_MAX_INFLIGHT": "1",
            "TRACKER_LEASE_WAIT_MS": "0",
            "TRACKER_ADMISSION_WAIT_S": "0.5",
        }
    ).url


def _concurrently(*calls):
    results = [None] * len(calls)

    def run(i, fn):
        results[i] = fn()

    threads = [threading.Thread(target=run, args=(i, fn)) for i, fn in enumerate(calls)]
    for i, t in enumerate(threads):
        t.start()
        time.sleep(0.3 if i == 0 else 0)  # let the first call take the slot / lease
    for t in threads:
        t.join()
    return results


def test_session_busy_and_overloaded(slow_url, jpeg_sequence):
    seq = jpeg_sequence
    a = create(slow_url, seq.frames[0], seq.first_box, FAST_CONFIG).json()["session_id"]
    b = create(slow_url, seq.frames[0], seq.first_box, FAST_CONFIG).json()["session_id"]
    first, busy = _concurrently(
        lambda: frame(slow_url, a, 1, seq.frames[1]), lambda: frame(slow_url, a, 2, seq.frames[2])
    )
    assert first.status_code == 200
    assert_problem(busy, 409, "session_busy")
    first, over = _concurrently(
        lambda: frame(slow_url, a, 2, seq.frames[2]), lambda: frame(slow_url, b, 1, seq.frames[1])
    )
    assert first.status_code == 200
    assert_problem(over, 503, "overloaded")
    assert int(over.headers["retry-after"]) >= 1
    # the refused frames changed nothing: b is still at seq 0, version 1
    info = httpx.get(f"{slow_url}/v1/sessions/{b}").json()
    assert (info["last_seq"], info["version"]) == (0, 1)


def test_state_store_unavailable(service_factory, jpeg_sequence):
    url = service_factory(
        {"TRACKER_REDIS_URL": "redis://127.0.0.1:1/0", "TRACKER_REDIS_TIMEOUT_S": "0.3"},
        ready_path="/healthz",
    ).url
    ready = httpx.get(f"{url}/readyz")
    assert ready.status_code == 503 and ready.json()["checks"]["store"] is False
    r = create(url, jpeg_sequence.frames[0], jpeg_sequence.first_box)
    assert_problem(r, 503, "state_store_unavailable")
    assert "retry-after" in r.headers
    assert_problem(frame(url, "s_x", 1, jpeg_sequence.frames[1]), 503, "state_store_unavailable")
    assert httpx.get(f"{url}/healthz").status_code == 200  # liveness never depends on Redis


# ------------------------------------------------------------------ TTL


@pytest.fixture(scope="module")
def short_ttl_url(service_factory):
    return service_factory({"TRACKER_SESSION_TTL_S": "1.5"}).url


def test_idle_session_expires_but_traffic_keeps_it(short_ttl_url, jpeg_sequence):
    seq = jpeg_sequence
    idle = create(short_ttl_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    busy = create(short_ttl_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    idle_id, busy_id = idle.json()["session_id"], busy.json()["session_id"]
    for i in range(1, 6):  # a frame every 0.5 s for 2.5 s: longer than the TTL
        time.sleep(0.5)
        assert frame(short_ttl_url, busy_id, i, seq.frames[i]).status_code == 200
    body = assert_problem(httpx.get(f"{short_ttl_url}/v1/sessions/{idle_id}"), 410, "session_expired")
    assert body["reason"] == "expired"
    assert httpx.get(f"{short_ttl_url}/v1/sessions/{busy_id}").json()["last_seq"] == 5


def test_an_expired_session_answers_a_resent_frame_with_410(short_ttl_url, jpeg_sequence):
    """The replica's own copy of the last record must not answer for a session that is gone: a
    resent last frame (the replay) and an older one (stale) both get 410, like a new frame."""
    seq = jpeg_sequence
    sid = create(short_ttl_url, seq.frames[0], seq.first_box, FAST_CONFIG).json()["session_id"]
    assert frame(short_ttl_url, sid, 1, seq.frames[1]).status_code == 200
    assert frame(short_ttl_url, sid, 1, seq.frames[1]).headers.get("x-replayed") == "true"
    time.sleep(2.0)  # past the 1.5 s TTL
    for resent in (1, 0, 2):
        body = assert_problem(frame(short_ttl_url, sid, resent, seq.frames[resent]), 410, "session_expired")
        assert body["reason"] == "expired"
