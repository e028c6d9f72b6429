"""The session manager: one per-frame algorithm for REST and WebSocket, on any replica.

Per frame (docs/ARCHITECTURE.md, "One frame"): cheap checks (JPEG header, pixel cap) -> lease -> read record ->
`seq` rules (same seq = stored result again, smaller = 409 stale_frame) -> frame size check ->
compute in the worker pool -> compare-and-set commit (ver + 1) -> reply. The lease is released on
every failure path; the commit's version check makes correctness independent of lease timing.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import secrets
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from datetime import UTC, datetime

from core import boxes
from core.errors import InvalidBoxError
from core.result import Box, TrackState
from service.durability import CHECKPOINT, EVERY_FRAME, CheckpointPolicy, choose_mode, last_boxes
from service.errors import ServiceError
from service.jpeg import JpegInfo, check_frame_size, check_jpeg
from service.pool import TargetStep, WorkerPool
from service.recent import put_recent
from service.step import validate_config
from service.stores.base import SessionRecord, SessionStore

# seq must survive JSON (orjson: 64-bit ints; JavaScript: exact up to 2**53) and Redis round trips.
MAX_SEQ = 2**53 - 1
LOCAL_RECORDS = 4096  # sessions whose last committed record a replica keeps


class _LocalRecordStale(Exception):
    """An unleased commit was refused: another writer applied or holds the session."""


@dataclass(frozen=True)
class SessionLimits:
    """The service's limits for sessions and frames. No defaults here: the values (and their
    defaults) are the settings' (`api.settings.Settings.session_limits`)."""

    max_sessions: int
    max_targets_per_session: int
    session_ttl_s: float
    max_image_bytes: int
    max_pixels: int
    lease_ms: int
    lease_wait_ms: int
    key_max_sessions: int  # live sessions per API key (owner); 0 = no limit
    stream_durability: str  # the default durability of sessions created over the WebSocket
    checkpoint_frames: int  # K and T of durability `checkpoint`
    checkpoint_ms: int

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


def target_box(box, info: JpegInfo, name: str) -> Box:
    """`parse_box` + `check_box_in_frame` for the target called `name` (an index at create, a
    target id later): the error says which target's box it is."""
    try:
        parsed = parse_box(box)
        check_box_in_frame(parsed, info)
    except ServiceError as err:
        raise ServiceError("invalid_box", f"target {name}: {err.detail}", target=name) from None
    return parsed


MAX_LABEL_CHARS = 64


def check_label(label, name: str) -> str | None:
    if label is None:
        return None
    if not isinstance(label, str) or len(label) > MAX_LABEL_CHARS:
        raise ServiceError(
            "bad_request", f"target {name}: label must be a string of at most {MAX_LABEL_CHARS} characters"
        )
    return label


@dataclass(frozen=True)
class TargetChange:
    """What a frame does to the session's targets besides tracking them: `add` a target (box,
    label), or `reinit` one (target id, None = the first; box)."""

    kind: str  # "add" | "reinit"
    box: object
    target_id: str | None = None
    label: str | None = None

    def key(self, box: Box) -> list:
        """Identifies the operation, so that the same call again (a retry) is a replay."""
        return [self.kind, self.target_id, list(box), self.label]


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
        self.checkpoints = CheckpointPolicy(limits.checkpoint_frames, limits.checkpoint_ms)
        # `checkpoint` sessions whose live trackers, on this replica's workers, are newer than
        # their stored checkpoint: sid -> (committed version, monotonic time of that commit).
        self._dirty: dict[str, tuple[int, float]] = {}
        # The record this replica committed last, per session (bounded): while the pool still
        # holds that version's trackers, the next frame needs no read and no lease, only an
        # unleased compare-and-set commit (one store round trip instead of two).
        self._local: OrderedDict[str, SessionRecord] = OrderedDict()
        # One frame per session at a time on this replica (what the lease does across replicas):
        # a frame that finds another in progress waits for it, then starts from its result.
        self._turns: dict[str, asyncio.Event] = {}
        self._frames_running: set[asyncio.Task] = set()  # `_apply`'s, referenced until they end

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
        self,
        jpeg: bytes,
        steps: list[TargetStep],
        *,
        wait: bool,
        sid: str,
        ver: int,
        keep: list[str],
    ) -> tuple[dict[str, bytes], dict[str, dict], dict]:
        """Step `steps` (some or all targets) on one frame: ({tid: state}, {tid: result}, frame);
        a state is b"" where the worker kept the live tracker without serialising it."""
        params = {"delay_ms": self.step_delay_ms} if self.step_delay_ms else {}
        states, results, frame = await self.pool.step_frame(
            jpeg, steps, params, wait=wait, sid=sid, ver=ver, keep=keep
        )
        if results is None:
            raise ServiceError(frame["error"]["code"], frame["error"]["detail"])
        return states, {st.tid: out for st, out in zip(steps, results)}, frame

    def _too_many(self, n: int) -> None:
        limit = self.limits.max_targets_per_session
        if n > limit:
            raise ServiceError("too_many_targets", f"{n} targets, at most {limit} per session", limit=limit)

    @staticmethod
    def _result(
        sid: str,
        seq: int,
        targets: list[dict],
        results: dict[str, dict],
        frame: dict,
        *,
        dropped: int,
        lease_ms: float,
        t_start: float,
    ) -> dict:
        """The result document for a frame: one `targets` entry per live target (`results` by
        target id; a target not stepped on this frame already has its entry there), and for a
        one-target session that target's fields at the top level too, as v1 has them. The caller
        fills in `state_io` once the store has answered."""
        entries = []
        for target in targets:
            out = results[target["target_id"]]
            entry = {"target_id": target["target_id"], "label": target.get("label")}
            entry.update(
                {k: v for k, v in out.items() if k not in ("latency_ms", "config", "state_bytes", "resumed")}
            )
            entry["lost"] = TrackState(out["state"]) is TrackState.LOST
            entries.append(entry)
        result: dict = {"session_id": sid, "seq": seq}
        if len(entries) == 1:
            result.update({k: v for k, v in entries[0].items() if k not in ("target_id", "label")})
        stepped = [out["latency_ms"] for out in results.values() if "latency_ms" in out]
        lat = frame["latency_ms"]
        result["frame_size"] = frame["frame_size"]
        result["targets"] = entries
        result["dropped_since_last"] = dropped
        result["latency_ms"] = {
            "queue": round(lat.get("queue", 0.0), 3),
            "decode": round(lat.get("decode", 0.0), 3),
            "track": round(sum(t["track"] for t in stepped), 3),
            "state_codec": round(sum(t["state_codec"] for t in stepped), 3),
            "return": round(lat.get("return", 0.0), 3),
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
            "targets": meta["targets"],
            "durability": meta.get("durability", EVERY_FRAME),
            # checkpoint: the oldest frame a target's stored state belongs to (what a failover
            # of this replica would resume from); every_frame: always the last frame
            "checkpoint_seq": min(meta["checkpoint"]["seqs"].values(), default=rec.seq)
            if meta.get("durability") == CHECKPOINT
            else rec.seq,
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
        self,
        jpeg: bytes,
        box,
        config: dict | None,
        *,
        owner: str | None,
        seq: int = 0,
        boxes: list | None = None,
        labels: list | None = None,
        durability: str | None = None,
        stream: bool = False,
    ) -> tuple[SessionRecord, dict]:
        """A session with one target (`box`) or several (`boxes`, optional `labels`).
        `durability` (also accepted inside `config`): every_frame | checkpoint; by default
        every_frame for REST and the `stream_durability` setting for a WebSocket (`stream`)."""
        t_start = time.perf_counter()
        default = self.limits.stream_durability if stream else EVERY_FRAME
        mode, config = choose_mode(durability, config, default)
        info = self._check_jpeg(jpeg)
        wanted = [box] if boxes is None else list(boxes)
        if not wanted or (boxes is not None and box is not None):
            raise ServiceError("bad_request", "give one `box`, or `boxes` (a list of [x, y, w, h])")
        self._too_many(len(wanted))
        labels = [None] * len(wanted) if labels is None else list(labels)
        if len(labels) != len(wanted):
            raise ServiceError("bad_request", f"{len(wanted)} boxes but {len(labels)} labels")
        targets = [
            {
                "target_id": f"t{i}",
                "label": check_label(label, str(i)),
                "init_box": list(target_box(b, info, str(i))),
            }
            for i, (b, label) in enumerate(zip(wanted, labels))
        ]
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
            return await self._create(
                sid, jpeg, targets, effective, owner=owner, seq=seq, mode=mode, t_start=t_start
            )
        finally:
            self._creating -= 1

    async def _create(self, sid, jpeg, targets, effective, *, owner, seq, mode, t_start):
        steps = [
            TargetStep(t["target_id"], {"op": "init", "box": t["init_box"], "config": effective}, None)
            for t in targets
        ]
        states, results, frame = await self._compute(jpeg, steps, wait=True, sid=sid, ver=0, keep=[])
        now_ms = int(time.time() * 1000)
        meta = {
            "config": results[steps[0].tid].get("config", effective),
            "frame_size": frame["frame_size"],
            "init_box": targets[0]["init_box"],
            "targets": targets,
            "next_target": len(targets),
            "created_at_ms": now_ms,
            "owner": owner,
            "durability": mode,
        }
        if mode == CHECKPOINT:
            meta["checkpoint"] = self.checkpoints.initial([t["target_id"] for t in targets], seq, now_ms)
        t_io = time.perf_counter()
        result = self._result(sid, seq, targets, results, frame, dropped=0, lease_ms=0.0, t_start=t_start)
        rec = await self.store.create(
            sid,
            meta=meta,
            states=states,
            last=result,
            seq=seq,
            ttl_ms=self.limits.ttl_ms,
            max_sessions=self.limits.max_sessions,
            max_per_owner=self.limits.key_max_sessions,
        )
        self.pool.committed(sid, rec.ver)
        self._keep_local(rec, sid)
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
        """Track one frame, every target of the session on it; returns (result, replayed) where
        replayed means `seq` was the last applied one and the stored result came back (every
        field but latency_ms identical). wait_for_pool=False (realtime streams): 503 at once
        when no worker slot is free, instead of waiting in the admission queue."""
        return await self._apply(
            sid, seq, jpeg, owner=owner, change=None, wait=wait_for_pool, dropped=dropped, t_start=t_start
        )

    async def reinit(
        self,
        sid: str,
        seq: int,
        jpeg: bytes,
        box,
        *,
        owner: str | None,
        target_id: str | None = None,
        wait_for_pool: bool = True,
        t_start: float | None = None,
    ) -> tuple[dict, bool]:
        """Re-initialise one target (`target_id`; None = the first, v1's `PUT /target`) on
        frame `seq`; the other targets are tracked on it."""
        change = TargetChange("reinit", box, target_id=target_id)
        return await self._apply(
            sid, seq, jpeg, owner=owner, change=change, wait=wait_for_pool, dropped=0, t_start=t_start
        )

    async def add_target(
        self,
        sid: str,
        seq: int,
        jpeg: bytes,
        box,
        *,
        owner: str | None,
        label: str | None = None,
        wait_for_pool: bool = True,
        t_start: float | None = None,
    ) -> tuple[dict, bool]:
        """A new target on frame `seq`; the other targets are tracked on it (or, when `seq` is
        the frame already applied, kept as they are)."""
        change = TargetChange("add", box, label=label)
        return await self._apply(
            sid, seq, jpeg, owner=owner, change=change, wait=wait_for_pool, dropped=0, t_start=t_start
        )

    async def _apply(self, sid, seq, jpeg, *, owner, change: TargetChange | None, wait, dropped, t_start):
        """One frame (or target change) of `sid`, in its turn. Once its turn has begun, the frame
        runs to its commit in a task of its own, even when the caller goes away (a WebSocket
        closed mid-frame, the stream stopped at shutdown): abandoned half-way, the worker would
        have stepped the live tracker without the pool or the store learning of it, and a
        `checkpoint` session would fall back to its checkpoint. A client that resends the seq
        gets the committed result (a replay)."""
        t_start = t_start if t_start is not None else time.perf_counter()
        await self._wait_turn(sid)
        turn = self._turns[sid] = asyncio.Event()
        work = asyncio.get_running_loop().create_task(
            self._apply_in_turn(
                sid, seq, jpeg, turn, owner=owner, change=change, wait=wait, dropped=dropped, t_start=t_start
            )
        )
        self._frames_running.add(work)
        work.add_done_callback(self._frame_done)
        return await asyncio.shield(work)

    def _frame_done(self, work: asyncio.Task) -> None:
        self._frames_running.discard(work)
        if not work.cancelled():
            work.exception()  # seen: its caller, if still there, got it through the shield

    async def settle(self, timeout_s: float) -> None:
        """Wait (at most `timeout_s`) for the frames still running to commit (before a drain's
        flush: a session busy with a frame is not flushed)."""
        if self._frames_running:
            await asyncio.wait(set(self._frames_running), timeout=timeout_s)

    async def _apply_in_turn(
        self,
        sid,
        seq,
        jpeg,
        turn: asyncio.Event,
        *,
        owner,
        change: TargetChange | None,
        wait,
        dropped,
        t_start,
    ):
        try:
            attempt = functools.partial(
                self._apply_once,
                sid,
                seq,
                jpeg,
                owner=owner,
                change=change,
                wait=wait,
                dropped=dropped,
                t_start=t_start,
            )
            try:
                return await attempt()
            except _LocalRecordStale:  # the session moved on elsewhere: read it, under the lease
                return await attempt(local=False)
        finally:
            del self._turns[sid]
            turn.set()

    async def _wait_turn(self, sid: str) -> None:
        """Wait while another frame of `sid` is in progress on this replica (409 session_busy
        after lease_wait_ms, as for a lease held elsewhere)."""
        deadline = time.monotonic() + self.limits.lease_wait_ms / 1000.0
        while (turn := self._turns.get(sid)) is not None:
            try:
                async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
                    await turn.wait()
            except TimeoutError:
                raise ServiceError(
                    "session_busy", "another request holds this session", session_id=sid, retry_after_s=1
                ) from None

    def _local_record(self, sid: str) -> SessionRecord | None:
        """This replica's last committed record of `sid`, if the pool still holds every target's
        tracker of that version (otherwise the frame needs the store's blobs anyway)."""
        rec = self._local.get(sid)
        if rec is None:
            return None
        held = self.pool.held(sid, rec.ver)
        if not all(t["target_id"] in held for t in rec.meta["targets"]):
            return None
        return rec

    def _keep_local(self, rec: SessionRecord, sid: str) -> None:
        put_recent(self._local, sid, rec, LOCAL_RECORDS)
        # Records of sessions that have expired since (each holds a whole tracker state) go
        # now, not after 4096 newer ones: the least recently committed come first, so the scan
        # stops at the first live one, and each record is dropped once.
        now_ms = time.time() * 1000.0
        while self._local:
            oldest = next(iter(self._local.values()))
            if oldest.expires_at_ms > now_ms:
                break
            self._local.popitem(last=False)

    async def _apply_once(
        self, sid, seq, jpeg, *, owner, change: TargetChange | None, wait, dropped, t_start, local=True
    ):
        if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_SEQ:
            raise ServiceError("bad_request", "seq must be an integer in [0, 2**53 - 1]")
        info = self._check_jpeg(jpeg)
        box: Box = (0.0, 0.0, 0.0, 0.0)  # the change's box (only read when there is a change)
        if change is not None:
            name = "new" if change.kind == "add" else (change.target_id or "t0")
            box = target_box(change.box, info, name)
            check_label(change.label, name)
        known = self._local_record(sid) if local and change is None else None
        if known is not None and seq <= known.seq:
            # A replay or a stale frame is answered from the store's record, not this
            # replica's: the session may have moved on on another replica, or been deleted or
            # expired since (410). Rare, so the extra read costs nothing that matters.
            known = None
        token: str | None
        if known is not None:
            token, rec, lease_ms, io_ms = None, known, 0.0, 0.0
        else:
            token, rec, lease_ms, io_ms = await self._acquire_read(sid)
        committed = False
        try:
            self._check_owner(rec, owner)
            meta = rec.meta
            targets = list(meta["targets"])
            changed: str | None = None  # the id of the target a re-init is about
            if change is not None and change.kind == "reinit":
                wanted = change.target_id or (targets[0]["target_id"] if targets else None)
                changed = next((t["target_id"] for t in targets if t["target_id"] == wanted), None)
                if changed is None:
                    raise ServiceError(
                        "target_not_found",
                        f"no target {wanted} in session {sid}",
                        session_id=sid,
                        target=wanted,
                    )
            same_frame = False
            if seq == rec.seq and rec.last is not None:
                op_at = meta.get("op_at")
                if change is None or op_at == {"seq": seq, "key": change.key(box)}:
                    return rec.last, True  # idempotent replay: the stored result, not tracked twice
                same_frame = True  # add / re-init on the frame already applied: the others stay
            if seq < rec.seq:
                raise ServiceError(
                    "stale_frame",
                    f"seq {seq} <= last applied seq {rec.seq}",
                    session_id=sid,
                    seq=seq,
                    last_seq=rec.seq,
                )
            # A lone target's re-init may change the resolution; otherwise every target is on
            # frames of the session's size.
            resize = changed is not None and len(targets) == 1
            if not resize:
                check_frame_size(info, meta["frame_size"], session_id=sid)
            ckpt = meta.get("checkpoint") if meta.get("durability") == CHECKPOINT else None
            now_ms = int(time.time() * 1000)
            # checkpoint: the full state goes with this commit when one is due, or when the
            # frame changes the targets (a new or re-initialised target has no stored state)
            scheduled = ckpt is not None and self.checkpoints.due(ckpt, rec.processed + 1, now_ms)
            emit = ckpt is None or scheduled or change is not None or resize
            boxes_now = last_boxes(rec.last) if ckpt is not None else {}
            steps, keep = [], []
            for t in targets:
                tid = t["target_id"]
                if tid == changed:
                    params = {"op": "reinit", "box": list(box), "config": meta["config"]}
                    steps.append(TargetStep(tid, params, rec.states[tid]))
                elif same_frame:
                    keep.append(tid)
                elif ckpt is not None:
                    params = self.checkpoints.update_params(ckpt, tid, rec.seq, boxes_now.get(tid), emit=emit)
                    # a blob older than the last frame must not replace the live tracker
                    current = ckpt["seqs"].get(tid) == rec.seq
                    steps.append(TargetStep(tid, params, rec.states[tid], current))
                else:
                    steps.append(TargetStep(tid, {"op": "update"}, rec.states[tid]))
            new_meta: dict = {}  # the meta to store when the change alters it, {} = unchanged
            if change is not None:
                new_meta = {**meta, "op_at": {"seq": seq, "key": change.key(box)}}
                if change.kind == "add":
                    self._too_many(len(targets) + 1)
                    tid = f"t{meta['next_target']}"
                    targets.append({"target_id": tid, "label": change.label, "init_box": list(box)})
                    new_meta["next_target"] = meta["next_target"] + 1
                    steps.append(
                        TargetStep(tid, {"op": "init", "box": list(box), "config": meta["config"]}, None)
                    )
                else:
                    targets = [
                        {**t, "init_box": list(box)} if t["target_id"] == changed else t for t in targets
                    ]
                new_meta["targets"] = targets
                if changed is not None and targets[0]["target_id"] == changed:
                    new_meta["init_box"] = list(box)
            self._local.pop(sid, None)  # superseded by this frame, whatever happens to it
            if steps:
                states, results, frame = await self._compute(
                    jpeg, steps, wait=wait, sid=sid, ver=rec.ver, keep=keep
                )
            else:  # nothing to track (no targets left): the frame is only counted
                states, results = {}, {}
                frame = {"frame_size": meta["frame_size"], "latency_ms": {}}
            if resize:
                new_meta["frame_size"] = frame["frame_size"]
            previous = {e["target_id"]: e for e in (rec.last or {}).get("targets", [])}
            for tid in keep:
                results[tid] = previous[tid]
            result = self._result(
                sid, seq, targets, results, frame, dropped=dropped, lease_ms=lease_ms, t_start=t_start
            )
            live = [t["target_id"] for t in targets]
            if ckpt is not None:
                resumed = [tid for tid, out in results.items() if out.get("resumed")]
                if resumed:
                    result["resumed_from_seq"] = min(ckpt["seqs"].get(tid, rec.seq) for tid in resumed)
                emitted = [tid for tid, blob in states.items() if blob]
                if emitted or scheduled:
                    processed = rec.processed + 1
                    after = self.checkpoints.after(
                        ckpt, emitted, seq, scheduled=scheduled, processed=processed, now_ms=now_ms
                    )
                    new_meta = {**(new_meta or meta), "checkpoint": after}
                    ckpt = after
            t_io = time.perf_counter()
            try:
                new_ver = await self.store.commit(
                    sid,
                    token=token,
                    ver=rec.ver,
                    seq=seq,
                    # b"": the worker kept the live tracker unserialised; the store keeps its blob
                    states={tid: states.get(tid) or None for tid in live},
                    last=result,
                    ttl_ms=self.limits.ttl_ms,
                    meta=new_meta or None,
                    dropped=dropped,
                )
            except ServiceError as err:
                if token is None and err.code == "session_busy":
                    raise _LocalRecordStale() from None
                raise
            committed = True
            self.pool.committed(sid, new_ver)
            if change is None:
                self._keep_local(
                    replace(
                        rec,
                        ver=new_ver,
                        seq=seq,
                        meta=new_meta or meta,
                        states={tid: states.get(tid) or rec.states[tid] for tid in live},
                        last={**result, "latency_ms": dict(result["latency_ms"])},
                        processed=rec.processed + 1,
                        dropped=rec.dropped + dropped,
                        expires_at_ms=int(time.time() * 1000) + self.limits.ttl_ms,
                    ),
                    sid,
                )
            self._note_checkpoint(sid, new_ver, ckpt, live, seq)
            io_ms += (time.perf_counter() - t_io) * 1000.0
            # The stored copy carries the pre-commit timings; the live reply the full ones.
            result["latency_ms"]["state_io"] = round(io_ms, 3)
            result["latency_ms"]["total"] = round((time.perf_counter() - t_start) * 1000.0, 3)
            return result, False
        finally:
            if not committed and token is not None:
                await self._release(sid, token)

    async def _release(self, sid: str, token: str) -> None:
        """Give a lease back on a failure path; if the store is down, it expires on its own."""
        try:
            await self.store.release(sid, token)
        except ServiceError:
            pass

    def _note_checkpoint(self, sid: str, ver: int, ckpt: dict | None, live: list[str], seq: int) -> None:
        """Keep `_dirty` in step with a commit: a `checkpoint` session some of whose targets'
        stored state is older than this frame needs a flush if it goes idle or the replica
        stops."""
        if ckpt is not None and self.checkpoints.stale(ckpt, live, seq):
            self._dirty[sid] = (ver, time.monotonic())
        else:
            self._dirty.pop(sid, None)

    async def flush_checkpoints(self, idle_ms: float = 0.0) -> int:
        """Commit the live trackers of this replica's `checkpoint` sessions that have had no
        commit for `idle_ms` (0: all of them, at drain and shutdown) as their checkpoint. A
        session busy with a frame, or that moved on elsewhere, is left alone. Returns how many
        were flushed."""
        now = time.monotonic()
        flushed = 0
        for sid, (ver, at) in list(self._dirty.items()):
            if (now - at) * 1000.0 < idle_ms:
                continue
            try:
                flushed += await self._flush(sid, ver)
            except ServiceError as err:  # busy or the store is down: the next round tries again
                if err.code in ("session_not_found", "session_expired"):  # gone: nothing to save
                    self._dirty.pop(sid, None)
                    self._local.pop(sid, None)
        return flushed

    async def _flush(self, sid: str, ver: int) -> int:
        if sid in self._turns:
            return 0  # a frame is running here: it commits (and schedules) its own checkpoint
        got = await self.store.acquire_read(sid, self.limits.lease_ms)
        if got is None:
            return 0  # a frame is running: it commits (and schedules) its own checkpoint
        token, rec = got
        committed = False
        self._local.pop(sid, None)
        try:
            ckpt = rec.meta.get("checkpoint")
            if rec.ver != ver or ckpt is None:
                self._dirty.pop(sid, None)
                return 0
            live = [t["target_id"] for t in rec.meta["targets"]]
            stale = self.checkpoints.stale(ckpt, live, rec.seq)
            held = self.pool.held(sid, ver)
            if any(tid not in held for tid in stale):
                self._dirty.pop(sid, None)
                return 0  # the live tracker is gone (worker replaced): nothing newer to save
            blobs = await self.pool.export(sid, {tid: held[tid] for tid in stale})
            if blobs is None:
                self._dirty.pop(sid, None)
                return 0
            after = self.checkpoints.after(ckpt, stale, rec.seq, scheduled=False, processed=0, now_ms=0)
            states = {tid: blobs.get(tid) for tid in live}
            await self._commit_unstepped(sid, token, rec, states, {**rec.meta, "checkpoint": after})
            committed = True
            self._dirty.pop(sid, None)
            return 1
        finally:
            if not committed:
                await self._release(sid, token)

    async def _commit_unstepped(
        self, sid: str, token: str, rec: SessionRecord, states: dict, meta: dict
    ) -> int:
        """Commit, under the lease, a change that tracks no frame (`seq`, the last result and the
        counters stay; `states`: the new blobs, None = keep the stored one) and tell the pool
        the trackers it holds for `rec.ver` are those of the new version. Returns it."""
        new_ver = await self.store.commit(
            sid,
            token=token,
            ver=rec.ver,
            seq=rec.seq,
            states=states,
            last=rec.last or {},
            ttl_ms=self.limits.ttl_ms,
            meta=meta,
            processed=0,
        )
        self.pool.carried(sid, rec.ver, new_ver)
        return new_ver

    async def remove_target(self, sid: str, target_id: str, *, owner: str | None) -> None:
        """Remove one target: its state blob is freed in the same commit; nothing is tracked,
        `seq` and the stored last result stay (a replay of that frame answers as it did)."""
        token, rec, _, _ = await self._acquire_read(sid)
        committed = False
        self._local.pop(sid, None)
        try:
            self._check_owner(rec, owner)
            targets = rec.meta["targets"]
            if not any(t["target_id"] == target_id for t in targets):
                raise ServiceError(
                    "target_not_found",
                    f"no target {target_id} in session {sid}",
                    session_id=sid,
                    target=target_id,
                )
            left = [t for t in targets if t["target_id"] != target_id]
            states = {t["target_id"]: None for t in left}
            meta = {**rec.meta, "targets": left}
            ckpt = meta.get("checkpoint")
            if ckpt is not None:  # checkpoint_seq is the oldest of the live targets' stored states
                meta["checkpoint"] = {
                    **ckpt,
                    "seqs": {k: v for k, v in ckpt["seqs"].items() if k != target_id},
                }
            new_ver = await self._commit_unstepped(sid, token, rec, states, meta)
            committed = True
            if sid in self._dirty:
                self._dirty[sid] = (new_ver, self._dirty[sid][1])
        finally:
            if not committed:
                await self._release(sid, token)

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
        self._dirty.pop(sid, None)
        self._local.pop(sid, None)
