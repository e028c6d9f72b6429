"""In-process session store: the embedded default for a single machine.

Same protocol as the Redis store (lease token, CAS on ver, sliding TTL, tombstones). Every method
runs without awaiting in between, so on one event loop each is atomic. Expiry is checked lazily on
access, against the wall clock, like Redis' own key expiry.
"""

from __future__ import annotations

import copy
import secrets
import time
from dataclasses import dataclass, replace

from service.errors import ServiceError
from service.stores.base import SessionRecord, expired_error, not_found_error, quota_error


def _now_ms() -> int:
    return int(time.time() * 1000)


@dataclass
class _Lease:
    token: str
    until_ms: int


class MemoryStore:
    kind = "memory"

    def __init__(self, *, tombstone_grace_ms: int):
        """`tombstone_grace_ms`: how long a deleted or expired session answers 410 before 404."""
        self._records: dict[str, SessionRecord] = {}
        self._leases: dict[str, _Lease] = {}
        # sid -> (reason, until_ms); "created" entries outlive the record so expiry answers 410
        self._known: dict[str, tuple[str, int]] = {}
        self._grace_ms = tombstone_grace_ms

    @staticmethod
    def _copy(rec: SessionRecord) -> SessionRecord:
        """Callers get their own copy, as they would from Redis: no aliasing of stored dicts."""
        return replace(
            rec, meta=copy.deepcopy(rec.meta), states=dict(rec.states), last=copy.deepcopy(rec.last)
        )

    def _live(self, sid: str) -> SessionRecord | None:
        rec = self._records.get(sid)
        if rec is not None and rec.expires_at_ms <= _now_ms():
            del self._records[sid]
            self._leases.pop(sid, None)
            rec = None
        return rec

    def _missing(self, sid: str) -> ServiceError:
        known = self._known.get(sid)
        if known is not None and known[1] > _now_ms():
            return expired_error(sid, "deleted" if known[0] == "deleted" else "expired")
        self._known.pop(sid, None)
        return not_found_error(sid)

    async def create(self, sid, *, meta, states, last, seq, ttl_ms, max_sessions, max_per_owner=0):
        if await self.count() >= max_sessions:
            raise ServiceError(
                "too_many_sessions",
                f"{max_sessions} sessions are open",
                retry_after_s=max(1.0, ttl_ms / 1000),
            )
        owner = meta.get("owner")
        if max_per_owner > 0 and owner is not None:
            # count() just dropped the expired records
            if sum(r.meta.get("owner") == owner for r in self._records.values()) >= max_per_owner:
                raise quota_error(max_per_owner, ttl_ms)
        now = _now_ms()
        rec = SessionRecord(
            session_id=sid,
            ver=1,
            seq=seq,
            meta=copy.deepcopy(meta),
            states={tid: bytes(blob) for tid, blob in states.items()},
            last=copy.deepcopy(last),
            processed=1,
            dropped=0,
            expires_at_ms=now + ttl_ms,
        )
        self._records[sid] = rec
        self._known[sid] = ("created", now + ttl_ms + self._grace_ms)
        return self._copy(rec)

    async def acquire(self, sid, lease_ms):
        now = _now_ms()
        lease = self._leases.get(sid)
        if lease is not None and lease.until_ms > now:
            return None
        token = secrets.token_hex(16)
        self._leases[sid] = _Lease(token, now + lease_ms)
        return token

    async def acquire_read(self, sid, lease_ms):
        rec = self._live(sid)
        if rec is None:
            raise self._missing(sid)  # no lease is taken for a session that is gone
        token = await self.acquire(sid, lease_ms)
        return None if token is None else (token, self._copy(rec))

    async def release(self, sid, token):
        lease = self._leases.get(sid)
        if lease is not None and lease.token == token:
            del self._leases[sid]

    async def read(self, sid):
        rec = self._live(sid)
        if rec is None:
            raise self._missing(sid)
        return self._copy(rec)

    async def commit(self, sid, *, token, ver, seq, states, last, ttl_ms, meta=None, dropped=0, processed=1):
        now = _now_ms()
        lease = self._leases.get(sid)
        if lease is not None and lease.until_ms <= now:
            lease = None  # expired: nobody holds it
        if token is None:
            if lease is not None:
                raise ServiceError("session_busy", "another writer holds the lease", session_id=sid)
        elif lease is None or lease.token != token:
            raise ServiceError("session_busy", "lease lost before commit; result discarded", session_id=sid)
        rec = self._live(sid)
        if rec is None:
            raise self._missing(sid)
        if rec.ver != ver:
            raise ServiceError("session_busy", "session changed during this frame; discarded", session_id=sid)
        unknown = [tid for tid, blob in states.items() if blob is None and tid not in rec.states]
        if unknown:
            raise ServiceError("internal", f"commit keeps targets the session does not have: {unknown}")
        rec.ver += 1
        rec.seq = seq
        # One assignment of the whole target set: kept blobs carried over, left-out ones gone.
        rec.states = {tid: rec.states[tid] if blob is None else bytes(blob) for tid, blob in states.items()}
        rec.last = copy.deepcopy(last)
        if meta is not None:
            rec.meta = copy.deepcopy(meta)
        rec.processed += processed
        rec.dropped += dropped
        rec.expires_at_ms = now + ttl_ms
        self._known[sid] = ("created", now + ttl_ms + self._grace_ms)
        self._leases.pop(sid, None)
        return rec.ver

    async def delete(self, sid):
        if self._live(sid) is None:
            raise self._missing(sid)
        del self._records[sid]
        self._leases.pop(sid, None)
        self._known[sid] = ("deleted", _now_ms() + self._grace_ms)

    async def count(self):
        now = _now_ms()
        for sid in [s for s, r in self._records.items() if r.expires_at_ms <= now]:
            self._live(sid)
        for sid in [s for s, (_, until) in self._known.items() if until <= now]:
            del self._known[sid]
        return len(self._records)

    async def ping(self):
        return True

    async def close(self):
        pass
