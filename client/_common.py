"""What the sync and async clients share: session bookkeeping and response handling.

Only the I/O differs between the two clients; everything that decides *what* to send and how to
read the answer lives here so that both behave the same.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from .errors import ProtocolError, TrackerClientError, error_from_problem
from .images import ImageLike, box_to_form, to_jpeg
from .models import Box, FrameResult, TargetResult

USER_AGENT = "astabscf-client/0.1"


@dataclass
class SessionBook:
    """The client's memory of its current session: enough to re-create it if the server lost it."""

    session_id: str | None = None
    last_seq: int = -1
    last_box: Box | None = None
    # every live target's last entry (id, label, box), to re-create a several-target session
    last_targets: list[TargetResult] = field(default_factory=list)
    config: dict[str, Any] | None = None
    expires_at: Any = None
    stream_url: str | None = None
    recreations: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def require_session(self) -> str:
        if self.session_id is None:
            raise TrackerClientError("no session: call create_session(image, box) first")
        return self.session_id

    def next_seq(self) -> int:
        return self.last_seq + 1

    def remember(self, result: FrameResult) -> None:
        self.last_seq = max(self.last_seq, result.seq)
        if result.box is not None:
            self.last_box = result.box
        if result.targets:
            self.last_targets = list(result.targets)
        if result.session_id:
            self.session_id = result.session_id

    def forget_target(self, target_id: str) -> None:
        """A removed target must not come back when the session is re-created."""
        self.last_targets = [t for t in self.last_targets if t.target_id != target_id]
        if not self.last_targets:
            self.last_box = None  # what is left of a one-target session's box is that target's

    def can_recreate(self) -> bool:
        return self.last_box is not None or bool(self.last_targets)

    def recreate_args(self) -> tuple[Box | None, list[Box] | None, list[str | None] | None]:
        """(box, boxes, labels) that re-create the session with the targets it last had: the
        one-box form for one unlabelled target (a v1 session stays one), `boxes` otherwise."""
        targets = self.last_targets
        if not targets:
            return self.last_box, None, None  # a v1 answer without `targets`, or attach(last_box)
        if len(targets) == 1 and targets[0].label is None:
            return targets[0].box, None, None
        return None, [t.box for t in targets], [t.label for t in targets]


def auth_headers(api_key: str | None) -> dict[str, str]:
    headers = {"User-Agent": USER_AGENT}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    return headers


def check_targets(call: str, box, boxes, labels) -> None:
    """A new session's targets: one `box` or several `boxes` (with optional `labels`)."""
    if (box is None) == (boxes is None):
        raise ValueError(f"{call} needs either box or boxes")
    if labels is not None and boxes is None:
        raise ValueError("labels go with boxes")


def session_form(
    image: ImageLike,
    box,
    config: dict[str, Any] | None,
    *,
    boxes=None,
    labels=None,
    label: str | None = None,
) -> tuple[dict, dict]:
    """multipart parts for create / re-init / add target: `image` as a JPEG file, `box` (or
    `box` once per target for `boxes`), optional `labels` (create), `label` (add) and `config`."""
    files = {"image": ("frame.jpg", to_jpeg(image), "image/jpeg")}
    data: dict[str, Any] = {"box": box_to_form(box) if boxes is None else [box_to_form(b) for b in boxes]}
    if labels is not None:
        data["labels"] = json.dumps(list(labels))
    if label is not None:
        data["label"] = label
    if config:
        data["config"] = json.dumps(config)
    return files, data


def check_response(response: httpx.Response) -> Any:
    """The decoded JSON body of a success, or the typed error of a failure."""
    if response.status_code >= 400:
        try:
            body = response.json()
        except ValueError:  # not the service's problem+json: a proxy's page, most likely
            kind = response.headers.get("content-type", "").split(";")[0] or "no content type"
            text = response.text if kind.startswith("text/plain") else f"a {kind} body, not problem+json"
            body = {"detail": f"{response.reason_phrase}: {' '.join(text.split())[:300]}"}
        raise error_from_problem(response.status_code, body, response.headers.get("retry-after"))
    if response.status_code == 204 or not response.content:
        return None
    try:
        return response.json()
    except ValueError as exc:
        raise ProtocolError(
            f"expected JSON from {response.request.url}, got {response.text[:200]!r}"
        ) from exc


def read_created(book: SessionBook, body: dict[str, Any], config, recreated: bool) -> FrameResult:
    """Store what a 201 from POST /v1/sessions says and return its first result."""
    if not isinstance(body, dict) or "session_id" not in body or "result" not in body:
        raise ProtocolError(f"unexpected create response: {body!r}")
    book.session_id = str(body["session_id"])
    book.config = config
    book.expires_at = body.get("expires_at")
    book.stream_url = body.get("stream_url")
    result_body = dict(body["result"])
    result_body.setdefault("session_id", book.session_id)
    result = FrameResult.from_json(result_body, recreated=recreated)
    book.last_seq = result.seq
    book.last_box = result.box
    book.last_targets = list(result.targets)
    return result


def websocket_url(base_url: str, path: str, query: str = "") -> str:
    """ws:// or wss:// URL for `path` under the client's http(s) base URL."""
    parts = urlsplit(base_url)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"base_url must be http(s)://…, got {base_url!r}")
    prefix = parts.path.rstrip("/")
    return urlunsplit((scheme, parts.netloc, prefix + path, query, ""))
