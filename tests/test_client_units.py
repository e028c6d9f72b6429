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
    FrameDroppedError,
    GatewayError,
    NotFoundError,
    PayloadTooLargeError,
    ProtocolError,
    RateLimitedError,
    ServerError,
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
    error = error_from_problem(418, "<html>teapot</html>")
    assert type(error) is TrackerAPIError and error.code == "http_418"


@pytest.mark.parametrize(
    "status,code,cls",
    [
        (404, "target_not_found", NotFoundError),  # not the session's: it is still there
        (404, "not_found", NotFoundError),  # no such path (a wrong base URL)
        (422, "too_many_targets", BadRequestError),
        (429, "session_quota_exceeded", RateLimitedError),
        (500, "internal", ServerError),
    ],
)
def test_every_code_maps_the_same_over_rest_and_websocket(status, code, cls):
    rest = error_from_problem(status, {"code": code, "detail": "why"})
    ws = error_from_ws_message({"type": "error", "code": code, "detail": "why"})
    assert type(rest) is type(ws) is cls and rest.status == ws.status == status


def test_the_clients_code_table_is_the_services():
    """WebSocket errors carry the code alone; the client's code -> status table must know every
    code the service sends, with the service's status (before, five were missing and came out
    as status 0)."""
    from client.errors import _STATUS_BY_CODE
    from service.errors import PROBLEM_CODES

    assert {code: status for code, (status, _) in PROBLEM_CODES.items()}.items() <= _STATUS_BY_CODE.items()


def test_a_proxys_502_page_is_a_gateway_error_retried_only_when_the_call_may_be_repeated():
    import httpx

    from client._common import check_response
    from client.retry import RetryPolicy

    page = "<html><body><h1>502 Bad Gateway</h1><hr><center>nginx</center></body></html>"
    response = httpx.Response(502, text=page, headers={"content-type": "text/html"})
    with pytest.raises(GatewayError) as err:
        check_response(response)
    assert "<" not in err.value.detail and "Bad Gateway" in err.value.detail
    assert RetryPolicy.retryable(err.value, idempotent=True)
    assert not RetryPolicy.retryable(err.value, idempotent=False)  # a create may have happened


@pytest.mark.parametrize(
    "error",
    [
        TrackerAPIError(400, "bad_request", "why", {"code": "bad_request"}, 2.0),
        AuthError(401, "unauthenticated", "no key"),
        SessionNotFoundError(404, "session_not_found", "gone"),
        FrameDroppedError(7, "rate_limited"),
    ],
)
def test_errors_survive_pickling_as_a_process_pool_sends_them(error):
    import pickle

    again = pickle.loads(pickle.dumps(error))
    assert type(again) is type(error) and str(again) == str(error)
    assert (again.status, again.code, again.detail, again.problem) == (
        error.status,
        error.code,
        error.detail,
        error.problem,
    )


def test_stream_close_codes_map_to_the_rest_errors_of_the_same_problem():
    from websockets.exceptions import ConnectionClosedError
    from websockets.frames import Close

    from client.stream import _closed_error

    too_big = _closed_error(ConnectionClosedError(Close(1009, "message too big"), None))
    assert isinstance(too_big, PayloadTooLargeError) and too_big.status == 413
    broken = _closed_error(ConnectionClosedError(Close(1011, "internal error"), None))
    assert isinstance(broken, ServerError) and broken.status == 500


@pytest.mark.parametrize("targets", [{}, {"box": (1, 2, 3, 4), "boxes": [(1, 2, 3, 4)]}])
def test_create_session_needs_exactly_one_of_box_and_boxes(targets):
    from client import TrackerClient

    with TrackerClient("http://127.0.0.1:9") as client, pytest.raises(ValueError, match="box or boxes"):
        client.create_session(np.zeros((32, 32, 3), np.uint8), **targets)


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
