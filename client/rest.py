"""What the sync and async REST clients share: every call as a plain request description.

Each operation is split in two: *what to send* (a `Request`: method, path, httpx keyword
arguments) and *how to read the answer* (into the session book). Both live here; the two
clients only differ in how they send a `Request` (blocking or awaited).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import httpx

from ._common import SessionBook, auth_headers, check_response, check_targets, read_created, session_form
from .errors import SESSION_LOST_CODES, TrackerAPIError, TransportError
from .images import ImageLike
from .models import Box, FrameResult
from .retry import DEFAULT_RETRY, RetryPolicy

# httpx errors raised before any byte of the request left: the server cannot have acted on it.
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)


class Request(NamedTuple):
    method: str
    path: str
    options: dict[str, Any]  # httpx request keyword arguments (params, content, files, ...)
    idempotent: bool = True  # sending it twice does what sending it once does (client.retry)

    @property
    def call(self) -> str:
        return f"{self.method} {self.path}"


class RestClientBase:
    """REST client: `create_session`, then `track(frame)` per frame (the client numbers frames).

    If the server answers 404/410 for the session (it expired, or the store lost it), `track`
    re-creates the session from the last box on the current frame and returns that result with
    `recreated=True`; turn this off with `auto_recreate=False`.

    Calls the server refused for now (503, 429) or could not receive are retried with backoff
    and jitter, honouring Retry-After, within a total deadline (`retry`, see client.retry;
    `retry=NO_RETRY` turns it off).
    """

    http_client_class: type[httpx.Client] | type[httpx.AsyncClient]

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        auto_recreate: bool = True,
        retry: RetryPolicy = DEFAULT_RETRY,
    ):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.auto_recreate = auto_recreate
        self.timeout = timeout
        self.retry = retry
        self.session = SessionBook()
        self._http = self.http_client_class(
            base_url=self.base_url, headers=auth_headers(api_key), timeout=timeout
        )

    @property
    def session_id(self) -> str | None:
        return self.session.session_id

    # -- what to send ---------------------------------------------------------------------
    @staticmethod
    def _create_request(
        image: ImageLike, box: Box | None, config: dict[str, Any] | None, boxes=None, labels=None
    ) -> Request:
        check_targets("create_session", box, boxes, labels)
        files, data = session_form(image, box, config, boxes=boxes, labels=labels)
        # not idempotent: after a broken connection the session may exist already
        return Request("POST", "/v1/sessions", {"files": files, "data": data}, idempotent=False)

    def _frame_request(self, jpeg: bytes) -> Request:
        session_id = self.session.require_session()
        return Request(
            "POST",
            f"/v1/sessions/{session_id}/frames",
            {
                "params": {"seq": self.session.next_seq()},
                "content": jpeg,
                "headers": {"Content-Type": "image/jpeg"},
            },
        )

    def _reinit_request(self, image: ImageLike, box: Box, target_id: str | None = None) -> Request:
        session_id = self.session.require_session()
        files, data = session_form(image, box, None)
        path = f"/v1/sessions/{session_id}/target" + ("" if target_id is None else f"s/{target_id}")
        return Request(
            "PUT", path, {"params": {"seq": self.session.next_seq()}, "files": files, "data": data}
        )

    def _add_target_request(self, image: ImageLike, box: Box, label: str | None) -> Request:
        session_id = self.session.require_session()
        files, data = session_form(image, box, None, label=label)
        # a retry of the same add on the same seq is a replay on the server, never a second target
        return Request(
            "POST",
            f"/v1/sessions/{session_id}/targets",
            {"params": {"seq": self.session.next_seq()}, "files": files, "data": data},
        )

    def _remove_target_request(self, target_id: str) -> Request:
        path = f"/v1/sessions/{self.session.require_session()}/targets/{target_id}"
        return Request("DELETE", path, {}, idempotent=False)  # a repeat would answer 404

    def _session_request(self, method: str) -> Request:
        # A DELETE repeated after a lost answer would get 410 for the delete that worked.
        path = f"/v1/sessions/{self.session.require_session()}"
        return Request(method, path, {}, idempotent=method == "GET")

    # -- how to read the answer -----------------------------------------------------------
    @staticmethod
    def _transport_error(request: Request, exc: httpx.HTTPError) -> TransportError:
        return TransportError(f"{request.call}: {exc}", request_sent=not isinstance(exc, _NOT_SENT))

    @staticmethod
    def _check(response: httpx.Response) -> Any:
        return check_response(response)

    def _read_created(self, body: Any, config, recreated: bool) -> FrameResult:
        return read_created(self.session, body, config, recreated)

    def _read_result(self, body: Any) -> FrameResult:
        result = FrameResult.from_json(body)
        self.session.remember(result)
        return result

    def _should_recreate(self, exc: TrackerAPIError) -> bool:
        """Whether `track` answers a lost session by re-creating it (and counts that)."""
        if not (self.auto_recreate and exc.code in SESSION_LOST_CODES and self.session.can_recreate()):
            return False
        self.session.recreations += 1
        return True

    def _forget_session(self) -> None:
        self.session = SessionBook()
