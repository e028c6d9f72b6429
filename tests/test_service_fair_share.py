"""Fair sharing between API keys, against a real service with two keys (api/quota.py, the store's
per-key index): one key that opens too many sessions or sends frames too fast gets 429 with
`Retry-After` and its own problem code, while the other key is served as if it were alone.

The service runs on Redis, where the session quota is counted across replicas."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from websockets.sync.client import connect

from service.framing import encode_message

from helpers.rest import FAST_CONFIG, assert_problem, create, create_sid, frame

pytestmark = pytest.mark.slow

KEY_A, KEY_B = "key-a-" + "1" * 20, "key-b-" + "2" * 20
RATE, BURST = 0.5, 3  # low enough that a loaded 2-core machine still sends faster


@pytest.fixture(scope="module")
def service(service_factory, redis_url, module_redis_prefix):
    return service_factory(
        {
            "TRACKER_REDIS_URL": redis_url,
            "TRACKER_REDIS_PREFIX": module_redis_prefix,
            "TRACKER_API_KEYS": f"{KEY_A},{KEY_B}",
            "TRACKER_KEY_MAX_SESSIONS": 2,
            "TRACKER_KEY_FRAME_RATE": RATE,
            "TRACKER_KEY_FRAME_BURST": BURST,
        }
    )


def _auth(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def test_session_quota_per_key(service, jpeg_sequence):
    seq = jpeg_sequence
    a = [
        create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_A))
        for _ in range(2)
    ]
    refused = create(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_A))
    body = assert_problem(refused, 429, "session_quota_exceeded")
    assert int(refused.headers["retry-after"]) >= 1 and "2 live sessions" in body["detail"]
    # the other key is not affected by A's sessions
    b = create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_B))
    # a deleted session frees A's place
    assert httpx.delete(f"{service.url}/v1/sessions/{a[0]}", headers=_auth(KEY_A)).status_code == 204
    a.append(create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_A)))
    for sid, key in [(a[1], KEY_A), (a[2], KEY_A), (b, KEY_B)]:
        assert httpx.delete(f"{service.url}/v1/sessions/{sid}", headers=_auth(key)).status_code == 204


def test_frame_rate_per_key(service, jpeg_sequence):
    """A sends twice its rate: beyond the burst it is refused (429 rate_limited, Retry-After),
    nothing of a refused frame is applied, and B, interleaved with A, gets only 200s."""
    seq = jpeg_sequence
    sid_a = create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_A))
    sid_b = create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_B))
    time.sleep(BURST / RATE)  # both buckets full (the quota test sent no frames, but be sure)
    applied, refused = 0, []
    n_a = 1
    for i in range(1, 2 * BURST + 1):
        r = frame(service.url, sid_a, n_a, seq.frames[n_a], headers=_auth(KEY_A))
        if r.status_code == 200:
            applied, n_a = applied + 1, n_a + 1
        else:
            refused.append(assert_problem(r, 429, "rate_limited"))
            assert int(r.headers["retry-after"]) >= 1
        if i % 2 == 0:  # B at a quarter of A's pace stays within its own rate
            rb = frame(service.url, sid_b, i // 2, seq.frames[i // 2], headers=_auth(KEY_B))
            assert rb.status_code == 200, rb.text
    assert refused, "A sent 2x its burst at once and was never limited"
    assert BURST <= applied < 2 * BURST
    info = httpx.get(f"{service.url}/v1/sessions/{sid_a}", headers=_auth(KEY_A)).json()
    assert info["last_seq"] == applied  # refused frames changed nothing
    time.sleep(1.0 / RATE + 0.1)  # one token back
    assert frame(service.url, sid_a, n_a, seq.frames[n_a], headers=_auth(KEY_A)).status_code == 200


def test_lossless_stream_over_rate_gets_an_error_with_retry_after(service, jpeg_sequence):
    """Over the rate, a lossless WebSocket stream is told (error rate_limited, retry_after_s) and
    may send the same seq again; a realtime one would drop the frame (reason rate_limited)."""
    seq = jpeg_sequence
    sid = create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG, headers=_auth(KEY_B))
    time.sleep(BURST / RATE)
    url = service.url.replace("http://", "ws://") + f"/v1/sessions/{sid}/stream?mode=lossless"
    with connect(url, additional_headers=_auth(KEY_B), compression=None) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        for n in range(1, 2 * BURST + 1):
            ws.send(encode_message({"type": "frame", "seq": n}, seq.frames[n % len(seq.frames)]))
        answers = [json.loads(ws.recv(timeout=30)) for _ in range(2 * BURST)]
    errors = [m for m in answers if m["type"] == "error"]
    assert errors and all(m["code"] == "rate_limited" and m["retry_after_s"] >= 1 for m in errors)
    assert [m["seq"] for m in answers if m["type"] == "result"][:BURST] == list(range(1, BURST + 1))
