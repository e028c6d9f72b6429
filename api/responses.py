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


class ResultModel(BaseModel):
    """One tracked frame (REST body; WebSocket `{"type": "result", ...}`)."""

    session_id: str
    seq: int
    box: BoxModel
    frame_size: SizeModel
    confidence: float
    psr: float
    state: TrackState
    lost: bool
    age: int
    scale: float
    model_updated: bool | None = None
    frames_since_confident: int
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
