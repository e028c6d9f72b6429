"""Asyncio REST client (httpx.AsyncClient) for one tracking session at a time."""

from __future__ import annotations

import time
from typing import Any

import httpx
from tenacity import AsyncRetrying

from .errors import TrackerAPIError, TransportError
from .images import ImageLike, to_jpeg
from .models import Box, FrameResult
from .rest import Request, RestClientBase


class AsyncTrackerClient(RestClientBase):
    __doc__ = RestClientBase.__doc__
    http_client_class = httpx.AsyncClient

    async def _send(self, request: Request) -> Any:
        """`request`, retried as `self.retry` says (client.retry)."""
        started = time.monotonic()
        async for attempt in AsyncRetrying(
            **self.retry.tenacity_options(request.call, idempotent=request.idempotent)
        ):
            with attempt:
                return await self._send_once(
                    request, self.retry.attempt_timeout(started, self.timeout, idempotent=request.idempotent)
                )
        raise AssertionError("tenacity neither returned nor raised")  # unreachable: reraise=True

    async def _send_once(self, request: Request, timeout: float | None = None) -> Any:
        try:
            response = await self._http.request(
                request.method, request.path, timeout=timeout or self.timeout, **request.options
            )
        except httpx.HTTPError as exc:
            raise self._transport_error(request, exc) from exc
        return self._check(response)

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncTrackerClient:
        return self

    async def __aexit__(self, *exc_info) -> None:
        await self.close()

    # -- sessions -------------------------------------------------------------------------
    async def create_session(
        self,
        image: ImageLike,
        box: Box | None = None,
        config: dict[str, Any] | None = None,
        *,
        boxes: list[Box] | None = None,
        labels: list[str | None] | None = None,
    ) -> FrameResult:
        """A session with one target (`box`) or several (`boxes`, optional `labels`)."""
        return await self._create(image, box, config, recreated=False, boxes=boxes, labels=labels)

    async def _create(self, image, box, config, recreated: bool, boxes=None, labels=None) -> FrameResult:
        body = await self._send(self._create_request(image, box, config, boxes, labels))
        return self._read_created(body, config, recreated)

    async def track(self, frame: ImageLike) -> FrameResult:
        self.session.require_session()  # before encoding: a missing session is the error to report
        jpeg = to_jpeg(frame)
        try:
            body = await self._send(self._frame_request(jpeg))
        except TrackerAPIError as exc:
            if not self._should_recreate(exc):
                raise
            box, boxes, labels = self.session.recreate_args()
            return await self._create(
                jpeg, box, self.session.config, recreated=True, boxes=boxes, labels=labels
            )
        return self._read_result(body)

    async def reinit(self, image: ImageLike, box: Box, target_id: str | None = None) -> FrameResult:
        """Re-initialise the target (`target_id` of a several-target session) on a new frame."""
        return self._read_result(await self._send(self._reinit_request(image, box, target_id)))

    async def add_target(self, image: ImageLike, box: Box, label: str | None = None) -> FrameResult:
        """A new target on this frame (the next seq); the other targets are tracked on it."""
        return self._read_result(await self._send(self._add_target_request(image, box, label)))

    async def remove_target(self, target_id: str) -> None:
        """Remove one target; its state is freed on the server at once."""
        await self._send(self._remove_target_request(target_id))
        self.session.forget_target(target_id)

    async def info(self) -> dict[str, Any]:
        """GET /v1/sessions/{id}: config, frame size, last seq and result, counters."""
        return await self._send(self._session_request("GET"))

    async def delete(self) -> None:
        await self._send(self._session_request("DELETE"))
        self._forget_session()

    # -- service --------------------------------------------------------------------------
    async def server_info(self) -> dict[str, Any]:
        """GET /v1/info: version and limits (max_image_bytes, max_pixels, …)."""
        return await self._send(Request("GET", "/v1/info", {}))

    async def healthy(self) -> bool:
        try:
            await self._send_once(Request("GET", "/healthz", {}))  # a probe: one try
        except (TransportError, TrackerAPIError):
            return False
        return True
