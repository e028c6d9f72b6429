"""The result of one tracked frame, as the client hands it to callers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .errors import ProtocolError

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class FrameResult:
    session_id: str
    seq: int
    box: Box
    confidence: float
    state: str
    lost: bool
    psr: float | None = None
    scale: float | None = None
    age: int | None = None
    dropped_since_last: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    # True when the client had to re-create the session (404/410) to produce this result.
    recreated: bool = False
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: dict[str, Any], recreated: bool = False) -> FrameResult:
        try:
            b = body["box"]
            box = (float(b["x"]), float(b["y"]), float(b["w"]), float(b["h"]))
            state = str(body["state"])
            return cls(
                session_id=str(body.get("session_id", "")),
                seq=int(body.get("seq", 0)),
                box=box,
                confidence=float(body.get("confidence", 0.0)),
                state=state,
                lost=bool(body.get("lost", state == "lost")),
                psr=_optional_float(body.get("psr")),
                scale=_optional_float(body.get("scale")),
                age=None if body.get("age") is None else int(body["age"]),
                dropped_since_last=int(body.get("dropped_since_last") or 0),
                latency_ms={k: float(v) for k, v in (body.get("latency_ms") or {}).items()},
                recreated=recreated,
                raw=body,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"malformed result from the server: {exc!r}") from exc


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)
