"""Closing a WebSocket, even when its client has stopped reading.

`safe_close` sends the close frame, with a 2 s limit. A client that has stopped reading (a
stalled browser tab, a dead peer whose TCP window is full) never takes that frame, and then the
connection has to be dropped instead. ASGI has no message for "drop the connection", and uvicorn
only closes transports gracefully, which waits forever for the unsent bytes and keeps the socket
and its kernel buffers.

The workaround reaches into uvicorn, so it lives here and nowhere else: `KeepServerSend`
(middleware) saves the server's own `send` callable in the scope before Starlette wraps it; in
uvicorn that callable is a method of its protocol object, which holds the asyncio transport, and
`abort_transport` calls `transport.abort()` on it. Under any other server the attributes are not
there and `abort_transport` does nothing (the connection then lingers until the server's own
timeouts end it). tests/test_reliability_ws.py checks that the socket really goes away.
"""

from __future__ import annotations

import asyncio

from fastapi import WebSocket

CLOSE_FRAME_TIMEOUT_S = 2.0
SERVER_SEND_KEY = "astabscf.server_send"


class KeepServerSend:
    """ASGI middleware: remember, for WebSocket scopes, the server's own `send` callable (the
    app's is wrapped by Starlette), so that `abort_transport` can reach the connection."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket":
            scope[SERVER_SEND_KEY] = send
        await self.app(scope, receive, send)


def abort_transport(ws: WebSocket) -> None:
    """Drop the TCP connection at once (uvicorn only; elsewhere a no-op, see the module doc)."""
    protocol = getattr(ws.scope.get(SERVER_SEND_KEY), "__self__", None)
    transport = getattr(protocol, "transport", None)
    if transport is not None and hasattr(transport, "abort"):
        transport.abort()


async def safe_close(ws: WebSocket, code: int, reason: str = "") -> None:
    """Close with `code`; if not even the close frame goes out in time, drop the connection."""
    try:
        async with asyncio.timeout(CLOSE_FRAME_TIMEOUT_S):
            await ws.close(code=code, reason=reason[:120])
    except TimeoutError:
        abort_transport(ws)  # not even the close frame goes out: the client stopped reading
    except Exception:
        pass
