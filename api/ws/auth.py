"""The three ways a WebSocket client authenticates; the key itself is checked by `api.auth`.

1. A header, as for REST: `Authorization: Bearer <key>` or `X-API-Key: <key>`.
2. The subprotocol `bearer.<key>` offered next to `tracker.v1`, for browsers, which cannot set
   headers on a WebSocket. The server answers with `tracker.v1` only, never echoing the key.
3. A first message `{"type": "auth", "token": "<key>"}` within 2 s, for a browser that offers
   only `tracker.v1` (it keeps the key out of the handshake altogether).

A client refused by 1. or 2. gets an HTTP 401 problem before the handshake (where the server
supports denial responses); one refused by 3. has been accepted already, so it gets an `error`
message and close 1008.
"""

from __future__ import annotations

import asyncio
import contextlib

import orjson
from fastapi import WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from api.auth import BEARER_SUBPROTOCOL_PREFIX, TRACKER_SUBPROTOCOL
from api.context import AppContext
from api.problems import problem_response
from api.ws.messages import CLOSE_POLICY, error_message, to_text
from api.ws.transport import safe_close
from service.errors import ServiceError

AUTH_MESSAGE_TIMEOUT_S = 2.0


async def authenticate(ws: WebSocket, ctx: AppContext) -> tuple[bool, str | None]:
    """(ok, owner fingerprint) by whichever of the three ways the client chose; on refusal the
    client has been answered and the connection is closed."""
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


async def accept(ws: WebSocket) -> None:
    """Accept (selecting `tracker.v1` when offered), unless the auth message needed it already."""
    if ws.application_state is WebSocketState.CONNECTED:
        return  # already accepted for first-message authentication
    offered = ws.scope.get("subprotocols", [])
    await ws.accept(subprotocol=TRACKER_SUBPROTOCOL if TRACKER_SUBPROTOCOL in offered else None)


def _wants_auth_message(ws: WebSocket, ctx: AppContext) -> bool:
    """A browser that speaks tracker.v1 but sent no key (no header, no bearer.<key>
    subprotocol) authenticates with its first message instead."""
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
    await accept(ws)
    token = None
    try:
        async with asyncio.timeout(AUTH_MESSAGE_TIMEOUT_S):
            message = await ws.receive()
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
            await ws.send_text(to_text(error_message(err.code, err.detail)))
        await safe_close(ws, CLOSE_POLICY, err.code)
        return False, None
