"""Client pieces that need no server: framing, error mapping, image handling, result parsing."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from client._common import websocket_url
from client.errors import (
    AuthError,
    BadRequestError,
    ConflictError,
    ProtocolError,
    SessionGoneError,
    SessionNotFoundError,
    TrackerAPIError,
    UnavailableError,
    error_from_problem,
    error_from_ws_message,
)
from client.framing import decode_frame_message, encode_frame_message
from client.images import box_to_form, to_jpeg
from client.models import FrameResult


def test_frame_message_layout_is_u32_be_length_json_then_jpeg():
    jpeg = b"\xff\xd8" + bytes(range(256)) + b"\xff\xd9"
    message = encode_frame_message({"type": "frame", "seq": 7}, jpeg)
    (length,) = struct.unpack(">I", message[:4])
    assert json.loads(message[4 : 4 + length]) == {"type": "frame", "seq": 7}
    assert message[4 + length :] == jpeg
    assert decode_frame_message(message) == ({"type": "frame", "seq": 7}, jpeg)


def test_service_reads_what_the_client_writes():
    framing = pytest.importorskip("service.framing", reason="service package not importable")
    header = {"type": "init", "box": [1.5, 2.0, 30.0, 40.0], "config": {"preset": "full"}}
    message = encode_frame_message(header, b"\xff\xd8jpeg")
    assert framing.decode_message(message) == (header, b"\xff\xd8jpeg")


@pytest.mark.parametrize("bad", [b"", b"\x00\x00", b"\x00\x00\x00\x09{}", b"\x00\x00\x00\x02[]"])
def test_decode_rejects_malformed_messages(bad):
    with pytest.raises(ValueError):
        decode_frame_message(bad)


@pytest.mark.parametrize(
    "status,code,cls",
    [
        (404, "session_not_found", SessionNotFoundError),
        (410, "session_deleted", SessionGoneError),
        (409, "stale_frame", ConflictError),
        (422, "invalid_box", BadRequestError),
        (401, "unauthenticated", AuthError),
        (503, "overloaded", UnavailableError),
    ],
)
def test_problem_json_maps_to_typed_errors(status, code, cls):
    error = error_from_problem(
        status, {"type": "about:blank", "status": status, "code": code, "detail": "why"}
    )
    assert type(error) is cls and error.code == code and error.status == status and error.detail == "why"


def test_problem_without_code_still_gives_a_typed_error():
    error = error_from_problem(502, "<html>bad gateway</html>")
    assert type(error) is TrackerAPIError and error.code == "http_502"


def test_ws_error_message_maps_by_code():
    error = error_from_ws_message({"type": "error", "code": "invalid_image", "detail": "truncated", "seq": 3})
    assert isinstance(error, BadRequestError) and error.status == 422 and error.code == "invalid_image"


def test_to_jpeg_accepts_arrays_paths_and_jpeg_bytes(tmp_path):
    import cv2

    frame = np.zeros((48, 64, 3), np.uint8)
    frame[10:30, 20:40] = (0, 128, 255)
    jpeg = to_jpeg(frame)
    assert jpeg[:2] == b"\xff\xd8"
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
    assert to_jpeg(jpeg) == jpeg
    png = tmp_path / "f.png"
    cv2.imwrite(str(png), frame)
    assert to_jpeg(png)[:2] == b"\xff\xd8"
    with pytest.raises(ValueError):
        to_jpeg(b"\x89PNG not a jpeg")


def test_box_form_field():
    assert box_to_form((1, 2.5, 30, 40.25)) == "1,2.5,30,40.25"


def test_result_parsing_and_malformed_result():
    body = {
        "session_id": "s1",
        "seq": 3,
        "box": {"x": 1, "y": 2, "w": 3, "h": 4},
        "confidence": 0.5,
        "state": "tracking",
        "lost": False,
        "psr": 8.0,
        "latency_ms": {"total": 12.5},
    }
    result = FrameResult.from_json(body)
    assert result.box == (1.0, 2.0, 3.0, 4.0) and result.seq == 3 and result.latency_ms["total"] == 12.5
    with pytest.raises(ProtocolError):
        FrameResult.from_json({"seq": 1, "state": "tracking"})


def test_websocket_url_follows_the_base_url():
    assert (
        websocket_url("http://h:8000", "/v1/stream", "mode=realtime") == "ws://h:8000/v1/stream?mode=realtime"
    )
    assert websocket_url("https://h/prefix/", "/v1/stream") == "wss://h/prefix/v1/stream"
    with pytest.raises(ValueError):
        websocket_url("ftp://h", "/v1/stream")
