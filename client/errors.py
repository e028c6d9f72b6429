"""Typed client errors built from the service's problem+json bodies.

Every REST error of the service is RFC 9457 problem+json with a stable `code`; callers branch on
the exception class (or on `.code`), never on message text.
"""

from __future__ import annotations

import time
from email.utils import parsedate_to_datetime
from typing import Any


class TrackerClientError(Exception):
    """Base of every error this client raises."""


class TransportError(TrackerClientError):
    """The server could not be reached, or the connection broke.

    `request_sent` is False when the connection could not even be opened (refused, connect
    timeout): then the server cannot have acted on the request, and any call may be retried."""

    def __init__(self, message: str, *, request_sent: bool = True):
        super().__init__(message)
        self.request_sent = request_sent


class ProtocolError(TrackerClientError):
    """The server answered something this client does not understand."""


class TrackerAPIError(TrackerClientError):
    """The service answered with an error; `code` is its stable problem code."""

    def __init__(
        self,
        status: int,
        code: str,
        detail: str = "",
        problem: dict[str, Any] | None = None,
        retry_after_s: float | None = None,
    ):
        self.status = status
        self.code = code
        self.detail = detail
        self.problem = problem or {}
        self.retry_after_s = retry_after_s  # the server's Retry-After, seconds (429, 503, 409 busy)
        super().__init__(f"{status} {code}: {detail}" if detail else f"{status} {code}")

    def __reduce__(self):
        # rebuilt from its fields (pickle would call __init__ with the message alone): errors
        # raised in a process pool's worker reach the parent as what they are
        return (type(self), (self.status, self.code, self.detail, self.problem, self.retry_after_s))


class BadRequestError(TrackerAPIError):
    """400, or one of the 422 validation codes: the request itself is wrong."""


class AuthError(TrackerAPIError):
    """401 unauthenticated / 403 forbidden."""


class NotFoundError(TrackerAPIError):
    """404: target_not_found (no such target in the session), not_found (no such path: a wrong
    base URL), and the session's own `SessionNotFoundError`."""


class SessionNotFoundError(NotFoundError):
    """404 session_not_found: unknown id, or the store lost the session."""


class SessionGoneError(TrackerAPIError):
    """410 session_expired / session_deleted."""


class ConflictError(TrackerAPIError):
    """409: stale_frame, session_busy, frame_size_mismatch."""


class PayloadTooLargeError(TrackerAPIError):
    """413 payload_too_large."""


class UnsupportedMediaTypeError(TrackerAPIError):
    """415 unsupported_media_type."""


class RateLimitedError(TrackerAPIError):
    """429 too_many_sessions / rate_limited."""


class UnavailableError(TrackerAPIError):
    """503 overloaded / state_store_unavailable; worth a retry later."""


class FrameDroppedError(TrackerAPIError):
    """Realtime stream: the frame `track()` waited for was dropped instead of tracked; `reason`
    is the server's (superseded, overloaded, session_busy, rate_limited)."""

    def __init__(self, seq: int, reason: str):
        super().__init__(
            0, "dropped", f"frame {seq} was dropped by the server ({reason})", {"seq": seq, "reason": reason}
        )
        self.seq = seq
        self.reason = reason

    def __reduce__(self):
        return (type(self), (self.seq, self.reason))


class ServerError(TrackerAPIError):
    """500 internal: the server's own failure (its detail names an incident)."""


class GatewayError(TrackerAPIError):
    """502 / 504 from a proxy in front of the service (no replica answered, or not in time).
    The request may or may not have reached a replica: only calls that may be repeated are
    retried."""


_BY_STATUS: dict[int, type[TrackerAPIError]] = {
    400: BadRequestError,
    401: AuthError,
    403: AuthError,
    404: NotFoundError,
    409: ConflictError,
    410: SessionGoneError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: BadRequestError,
    429: RateLimitedError,
    500: ServerError,
    502: GatewayError,
    503: UnavailableError,
    504: GatewayError,
}
# Where the code says more than the status.
_BY_CODE: dict[str, type[TrackerAPIError]] = {"session_not_found": SessionNotFoundError}

# Codes that mean "this session is no longer on the server": the client re-creates it.
SESSION_LOST_CODES = frozenset({"session_not_found", "session_expired", "session_deleted"})


def parse_retry_after(value: Any) -> float | None:
    """Seconds from a Retry-After value: a number of seconds, or an HTTP date (RFC 9110)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        return max(0.0, float(value))
    except (TypeError, ValueError):
        pass
    try:
        return max(0.0, parsedate_to_datetime(str(value)).timestamp() - time.time())
    except (TypeError, ValueError, IndexError):
        return None


def error_from_problem(status: int, body: Any, retry_after: str | None = None) -> TrackerAPIError:
    """Build the typed error for an HTTP status, its (decoded JSON, if any) body and its
    Retry-After header."""
    problem = body if isinstance(body, dict) else {}
    code = str(problem.get("code") or f"http_{status}")
    detail = str(problem.get("detail") or problem.get("title") or "")
    return _error_class(status, code)(status, code, detail, problem, parse_retry_after(retry_after))


def error_from_ws_message(message: dict[str, Any]) -> TrackerAPIError:
    """A WebSocket `{"type": "error", "code", "detail", "seq", "retry_after_s"?}` message as a
    typed error."""
    code = str(message.get("code") or "error")
    status = _STATUS_BY_CODE.get(code, 0)
    detail = str(message.get("detail") or "")
    return _error_class(status, code)(
        status, code, detail, message, parse_retry_after(message.get("retry_after_s"))
    )


def _error_class(status: int, code: str) -> type[TrackerAPIError]:
    """The typed error of a problem: by its code where the code says more, else by its status."""
    return _BY_CODE.get(code) or _BY_STATUS.get(status, TrackerAPIError)


# Every problem code of docs/api.md with its HTTP status (a test holds it to the service's own
# table), for WebSocket errors, which carry the code alone.
_STATUS_BY_CODE = {
    "bad_request": 400,
    "unauthenticated": 401,
    "forbidden": 403,
    "session_not_found": 404,
    "not_found": 404,
    "target_not_found": 404,
    "method_not_allowed": 405,
    "stale_frame": 409,
    "session_busy": 409,
    "frame_size_mismatch": 409,
    "session_expired": 410,
    "session_deleted": 410,
    "payload_too_large": 413,
    "unsupported_media_type": 415,
    "invalid_image": 422,
    "image_too_large": 422,
    "invalid_box": 422,
    "invalid_config": 422,
    "too_many_targets": 422,
    "too_many_sessions": 429,
    "session_quota_exceeded": 429,
    "rate_limited": 429,
    "internal": 500,
    "overloaded": 503,
    "state_store_unavailable": 503,
}

KNOWN_CODES = frozenset(_STATUS_BY_CODE)
