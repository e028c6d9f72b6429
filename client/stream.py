"""WebSocket streaming of frames into a session (docs/api.md, "WebSocket").

`AsyncTrackerStream` opens either `/v1/stream` (the session is created in-band by an `init`
message) or `/v1/sessions/{id}/stream` (an existing session). Frames go out as binary messages
`[u32 BE header length][JSON header][JPEG]`; results, drops and per-frame errors come back as
text JSON. `TrackerStream` is the blocking twin: it drives the same code on a private event loop.

A session may hold several targets: `start(image, boxes=[...], labels=[...])`, then
`send_add_target` (a new target on the next frame) and `send_remove_target`; every result lists
its `targets`, and `receive` reports a removal the server applied as `TargetRemoved`.

If the server closes the stream because the session is gone (4404 / 4410, or an error message
with `session_not_found` / `session_expired`), `track` opens a new stream with an `init` from the
current frame and the last box of every live target (with its label), and marks that result
`recreated=True`. The new session numbers its targets afresh (t0, t1, … in the same order).

`start` and `track` retry what the server refused for now (an `init` or a lossless frame answered
`overloaded` / `too_many_sessions`, a stream that could not be opened) as the REST clients do
(client.retry): the same `seq` is sent again, so nothing is tracked twice. A stream that broke is
not retried: it raises, and the caller opens a new one.
"""

from __future__ import annotations

import asyncio
import json
import threading
from dataclasses import dataclass, field
from typing import Any

from tenacity import AsyncRetrying
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

from ._common import SessionBook, auth_headers, check_targets, websocket_url
from .errors import (
    KNOWN_CODES,
    SESSION_LOST_CODES,
    FrameDroppedError,
    PayloadTooLargeError,
    ProtocolError,
    ServerError,
    SessionGoneError,
    SessionNotFoundError,
    TrackerAPIError,
    TrackerClientError,
    TransportError,
    error_from_problem,
    error_from_ws_message,
)
from .framing import encode_frame_message
from .images import ImageLike, box_to_json, to_jpeg
from .models import Box, FrameResult
from .retry import DEFAULT_RETRY, RetryPolicy

# Close codes of docs/api.md that say the session itself is gone.
CLOSE_SESSION_NOT_FOUND = 4404
CLOSE_SESSION_EXPIRED = 4410


@dataclass(frozen=True)
class DroppedFrame:
    """Realtime mode: this frame was superseded by a newer one before it was tracked."""

    seq: int
    reason: str = "superseded"


@dataclass(frozen=True)
class FrameError:
    """A non-fatal error for one frame; the stream goes on."""

    seq: int | None
    error: TrackerAPIError


@dataclass(frozen=True)
class TargetRemoved:
    """The server applied a `remove_target`: the results after this one no longer list it."""

    target_id: str


StreamEvent = FrameResult | DroppedFrame | FrameError | TargetRemoved


@dataclass
class StreamStats:
    sent: int = 0
    results: int = 0
    dropped: int = 0
    errors: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class AsyncTrackerStream:
    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        mode: str = "realtime",
        open_timeout: float = 10.0,
        receive_timeout: float = 60.0,
        auto_recreate: bool = True,
        retry: RetryPolicy = DEFAULT_RETRY,
    ):
        if mode not in ("realtime", "lossless"):
            raise ValueError("mode must be 'realtime' or 'lossless'")
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.mode = mode
        self.open_timeout = open_timeout
        self.receive_timeout = receive_timeout
        self.auto_recreate = auto_recreate
        self.retry = retry
        self.session = SessionBook()
        self.stats = StreamStats()
        self.hello: dict[str, Any] | None = None
        self._ws: ClientConnection | None = None

    @property
    def session_id(self) -> str | None:
        return self.session.session_id

    # -- connecting -----------------------------------------------------------------------
    async def _connect(self, path: str) -> None:
        await self.close()
        url = websocket_url(self.base_url, path, f"mode={self.mode}")
        headers = auth_headers(self.api_key)
        headers.pop("User-Agent")
        try:
            self._ws = await connect(
                url,
                additional_headers=headers,
                open_timeout=self.open_timeout,
                compression=None,
                max_size=2**22,
            )
        except InvalidStatus as exc:
            response = exc.response
            try:
                body = json.loads(response.body or b"{}")
            except ValueError:
                body = {}
            raise error_from_problem(response.status_code, body, response.headers.get("retry-after")) from exc
        except (TimeoutError, OSError, WebSocketException) as exc:
            raise TransportError(f"cannot open {url}: {exc}", request_sent=False) from exc

    async def start(
        self,
        image: ImageLike,
        box: Box | None = None,
        config: dict[str, Any] | None = None,
        *,
        boxes: list[Box] | None = None,
        labels: list[str | None] | None = None,
    ) -> FrameResult:
        """Open /v1/stream and create the session in-band with one target (`box`) or several
        (`boxes`, optional `labels`); returns the init frame's result."""
        check_targets("start", box, boxes, labels)
        jpeg = to_jpeg(image)
        return await self._retrying(
            "stream init", lambda: self._start(jpeg, box, config, recreated=False, boxes=boxes, labels=labels)
        )

    async def _retrying(self, call: str, attempt):
        """`await attempt()`, retried as `self.retry` says; a broken stream is never retried."""
        async for trying in AsyncRetrying(**self.retry.tenacity_options(call, idempotent=False)):
            with trying:
                return await attempt()
        raise AssertionError("tenacity neither returned nor raised")  # unreachable: reraise=True

    async def _start(
        self, jpeg: bytes, box: Box | None, config, recreated: bool, boxes=None, labels=None
    ) -> FrameResult:
        await self._connect("/v1/stream")
        header: dict[str, Any] = {"type": "init"}
        if boxes is None:
            header["box"] = box_to_json(box)
        else:
            header["boxes"] = [box_to_json(b) for b in boxes]
            if labels is not None:
                header["labels"] = list(labels)
        if config:
            header["config"] = config
        self.session = SessionBook(config=config, recreations=self.session.recreations)
        await self._send(encode_frame_message(header, jpeg))
        result = await self._wait_for_result(seq=None)
        return FrameResult.from_json(result.raw, recreated=recreated)

    async def attach(
        self, session_id: str, last_seq: int = -1, last_box: Box | None = None
    ) -> dict[str, Any]:
        """Stream into an existing session; returns the server's hello."""
        await self._connect(f"/v1/sessions/{session_id}/stream")
        self.session = SessionBook(session_id=session_id, last_seq=last_seq, last_box=last_box)
        while True:
            message = await self._next_message()
            if message.get("type") == "hello":
                self._absorb_hello(message)
                break
            if message.get("type") == "error":
                raise error_from_ws_message(message)
        if self.hello.get("last_seq") is not None:
            self.session.last_seq = max(self.session.last_seq, int(self.hello["last_seq"]))
        return self.hello

    # -- sending --------------------------------------------------------------------------
    async def _send(self, message: bytes | str) -> None:
        if self._ws is None:
            raise TrackerClientError("stream is not open: call start() or attach() first")
        try:
            await self._ws.send(message)
        except ConnectionClosed as exc:
            raise _closed_error(exc) from exc
        self.stats.sent += 1

    async def send_frame(self, frame: ImageLike, ts_ms: float | None = None) -> int:
        """Send one frame without waiting; returns its seq. Read answers with receive()."""
        seq = self.session.next_seq()
        await self._send_frame_as(seq, to_jpeg(frame), ts_ms)
        return seq

    async def _send_frame_as(self, seq: int, jpeg: bytes, ts_ms: float | None = None) -> None:
        header: dict[str, Any] = {"type": "frame", "seq": seq}
        if ts_ms is not None:
            header["ts_ms"] = ts_ms
        await self._send(encode_frame_message(header, jpeg))
        self.session.last_seq = max(self.session.last_seq, seq)

    async def send_reinit(self, frame: ImageLike, box: Box, target_id: str | None = None) -> int:
        """Re-initialise a target (`target_id`; None: the first) on this frame; returns its seq."""
        seq = self.session.next_seq()
        await self._send_target_change("reinit", seq, to_jpeg(frame), box, target_id=target_id)
        return seq

    async def send_add_target(self, frame: ImageLike, box: Box, label: str | None = None) -> int:
        """A new target on this frame (the others are tracked on it), without waiting; returns
        the frame's seq. Its result lists the new target last, `initialized`."""
        seq = self.session.next_seq()
        await self._send_target_change("add_target", seq, to_jpeg(frame), box, label=label)
        return seq

    async def add_target(self, frame: ImageLike, box: Box, label: str | None = None) -> FrameResult:
        """`send_add_target` and wait for that frame's result. A try the server refused for now
        is sent again with the same seq, which the server answers as a replay, never a second
        target."""
        jpeg = to_jpeg(frame)
        seq = self.session.next_seq()

        async def once() -> FrameResult:
            await self._send_target_change("add_target", seq, jpeg, box, label=label)
            return await self._wait_for_result(seq)

        return await self._retrying(f"add_target {seq}", once)

    async def _send_target_change(
        self, kind: str, seq: int, jpeg: bytes, box: Box, **optional_fields: str | None
    ) -> None:
        """A `reinit` / `add_target` header with its frame; optional fields that are None are
        left out, so the server applies its defaults (the first target, no label)."""
        header: dict[str, Any] = {"type": kind, "seq": seq, "box": box_to_json(box)}
        header.update({key: value for key, value in optional_fields.items() if value is not None})
        await self._send(encode_frame_message(header, jpeg))
        self.session.last_seq = max(self.session.last_seq, seq)

    async def send_remove_target(self, target_id: str) -> None:
        """Remove a target, without waiting. Lossless: after the frames already sent; realtime:
        ahead of a frame still waiting there. The server answers with a `TargetRemoved` event,
        or a `FrameError` without seq (`target_not_found`), which a `track` reading it raises.
        The target is forgotten at once, so a re-created session does not bring it back."""
        await self._send(json.dumps({"type": "remove_target", "target_id": target_id}))
        self.session.forget_target(target_id)

    # -- receiving ------------------------------------------------------------------------
    async def receive(self, timeout: float | None = None) -> StreamEvent:
        """The next result / drop / per-frame error / applied removal (the hello is absorbed
        into self.hello)."""
        while True:
            message = await self._next_message(timeout)
            kind = message.get("type")
            if kind == "hello":
                self._absorb_hello(message)
                continue
            if kind == "result":
                result = FrameResult.from_json(message)
                self.session.remember(result)
                self.stats.results += 1
                return result
            if kind == "target_removed":
                removed = TargetRemoved(str(message.get("target_id", "")))
                # frames tracked before the removal listed it again
                self.session.forget_target(removed.target_id)
                return removed
            if kind == "dropped":
                self.stats.dropped += 1
                return DroppedFrame(int(message.get("seq", -1)), str(message.get("reason", "superseded")))
            if kind == "error":
                self.stats.errors += 1
                seq = message.get("seq")
                return FrameError(None if seq is None else int(seq), error_from_ws_message(message))
            # "bye" and message types added later are not events; keep reading.

    async def _next_message(self, timeout: float | None = None) -> dict[str, Any]:
        """The next text message from the server, decoded."""
        if self._ws is None:
            raise TrackerClientError("stream is not open")
        try:
            async with asyncio.timeout(timeout or self.receive_timeout):
                raw = await self._ws.recv()
        except ConnectionClosed as exc:
            raise _closed_error(exc) from exc
        except TimeoutError as exc:
            raise TransportError("no message from the server in time") from exc
        if isinstance(raw, bytes):
            raise ProtocolError("the server sent a binary message; only text JSON is expected")
        try:
            message = json.loads(raw)
        except ValueError as exc:
            raise ProtocolError(f"server sent non-JSON text: {raw[:200]!r}") from exc
        if not isinstance(message, dict):
            raise ProtocolError(f"server sent a JSON {type(message).__name__}, not an object")
        return message

    def _absorb_hello(self, message: dict[str, Any]) -> None:
        self.hello = message
        if message.get("session_id"):
            self.session.session_id = str(message["session_id"])

    async def _wait_for_result(self, seq: int | None) -> FrameResult:
        """Read until the result for `seq` (None: the first result) or its error / drop."""
        while True:
            event = await self.receive()
            if isinstance(event, FrameResult) and (seq is None or event.seq >= seq):
                self.session.last_seq = max(self.session.last_seq, event.seq)
                return event
            if isinstance(event, FrameError) and (seq is None or event.seq in (None, seq)):
                raise event.error
            if isinstance(event, DroppedFrame) and event.seq == seq:
                raise FrameDroppedError(event.seq, event.reason)

    async def track(self, frame: ImageLike) -> FrameResult:
        """Send one frame and wait for its result (request/response use of the stream). In
        lossless mode a frame the server could not admit in time is sent again, same `seq`."""
        jpeg = to_jpeg(frame)
        seq = self.session.next_seq()

        async def once() -> FrameResult:
            await self._send_frame_as(seq, jpeg)
            return await self._wait_for_result(seq)

        try:
            return await self._retrying(f"frame {seq}", once)
        except (SessionNotFoundError, SessionGoneError) as exc:
            if not (self.auto_recreate and self.session.can_recreate() and exc.code in SESSION_LOST_CODES):
                raise
            self.session.recreations += 1
            box, boxes, labels = self.session.recreate_args()
            config = self.session.config
            return await self._retrying(
                "stream init",
                lambda: self._start(jpeg, box, config, recreated=True, boxes=boxes, labels=labels),
            )

    async def close(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            try:
                await ws.send(json.dumps({"type": "close"}))
            except ConnectionClosed:
                pass
            await ws.close()

    async def __aenter__(self) -> AsyncTrackerStream:
        return self

    async def __aexit__(self, *exc_info) -> None:
        await self.close()


def _closed_error(exc: ConnectionClosed) -> TrackerClientError:
    """Map a close frame to the typed error its code means."""
    close = exc.rcvd
    code = close.code if close is not None else None
    reason = close.reason if close is not None else ""
    if code == CLOSE_SESSION_NOT_FOUND:
        return SessionNotFoundError(404, "session_not_found", reason)
    if code == CLOSE_SESSION_EXPIRED:
        return SessionGoneError(410, "session_expired", reason)
    if reason in KNOWN_CODES:  # the service puts the problem code in the close reason
        return error_from_ws_message({"code": reason, "detail": f"stream closed with {code}"})
    if code == 1009:  # a message over the server's limit, as REST's 413
        return PayloadTooLargeError(413, "payload_too_large", reason or "message too big")
    if code == 1011:  # the server's own failure, as REST's 500
        return ServerError(500, "internal", reason or "stream closed with 1011")
    if code is not None and code not in (1000, 1001, 1005, 1006):
        return TrackerAPIError(code, f"ws_close_{code}", reason)
    return TransportError(f"stream closed ({code}) {reason}".strip())


class TrackerStream:
    """Blocking twin of AsyncTrackerStream: same methods, run on a private event loop.

    The loop runs on a thread of its own for the stream's life, not only during a call: the
    WebSocket's keepalive (answering the server's pings) must go on while the caller is busy
    elsewhere, or the server closes an idle stream after its ping interval and timeout."""

    def __init__(self, base_url: str, api_key: str | None = None, **kwargs):
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="tracker-stream", daemon=True)
        self._thread.start()
        self._inner = AsyncTrackerStream(base_url, api_key, **kwargs)

    def _run(self, coro):
        if self._loop.is_closed():
            coro.close()
            raise RuntimeError("the stream is closed")
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result()

    @property
    def session(self) -> SessionBook:
        return self._inner.session

    @property
    def session_id(self) -> str | None:
        return self._inner.session_id

    @property
    def stats(self) -> StreamStats:
        return self._inner.stats

    @property
    def hello(self) -> dict[str, Any] | None:
        return self._inner.hello

    def start(
        self,
        image: ImageLike,
        box: Box | None = None,
        config: dict[str, Any] | None = None,
        *,
        boxes: list[Box] | None = None,
        labels: list[str | None] | None = None,
    ) -> FrameResult:
        return self._run(self._inner.start(image, box, config, boxes=boxes, labels=labels))

    def attach(self, session_id: str, last_seq: int = -1, last_box: Box | None = None) -> dict[str, Any]:
        return self._run(self._inner.attach(session_id, last_seq, last_box))

    def send_frame(self, frame: ImageLike, ts_ms: float | None = None) -> int:
        return self._run(self._inner.send_frame(frame, ts_ms))

    def send_reinit(self, frame: ImageLike, box: Box, target_id: str | None = None) -> int:
        return self._run(self._inner.send_reinit(frame, box, target_id))

    def send_add_target(self, frame: ImageLike, box: Box, label: str | None = None) -> int:
        return self._run(self._inner.send_add_target(frame, box, label))

    def add_target(self, frame: ImageLike, box: Box, label: str | None = None) -> FrameResult:
        return self._run(self._inner.add_target(frame, box, label))

    def send_remove_target(self, target_id: str) -> None:
        self._run(self._inner.send_remove_target(target_id))

    def receive(self, timeout: float | None = None) -> StreamEvent:
        return self._run(self._inner.receive(timeout))

    def track(self, frame: ImageLike) -> FrameResult:
        return self._run(self._inner.track(frame))

    def close(self) -> None:
        if self._loop.is_closed():
            return
        try:
            self._run(self._inner.close())
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join()
            self._loop.close()

    def __enter__(self) -> TrackerStream:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
