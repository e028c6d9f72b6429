"""Hostile and wrong input against a real service process (docs/RELIABILITY.md rows 6-20).

Every rejected request must answer the documented problem code AND leave the session exactly as
it was (same version, same last seq), and the session must go on tracking afterwards.
"""

from __future__ import annotations

import select
import socket
import struct
import time

import cv2
import httpx
import numpy as np
import pytest

from helpers.processes import Replica
from helpers.rest import FAST_CONFIG, assert_problem, box_text, create, create_sid, frame, info

MAX_IMAGE_BYTES = 256 * 1024


@pytest.fixture(scope="module")
def svc():
    replica = Replica(
        {
            "TRACKER_REDIS_URL": "",
            "TRACKER_MAX_IMAGE_BYTES": MAX_IMAGE_BYTES,
            "TRACKER_MAX_PIXELS": 1920 * 1080,
        }
    )
    yield replica
    replica.stop()


@pytest.fixture
def session(svc, jpeg_sequence):
    """A fresh session with frame 1 applied: (sid, version, last_seq)."""
    seq = jpeg_sequence
    sid = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert frame(svc.url, sid, 1, seq.frames[1]).status_code == 200
    return sid


def _unchanged(url, sid, version=2, last_seq=1):
    body = info(url, sid).json()
    assert (body["version"], body["last_seq"]) == (version, last_seq), body


def _still_tracks(url, sid, seq_no, jpeg):
    r = frame(url, sid, seq_no, jpeg)
    assert r.status_code == 200, r.text
    assert r.json()["seq"] == seq_no


def with_dimensions(jpeg: bytes, width: int, height: int) -> bytes:
    """The same JPEG with its SOF header claiming another size: a decompression bomb."""
    data = bytearray(jpeg)
    i = 2
    while i < len(data):
        assert data[i] == 0xFF
        marker = data[i + 1]
        length = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):  # SOF0/1/2: length, precision, height, width
            data[i + 5 : i + 9] = struct.pack(">HH", height, width)
            return bytes(data)
        i += 2 + length
    raise AssertionError("no SOF marker")


# ------------------------------------------------------------------ body size


def test_oversized_body_with_content_length(svc, session, jpeg_sequence):
    big = b"\xff\xd8" + b"\0" * (MAX_IMAGE_BYTES + 10)
    r = frame(svc.url, session, 2, big)
    assert_problem(r, 413, "payload_too_large")
    _unchanged(svc.url, session)
    _still_tracks(svc.url, session, 2, jpeg_sequence.frames[2])


def _assert_refused_while_streaming(port: int, start: bytes, limit: int = 40 * 1024 * 1024) -> None:
    """Send `start` (a chunked request's head and first chunks), then endless 16 KiB chunks:
    the server's 413 `payload_too_large` must come back before `limit` bytes have been sent
    (the cap plus what the kernel buffers hold)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(start)
    chunk = b"4000\r\n" + b"\0" * 0x4000 + b"\r\n"
    sent, answer = 0, b""
    with sock:
        while sent < limit and b"\r\n\r\n" not in answer:
            if select.select([sock], [], [], 0)[0]:
                answer += sock.recv(65536)
            sock.sendall(chunk)
            sent += 0x4000
        while b"}" not in answer:  # the rest of the problem document
            answer += sock.recv(65536)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b'"code":"payload_too_large"' in answer
    assert sent < limit


def test_oversized_body_without_content_length(svc, session, jpeg_sequence):
    """Chunked upload: no Content-Length to check, so the cap applies while streaming. The body
    is endless; the 413 must come back while we are still sending (after the cap plus what the
    kernel buffers hold), and the server must not keep what it reads."""
    rss_before = svc.process_rss_kib()["api"]
    _assert_refused_while_streaming(
        svc.port,
        f"POST /v1/sessions/{session}/frames?seq=2 HTTP/1.1\r\nHost: t\r\n"
        "Content-Type: image/jpeg\r\nTransfer-Encoding: chunked\r\n\r\n"
        "2\r\n\xff\xd8\r\n".encode("latin-1"),
    )
    assert svc.process_rss_kib()["api"] - rss_before < 20_000  # KiB: nothing was kept
    _unchanged(svc.url, session)
    _still_tracks(svc.url, session, 2, jpeg_sequence.frames[2])


def test_oversized_chunked_multipart_create_is_refused_while_streaming(svc, jpeg_sequence):
    """A chunked multipart create whose image part never ends: like a raw frame, the 413 comes
    back while we are still sending, not after the server has read (and spooled) the whole
    body. Before, the multipart routes only checked Content-Length, so a chunked upload was
    read to its end before its size was looked at."""
    before = svc.metrics()["tracker_sessions_created_total"]
    head = (
        b'--xx\r\nContent-Disposition: form-data; name="box"\r\n\r\n'
        + box_text(jpeg_sequence.first_box).encode()
        + b'\r\n--xx\r\nContent-Disposition: form-data; name="image"; filename="f.jpg"\r\n'
        b"Content-Type: image/jpeg\r\n\r\n" + jpeg_sequence.frames[0]
    )
    _assert_refused_while_streaming(
        svc.port,
        b"POST /v1/sessions HTTP/1.1\r\nHost: t\r\nTransfer-Encoding: chunked\r\n"
        b"Content-Type: multipart/form-data; boundary=xx\r\n\r\n"
        + f"{len(head):x}\r\n".encode()
        + head
        + b"\r\n",
    )
    assert svc.metrics()["tracker_sessions_created_total"] == before


def test_oversized_multipart_create(svc, jpeg_sequence):
    before = svc.metrics()["tracker_sessions_created_total"]
    big = b"\xff\xd8" + b"\0" * (MAX_IMAGE_BYTES + 10)
    assert_problem(create(svc.url, big, jpeg_sequence.first_box, FAST_CONFIG), 413, "payload_too_large")
    assert svc.metrics()["tracker_sessions_created_total"] == before


# ------------------------------------------------------------------ not / broken JPEG


@pytest.mark.parametrize(
    "body, content_type, status, code",
    [
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 64, "image/jpeg", 415, "unsupported_media_type"),
        (b"GIF89a" + b"\1" * 64, "image/jpeg", 415, "unsupported_media_type"),
        (b"", "image/jpeg", 415, "unsupported_media_type"),
        (bytes(range(256)) * 4, "image/jpeg", 415, "unsupported_media_type"),
        (b"\xff\xd8" + b"\x00" * 300, "image/jpeg", 422, "invalid_image"),
        (b"\xff\xd8\xff\xe0" + b"\xff" * 300, "image/jpeg", 422, "invalid_image"),
        (None, "image/png", 415, "unsupported_media_type"),  # a real JPEG, wrong type
        (None, "application/octet-stream", 415, "unsupported_media_type"),
        (None, "", 415, "unsupported_media_type"),
    ],
)
def test_not_a_jpeg(svc, session, jpeg_sequence, body, content_type, status, code):
    body = jpeg_sequence.frames[2] if body is None else body
    r = frame(svc.url, session, 2, body, content_type=content_type or None)
    problem = assert_problem(r, status, code)
    if status == 415:
        assert r.headers.get("accept") == "image/jpeg"
    assert problem["instance"] == f"/v1/sessions/{session}/frames"
    _unchanged(svc.url, session)
    _still_tracks(svc.url, session, 2, jpeg_sequence.frames[2])


@pytest.mark.parametrize("keep", [0.9, 0.5, 0.1])
def test_truncated_jpeg(svc, session, jpeg_sequence, keep):
    """The header survives truncation, so the worker decodes and refuses it: 422, no state."""
    good = jpeg_sequence.frames[2]
    r = frame(svc.url, session, 2, good[: int(len(good) * keep)])
    assert_problem(r, 422, "invalid_image")
    _unchanged(svc.url, session)
    _still_tracks(svc.url, session, 2, good)


def test_corrupted_scan_data_never_5xx(svc, session, jpeg_sequence):
    """Random bytes flipped inside the entropy-coded data: either tracked or 422, never 5xx."""
    rng = np.random.default_rng(6)
    good = bytearray(jpeg_sequence.frames[2])
    applied = 1
    for _ in range(6):
        bad = bytearray(good)
        for pos in rng.integers(len(bad) // 2, len(bad) - 2, size=20):
            bad[pos] = int(rng.integers(0, 256))
        r = frame(svc.url, session, applied + 1, bytes(bad))
        assert r.status_code in (200, 422), r.text
        if r.status_code == 200:
            applied += 1
        else:
            assert r.json()["code"] == "invalid_image"
        _unchanged(svc.url, session, version=applied + 1, last_seq=applied)


# ------------------------------------------------------------------ decompression bombs


@pytest.mark.parametrize(
    "width, height, codes",
    [
        (30000, 30000, {"image_too_large"}),
        (1921, 1081, {"image_too_large"}),  # one pixel over the cap each way
        # libjpeg-turbo cannot even lay out MCUs for this header: refused as unreadable instead
        (65535, 65535, {"image_too_large", "invalid_image"}),
    ],
)
def test_decompression_bomb_on_frame(svc, session, jpeg_sequence, width, height, codes):
    bomb = with_dimensions(jpeg_sequence.frames[2], width, height)
    assert len(bomb) < 100_000
    rss_before = {k: v for k, v in svc.process_rss_kib().items()}
    t0 = time.perf_counter()
    r = frame(svc.url, session, 2, bomb)
    assert r.status_code == 422 and r.json()["code"] in codes, r.text
    assert time.perf_counter() - t0 < 5.0
    # refused from the header: no process allocated the decoded image (30000^2 x 3 = 2.7 GB)
    for name, rss in svc.process_rss_kib().items():
        assert rss - rss_before.get(name, rss) < 100_000, (name, rss_before, rss)
    _unchanged(svc.url, session)
    _still_tracks(svc.url, session, 2, jpeg_sequence.frames[2])


def test_decompression_bomb_on_create(svc, jpeg_sequence):
    before = svc.metrics()["tracker_sessions_created_total"]
    bomb = with_dimensions(jpeg_sequence.frames[0], 30000, 30000)
    assert_problem(create(svc.url, bomb, jpeg_sequence.first_box, FAST_CONFIG), 422, "image_too_large")
    assert svc.metrics()["tracker_sessions_created_total"] == before


# ------------------------------------------------------------------ resolution change


def test_resolution_change_needs_reinit(svc, session, jpeg_sequence):
    seq = jpeg_sequence
    img = cv2.imdecode(np.frombuffer(seq.frames[2], np.uint8), cv2.IMREAD_COLOR)
    small = cv2.imencode(".jpg", cv2.resize(img, (seq.width // 2, seq.height // 2)))[1].tobytes()
    body = assert_problem(frame(svc.url, session, 2, small), 409, "frame_size_mismatch")
    assert f"{seq.width}x{seq.height}" in body["detail"]
    _unchanged(svc.url, session)
    box = [v / 2 for v in seq.first_box]
    r = httpx.put(
        f"{svc.url}/v1/sessions/{session}/target",
        params={"seq": 2},
        files={"image": ("f.jpg", small, "image/jpeg")},
        data={"box": box_text(box)},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "reinitialized"
    assert r.json()["frame_size"] == {"w": seq.width // 2, "h": seq.height // 2}
    _unchanged(svc.url, session, version=3, last_seq=2)
    assert frame(svc.url, session, 3, small).status_code == 200


# ------------------------------------------------------------------ unknown / deleted sessions


def test_unknown_session(svc, jpeg_sequence):
    sid = "s_" + "0" * 24
    assert_problem(info(svc.url, sid), 404, "session_not_found")
    assert_problem(frame(svc.url, sid, 1, jpeg_sequence.frames[1]), 404, "session_not_found")
    assert_problem(httpx.delete(f"{svc.url}/v1/sessions/{sid}"), 404, "session_not_found")
    r = httpx.put(
        f"{svc.url}/v1/sessions/{sid}/target",
        params={"seq": 1},
        files={"image": ("f.jpg", jpeg_sequence.frames[1], "image/jpeg")},
        data={"box": "1,1,10,10"},
    )
    assert_problem(r, 404, "session_not_found")
    for weird in ("..%2F..%2Fetc", "x" * 500, "s_%00", "*"):
        r = httpx.get(f"{svc.url}/v1/sessions/{weird}")
        assert r.status_code in (404, 400), (weird, r.status_code)


def test_deleted_session_is_410(svc, session, jpeg_sequence):
    assert httpx.delete(f"{svc.url}/v1/sessions/{session}").status_code == 204
    for r in (
        info(svc.url, session),
        frame(svc.url, session, 2, jpeg_sequence.frames[2]),
        httpx.delete(f"{svc.url}/v1/sessions/{session}"),
    ):
        body = assert_problem(r, 410, "session_expired")
        assert body.get("reason") == "deleted"


# ------------------------------------------------------------------ seq rules


def test_seq_duplicate_replays_and_regression_is_stale(svc, session, jpeg_sequence):
    seq = jpeg_sequence
    first = frame(svc.url, session, 2, seq.frames[2])
    assert first.status_code == 200
    again = frame(svc.url, session, 2, seq.frames[3])  # same seq, other bytes: still the replay
    assert again.status_code == 200 and again.headers.get("x-replayed") == "true"
    strip = lambda d: {k: v for k, v in d.items() if k != "latency_ms"}  # noqa: E731
    assert strip(again.json()) == strip(first.json())
    _unchanged(svc.url, session, version=3, last_seq=2)
    for old in (1, 0):
        body = assert_problem(frame(svc.url, session, old, seq.frames[1]), 409, "stale_frame")
        assert body["last_seq"] == 2 and body["seq"] == old
    _unchanged(svc.url, session, version=3, last_seq=2)
    # a gap forward is allowed (frames the client skipped), and later frames continue from it
    assert frame(svc.url, session, 10, seq.frames[3]).status_code == 200
    _unchanged(svc.url, session, version=4, last_seq=10)


@pytest.mark.parametrize("raw", ["-1", "abc", "1.5", "", "99999999999999999999999999"])
def test_bad_seq_is_400(svc, session, jpeg_sequence, raw):
    r = httpx.post(
        f"{svc.url}/v1/sessions/{session}/frames?seq={raw}",
        content=jpeg_sequence.frames[2],
        headers={"content-type": "image/jpeg"},
    )
    assert r.status_code in (400, 422), r.text
    assert r.status_code < 500
    _unchanged(svc.url, session)


def test_missing_seq_is_400(svc, session, jpeg_sequence):
    r = httpx.post(
        f"{svc.url}/v1/sessions/{session}/frames",
        content=jpeg_sequence.frames[2],
        headers={"content-type": "image/jpeg"},
    )
    assert_problem(r, 400, "bad_request")
    _unchanged(svc.url, session)


# ------------------------------------------------------------------ bad boxes and configs


@pytest.mark.parametrize(
    "box",
    [
        "0,0,0,10",
        "0,0,10,-5",
        "5000,10,20,20",
        "-50,-50,10,10",
        "nan,1,10,10",
        "1,1,inf,10",
        "1,2,3",
        "1,2,3,4,5",
        "a,b,c,d",
        "",
    ],
)
def test_bad_box_on_create(svc, jpeg_sequence, box):
    before = svc.metrics()["tracker_sessions_created_total"]
    r = create(svc.url, jpeg_sequence.frames[0], box, FAST_CONFIG)
    assert r.status_code in (400, 422), r.text
    assert r.json()["code"] in ("invalid_box", "bad_request")
    assert svc.metrics()["tracker_sessions_created_total"] == before


def test_bad_box_on_reinit(svc, session, jpeg_sequence):
    for box in ("0,0,0,0", "9999,9999,5,5", "x"):
        r = httpx.put(
            f"{svc.url}/v1/sessions/{session}/target",
            params={"seq": 2},
            files={"image": ("f.jpg", jpeg_sequence.frames[2], "image/jpeg")},
            data={"box": box},
        )
        assert_problem(r, 422, "invalid_box")
    _unchanged(svc.url, session)


@pytest.mark.parametrize("config", ['{"no_such_knob": 1}', "[1, 2]", "not json", '{"preset": "nope"}'])
def test_bad_config_on_create(svc, jpeg_sequence, config):
    r = create(svc.url, jpeg_sequence.frames[0], jpeg_sequence.first_box, config)
    assert_problem(r, 422, "invalid_config")


def test_batch_stops_at_first_bad_frame(svc, session, jpeg_sequence):
    seq = jpeg_sequence
    parts = [
        ("image", ("a.jpg", seq.frames[2], "image/jpeg")),
        ("image", ("b.jpg", seq.frames[3][:500], "image/jpeg")),
        ("image", ("c.jpg", seq.frames[4], "image/jpeg")),
    ]
    r = httpx.post(
        f"{svc.url}/v1/sessions/{session}/frames:batch", params={"start_seq": 2}, files=parts, timeout=60
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert [x["seq"] for x in body["results"]] == [2]
    assert body["error"]["code"] == "invalid_image" and body["error"]["seq"] == 3
    _unchanged(svc.url, session, version=3, last_seq=2)


def test_service_healthy_after_all_of_it(svc):
    assert svc.proc.poll() is None
    assert httpx.get(f"{svc.url}/readyz").status_code == 200
    m = svc.metrics()
    assert m.get('tracker_errors_total{code="internal"}', 0) == 0
    assert m["tracker_pool_restarts"] == 0
