"""The interface every session store implements.

A session is one record: `ver` (rises by one per commit; the fencing token), `seq` (last applied
client frame counter), `meta` (config, frame size, owner, created, the targets), `states` (one
tracker state blob per target, by target id), `last` (last result, for idempotent replay) and
counters. Writers follow one protocol:

    token, rec = await store.acquire_read(sid, lease_ms)  # None: another writer holds the lease
                                                      # 404 / 410 raised as ServiceError
    ... compute ...
    await store.commit(sid, token=token, ver=rec.ver, ...)   # CAS on lease token AND ver
    await store.release(sid, token)                   # on failure paths (commit releases itself)

The commit checks the version at the store, so a writer that lost its lease (paused past the
lease, or crashed and came back) can never overwrite newer state. A commit writes every target's
blob of a frame and the new `seq` at once, or nothing: a frame is never half applied, whatever
happens to the writer in between.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass
class SessionRecord:
    session_id: str
    ver: int
    seq: int
    meta: dict
    states: dict[str, bytes]  # target id -> tracker state blob
    last: dict | None
    processed: int
    dropped: int
    expires_at_ms: int  # wall clock, milliseconds since the epoch


class SessionStore(Protocol):
    kind: str  # "memory" | "redis"

    async def create(
        self,
        sid: str,
        *,
        meta: dict,
        states: dict[str, bytes],
        last: dict,
        seq: int,
        ttl_ms: int,
        max_sessions: int,
        max_per_owner: int = 0,
    ) -> SessionRecord:
        """Store a new session at ver 1; ServiceError too_many_sessions when full, and
        session_quota_exceeded when `max_per_owner` > 0 and `meta["owner"]` (an API key's
        fingerprint) already has that many live sessions."""

    async def acquire(self, sid: str, lease_ms: int) -> str | None:
        """Take the per-session lease; return its token, or None when someone else holds it."""

    async def acquire_read(self, sid: str, lease_ms: int) -> tuple[str, SessionRecord] | None:
        """Lease and record in one step (one round trip for Redis): (token, record), None when
        someone else holds the lease; 404 / 410 (and no lease taken) when the session is gone."""

    async def release(self, sid: str, token: str) -> None:
        """Drop the lease if (and only if) it is still ours."""

    async def read(self, sid: str) -> SessionRecord:
        """The live record; ServiceError session_not_found / session_expired otherwise."""

    async def commit(
        self,
        sid: str,
        *,
        token: str | None,
        ver: int,
        seq: int,
        states: dict[str, bytes | None],
        last: dict,
        ttl_ms: int,
        meta: dict | None = None,
        dropped: int = 0,
        processed: int = 1,
    ) -> int:
        """Compare-and-set write: lease token still ours and ver unchanged -> ver + 1, sliding TTL
        refreshed, lease released. Otherwise ServiceError session_busy (nothing written).

        `token=None`: an unleased commit, for a writer that already knows the record of `ver`
        (it wrote it): it succeeds only while nobody holds the lease and ver is unchanged, so
        a frame costs one round trip instead of two, with the same guarantee against lost
        updates.

        `states` is the session's whole set of targets after this commit: a blob replaces that
        target's state, None keeps the stored one, and a stored target left out is removed (its
        blob freed in the same step). `processed`: frames this commit counts (0 for a target
        removal, which tracks nothing)."""

    async def delete(self, sid: str) -> None:
        """Remove the session and leave a tombstone (later calls answer 410)."""

    async def count(self) -> int:
        """Number of live (not expired, not deleted) sessions."""

    async def ping(self) -> bool:
        """True when the store answers."""

    async def close(self) -> None: ...


def expired_error(sid: str, reason: str):
    from service.errors import ServiceError

    what = "was deleted" if reason == "deleted" else "expired (idle longer than its TTL)"
    return ServiceError("session_expired", f"session {sid} {what}", session_id=sid, reason=reason)


def quota_error(max_per_owner: int, ttl_ms: int):
    from service.errors import ServiceError

    # A place frees when one of the key's sessions is deleted or expires: the TTL bounds that.
    return ServiceError(
        "session_quota_exceeded",
        f"this API key already has {max_per_owner} live sessions (TRACKER_KEY_MAX_SESSIONS)",
        retry_after_s=max(1.0, ttl_ms / 1000),
    )


def not_found_error(sid: str):
    from service.errors import ServiceError

    return ServiceError("session_not_found", f"no session {sid}", session_id=sid)
