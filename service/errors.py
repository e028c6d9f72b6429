"""Service errors with the stable problem `code`s of docs/api.md.

The service layer raises these; the API layer turns them into problem+json (REST) or
`{"type": "error"}` messages / close codes (WebSocket). One table keeps code -> HTTP status in one
place so both transports agree.
"""

from __future__ import annotations

import math

# code -> (HTTP status, title)
PROBLEM_CODES: dict[str, tuple[int, str]] = {
    "bad_request": (400, "Bad request"),
    "unauthenticated": (401, "Unauthenticated"),
    "forbidden": (403, "Forbidden"),
    "session_not_found": (404, "Session not found"),
    "not_found": (404, "Not found"),
    "target_not_found": (404, "Target not found"),
    "method_not_allowed": (405, "Method not allowed"),
    "stale_frame": (409, "Stale frame"),
    "session_busy": (409, "Session busy"),
    "frame_size_mismatch": (409, "Frame size mismatch"),
    "session_expired": (410, "Session expired"),
    "payload_too_large": (413, "Payload too large"),
    "unsupported_media_type": (415, "Unsupported media type"),
    "invalid_image": (422, "Invalid image"),
    "image_too_large": (422, "Image too large"),
    "invalid_box": (422, "Invalid box"),
    "invalid_config": (422, "Invalid config"),
    "too_many_targets": (422, "Too many targets"),
    "too_many_sessions": (429, "Too many sessions"),
    "session_quota_exceeded": (429, "Session quota exceeded"),
    "rate_limited": (429, "Rate limited"),
    "internal": (500, "Internal error"),
    "overloaded": (503, "Overloaded"),
    "state_store_unavailable": (503, "State store unavailable"),
}


class ServiceError(Exception):
    """An error a client can act on; `code` is stable, `detail` is for humans."""

    def __init__(self, code: str, detail: str = "", *, retry_after_s: float | None = None, **extra):
        if code not in PROBLEM_CODES:
            raise ValueError(f"unknown problem code {code!r}")
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.retry_after_s = retry_after_s
        self.extra = extra  # extension members of the problem document (session_id, seq, ...)

    @property
    def status(self) -> int:
        return PROBLEM_CODES[self.code][0]

    @property
    def title(self) -> str:
        return PROBLEM_CODES[self.code][1]

    @property
    def retry_after_header(self) -> int | None:
        """Retry-After in whole seconds as sent (REST header, WebSocket `retry_after_s`): the
        estimate rounded up, at least 1."""
        if self.retry_after_s is None:
            return None
        return max(1, math.ceil(self.retry_after_s))
