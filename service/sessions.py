"""The session manager: one per-frame algorithm for REST and WebSocket, on any replica.

Per frame (docs/ARCHITECTURE.md, "One frame"): cheap checks (JPEG header, pixel cap) -> lease -> read record ->
`seq` rules (same seq = stored result again, smaller = 409 stale_frame) -> frame size check ->
compute in the worker pool -> compare-and-set commit (ver + 1) -> reply. The lease is released on
every failure path; the commit's version check makes correctness independent of lease timing.
"""

from __future__ import annotations

import asyncio
import hashlib
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime

from core import boxes
from core.errors import InvalidBoxError
from core.result import Box, TrackState
from service.errors import ServiceError
from service.jpeg import JpegInfo, check_frame_size, check_jpeg
from service.pool import WorkerPool
from service.step import validate_config
from service.stores.base import SessionRecord, SessionStore

# seq must survive JSON (orjson: 64-bit ints; JavaScript: exact up to 2**53) and Redis round trips.
MAX_SEQ = 2**53 - 1


@dataclass(frozen=True)
class SessionLimits:
    """The service's limits for sessions and frames. No defaults here: the values (and their
    defaults) are the settings' (`api.settings.Settings.session_limits`)."""

    max_sessions: int
    session_ttl_s: float
    max_image_bytes: int
    max_pixels: int
    lease_ms: int
    lease_wait_ms: int
    key_max_sessions: int  # live sessions per API key (owner); 0 = no limit

    @property
    def ttl_ms(self) -> int:
        return int(self.session_ttl_s * 1000)


def owner_fingerprint(api_key: str | None) -> str | None:
    """Sessions record who created them by a hash of the key, never the key itself."""
    if not api_key:
        return None
    return hashlib.sha256(api_key.encode()).hexdigest()[:32]


def iso_ms(ms: int) -> str:
    return datetime.fromtimestamp(ms / 1000, tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# The box rule is the tracker's own (core.boxes); the service checks it before any worker decodes
# the frame, and answers 422 invalid_box with core's reason.


def parse_box(box) -> Box:
    """A box from the wire: the "x,y,w,h" form field or an [x, y, w, h] header field."""
    if isinstance(box, str):
        box = box.split(",")
    if not isinstance(box, (list, tuple)):
        raise ServiceError("invalid_box", "box must be 'x,y,w,h' or [x, y, w, h]")
    try:
        return boxes.parse_box(box)
    except InvalidBoxError as exc:
        raise ServiceError("invalid_box", str(exc)) from None


def check_box_in_frame(box: Box, info: JpegInfo) -> None:
    """The box overlaps the frame whose JPEG header is `info`."""
    try:
        boxes.check_box(box, (info.height, info.width))
    except InvalidBoxError as exc:
        raise ServiceError("invalid_box", str(exc)) from None


class SessionManager:
    def __init__(
        self, store: SessionStore, pool: WorkerPool, limits: SessionLimits, *, step_delay_ms: int = 0
    ):
        """`step_delay_ms`: test-only fault injection (`api.faults`), every step sleeps this long."""
        self.store = store
        self.pool = pool
        self.limits = limits
        self._creating = 0  # creates of this replica past the session-limit check, not yet stored
        self.step_delay_ms = step_delay_ms

    # ------------------------------------------------------------------ helpers

    def _check_jpeg(self, jpeg: bytes) -> JpegInfo:
        return check_jpeg(jpeg, max_bytes=self.limits.max_image_bytes, max_pixels=self.limits.max_pixels)

    @staticmethod
    def _check_owner(rec: SessionRecord, owner: str | None) -> None:
        expected = rec.meta.get("owner")
        if expected is not None and not secrets.compare_digest(expected, owner or ""):
            raise ServiceError(
                "forbidden", "this session belongs to another API key", session_id=rec.session_id
            )

    async def _acquire_read(self, sid: str) -> tuple[str, SessionRecord, float, float]:
        """Lease + record, waiting up to lease_wait_ms for the lease (409 session_busy after).
        Returns (token, record, ms spent waiting for the lease, ms of the successful call)."""
        t0 = time.perf_counter()
        deadline = t0 + self.limits.lease_wait_ms / 1000.0
        pause = 0.002
        while True:
            t_call = time.perf_counter()
            got = await self.store.acquire_read(sid, self.limits.lease_ms)
            now = time.perf_counter()
            if got is not None:
                return got[0], got[1], (t_call - t0) * 1000.0, (now - t_call) * 1000.0
            if now >= deadline:
                raise ServiceError(
                    "session_busy", "another request holds this session", session_id=sid, retry_after_s=1
                )
            await asyncio.sleep(pause)
            pause = min(pause * 2, 0.05)

    async def _compute(
        self, state, jpeg, params, *, wait: bool, session: tuple[str, int]
    ) -> tuple[bytes, dict]:
        if self.step_delay_ms:
            params = {**params, "delay_ms": self.step_delay_ms}
        t0 = time.perf_counter()
        new_state, out = await self.pool.step(state, jpeg, params, wait=wait, session=session)
        if "error" in out:
            raise ServiceError(out["error"]["code"], out["error"]["detail"])
        lat = out["latency_ms"]
        # the way back from the worker: result pickling, pipe, executor thread, event loop
        pool_ms = (time.perf_counter() - t0) * 1000.0
        lat["return"] = max(0.0, pool_ms - lat["queue"] - lat["worker"])
        return new_state, out

    @staticmethod
    def _result(sid: str, seq: int, out: dict, *, dropped: int, lease_ms: float, t_start: float) -> dict:
        """The result document; the caller fills in `state_io` once the store has answered. The
        tracker's own fields (box, state, frames_since_confident, ...) come as they are."""
        worker = out["latency_ms"]
        result = {
            "session_id": sid,
            "seq": seq,
            **{k: v for k, v in out.items() if k not in ("latency_ms", "config", "state_bytes")},
            "lost": TrackState(out["state"]) is TrackState.LOST,
            "dropped_since_last": dropped,
        }
        result["latency_ms"] = {
            "queue": round(worker["queue"], 3),
            "decode": round(worker["decode"], 3),
            "track": round(worker["track"], 3),
            "state_codec": round(worker["state_codec"], 3),
            "return": round(worker["return"], 3),
            "lease_wait": round(lease_ms, 3),
            "state_io": 0.0,
            "total": round((time.perf_counter() - t_start) * 1000.0, 3),
        }
        return result

    def session_view(self, rec: SessionRecord) -> dict:
        meta = rec.meta
        return {
            "session_id": rec.session_id,
            "config": meta["config"],
            "frame_size": meta["frame_size"],
            "init_box": meta.get("init_box"),
            "last_seq": rec.seq,
            "version": rec.ver,
            "last_result": rec.last,
            "counters": {"processed": rec.processed, "dropped": rec.dropped},
            "created_at": iso_ms(meta["created_at_ms"]),
            "expires_at": iso_ms(rec.expires_at_ms),
            "stream_url": f"/v1/sessions/{rec.session_id}/stream",
        }

    # ------------------------------------------------------------------ operations

    async def create(
        self, jpeg: bytes, box, config: dict | None, *, owner: str | None, seq: int = 0
    ) -> tuple[SessionRecord, dict]:
        t_start = time.perf_counter()
        info = self._check_jpeg(jpeg)
        box = parse_box(box)
        check_box_in_frame(box, info)
        effective = validate_config(config)
        # The session limit (429) is decided here, before any tracker work, counting the creates
        # already on their way, so a burst larger than the room is refused at once instead of
        # spending an init on each and being refused at commit. Busy workers are not a reason to
        # refuse a create: it waits in the pool's admission queue like any REST call (503 only
        # when that wait runs out). The store's create checks the limit again, atomically.
        if await self.store.count() + self._creating >= self.limits.max_sessions:
            raise ServiceError(
                "too_many_sessions",
                f"{self.limits.max_sessions} sessions are open",
                retry_after_s=max(1.0, self.limits.session_ttl_s),
            )
        sid = "s_" + secrets.token_hex(12)
        self._creating += 1
        try:
            return await self._create(sid, jpeg, box, effective, owner=owner, seq=seq, t_start=t_start)
        finally:
            self._creating -= 1

    async def _create(self, sid, jpeg, box, effective, *, owner, seq, t_start):
        state, out = await self._compute(
            None, jpeg, {"op": "init", "box": list(box), "config": effective}, wait=True, session=(sid, 0)
        )
        now_ms = int(time.time() * 1000)
        meta = {
            "config": out.get("config", effective),
            "frame_size": out["frame_size"],
            "init_box": list(box),
            "created_at_ms": now_ms,
            "owner": owner,
        }
        t_io = time.perf_counter()
        result = self._result(sid, seq, out, dropped=0, lease_ms=0.0, t_start=t_start)
        rec = await self.store.create(
            sid,
            meta=meta,
            state=state,
            last=result,
            seq=seq,
            ttl_ms=self.limits.ttl_ms,
            max_sessions=self.limits.max_sessions,
            max_per_owner=self.limits.key_max_sessions,
        )
        self.pool.committed(sid, rec.ver)
        result["latency_ms"]["state_io"] = round((time.perf_counter() - t_io) * 1000.0, 3)
        result["latency_ms"]["total"] = round((time.perf_counter() - t_start) * 1000.0, 3)
        return rec, result

    async def push_frame(
        self,
        sid: str,
        seq: int,
        jpeg: bytes,
        *,
        owner: str | None,
        wait_for_pool: bool = True,
        dropped: int = 0,
        t_start: float | None = None,
    ) -> tuple[dict, bool]:
        """Track one frame; returns (result, replayed) where replayed means `seq` was the last
        applied one and the stored result came back (every field but latency_ms identical).
        wait_for_pool=False (realtime streams): 503 at once when no worker slot is free,
        instead of waiting in the admission queue."""
        return await self._apply(
            sid, seq, jpeg, owner=owner, box=None, wait=wait_for_pool, dropped=dropped, t_start=t_start
        )

    async def reinit(
        self,
        sid: str,
        seq: int,
        jpeg: bytes,
        box,
        *,
        owner: str | None,
        wait_for_pool: bool = True,
        t_start: float | None = None,
    ) -> tuple[dict, bool]:
        return await self._apply(
            sid, seq, jpeg, owner=owner, box=box, wait=wait_for_pool, dropped=0, t_start=t_start
        )

    async def _apply(self, sid, seq, jpeg, *, owner, box, wait, dropped, t_start):
        t_start = t_start if t_start is not None else time.perf_counter()
        if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_SEQ:
            raise ServiceError("bad_request", "seq must be an integer in [0, 2**53 - 1]")
        info = self._check_jpeg(jpeg)
        if box is not None:
            box = parse_box(box)
            check_box_in_frame(box, info)
        token, rec, lease_ms, io_ms = await self._acquire_read(sid)
        committed = False
        try:
            self._check_owner(rec, owner)
            if seq == rec.seq and rec.last is not None:
                return rec.last, True  # idempotent replay: the stored result, not tracked twice
            if seq < rec.seq:
                raise ServiceError(
                    "stale_frame",
                    f"seq {seq} <= last applied seq {rec.seq}",
                    session_id=sid,
                    seq=seq,
                    last_seq=rec.seq,
                )
            meta = rec.meta
            if box is None:
                check_frame_size(info, meta["frame_size"])
                params = {"op": "update"}
            else:
                params = {"op": "reinit", "box": list(box), "config": meta["config"]}
            state, out = await self._compute(rec.state, jpeg, params, wait=wait, session=(sid, rec.ver))
            new_meta = None
            if box is not None:
                new_meta = {**meta, "frame_size": out["frame_size"], "init_box": list(box)}
            result = self._result(sid, seq, out, dropped=dropped, lease_ms=lease_ms, t_start=t_start)
            t_io = time.perf_counter()
            new_ver = await self.store.commit(
                sid,
                token=token,
                ver=rec.ver,
                seq=seq,
                state=state,
                last=result,
                ttl_ms=self.limits.ttl_ms,
                meta=new_meta,
                dropped=dropped,
            )
            committed = True
            self.pool.committed(sid, new_ver)
            io_ms += (time.perf_counter() - t_io) * 1000.0
            # The stored copy carries the pre-commit timings; the live reply the full ones.
            result["latency_ms"]["state_io"] = round(io_ms, 3)
            result["latency_ms"]["total"] = round((time.perf_counter() - t_start) * 1000.0, 3)
            return result, False
        finally:
            if not committed:
                try:
                    await self.store.release(sid, token)
                except ServiceError:
                    pass  # the store is down; the lease expires on its own

    async def info(self, sid: str, *, owner: str | None) -> dict:
        rec = await self.store.read(sid)
        self._check_owner(rec, owner)
        return self.session_view(rec)

    async def record(self, sid: str, *, owner: str | None) -> SessionRecord:
        rec = await self.store.read(sid)
        self._check_owner(rec, owner)
        return rec

    async def delete(self, sid: str, *, owner: str | None) -> None:
        rec = await self.store.read(sid)
        self._check_owner(rec, owner)
        await self.store.delete(sid)
        self.pool.forget(sid)
