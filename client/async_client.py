"""Asyncio REST client (httpx.AsyncClient) for one tracking session at a time."""
from __future__ import annotations

from typing import Any

import httpx

from ._common import SessionBook, auth_headers, check_response, read_created, session_form
from .errors import SESSION_LOST_CODES, TrackerAPIError, TransportError
from .images import ImageLike, to_jpeg
from .models import Box, FrameResult


class AsyncTrackerClient:
    """REST client: `create_session`, then `track(frame)` per frame (the client numbers frames).

    If the server answers 404/410 for the session (it expired, or the store lost it), `track`
    re-creates the session from the last box on the current frame and returns that result with
    `recreated=True`; turn this off with `auto_recreate=False`.
    """

    def __init__(self, base_url: str, api_key: str | None = None, *, timeout: float = 30.0,
                 auto_recreate: bool = True):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.auto_recreate = auto_recreate
        self.session = SessionBook()
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=auth_headers(api_key), timeout=timeout)

    # -- plumbing -------------------------------------------------------------------------
    async def _request(self, method: str, path: str, **kwargs) -> Any:
        try:
            response = await self._http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise TransportError(f"{method} {path}: {exc}") from exc
        return check_response(response)

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncTrackerClient":
        return self

    async def __aexit__(self, *exc_info) -> None:
        await self.close()

    @property
    def session_id(self) -> str | None:
        return self.session.session_id

    # -- sessions -------------------------------------------------------------------------
    async def create_session(self, image: ImageLike, box: Box, config: dict[str, Any] | None = None) -> FrameResult:
        return await self._create(image, box, config, recreated=False)

    async def _create(self, image, box, config, recreated: bool) -> FrameResult:
        files, data = session_form(image, box, config)
        body = await self._request("POST", "/v1/sessions", files=files, data=data)
        return read_created(self.session, body, config, recreated)

    async def track(self, frame: ImageLike) -> FrameResult:
        session_id = self.session.require_session()
        jpeg = to_jpeg(frame)
        seq = self.session.next_seq()
        try:
            body = await self._request("POST", f"/v1/sessions/{session_id}/frames", params={"seq": seq},
                                 content=jpeg, headers={"Content-Type": "image/jpeg"})
        except TrackerAPIError as exc:
            if not (self.auto_recreate and exc.code in SESSION_LOST_CODES and self.session.last_box):
                raise
            self.session.recreations += 1
            return await self._create(jpeg, self.session.last_box, self.session.config, recreated=True)
        result = FrameResult.from_json(body)
        self.session.remember(result)
        return result

    async def reinit(self, image: ImageLike, box: Box) -> FrameResult:
        session_id = self.session.require_session()
        files, data = session_form(image, box, None)
        body = await self._request("PUT", f"/v1/sessions/{session_id}/target",
                             params={"seq": self.session.next_seq()}, files=files, data=data)
        result = FrameResult.from_json(body)
        self.session.remember(result)
        return result

    async def info(self) -> dict[str, Any]:
        """GET /v1/sessions/{id}: config, frame size, last seq and result, counters."""
        return await self._request("GET", f"/v1/sessions/{self.session.require_session()}")

    async def delete(self) -> None:
        session_id = self.session.require_session()
        await self._request("DELETE", f"/v1/sessions/{session_id}")
        self.session = SessionBook()

    # -- service --------------------------------------------------------------------------
    async def server_info(self) -> dict[str, Any]:
        """GET /v1/info: version and limits (max_image_bytes, max_pixels, …)."""
        return await self._request("GET", "/v1/info")

    async def healthy(self) -> bool:
        try:
            await self._request("GET", "/healthz")
        except (TransportError, TrackerAPIError):
            return False
        return True
