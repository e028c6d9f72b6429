"""Session state stores: `memory` (embedded, one process) and `redis` (shared by replicas).

Both implement `SessionStore` from `base` with the same semantics; the tests run one suite against
both. `open_store(url, ...)` picks one from a URL (empty = memory) and hands each the service's
settings; neither store has defaults of its own for them.
"""

from __future__ import annotations

from service.stores.base import SessionRecord, SessionStore


def open_store(
    redis_url: str, *, tombstone_grace_ms: int, prefix: str, socket_timeout_s: float
) -> SessionStore:
    """The memory store for an empty URL, else a Redis store. `tombstone_grace_ms` (how long an
    ended session answers 410 before 404) holds for both; `prefix` and `socket_timeout_s` are
    Redis's key prefix and socket timeout."""
    if not redis_url:
        from service.stores.memory import MemoryStore

        return MemoryStore(tombstone_grace_ms=tombstone_grace_ms)
    from service.stores.redis import RedisStore

    return RedisStore(
        redis_url, prefix=prefix, socket_timeout_s=socket_timeout_s, tombstone_grace_ms=tombstone_grace_ms
    )


__all__ = ["SessionRecord", "SessionStore", "open_store"]
