"""What the server sends on a stream: JSON text messages and close codes (docs/api.md)."""

from __future__ import annotations

import orjson

from service.errors import ServiceError

CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_POLICY, CLOSE_SERVER_ERROR = 1000, 1001, 1008, 1011
CLOSE_TRY_AGAIN, CLOSE_NOT_FOUND, CLOSE_SUPERSEDED, CLOSE_EXPIRED = 1013, 4404, 4409, 4410

# Problems that end the stream, with their close code; every other problem is per frame.
FATAL_CLOSE_CODES = {
    "session_not_found": CLOSE_NOT_FOUND,
    "session_expired": CLOSE_EXPIRED,
    "forbidden": CLOSE_POLICY,
    "unauthenticated": CLOSE_POLICY,
}


def init_refusal_close_code(err: ServiceError) -> int:
    """The close code after a failed `init`'s error message: 1013 when a retry later may work
    (429, 503), 1011 for the server's own failure (500), 1008 for the client's request."""
    if err.status in (429, 503):
        return CLOSE_TRY_AGAIN
    return CLOSE_SERVER_ERROR if err.status >= 500 else CLOSE_POLICY


def to_text(msg: dict) -> str:
    return orjson.dumps(msg).decode()


def error_message(code: str, detail: str, seq: int | None = None) -> dict:
    """The `{"type": "error"}` message of docs/api.md (`seq`: the frame it is about, if any)."""
    return {"type": "error", "code": code, "detail": detail, "seq": seq}


def service_error_message(err: ServiceError, seq: int | None = None) -> dict:
    """The error message for a ServiceError: with `retry_after_s` (whole seconds, as REST's
    Retry-After) when the error says when to try again (503, 429, 409 session_busy)."""
    msg = error_message(err.code, err.detail, seq)
    if err.retry_after_header is not None:
        msg["retry_after_s"] = err.retry_after_header
    return msg


def hello_message(
    sid: str, mode: str, last_seq: int, frame_size: dict, *, max_message_bytes: int, ping_interval_s: float
) -> dict:
    """The first message of every stream: the session, its mode and frame size, and the limits."""
    return {
        "type": "hello",
        "session_id": sid,
        "mode": mode,
        "last_seq": last_seq,
        "frame_size": frame_size,
        "max_message_bytes": max_message_bytes,
        "ping_interval_s": ping_interval_s,
    }
