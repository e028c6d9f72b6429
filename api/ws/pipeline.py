"""One stream connection: three tasks joined by small bounded buffers.

    receiver --inbox--> processor --outbox (bounded)--> sender

- realtime (default): the inbox is a one-slot mailbox; a frame arriving while one is being tracked
  replaces the waiting one, which is reported as `dropped`. Target changes are never dropped:
  up to MAX_QUEUED_CHANGES wait in order, and a client that sends more waits for room like a
  lossless one. Memory per connection stays bounded.
- lossless: the inbox holds one frame and the receiver waits for room, so it stops reading the
  socket while busy and TCP backpressure reaches the client.
- The sender gives up on a client that does not read for `ws_send_timeout_s`: close 1008.
- One live connection per session: a new one closes the old one with 4409 (`api.ws.routes`).

The connection ends when the client closes or disconnects, on a problem that ends the stream
(`FATAL_CLOSE_CODES`), when the sender times out, or when `stop()` is called from outside
(superseded, session deleted, server shutting down).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import Any

import orjson
from fastapi import WebSocket

from api.context import AppContext
from api.ws.messages import (
    CLOSE_EXPIRED,
    CLOSE_NORMAL,
    CLOSE_POLICY,
    CLOSE_SERVER_ERROR,
    FATAL_CLOSE_CODES,
    error_message,
    service_error_message,
    to_text,
)
from api.ws.transport import safe_close
from service.errors import ServiceError
from service.framing import FramingError, decode_message
from service.sessions import MAX_SEQ

log = logging.getLogger(__name__)

TASK_STOP_TIMEOUT_S = 5.0  # how long a stream's cancelled tasks get to end
_ABANDONED: set[asyncio.Task] = set()  # tasks that did not end by then, kept referenced


@dataclass
class FrameItem:
    kind: str  # "frame" | "reinit" | "add_target" | "remove_target"
    seq: int
    jpeg: bytes
    box: list | None
    received: float  # perf_counter() when the message arrived
    target_id: str | None = None  # reinit (None = the first target), remove_target
    label: str | None = None  # add_target


# Messages that change the session's targets: never superseded by a newer frame in realtime mode
# (a dropped frame only costs a box; a dropped add or remove would change what the client tracks).
TARGET_KINDS = ("add_target", "remove_target", "reinit")
# Target changes a realtime inbox holds (each with its JPEG); beyond that the receiver stops
# reading the socket until the processor takes one, so a flood of them cannot grow memory.
MAX_QUEUED_CHANGES = 8


class RealtimeInbox:
    """One slot for frames: the newest frame wins; `put` returns the frame it replaced (if any).
    Target changes queue in order ahead of it instead (each one matters), at most
    MAX_QUEUED_CHANGES of them: `put` waits for room beyond that."""

    def __init__(self) -> None:
        self._item: FrameItem | None = None
        self._changes: list[FrameItem] = []
        self._ready = asyncio.Event()
        self._room = asyncio.Event()  # the change queue has room (or the inbox is closed)
        self._room.set()
        self._closed = False

    async def put(self, item: FrameItem) -> FrameItem | None:
        if item.kind in TARGET_KINDS:
            while len(self._changes) >= MAX_QUEUED_CHANGES and not self._closed:
                self._room.clear()
                await self._room.wait()
            if self._closed:
                return None  # the stream is ending: nothing will take it
            # A change of an older frame than the waiting one goes first; a frame waiting from
            # before the change is superseded by it (it has the newer seq or none).
            self._changes.append(item)
            self._ready.set()
            replaced = self._item if self._item is not None and self._item.seq <= item.seq else None
            if replaced is not None:
                self._item = None
            return replaced
        replaced, self._item = self._item, item
        self._ready.set()
        return replaced

    async def get(self) -> FrameItem | None:
        await self._ready.wait()
        if self._changes:
            item: FrameItem | None = self._changes.pop(0)
            self._room.set()
        else:
            item, self._item = self._item, None
        if not self._closed and not self._changes and self._item is None:
            self._ready.clear()
        return item

    def close(self, *, discard: bool = False) -> None:
        """No more frames: `get` hands out what is waiting (nothing with `discard`), then None."""
        self._closed = True
        if discard:
            self._item, self._changes = None, []
        self._ready.set()
        self._room.set()


class LosslessInbox:
    """One frame deep; `put` waits while it is full, so the receiver stops reading. After
    `close`, `get` hands out the frame still waiting, if any, and then None (an end marker in a
    full one-slot queue would have had nowhere to go)."""

    def __init__(self) -> None:
        self._item: FrameItem | None = None
        self._closed = False
        self._ready = asyncio.Event()  # a frame is waiting, or the inbox is closed
        self._room = asyncio.Event()  # the slot is free
        self._room.set()

    async def put(self, item: FrameItem) -> None:
        while self._item is not None:
            self._room.clear()
            await self._room.wait()
        self._item = item
        self._ready.set()

    async def get(self) -> FrameItem | None:
        while self._item is None:
            if self._closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        item, self._item = self._item, None
        self._room.set()
        return item

    def close(self, *, discard: bool = False) -> None:
        """No more frames: `get` hands out the waiting one (not with `discard`), then None."""
        self._closed = True
        if discard:
            self._item = None
            self._room.set()
        self._ready.set()


class StreamConnection:
    def __init__(self, ctx: AppContext, ws: WebSocket, sid: str, mode: str, owner: str | None):
        self.ctx, self.ws, self.sid, self.mode, self.owner = ctx, ws, sid, mode, owner
        self.inbox = RealtimeInbox() if mode == "realtime" else LosslessInbox()
        self.outbox: asyncio.Queue = asyncio.Queue(maxsize=ctx.settings.ws_outbound_queue)
        self.dropped_pending = 0
        self._stop = asyncio.Event()
        self._stop_code = CLOSE_NORMAL
        self._stop_reason = ""

    # ---------------------------------------------------------------- control from outside

    async def stop(self, code: int, reason: str) -> None:
        """End this stream (superseded, session deleted, shutdown)."""
        self._stop_code, self._stop_reason = code, reason
        self._stop.set()

    async def close_for_gone(self, why: str) -> None:
        await self.stop(CLOSE_EXPIRED, f"session {why}")

    # ---------------------------------------------------------------- messages out

    async def emit(self, msg: dict) -> None:
        await self.outbox.put(to_text(msg))

    def emit_if_room(self, msg: dict) -> None:
        with contextlib.suppress(asyncio.QueueFull):
            self.outbox.put_nowait(to_text(msg))

    # ---------------------------------------------------------------- tasks

    async def receiver(self) -> str:
        m = self.ctx.metrics
        while True:
            message = await self.ws.receive()
            if message["type"] == "websocket.disconnect":
                return "disconnect"
            if message.get("bytes") is not None:
                item = await self._parse_binary(message["bytes"])
                if item is None:
                    continue
                m.frames_received.labels("ws").inc()
                replaced = await self.inbox.put(item)
                if replaced is not None:
                    self.dropped_pending += 1
                    m.frames_dropped.labels("superseded").inc()
                    self.emit_if_room({"type": "dropped", "seq": replaced.seq, "reason": "superseded"})
                # `receive()` hands out buffered messages without yielding: a burst would reach
                # the inbox before the processor took its first frame (an idle stream dropping
                # it) and before the sender sent any notice (the outbox filling up)
                await asyncio.sleep(0)
            elif message.get("text") is not None:
                try:
                    msg = orjson.loads(message["text"])
                except orjson.JSONDecodeError:
                    msg = None
                if isinstance(msg, dict) and msg.get("type") == "close":
                    return "close"
                if isinstance(msg, dict) and msg.get("type") == "remove_target":
                    removal = self._remove_item(msg, time.perf_counter())
                    if removal is not None:
                        await self.inbox.put(removal)
                    continue
                await self.emit(
                    error_message(
                        "bad_request",
                        'text messages: {"type": "close"} or {"type": "remove_target", ...}; frames '
                        "are binary [u32 len][JSON header][JPEG]",
                    )
                )

    async def _parse_binary(self, data: bytes) -> FrameItem | None:
        received = time.perf_counter()
        try:
            header, jpeg = decode_message(data)
        except FramingError as exc:
            await self.emit(error_message("bad_request", str(exc)))
            return None
        kind, seq = header.get("type"), header.get("seq")
        valid_seq = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_SEQ
        echo = seq if valid_seq else None  # never echo arbitrary client JSON back
        if kind == "remove_target":
            return self._remove_item(header, received)
        if kind not in ("frame", "reinit", "add_target"):
            await self.emit(
                error_message(
                    "bad_request",
                    f"header type must be frame, reinit, add_target or remove_target, got {kind!r:.80}",
                    echo,
                )
            )
            return None
        if not isinstance(seq, int) or not valid_seq:
            await self.emit(error_message("bad_request", "header needs an integer seq in [0, 2**53 - 1]"))
            return None
        target_id, label = header.get("target_id"), header.get("label")
        return FrameItem(
            kind,
            seq,
            jpeg,
            header.get("box"),
            received,
            target_id=target_id if isinstance(target_id, str) else None,
            label=label if isinstance(label, str) else None,
        )

    def _remove_item(self, header: dict, received: float) -> FrameItem | None:
        """A `remove_target` message (binary without a JPEG, or text): it has no frame, and
        takes effect after the frames already received."""
        target_id = header.get("target_id")
        if not isinstance(target_id, str):
            self.emit_if_room(error_message("bad_request", "remove_target needs a string target_id"))
            return None
        return FrameItem("remove_target", -1, b"", None, received, target_id=target_id)

    async def processor(self) -> tuple[int, str] | None:
        """Track frames in order; returns (close code, reason) on a fatal problem, None when the
        inbox was closed and drained."""
        manager, m = self.ctx.manager, self.ctx.metrics
        lossless = self.mode == "lossless"
        while True:
            item = await self.inbox.get()
            if item is None:
                return None
            if item.kind == "remove_target":
                await self._remove(item)
                continue
            dropped, self.dropped_pending = self.dropped_pending, 0
            try:
                if item.kind == "add_target":
                    result, replayed = await manager.add_target(
                        self.sid,
                        item.seq,
                        item.jpeg,
                        item.box,
                        owner=self.owner,
                        label=item.label,
                        wait_for_pool=True,  # a change is never dropped for a busy pool
                        t_start=item.received,
                    )
                    self.dropped_pending += dropped
                elif item.kind == "frame":
                    self.ctx.rates.take(self.owner)
                    result, replayed = await manager.push_frame(
                        self.sid,
                        item.seq,
                        item.jpeg,
                        owner=self.owner,
                        wait_for_pool=lossless,
                        dropped=dropped,
                        t_start=item.received,
                    )
                    if replayed:  # nothing was committed: the next frame still has to count them
                        self.dropped_pending += dropped
                else:
                    result, replayed = await manager.reinit(
                        self.sid,
                        item.seq,
                        item.jpeg,
                        item.box,
                        owner=self.owner,
                        target_id=item.target_id,
                        wait_for_pool=True,  # a change is never dropped for a busy pool
                        t_start=item.received,
                    )
                    self.dropped_pending += dropped
            except ServiceError as err:
                self.dropped_pending += dropped
                m.errors.labels(err.code).inc()
                if err.code in FATAL_CLOSE_CODES:
                    await self.emit(error_message(err.code, err.detail, item.seq))
                    return FATAL_CLOSE_CODES[err.code], err.code
                if (
                    not lossless
                    and item.kind == "frame"
                    and err.code in ("overloaded", "session_busy", "rate_limited")
                ):
                    self.dropped_pending += 1
                    m.frames_dropped.labels(err.code).inc()
                    self.emit_if_room({"type": "dropped", "seq": item.seq, "reason": err.code})
                    continue
                await self.emit(service_error_message(err, item.seq))
                continue
            if not replayed:
                m.observe_result(result, "ws")
            await self.emit({"type": "result", **result})

    async def _remove(self, item: FrameItem) -> None:
        """remove_target: answered with `{"type": "target_removed", "target_id"}`, or an error."""
        try:
            await self.ctx.manager.remove_target(self.sid, item.target_id or "", owner=self.owner)
        except ServiceError as err:
            self.ctx.metrics.errors.labels(err.code).inc()
            await self.emit(service_error_message(err))
            return
        await self.emit({"type": "target_removed", "target_id": item.target_id})

    async def sender(self) -> None:
        timeout = self.ctx.settings.ws_send_timeout_s
        while True:
            text = await self.outbox.get()
            async with asyncio.timeout(timeout):
                await self.ws.send_text(text)
            self.outbox.task_done()

    async def _drain_outbox(self, timeout_s: float) -> None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self.outbox.join()

    async def run(self) -> None:
        tasks: dict[str, asyncio.Task[Any]] = {
            "receiver": asyncio.create_task(self.receiver()),
            "processor": asyncio.create_task(self.processor()),
            "sender": asyncio.create_task(self.sender()),
            "stop": asyncio.create_task(self._stop.wait()),
        }
        close: tuple[int, str] | None = None
        try:
            done, _ = await asyncio.wait(tasks.values(), return_when=asyncio.FIRST_COMPLETED)
            if tasks["stop"] in done:
                close = (self._stop_code, self._stop_reason)
            elif tasks["sender"] in done:
                exc = tasks["sender"].exception()
                if isinstance(exc, asyncio.TimeoutError):
                    self.ctx.metrics.errors.labels("ws_send_timeout").inc()
                    close = (CLOSE_POLICY, "client is not reading its results")
            elif tasks["receiver"] in done:
                outcome = tasks["receiver"].exception() or tasks["receiver"].result()
                if outcome == "close":
                    self.inbox.close()
                    fatal = await self._wait_processor(tasks["processor"])
                    await self._drain_outbox(self.ctx.settings.ws_send_timeout_s)
                    close = fatal or (CLOSE_NORMAL, "bye")
                # a disconnect (or a receive error) needs no close frame
            elif tasks["processor"] in done:
                exc = tasks["processor"].exception()
                if exc is not None:
                    log.error("stream processor failed", exc_info=exc)
                    close = (CLOSE_SERVER_ERROR, "internal error")
                else:
                    await self._drain_outbox(2.0)
                    close = tasks["processor"].result() or (CLOSE_NORMAL, "bye")
        finally:
            for task in tasks.values():
                task.cancel()
            # A task that lost its cancellation would wait on the inbox forever and keep the
            # stream registered (it happened through Python 3.11's asyncio.wait_for, which the
            # code no longer uses): a closed, emptied inbox ends it at its next `get`, and a
            # task that still does not end is left behind, loudly, rather than wedging the stream.
            self.inbox.close(discard=True)
            _, stuck = await asyncio.wait(tasks.values(), timeout=TASK_STOP_TIMEOUT_S)
            for name, task in tasks.items():
                if task in stuck:
                    log.error("stream %s: its %s task ignored its cancellation; left behind", self.sid, name)
                    _ABANDONED.add(task)  # a task only the loop references can be collected mid-run
                    task.add_done_callback(_ABANDONED.discard)
                elif not task.cancelled():
                    task.exception()  # seen: the outcome that mattered was read above
        if close is not None:
            await safe_close(self.ws, *close)

    @staticmethod
    async def _wait_processor(task) -> tuple[int, str] | None:
        try:
            return await task
        except Exception:
            log.exception("stream processor failed")
            return CLOSE_SERVER_ERROR, "internal error"
