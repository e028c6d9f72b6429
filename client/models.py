"""The result of one tracked frame, as the client hands it to callers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .errors import ProtocolError

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class TargetResult:
    """One target's part of a frame's result."""

    target_id: str
    label: str | None
    box: Box
    confidence: float
    state: str
    lost: bool
    psr: float | None = None
    scale: float | None = None
    age: int | None = None

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> TargetResult:
        state = str(body["state"])
        return cls(
            target_id=str(body["target_id"]),
            label=None if body.get("label") is None else str(body["label"]),
            box=_box(body["box"]),
            confidence=float(body.get("confidence", 0.0)),
            state=state,
            lost=bool(body.get("lost", state == "lost")),
            psr=_optional_float(body.get("psr")),
            scale=_optional_float(body.get("scale")),
            age=None if body.get("age") is None else int(body["age"]),
        )


@dataclass(frozen=True)
class FrameResult:
    """A frame's result. `targets`: one entry per live target. `box`, `confidence`, `state`, …
    are the target's when the session has exactly one (as v1 has them); with several targets
    `box` is None and `state` is empty: read `targets`."""

    session_id: str
    seq: int
    box: Box | None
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
    targets: tuple[TargetResult, ...] = ()
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: dict[str, Any], recreated: bool = False) -> FrameResult:
        try:
            targets = tuple(TargetResult.from_json(t) for t in body.get("targets") or ())
            box = _box(body["box"]) if "box" in body else None
            if box is None and "targets" not in body:
                raise KeyError("box")
            state = str(body.get("state", ""))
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
                targets=targets,
                raw=body,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"malformed result from the server: {exc!r}") from exc


def _box(b: dict[str, Any]) -> Box:
    return (float(b["x"]), float(b["y"]), float(b["w"]), float(b["h"]))


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)
