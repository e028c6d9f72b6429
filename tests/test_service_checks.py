"""Cheap checks that run on the event loop: JPEG header checks, WS framing, box parsing."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from service.errors import PROBLEM_CODES, ServiceError
from service.framing import FramingError, decode_message, encode_message
from service.jpeg import JpegInfo, check_frame_size, check_jpeg
from service.sessions import parse_box
from service.step import decode_jpeg


def _jpeg(w: int, h: int) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    img[h // 4 : h // 2, w // 4 : w // 2] = (40, 200, 90)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _code(fn, *args, **kw) -> str:
    with pytest.raises(ServiceError) as err:
        fn(*args, **kw)
    return err.value.code


def test_header_gives_size_without_decoding():
    info = check_jpeg(_jpeg(64, 48), max_bytes=10**6, max_pixels=10**6)
    assert (info.width, info.height) == (64, 48)


def test_real_frame_header(jpeg_sequence):
    info = check_jpeg(jpeg_sequence.frames[0], max_bytes=10**7, max_pixels=10**7)
    assert (info.width, info.height) == (jpeg_sequence.width, jpeg_sequence.height)


@pytest.mark.parametrize(
    "body, code",
    [
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 64, "unsupported_media_type"),
        (b"hello world", "unsupported_media_type"),
        (b"", "unsupported_media_type"),
        (b"\xff\xd8" + b"\x00" * 200, "invalid_image"),  # SOI, then garbage instead of a header
    ],
)
def test_not_a_jpeg(body, code):
    assert _code(check_jpeg, body, max_bytes=10**6, max_pixels=10**6) == code


def test_byte_and_pixel_caps():
    data = _jpeg(200, 100)
    assert _code(check_jpeg, data, max_bytes=len(data) - 1, max_pixels=10**6) == "payload_too_large"
    assert _code(check_jpeg, data, max_bytes=10**6, max_pixels=200 * 100 - 1) == "image_too_large"
    check_jpeg(data, max_bytes=len(data), max_pixels=200 * 100)  # exactly at the limits


def test_decompression_bomb_refused_from_header():
    """A 6000x6000 black JPEG is small on the wire, 108 MB decoded: refused unseen."""
    bomb = cv2.imencode(".jpg", np.zeros((6000, 6000), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 10])[1]
    assert len(bomb) < 1_000_000
    assert _code(check_jpeg, bomb.tobytes(), max_bytes=10**6, max_pixels=3840 * 2160) == "image_too_large"


def test_truncated_jpeg_passes_header_but_fails_decode(jpeg_frame):
    truncated = jpeg_frame[: len(jpeg_frame) // 3]
    check_jpeg(truncated, max_bytes=10**7, max_pixels=10**7)  # the header is intact
    assert decode_jpeg(truncated) is None  # the worker maps this to 422 invalid_image
    assert decode_jpeg(jpeg_frame).shape == (240, 360, 3)


def test_frame_size_mismatch():
    check_frame_size(JpegInfo(64, 48), {"w": 64, "h": 48})
    check_frame_size(JpegInfo(64, 48), None)
    assert _code(check_frame_size, JpegInfo(64, 48), {"w": 640, "h": 480}) == "frame_size_mismatch"


def test_framing_roundtrip():
    header = {"type": "frame", "seq": 7, "ts_ms": 123}
    msg = encode_message(header, b"\xff\xd8jpeg")
    assert struct.unpack(">I", msg[:4])[0] == len(msg) - 4 - len(b"\xff\xd8jpeg")
    assert decode_message(msg) == (header, b"\xff\xd8jpeg")
    assert decode_message(encode_message({"type": "close"})) == ({"type": "close"}, b"")


@pytest.mark.parametrize(
    "msg",
    [
        b"",
        b"\x00\x00",
        struct.pack(">I", 50) + b"{}",  # short, length past the end
        struct.pack(">I", 2) + b"\xff\xfe",  # not UTF-8
        struct.pack(">I", 3) + b"[1]",  # not an object
        struct.pack(">I", 1 << 30) + b"{}",  # absurd header length
    ],
)
def test_framing_rejects_malformed(msg):
    with pytest.raises(FramingError):
        decode_message(msg)


def test_parse_box():
    assert parse_box("1,2,3,4") == (1.0, 2.0, 3.0, 4.0)
    assert parse_box([1.5, 2, 3, 4]) == (1.5, 2.0, 3.0, 4.0)
    for bad in ("1,2,3", "a,b,c,d", "1,2,0,4", "1,2,-3,4", "nan,1,2,3", [1, 2, 3, float("inf")], None, 5):
        assert _code(parse_box, bad) == "invalid_box"


def test_problem_codes_cover_the_contract():
    """Every code of docs/api.md has a status, and the statuses are the documented ones."""
    documented = {
        "bad_request": 400,
        "unauthenticated": 401,
        "forbidden": 403,
        "session_not_found": 404,
        "stale_frame": 409,
        "session_busy": 409,
        "frame_size_mismatch": 409,
        "session_expired": 410,
        "payload_too_large": 413,
        "unsupported_media_type": 415,
        "invalid_image": 422,
        "image_too_large": 422,
        "invalid_box": 422,
        "invalid_config": 422,
        "too_many_sessions": 429,
        "session_quota_exceeded": 429,
        "rate_limited": 429,
        "overloaded": 503,
        "state_store_unavailable": 503,
    }
    assert {c: PROBLEM_CODES[c][0] for c in documented} == documented
    with pytest.raises(ValueError):
        ServiceError("no_such_code")


def test_documented_settings_are_the_real_ones():
    """The settings table of docs/api.md names exactly the service's settings, so neither can
    drift from the other. (Test-only fault injection is no setting: api.faults.)"""
    import re
    from pathlib import Path

    from api.settings import Settings

    doc = (Path(__file__).resolve().parents[1] / "docs" / "api.md").read_text()
    table = doc[doc.index("### Settings (environment") :]
    documented = {name.lower() for name in re.findall(r"`TRACKER_([A-Z0-9_]+)`", table)}
    assert documented == set(Settings.model_fields)
