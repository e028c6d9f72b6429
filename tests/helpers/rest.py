"""The REST calls the tests make, written once: create a session, push a frame, read a session,
and check a problem+json answer. Each returns the real `httpx.Response` of a real request."""

from __future__ import annotations

import json
import re
import threading
from concurrent.futures import Future, ThreadPoolExecutor

import httpx

PROBLEM_MEDIA_TYPE = "application/problem+json"
# The speed of the tracker is not what most service tests check; the cheapest preset keeps them short.
FAST_CONFIG = {"preset": "baseline"}


def box_text(box) -> str:
    """The multipart `box` field ("x,y,w,h") for a box given as four numbers."""
    return ",".join(str(v) for v in box)


def create(url, jpeg, box, config=None, *, headers=None, timeout=60, durability=None) -> httpx.Response:
    """POST /v1/sessions. `box`: four numbers or the raw field text; `config`: a dict, the raw
    field text (to send malformed JSON), or None for the service's default config;
    `durability`: the field's text, or None to leave it out."""
    data = {"box": box if isinstance(box, str) else box_text(box)}
    if config is not None:
        data["config"] = config if isinstance(config, str) else json.dumps(config)
    if durability is not None:
        data["durability"] = durability
    return httpx.post(
        f"{url}/v1/sessions",
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data=data,
        headers=headers,
        timeout=timeout,
    )


def create_sid(url, jpeg, box, config=None, **kw) -> str:
    """`create` that must succeed; the new session's id."""
    r = create(url, jpeg, box, config, **kw)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def frame(url, sid, seq, body, *, content_type="image/jpeg", headers=None, timeout=60) -> httpx.Response:
    """POST /v1/sessions/{sid}/frames?seq=N with `body` (content_type None: no Content-Type)."""
    sent = {"content-type": content_type} if content_type else {}
    return httpx.post(
        f"{url}/v1/sessions/{sid}/frames",
        params={"seq": seq},
        content=body,
        headers={**sent, **(headers or {})},
        timeout=timeout,
    )


def info(url, sid, *, headers=None) -> httpx.Response:
    return httpx.get(f"{url}/v1/sessions/{sid}", headers=headers, timeout=10)


def assert_problem(r: httpx.Response, status: int, code: str) -> dict:
    """`r` is an RFC 9457 problem document with this status and code; returns the body."""
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE), r.headers
    body = r.json()
    assert body["code"] == code and body["status"] == status, body
    assert {"type", "title", "detail", "instance"} <= set(body), body
    return body


def in_background(fn, *args, **kw) -> Future:
    """Run `fn(*args, **kw)` in a thread (a request the test does not wait for yet)."""
    pool = ThreadPoolExecutor(1)
    future = pool.submit(fn, *args, **kw)
    pool.shutdown(wait=False)
    return future


class KeepAlive:
    """Another client keeping a session alive from a thread (a frame every `every_s`) until
    stopped: it holds the one session slot in tests of a full session table."""

    def __init__(self, url: str, sid: str, frames: list[bytes], every_s: float = 0.4):
        self.url, self.sid, self.frames, self.every_s = url, sid, frames, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        n = 0
        while not self._stop.wait(self.every_s):
            n += 1
            frame(self.url, self.sid, n, self.frames[n % len(self.frames)])

    def __enter__(self) -> KeepAlive:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def __exit__(self, *exc) -> None:
        self.stop()


_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*(?:\{[^}]*\})?)\s+(\S+)$")


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {'name{label="v"}': value}; unlabelled samples keyed by bare name."""
    out = {}
    for line in text.splitlines():
        m = _SAMPLE.match(line.strip())
        if m and not line.startswith("#"):
            out[m.group(1)] = float(m.group(2))
    return out
