"""Python client for the ASTABSCF tracking service (REST and WebSocket, sync and async).

from client import TrackerClient
with TrackerClient("http://127.0.0.1:8000") as c:
    first = c.create_session(frame0, (x, y, w, h))
    for frame in frames:
        print(c.track(frame).box)
"""

from .async_client import AsyncTrackerClient
from .errors import (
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
    TrackerClientError,
    TransportError,
    UnavailableError,
    UnsupportedMediaTypeError,
)
from .models import FrameResult
from .retry import DEFAULT_RETRY, NO_RETRY, RetryNotice, RetryPolicy
from .stream import AsyncTrackerStream, DroppedFrame, FrameError, TargetRemoved, TrackerStream
from .sync_client import TrackerClient

__all__ = [
    "DEFAULT_RETRY",
    "NO_RETRY",
    "AsyncTrackerClient",
    "AsyncTrackerStream",
    "AuthError",
    "BadRequestError",
    "ConflictError",
    "DroppedFrame",
    "FrameDroppedError",
    "FrameError",
    "FrameResult",
    "GatewayError",
    "NotFoundError",
    "PayloadTooLargeError",
    "ProtocolError",
    "RateLimitedError",
    "RetryNotice",
    "RetryPolicy",
    "ServerError",
    "SessionGoneError",
    "SessionNotFoundError",
    "TargetRemoved",
    "TrackerAPIError",
    "TrackerClient",
    "TrackerClientError",
    "TrackerStream",
    "TransportError",
    "UnavailableError",
    "UnsupportedMediaTypeError",
]
