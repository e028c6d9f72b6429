"""API-key authentication, in one place for REST and WebSocket.

Keys come from settings (TRACKER_API_KEYS). With no keys configured auth is off: the embedded
single-machine mode. A key may arrive as `Authorization: Bearer <key>`, `X-API-Key: <key>`, or, for
browsers that cannot set WebSocket headers, the subprotocol `bearer.<key>` (next to `tracker.v1`).
Comparison is constant-time over every configured key.
"""

from __future__ import annotations

import hmac

from service.errors import ServiceError
from service.sessions import owner_fingerprint

BEARER_SUBPROTOCOL_PREFIX = "bearer."
TRACKER_SUBPROTOCOL = "tracker.v1"


class ApiKeyAuth:
    def __init__(self, keys: list[str]):
        self._keys = [k.encode() for k in keys]

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    @property
    def mode(self) -> str:
        """`api_key` or `off`, as /v1/info and the startup log report it."""
        return "api_key" if self.enabled else "off"

    def _matches(self, candidate: str) -> bool:
        given = candidate.encode()
        found = False
        for key in self._keys:  # no early exit: timing does not reveal which key matched
            found |= hmac.compare_digest(given, key)
        return found

    def authenticate(self, headers, subprotocols: list[str] | None = None) -> str | None:
        """The caller's owner fingerprint (None when auth is off); 401 unauthenticated else."""
        if not self.enabled:
            return None
        candidate = None
        authorization = headers.get("authorization")
        if authorization and authorization.lower().startswith("bearer "):
            candidate = authorization[7:].strip()
        elif headers.get("x-api-key"):
            candidate = headers.get("x-api-key").strip()
        else:
            for proto in subprotocols or []:
                if proto.startswith(BEARER_SUBPROTOCOL_PREFIX):
                    candidate = proto[len(BEARER_SUBPROTOCOL_PREFIX) :]
        if candidate is None:
            raise ServiceError("unauthenticated", "send an API key: Authorization: Bearer <key> or X-API-Key")
        if not self._matches(candidate):
            raise ServiceError("unauthenticated", "unknown API key")
        return owner_fingerprint(candidate)
