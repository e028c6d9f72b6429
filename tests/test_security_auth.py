"""API-key authentication and session ownership, against a real replica on the real Redis.

REST: `Authorization: Bearer <key>` or `X-API-Key`; missing/unknown key -> 401 with
WWW-Authenticate; a session belongs to the key that created it (403 for every other key, with
no state change). WebSocket: header, subprotocol pair `tracker.v1` + `bearer.<key>`, or (for a
browser that offers only `tracker.v1`) an `{"type": "auth", "token": ...}` first message within
2 s; refusals are HTTP 401 before the handshake, or close 1008 after it. Keys are compared in
constant time and never stored or logged in clear.
"""

from __future__ import annotations

import json
import secrets
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from api.auth import ApiKeyAuth
from api.settings import Settings
from service.errors import ServiceError
from service.framing import encode_message

from helpers.processes import Replica
from helpers.rest import FAST_CONFIG, assert_problem, create, create_sid, frame, info

KEY_A = "ka-" + secrets.token_hex(12)
KEY_B = "kb-" + secrets.token_hex(12)
A = {"Authorization": f"Bearer {KEY_A}"}
B = {"Authorization": f"Bearer {KEY_B}"}


@pytest.fixture(scope="module")
def svc(redis_url, module_redis_prefix):
    replica = Replica(
        {
            "TRACKER_REDIS_URL": redis_url,
            "TRACKER_REDIS_PREFIX": module_redis_prefix,
            "TRACKER_API_KEYS": f"{KEY_A}, {KEY_B}",
        }
    )
    yield replica
    replica.stop()


@pytest.fixture
def sid_a(svc, jpeg_sequence):
    return create_sid(svc.url, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG, headers=A)


def _ws(svc, path):
    return svc.ws_url + path


def _recv(ws, timeout=15):
    return json.loads(ws.recv(timeout=timeout))


def _closed_code(ws) -> int:
    with pytest.raises(ConnectionClosed) as closed:
        while True:
            ws.recv(timeout=10)
    return closed.value.rcvd.code if closed.value.rcvd else 1006


# ---------------------------------------------------------------- REST


def _session_calls(url, sid, jpeg, headers):
    """One request per session route."""
    return {
        "get": lambda: httpx.get(f"{url}/v1/sessions/{sid}", headers=headers),
        "frame": lambda: frame(url, sid, 1, jpeg, headers=headers),
        "batch": lambda: httpx.post(
            f"{url}/v1/sessions/{sid}/frames:batch",
            params={"start_seq": 1},
            headers=headers,
            timeout=30,
            files=[("image", ("a.jpg", jpeg, "image/jpeg"))],
        ),
        "target": lambda: httpx.put(
            f"{url}/v1/sessions/{sid}/target",
            params={"seq": 1},
            headers=headers,
            timeout=30,
            data={"box": "200,150,17,50"},
            files={"image": ("f.jpg", jpeg, "image/jpeg")},
        ),
        "delete": lambda: httpx.delete(f"{url}/v1/sessions/{sid}", headers=headers),
    }


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Authorization": "Bearer wrong"},
        {"Authorization": f"Basic {KEY_A}"},
        {"X-API-Key": KEY_A[:-1]},
        {"Authorization": "Bearer"},
        {"X-API-Key": KEY_A + "x"},
    ],
    ids=["none", "unknown", "basic-scheme", "prefix-of-key", "empty", "key-plus-one"],
)
def test_rest_without_a_valid_key_is_401(svc, sid_a, jpeg_sequence, headers):
    r = create(svc.url, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG, headers=headers)
    assert_problem(r, 401, "unauthenticated")
    assert r.headers["www-authenticate"].lower().startswith("bearer")
    for _name, call in _session_calls(svc.url, sid_a, jpeg_sequence.frames[1], headers).items():
        assert_problem(call(), 401, "unauthenticated")
    body = info(svc.url, sid_a, headers=A).json()
    assert (body["version"], body["last_seq"]) == (1, 0)  # nothing was applied or deleted


def test_ops_endpoints_need_no_key(svc):
    """Probes and scrapers carry no key: liveness, readiness, metrics and limits stay open."""
    for path in ("/healthz", "/readyz", "/metrics", "/v1/info", "/openapi.json"):
        assert httpx.get(svc.url + path).status_code == 200, path
    body = httpx.get(svc.url + "/v1/info").json()
    assert body["auth"] is True and body["auth_mode"] == "api_key"
    assert AUTH_OFF_WARNING not in svc.log_tail(1_000_000)


AUTH_OFF_WARNING = "AUTHENTICATION IS OFF"


def test_shared_store_without_keys_warns_loudly(redis_url, module_redis_prefix):
    """Auth off is meant for the embedded mode only: a Redis-backed replica without keys still
    starts (the compose file is what refuses), but says so at startup and in /v1/info."""
    replica = Replica({"TRACKER_REDIS_URL": redis_url, "TRACKER_REDIS_PREFIX": module_redis_prefix})
    try:
        body = httpx.get(replica.url + "/v1/info").json()
        assert body["auth"] is False and body["auth_mode"] == "off"
        assert f"WARNING api.app: {AUTH_OFF_WARNING}" in replica.log_tail(1_000_000)
    finally:
        replica.stop()


def test_both_header_forms_work(svc, sid_a, jpeg_sequence):
    r = frame(svc.url, sid_a, 1, jpeg_sequence.frames[1], headers={"X-API-Key": KEY_A})
    assert r.status_code == 200, r.text
    r = frame(svc.url, sid_a, 2, jpeg_sequence.frames[2], headers={"authorization": f"bearer {KEY_A}"})
    assert r.status_code == 200, r.text


def test_other_key_gets_403_and_changes_nothing(svc, sid_a, jpeg_sequence):
    for name, call in _session_calls(svc.url, sid_a, jpeg_sequence.frames[1], B).items():
        body = assert_problem(call(), 403, "forbidden")
        assert body["session_id"] == sid_a, name
    body = info(svc.url, sid_a, headers=A).json()
    assert (body["version"], body["last_seq"]) == (1, 0)
    assert frame(svc.url, sid_a, 1, jpeg_sequence.frames[1], headers=A).status_code == 200
    assert httpx.delete(f"{svc.url}/v1/sessions/{sid_a}", headers=A).status_code == 204


def test_sessions_of_each_key_are_separate(svc, jpeg_sequence):
    seq = jpeg_sequence
    sid_b = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=B)
    sid_a = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=A)
    assert frame(svc.url, sid_b, 1, seq.frames[1], headers=B).status_code == 200
    assert frame(svc.url, sid_a, 1, seq.frames[1], headers=A).status_code == 200
    assert_problem(frame(svc.url, sid_b, 2, seq.frames[2], headers=A), 403, "forbidden")


def test_keys_are_not_stored_or_logged_in_clear(svc, sid_a, redis_url, module_redis_prefix, jpeg_sequence):
    import redis

    frame(svc.url, sid_a, 1, jpeg_sequence.frames[1], headers=A)
    with connect(
        _ws(svc, f"/v1/sessions/{sid_a}/stream"), subprotocols=["tracker.v1", f"bearer.{KEY_A}"]
    ) as ws:
        assert _recv(ws)["type"] == "hello"
    client = redis.Redis.from_url(redis_url)
    try:
        dump = b"".join(
            b"".join(f"{k}={v}".encode() for k, v in client.hgetall(key).items())
            if client.type(key) == b"hash"
            else (client.get(key) or b"")
            for key in client.scan_iter(match=f"{module_redis_prefix}:*")
            if client.type(key) != b"zset"
        )
    finally:
        client.close()
    assert dump and KEY_A.encode() not in dump and KEY_B.encode() not in dump
    assert KEY_A not in svc.log_tail(200_000)
    assert KEY_A not in json.dumps(info(svc.url, sid_a, headers=A).json())


# ---------------------------------------------------------------- WebSocket


def test_ws_without_credentials_is_refused_before_the_handshake(svc, sid_a):
    for kwargs in (
        {},
        {"additional_headers": {"Authorization": "Bearer nope"}},
        {"subprotocols": ["tracker.v1", "bearer.nope"]},
    ):
        with pytest.raises(InvalidStatus) as refused:
            with connect(_ws(svc, f"/v1/sessions/{sid_a}/stream"), **kwargs):
                pass
        assert refused.value.response.status_code == 401, kwargs
        assert json.loads(refused.value.response.body)["code"] == "unauthenticated"


def test_ws_header_and_subprotocol_auth(svc, sid_a, jpeg_sequence):
    with connect(_ws(svc, f"/v1/sessions/{sid_a}/stream"), additional_headers=A) as ws:
        assert _recv(ws)["type"] == "hello"
    with connect(
        _ws(svc, f"/v1/sessions/{sid_a}/stream?mode=lossless"), subprotocols=["tracker.v1", f"bearer.{KEY_A}"]
    ) as ws:
        assert ws.subprotocol == "tracker.v1"  # the key is never echoed back as the protocol
        assert _recv(ws)["type"] == "hello"
        ws.send(encode_message({"type": "frame", "seq": 1}, jpeg_sequence.frames[1]))
        assert _recv(ws, 30)["seq"] == 1


def test_ws_first_message_auth(svc, sid_a, jpeg_sequence):
    with connect(_ws(svc, f"/v1/sessions/{sid_a}/stream?mode=lossless"), subprotocols=["tracker.v1"]) as ws:
        assert ws.subprotocol == "tracker.v1"
        ws.send(json.dumps({"type": "auth", "token": KEY_A}))
        assert _recv(ws)["type"] == "hello"
        ws.send(encode_message({"type": "frame", "seq": 1}, jpeg_sequence.frames[1]))
        assert _recv(ws, 30)["seq"] == 1


@pytest.mark.parametrize(
    "first",
    [
        json.dumps({"type": "auth", "token": "nope"}),
        json.dumps({"type": "auth"}),
        "not json",
        json.dumps({"type": "frame", "seq": 1}),
        None,
    ],
)
def test_ws_first_message_auth_refusals(svc, sid_a, jpeg_sequence, first):
    """Wrong token, no token, garbage, a frame instead of auth, or silence for 2 s: close 1008
    after an error message, and the session is untouched."""
    with connect(_ws(svc, f"/v1/sessions/{sid_a}/stream"), subprotocols=["tracker.v1"]) as ws:
        t0 = time.monotonic()
        if first is not None:
            ws.send(first)
        msg = _recv(ws, 10)
        assert msg["type"] == "error" and msg["code"] == "unauthenticated", msg
        assert _closed_code(ws) == 1008
        if first is None:
            assert 1.5 < time.monotonic() - t0 < 8
    assert info(svc.url, sid_a, headers=A).json()["version"] == 1


def test_ws_other_key_is_forbidden(svc, sid_a):
    for kwargs in ({"additional_headers": B}, {"subprotocols": ["tracker.v1", f"bearer.{KEY_B}"]}):
        with connect(_ws(svc, f"/v1/sessions/{sid_a}/stream"), **kwargs) as ws:
            msg = _recv(ws)
            assert msg["type"] == "error" and msg["code"] == "forbidden", msg
            assert _closed_code(ws) == 1008


def test_ws_inband_create_with_first_message_auth(svc, jpeg_sequence):
    seq = jpeg_sequence
    with connect(_ws(svc, "/v1/stream?mode=lossless"), subprotocols=["tracker.v1"]) as ws:
        ws.send(json.dumps({"type": "auth", "token": KEY_B}))
        ws.send(
            encode_message({"type": "init", "box": list(seq.first_box), "config": FAST_CONFIG}, seq.frames[0])
        )
        hello = _recv(ws, 30)
        assert hello["type"] == "hello"
        sid = hello["session_id"]
    # the in-band session belongs to key B
    assert info(svc.url, sid, headers=B).status_code == 200
    assert_problem(info(svc.url, sid, headers=A), 403, "forbidden")


# ---------------------------------------------------------------- unit: comparison, defaults


def test_every_key_is_compared_in_constant_time(monkeypatch):
    import api.auth as auth_module

    calls = []
    real = auth_module.hmac.compare_digest

    def spy(a, b):
        calls.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(auth_module.hmac, "compare_digest", spy)
    auth = ApiKeyAuth(["first-key", "second-key", "third-key"])
    assert auth.authenticate({"authorization": "Bearer first-key"}) is not None
    assert len(calls) == 3  # no early exit on the first match: timing says nothing
    calls.clear()
    with pytest.raises(ServiceError):
        auth.authenticate({"x-api-key": "third-keY"})
    assert len(calls) == 3


def test_auth_is_off_by_default_only_without_keys(monkeypatch):
    monkeypatch.delenv("TRACKER_API_KEYS", raising=False)
    assert Settings().api_key_list == [] and not ApiKeyAuth(Settings().api_key_list).enabled
    monkeypatch.setenv("TRACKER_API_KEYS", " a , ,b ")
    assert Settings().api_key_list == ["a", "b"]
    auth = ApiKeyAuth(Settings().api_key_list)
    assert auth.enabled
    assert auth.authenticate({"x-api-key": "a"}) != auth.authenticate({"x-api-key": "b"})
