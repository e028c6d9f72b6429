"""WebSocket streaming: /v1/sessions/{id}/stream (existing session) and /v1/stream (in-band init).

Per connection three tasks, joined by small bounded buffers (SERVICE.md §2.4):

    receiver --inbox--> processor --outbox (bounded)--> sender

- realtime (default): the inbox is a one-slot mailbox; a frame arriving while one is being tracked
  replaces the waiting one, which is reported as `dropped`. Memory per connection stays bounded.
- lossless: the inbox holds one frame and the receiver waits for room, so it stops reading the
  socket while busy and TCP backpressure reaches the client.
- The sender gives up on a client that does not read for `ws_send_timeout_s`: close 1008.
- One live connection per session: a new one closes the old one with 4409.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from api.auth import BEARER_SUBPROTOCOL_PREFIX, TRACKER_SUBPROTOCOL
from api.context import AppContext
from api.problems import problem_response
from service.errors import ServiceError
from service.framing import FramingError, decode_message
from service.sessions import MAX_SEQ

log = logging.getLogger(__name__)
router = APIRouter()

CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_POLICY, CLOSE_SERVER_ERROR = 1000, 1001, 1008, 1011
CLOSE_TRY_AGAIN, CLOSE_NOT_FOUND, CLOSE_SUPERSEDED, CLOSE_EXPIRED = 1013, 4404, 4409, 4410

# Problems that end the stream, with their close code; every other problem is per frame.
FATAL_CLOSE_CODES = {
    "session_not_found": CLOSE_NOT_FOUND,
    "session_expired": CLOSE_EXPIRED,
    "forbidden": CLOSE_POLICY,
    "unauthenticated": CLOSE_POLICY,
}


@dataclass
class FrameItem:
    kind: str  # "frame" | "reinit"
    seq: int
    jpeg: bytes
    box: list | None
    received: float  # perf_counter() when the message arrived


class RealtimeInbox:
    """One slot: the newest frame wins; `put` returns the frame it replaced (if any)."""

    def __init__(self):
        self._item: FrameItem | None = None
        self._ready = asyncio.Event()
        self._closed = False

    async def put(self, item: FrameItem) -> FrameItem | None:
        replaced, self._item = self._item, item
        self._ready.set()
        return replaced

    async def get(self) -> FrameItem | None:
        await self._ready.wait()
        item, self._item = self._item, None
        if not self._closed:
            self._ready.clear()
        return item

    def close(self) -> None:
        self._closed = True
        self._ready.set()


class LosslessInbox:
    """One frame deep; `put` waits while it is full, so the receiver stops reading."""

    def __init__(self):
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=1)

    async def put(self, item: FrameItem) -> None:
        await self._queue.put(item)

    async def get(self) -> FrameItem | None:
        return await self._queue.get()

    def close(self) -> None:
        with contextlib.suppress(asyncio.QueueFull):
            self._queue.put_nowait(None)


def _json(msg: dict) -> str:
    return orjson.dumps(msg).decode()


def error_message(code: str, detail: str, seq: int | None = None) -> dict:
    """The `{"type": "error"}` message of docs/api.md (`seq`: the frame it is about, if any)."""
    return {"type": "error", "code": code, "detail": detail, "seq": seq}


def service_error_message(err: ServiceError, seq: int | None = None) -> dict:
    """The error message for a ServiceError: with `retry_after_s` (whole seconds, as REST's
    Retry-After) when the error says when to try again (503, 429, 409 session_busy)."""
    msg = error_message(err.code, err.detail, seq)
    if err.retry_after_header is not None:
        msg["retry_after_s"] = err.retry_after_header
    return msg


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
        await self.outbox.put(_json(msg))

    def emit_if_room(self, msg: dict) -> None:
        with contextlib.suppress(asyncio.QueueFull):
            self.outbox.put_nowait(_json(msg))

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
            elif message.get("text") is not None:
                try:
                    msg = orjson.loads(message["text"])
                except orjson.JSONDecodeError:
                    msg = None
                if isinstance(msg, dict) and msg.get("type") == "close":
                    return "close"
                await self.emit(
                    error_message(
                        "bad_request",
                        'text messages: only {"type": "close"}; frames are '
                        "binary [u32 len][JSON header][JPEG]",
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
        if kind not in ("frame", "reinit"):
            await self.emit(
                error_message("bad_request", f"header type must be frame or reinit, got {kind!r:.80}", echo)
            )
            return None
        if not isinstance(seq, int) or not valid_seq:
            await self.emit(error_message("bad_request", "header needs an integer seq in [0, 2**53 - 1]"))
            return None
        return FrameItem(kind, seq, jpeg, header.get("box"), received)

    async def processor(self) -> tuple[int, str] | None:
        """Track frames in order; returns (close code, reason) on a fatal problem, None when the
        inbox was closed and drained."""
        manager, m = self.ctx.manager, self.ctx.metrics
        lossless = self.mode == "lossless"
        while True:
            item = await self.inbox.get()
            if item is None:
                return None
            dropped, self.dropped_pending = self.dropped_pending, 0
            try:
                if item.kind == "frame":
                    result, replayed = await manager.push_frame(
                        self.sid,
                        item.seq,
                        item.jpeg,
                        owner=self.owner,
                        wait_for_pool=lossless,
                        dropped=dropped,
                        t_start=item.received,
                    )
                else:
                    result, replayed = await manager.reinit(
                        self.sid,
                        item.seq,
                        item.jpeg,
                        item.box,
                        owner=self.owner,
                        wait_for_pool=lossless,
                        t_start=item.received,
                    )
                    self.dropped_pending += dropped
            except ServiceError as err:
                self.dropped_pending += dropped
                m.errors.labels(err.code).inc()
                if err.code in FATAL_CLOSE_CODES:
                    await self.emit(error_message(err.code, err.detail, item.seq))
                    return FATAL_CLOSE_CODES[err.code], err.code
                if not lossless and err.code in ("overloaded", "session_busy"):
                    self.dropped_pending += 1
                    m.frames_dropped.labels(err.code).inc()
                    self.emit_if_room({"type": "dropped", "seq": item.seq, "reason": err.code})
                    continue
                await self.emit(service_error_message(err, item.seq))
                continue
            if not replayed:
                m.observe_result(result, "ws")
            await self.emit({"type": "result", **result})

    async def sender(self) -> None:
        timeout = self.ctx.settings.ws_send_timeout_s
        while True:
            text = await self.outbox.get()
            await asyncio.wait_for(self.ws.send_text(text), timeout)
            self.outbox.task_done()

    async def _drain_outbox(self, timeout_s: float) -> None:
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self.outbox.join(), timeout_s)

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
            for task in tasks.values():
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        if close is not None:
            await safe_close(self.ws, *close)

    @staticmethod
    async def _wait_processor(task) -> tuple[int, str] | None:
        try:
            return await task
        except Exception:
            log.exception("stream processor failed")
            return CLOSE_SERVER_ERROR, "internal error"


async def safe_close(ws: WebSocket, code: int, reason: str = "") -> None:
    try:
        await asyncio.wait_for(ws.close(code=code, reason=reason[:120]), 2.0)
    except TimeoutError:
        _abort_transport(ws)  # not even the close frame goes out: the client stopped reading
    except Exception:
        pass


SERVER_SEND_KEY = "astabscf.server_send"


class KeepServerSend:
    """ASGI middleware: remember, for WebSocket scopes, the server's own `send` callable (the
    app's is wrapped by Starlette), so that `_abort_transport` can reach the connection."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket":
            scope[SERVER_SEND_KEY] = send
        await self.app(scope, receive, send)


def _abort_transport(ws: WebSocket) -> None:
    """Drop the TCP connection of a client that stopped reading. ASGI has no message for this,
    and uvicorn only closes transports gracefully, which waits for the unsent bytes forever and
    keeps the socket and its kernel buffers. uvicorn's `send` is a method of its protocol
    object, which holds the transport; under any other server this does nothing."""
    protocol = getattr(ws.scope.get(SERVER_SEND_KEY), "__self__", None)
    transport = getattr(protocol, "transport", None)
    if transport is not None and hasattr(transport, "abort"):
        transport.abort()


def _ctx(ws: WebSocket) -> AppContext:
    return ws.app.state.ctx


AUTH_MESSAGE_TIMEOUT_S = 2.0


def _wants_auth_message(ws: WebSocket, ctx: AppContext) -> bool:
    """A browser that speaks tracker.v1 but sent no key (no header, no bearer.<key>
    subprotocol) authenticates with its first message instead (SERVICE.md §2.4)."""
    offered = ws.scope.get("subprotocols", [])
    return (
        ctx.auth.enabled
        and TRACKER_SUBPROTOCOL in offered
        and not any(p.startswith(BEARER_SUBPROTOCOL_PREFIX) for p in offered)
        and not ws.headers.get("authorization")
        and not ws.headers.get("x-api-key")
    )


async def _authenticate_by_message(ws: WebSocket, ctx: AppContext) -> tuple[bool, str | None]:
    """Accept, then require {"type": "auth", "token": "<key>"} within 2 s; else close 1008."""
    await _accept(ws)
    token = None
    try:
        message = await asyncio.wait_for(ws.receive(), AUTH_MESSAGE_TIMEOUT_S)
        msg = orjson.loads(message["text"]) if message.get("text") is not None else None
        if isinstance(msg, dict) and msg.get("type") == "auth" and isinstance(msg.get("token"), str):
            token = msg["token"]
    except (TimeoutError, orjson.JSONDecodeError, WebSocketDisconnect):
        pass
    try:
        if token is None:
            raise ServiceError(
                "unauthenticated", 'first message must be {"type": "auth", "token": "<key>"} within 2 s'
            )
        return True, ctx.auth.authenticate({"authorization": f"Bearer {token}"})
    except ServiceError as err:
        ctx.metrics.errors.labels(err.code).inc()
        with contextlib.suppress(Exception):
            await ws.send_text(_json(error_message(err.code, err.detail)))
        await safe_close(ws, CLOSE_POLICY, err.code)
        return False, None


async def _authenticate(ws: WebSocket, ctx: AppContext) -> tuple[bool, str | None]:
    """(ok, owner). Refuses before accept: an HTTP 401 problem where the server supports it."""
    if _wants_auth_message(ws, ctx):
        return await _authenticate_by_message(ws, ctx)
    try:
        return True, ctx.auth.authenticate(ws.headers, ws.scope.get("subprotocols", []))
    except ServiceError as err:
        ctx.metrics.errors.labels(err.code).inc()
        try:
            await ws.send_denial_response(problem_response(err, ws.url.path))
        except RuntimeError:
            await safe_close(ws, CLOSE_POLICY, err.code)
        return False, None


async def _accept(ws: WebSocket) -> None:
    if ws.application_state is WebSocketState.CONNECTED:
        return  # already accepted for first-message authentication
    offered = ws.scope.get("subprotocols", [])
    await ws.accept(subprotocol=TRACKER_SUBPROTOCOL if TRACKER_SUBPROTOCOL in offered else None)


def _hello(ctx: AppContext, sid: str, mode: str, last_seq: int, frame_size: dict) -> dict:
    return {
        "type": "hello",
        "session_id": sid,
        "mode": mode,
        "last_seq": last_seq,
        "frame_size": frame_size,
        "max_message_bytes": ctx.settings.ws_max_message_bytes,
        "ping_interval_s": ctx.settings.ws_ping_interval_s,
    }


def _mode(ws: WebSocket) -> str | None:
    mode = ws.query_params.get("mode", "realtime")
    return mode if mode in ("realtime", "lossless") else None


async def _serve(ctx: AppContext, conn: StreamConnection) -> None:
    """Register as the session's one live connection (superseding an older one) and run."""
    old = ctx.streams.get(conn.sid)
    ctx.streams[conn.sid] = conn
    if old is not None:
        await old.stop(CLOSE_SUPERSEDED, "superseded by a newer connection")
    ctx.metrics.ws_connections.set(len(ctx.streams))
    try:
        await conn.run()
    finally:
        if ctx.streams.get(conn.sid) is conn:
            del ctx.streams[conn.sid]
        ctx.metrics.ws_connections.set(len(ctx.streams))


async def _open(ws: WebSocket) -> tuple[AppContext, str | None, str] | None:
    """Authenticate, accept and read `mode` for either stream endpoint: (ctx, owner, mode), or
    None when the connection was refused or closed (bad mode: error message, then 1008)."""
    ctx = _ctx(ws)
    ok, owner = await _authenticate(ws, ctx)
    if not ok:
        return None
    await _accept(ws)
    mode = _mode(ws)
    if mode is None:
        await ws.send_text(_json(error_message("bad_request", "mode must be realtime or lossless")))
        await safe_close(ws, CLOSE_POLICY, "bad mode")
        return None
    return ctx, owner, mode


@router.websocket("/v1/sessions/{session_id}/stream")
async def session_stream(ws: WebSocket, session_id: str):
    opened = await _open(ws)
    if opened is None:
        return
    ctx, owner, mode = opened
    try:
        rec = await ctx.manager.record(session_id, owner=owner)
    except ServiceError as err:
        await ws.send_text(_json(service_error_message(err)))
        return await safe_close(ws, FATAL_CLOSE_CODES.get(err.code, CLOSE_TRY_AGAIN), err.code)
    conn = StreamConnection(ctx, ws, session_id, mode, owner)
    await conn.emit(_hello(ctx, session_id, mode, rec.seq, rec.meta["frame_size"]))
    await _serve(ctx, conn)


@router.websocket("/v1/stream")
async def inband_stream(ws: WebSocket):
    """The first client message must be a binary `init` (header + JPEG); it creates the session."""
    opened = await _open(ws)
    if opened is None:
        return
    ctx, owner, mode = opened
    try:
        message = await asyncio.wait_for(ws.receive(), ctx.settings.ws_init_timeout_s)
    except TimeoutError:
        return await safe_close(ws, CLOSE_POLICY, "no init message")
    except WebSocketDisconnect:
        return
    if message["type"] == "websocket.disconnect":
        return
    try:
        if message.get("bytes") is None:
            raise ServiceError("bad_request", "first message must be a binary init message")
        try:
            header, jpeg = decode_message(message["bytes"])
        except FramingError as exc:
            raise ServiceError("bad_request", str(exc)) from None
        if header.get("type") != "init":
            raise ServiceError("bad_request", "first message must have header type init")
        ctx.metrics.frames_received.labels("ws").inc()
        rec, result = await ctx.manager.create(jpeg, header.get("box"), header.get("config"), owner=owner)
    except ServiceError as err:
        ctx.metrics.errors.labels(err.code).inc()
        await ws.send_text(_json(service_error_message(err, 0)))
        retry_later = err.status in (429, 503)
        return await safe_close(ws, CLOSE_TRY_AGAIN if retry_later else CLOSE_POLICY, err.code)
    ctx.metrics.sessions_created.inc()
    ctx.metrics.observe_result(result, "ws")
    conn = StreamConnection(ctx, ws, rec.session_id, mode, owner)
    await conn.emit(_hello(ctx, rec.session_id, mode, rec.seq, rec.meta["frame_size"]))
    await conn.emit({"type": "result", **result})
    await _serve(ctx, conn)
