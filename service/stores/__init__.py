"""Session state stores: `memory` (embedded, one process) and `redis` (shared by replicas).

Both implement `SessionStore` from `base` with the same semantics; the tests run one suite against
both. `open_store(url, ...)` picks one from a URL (empty = memory).
"""

from __future__ import annotations

from service.stores.base import SessionRecord, SessionStore


def open_store(redis_url: str, *, prefix: str = "trk", **redis_options) -> SessionStore:
    if not redis_url:
        from service.stores.memory import MemoryStore

        return MemoryStore()
    from service.stores.redis import RedisStore

    return RedisStore(redis_url, prefix=prefix, **redis_options)


__all__ = ["SessionRecord", "SessionStore", "open_store"]
