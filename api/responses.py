"""Fast JSON responses (orjson) and the OpenAPI shapes of the result documents."""

from __future__ import annotations

import orjson
from pydantic import BaseModel
from starlette.responses import Response

from core.result import TrackState


class JSONBody(Response):
    media_type = "application/json"

    def render(self, content) -> bytes:
        return orjson.dumps(content)


class BoxModel(BaseModel):
    x: float
    y: float
    w: float
    h: float


class SizeModel(BaseModel):
    w: int
    h: int


class TargetModel(BaseModel):
    """One target's part of a tracked frame."""

    target_id: str
    label: str | None = None
    box: BoxModel
    confidence: float
    psr: float
    state: TrackState
    lost: bool
    age: int
    scale: float
    model_updated: bool | None = None
    frames_since_confident: int


class ResultModel(BaseModel):
    """One tracked frame (REST body; WebSocket `{"type": "result", ...}`): `targets`, one entry
    per live target; for a one-target session that target's fields at the top level too (v1)."""

    session_id: str
    seq: int
    box: BoxModel | None = None
    frame_size: SizeModel
    confidence: float | None = None
    psr: float | None = None
    state: TrackState | None = None
    lost: bool | None = None
    age: int | None = None
    scale: float | None = None
    model_updated: bool | None = None
    frames_since_confident: int | None = None
    targets: list[TargetModel]
    dropped_since_last: int
    latency_ms: dict[str, float]


class CreatedModel(BaseModel):
    session_id: str
    result: ResultModel
    expires_at: str
    stream_url: str


class BatchModel(BaseModel):
    results: list[ResultModel]
    error: dict | None = None


class ProblemModel(BaseModel):
    type: str
    title: str
    status: int
    detail: str
    instance: str
    code: str


def problem_responses(*statuses: int) -> dict:
    return {s: {"model": ProblemModel, "content": {"application/problem+json": {}}} for s in statuses}
