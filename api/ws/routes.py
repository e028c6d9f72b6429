"""The two stream endpoints. Both open the same way (authenticate, accept, read `mode`), say
`hello`, register as the session's one live connection and run its pipeline."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from api.context import AppContext
from api.ws.auth import accept, authenticate
from api.ws.messages import (
    CLOSE_POLICY,
    CLOSE_SUPERSEDED,
    CLOSE_TRY_AGAIN,
    FATAL_CLOSE_CODES,
    error_message,
    hello_message,
    init_refusal_close_code,
    service_error_message,
    to_text,
)
from api.ws.pipeline import StreamConnection
from api.ws.transport import safe_close
from service.errors import ServiceError
from service.framing import FramingError, decode_message

router = APIRouter()

MODES = ("realtime", "lossless")


@router.websocket("/v1/sessions/{session_id}/stream")
async def session_stream(ws: WebSocket, session_id: str):
    opened = await _open(ws)
    if opened is None:
        return
    ctx, owner, mode = opened
    try:
        rec = await ctx.manager.record(session_id, owner=owner)
    except ServiceError as err:
        await ws.send_text(to_text(service_error_message(err)))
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
        async with asyncio.timeout(ctx.settings.ws_init_timeout_s):
            message = await ws.receive()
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
        boxes, labels = header.get("boxes"), header.get("labels")
        if boxes is not None and not isinstance(boxes, list):
            raise ServiceError("bad_request", "boxes must be a list of [x, y, w, h]")
        if labels is not None and not isinstance(labels, list):
            raise ServiceError("bad_request", "labels must be a list of strings")
        rec, result = await ctx.manager.create(
            jpeg,
            header.get("box"),
            header.get("config"),
            owner=owner,
            boxes=boxes,
            labels=labels,
            durability=header.get("durability"),
            stream=True,
        )
    except ServiceError as err:
        ctx.metrics.errors.labels(err.code).inc()
        await ws.send_text(to_text(service_error_message(err, 0)))
        return await safe_close(ws, init_refusal_close_code(err), err.code)
    ctx.metrics.sessions_created.inc()
    ctx.metrics.observe_result(result, "ws")
    conn = StreamConnection(ctx, ws, rec.session_id, mode, owner)
    await conn.emit(_hello(ctx, rec.session_id, mode, rec.seq, rec.meta["frame_size"]))
    await conn.emit({"type": "result", **result})
    await _serve(ctx, conn)


async def _open(ws: WebSocket) -> tuple[AppContext, str | None, str] | None:
    """Authenticate, accept and read `mode` for either stream endpoint: (ctx, owner, mode), or
    None when the connection was refused or closed (bad mode: error message, then 1008)."""
    ctx: AppContext = ws.app.state.ctx
    ok, owner = await authenticate(ws, ctx)
    if not ok:
        return None
    await accept(ws)
    mode = ws.query_params.get("mode", "realtime")
    if mode not in MODES:
        await ws.send_text(to_text(error_message("bad_request", "mode must be realtime or lossless")))
        await safe_close(ws, CLOSE_POLICY, "bad mode")
        return None
    return ctx, owner, mode


def _hello(ctx: AppContext, sid: str, mode: str, last_seq: int, frame_size: dict) -> dict:
    s = ctx.settings
    return hello_message(
        sid,
        mode,
        last_seq,
        frame_size,
        max_message_bytes=s.ws_max_message_bytes,
        ping_interval_s=s.ws_ping_interval_s,
    )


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
