"""REST: /v1/sessions create / info / delete, frames, frames:batch, targets (add, re-init,
remove)."""

from __future__ import annotations

import json
import time
from collections.abc import AsyncGenerator
from contextlib import aclosing

from fastapi import APIRouter, Depends, Query, Request
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.responses import Response

from api.context import AppContext, caller, get_ctx
from api.responses import BatchModel, CreatedModel, JSONBody, ResultModel, problem_responses
from service.errors import ServiceError
from service.sessions import MAX_SEQ, iso_ms

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])

MULTIPART_OVERHEAD = 64 * 1024  # boundaries, box and config fields next to the image

_MULTIPART_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "box"],
                    "properties": {
                        "image": {"type": "string", "format": "binary", "description": "JPEG file"},
                        "box": {
                            "type": "string",
                            "example": "10,20,40,60",
                            "description": "x,y,w,h in pixels, 0-based, top-left origin",
                        },
                    },
                }
            }
        },
    }
}
_BOX = {
    "type": "string",
    "example": "10,20,40,60",
    "description": "x,y,w,h in pixels, 0-based, top-left origin",
}
_CREATE_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {
                        "image": {"type": "string", "format": "binary", "description": "JPEG file"},
                        "box": {
                            "type": "array",
                            "items": _BOX,
                            "description": "one target's box; give the field once per target",
                        },
                        "boxes": {
                            "type": "string",
                            "example": "[[10, 20, 40, 60], [200, 80, 30, 30]]",
                            "description": "instead of `box`: a JSON list of [x, y, w, h], one per target",
                        },
                        "labels": {
                            "type": "string",
                            "example": '["person", "bag"]',
                            "description": "optional JSON list of strings, one per target",
                        },
                        "config": {
                            "type": "string",
                            "example": '{"preset": "full"}',
                            "description": "JSON object of TrackerConfig fields (one config for every target)",
                        },
                        "durability": {
                            "type": "string",
                            "enum": ["every_frame", "checkpoint"],
                            "description": "how much state each frame commits (docs/api.md, Durability); "
                            "default every_frame over REST",
                        },
                    },
                }
            }
        },
    }
}
_ADD_TARGET_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "box"],
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "JPEG file of frame `seq`",
                        },
                        "box": _BOX,
                        "label": {"type": "string", "example": "person", "description": "optional"},
                    },
                }
            }
        },
    }
}
_JPEG_DOC = {
    "requestBody": {
        "required": True,
        "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
    }
}
_BATCH_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {
                        "image": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "ordered JPEG parts",
                        },
                        "seq": {
                            "type": "array",
                            "items": {"type": "integer"},
                            "description": "one seq per image, in order (or use ?start_seq=)",
                        },
                    },
                }
            }
        },
    }
}

_COMMON = (400, 401, 403, 404, 409, 410, 413, 415, 422, 503)


def _check_content_length(request: Request, cap: int) -> None:
    length = request.headers.get("content-length")
    if length is not None:
        try:
            n = int(length)
        except ValueError:
            raise ServiceError("bad_request", "Content-Length is not a number") from None
        if n > cap:
            raise ServiceError("payload_too_large", f"body is {n} bytes, limit {cap}")


async def _capped_body(request: Request, cap: int) -> AsyncGenerator[bytes, None]:
    """The request body's chunks, refused once they add up to more than `cap` bytes: a chunked
    upload has no Content-Length to refuse it by before reading."""
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > cap:
            raise ServiceError("payload_too_large", f"body exceeds {cap} bytes")
        yield chunk


async def read_jpeg_body(request: Request, cap: int) -> bytes:
    """Raw image/jpeg body, refused at the Content-Length or while streaming past `cap`."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type != "image/jpeg":
        raise ServiceError(
            "unsupported_media_type", f"frames are raw image/jpeg bodies, got {content_type or 'none'!r}"
        )
    _check_content_length(request, cap)
    async with aclosing(_capped_body(request, cap)) as body:
        return b"".join([chunk async for chunk in body])


async def read_form(request: Request, cap: int, *, max_files: int, max_part: int, max_fields: int = 8):
    """The multipart body, within `cap` bytes, `max_files` files and `max_fields` text fields
    (beyond one per file)."""
    content_type = request.headers.get("content-type", "").lower()
    if not content_type.startswith("multipart/form-data"):
        raise ServiceError("unsupported_media_type", "send multipart/form-data with an `image` JPEG part")
    _check_content_length(request, cap)
    try:
        async with aclosing(_capped_body(request, cap)) as body:
            parser = MultiPartParser(
                request.headers,
                body,
                max_files=max_files,
                max_fields=max_files + max_fields,
                max_part_size=max_part,
            )
            return await parser.parse()
    except MultiPartException as exc:
        if "maximum size" in exc.message.lower():
            raise ServiceError("payload_too_large", exc.message) from None
        raise ServiceError("bad_request", f"unreadable multipart body: {exc.message}") from None


async def _image_part(form, name: str = "image") -> bytes:
    part = form.get(name)
    if not isinstance(part, UploadFile):
        raise ServiceError("bad_request", f"multipart field `{name}` (a JPEG file) is missing")
    return await part.read()


def _box_field(form) -> str:
    box = form.get("box")
    if not isinstance(box, str):
        raise ServiceError("bad_request", 'multipart field `box` ("x,y,w,h") is missing')
    return box


def _json_list_field(form, name: str) -> list | None:
    raw = form.get(name)
    if raw is None or raw == "":
        return None
    try:
        value = json.loads(raw) if isinstance(raw, str) else None
    except json.JSONDecodeError as exc:
        raise ServiceError("bad_request", f"`{name}` is not JSON: {exc}") from None
    if not isinstance(value, list):
        raise ServiceError("bad_request", f"`{name}` must be a JSON list")
    return value


def _targets_fields(form) -> tuple[str | None, list | None, list | None]:
    """(box, boxes, labels) of a create: `box` once (v1), `box` more than once, or `boxes`."""
    given = [b for b in form.getlist("box") if isinstance(b, str)]
    boxes = _json_list_field(form, "boxes")
    labels = _json_list_field(form, "labels")
    if boxes is not None and given:
        raise ServiceError("bad_request", "give `box` (once per target) or `boxes`, not both")
    if boxes is None and not given:
        raise ServiceError("bad_request", 'multipart field `box` ("x,y,w,h") is missing')
    if boxes is None and len(given) == 1:
        return given[0], None, labels
    return None, boxes if boxes is not None else given, labels


def _config_field(form) -> dict | None:
    raw = form.get("config")
    if raw is None or raw == "":
        return None
    if not isinstance(raw, str):
        raise ServiceError("invalid_config", "config must be a JSON object string")
    try:
        config = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ServiceError("invalid_config", f"config is not JSON: {exc}") from None
    if not isinstance(config, dict):
        raise ServiceError("invalid_config", "config must be a JSON object")
    return config


def _observe(ctx: AppContext, result: dict, replayed: bool, transport="rest") -> None:
    if not replayed:
        ctx.metrics.observe_result(result, transport)


async def _frame_and_box(request: Request, ctx: AppContext):
    """The multipart form of a call that (re)starts a target on a frame, its JPEG and its box."""
    cap = ctx.settings.max_image_bytes
    form = await read_form(request, cap + MULTIPART_OVERHEAD, max_files=1, max_part=cap)
    return form, await _image_part(form), _box_field(form)


def _frame_response(ctx: AppContext, result: dict, replayed: bool) -> JSONBody:
    """A frame's result, counted in the metrics unless it is a replay, which the header names."""
    _observe(ctx, result, replayed)
    return JSONBody(result, headers={"X-Replayed": "true"} if replayed else None)


@router.post(
    "",
    status_code=201,
    response_model=CreatedModel,
    openapi_extra=_CREATE_DOC,
    responses=problem_responses(400, 401, 413, 415, 422, 429, 503),
    summary="Create a session from a first frame and one box or several",
)
async def create_session(
    request: Request, ctx: AppContext = Depends(get_ctx), owner: str | None = Depends(caller)
):
    t_start = time.perf_counter()
    cap = ctx.settings.max_image_bytes
    # `box` may come once per target: room for twice the limit, so that a create over it is
    # answered 422 too_many_targets, not refused as an unreadable body
    fields = 8 + 2 * ctx.settings.max_targets_per_session
    form = await read_form(request, cap + MULTIPART_OVERHEAD, max_files=1, max_part=cap, max_fields=fields)
    jpeg = await _image_part(form)
    box, boxes, labels = _targets_fields(form)
    config = _config_field(form)
    ctx.metrics.frames_received.labels("rest").inc()
    durability = form.get("durability")
    if durability is not None and not isinstance(durability, str):
        raise ServiceError("invalid_config", "durability must be every_frame or checkpoint")
    rec, result = await ctx.manager.create(
        jpeg, box, config, owner=owner, boxes=boxes, labels=labels, durability=durability
    )
    ctx.metrics.sessions_created.inc()
    _observe(ctx, result, False)
    sid = rec.session_id
    body = {
        "session_id": sid,
        "result": result,
        "expires_at": iso_ms(rec.expires_at_ms),
        "stream_url": f"/v1/sessions/{sid}/stream",
    }
    result["latency_ms"]["total"] = round((time.perf_counter() - t_start) * 1000.0, 3)
    return JSONBody(body, status_code=201, headers={"Location": f"/v1/sessions/{sid}"})


@router.get(
    "/{session_id}",
    summary="Session info: config, frame size, last seq and result",
    responses=problem_responses(401, 403, 404, 410, 503),
)
async def get_session(
    session_id: str, ctx: AppContext = Depends(get_ctx), owner: str | None = Depends(caller)
):
    return JSONBody(await ctx.manager.info(session_id, owner=owner))


@router.delete(
    "/{session_id}",
    status_code=204,
    summary="Delete a session (later calls: 410)",
    responses=problem_responses(401, 403, 404, 410, 503),
)
async def delete_session(
    session_id: str, ctx: AppContext = Depends(get_ctx), owner: str | None = Depends(caller)
):
    await ctx.manager.delete(session_id, owner=owner)
    stream = ctx.streams.get(session_id)
    if stream is not None:
        await stream.close_for_gone("deleted")
    return Response(status_code=204)


@router.post(
    "/{session_id}/frames",
    response_model=ResultModel,
    openapi_extra=_JPEG_DOC,
    responses=problem_responses(*_COMMON),
    summary="Track one frame (raw image/jpeg)",
)
async def push_frame(
    session_id: str,
    request: Request,
    seq: int = Query(..., ge=0, le=MAX_SEQ),
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    jpeg = await read_jpeg_body(request, ctx.settings.max_image_bytes)
    t_start = time.perf_counter()
    ctx.metrics.frames_received.labels("rest").inc()
    ctx.rates.take(owner)
    result, replayed = await ctx.manager.push_frame(session_id, seq, jpeg, owner=owner, t_start=t_start)
    return _frame_response(ctx, result, replayed)


@router.post(
    "/{session_id}/frames:batch",
    response_model=BatchModel,
    openapi_extra=_BATCH_DOC,
    responses=problem_responses(*_COMMON),
    summary="Track ordered frames of one session in one call",
)
async def push_batch(
    session_id: str,
    request: Request,
    start_seq: int | None = Query(None, ge=0, le=MAX_SEQ),
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    s = ctx.settings
    cap = s.max_batch_frames * (s.max_image_bytes + 1024)
    form = await read_form(request, cap, max_files=s.max_batch_frames, max_part=s.max_image_bytes)
    images = [p for p in form.getlist("image") if isinstance(p, UploadFile)]
    if not images:
        raise ServiceError("bad_request", "no `image` parts")
    seqs_raw = form.getlist("seq")
    if seqs_raw:
        if len(seqs_raw) != len(images):
            raise ServiceError("bad_request", f"{len(images)} images but {len(seqs_raw)} seqs")
        try:
            seqs = [int(v) for v in seqs_raw]
        except (TypeError, ValueError):
            raise ServiceError("bad_request", "every `seq` must be an integer") from None
    elif start_seq is not None:
        seqs = list(range(start_seq, start_seq + len(images)))
    else:
        raise ServiceError("bad_request", "give one `seq` field per image or ?start_seq=N")
    results: list[dict] = []
    error = None
    for seq, part in zip(seqs, images):
        jpeg = await part.read()
        ctx.metrics.frames_received.labels("rest").inc()
        try:
            ctx.rates.take(owner)
            result, replayed = await ctx.manager.push_frame(
                session_id, seq, jpeg, owner=owner, wait_for_pool=True
            )
        except ServiceError as err:
            if not results:
                raise  # nothing applied: the plain problem response
            from api.problems import problem_body

            ctx.metrics.errors.labels(err.code).inc()
            error = {**problem_body(err, request.url.path), "seq": seq}
            break
        _observe(ctx, result, replayed)
        results.append(result)
    return JSONBody({"results": results, "error": error})


@router.put(
    "/{session_id}/target",
    response_model=ResultModel,
    openapi_extra=_MULTIPART_DOC,
    responses=problem_responses(*_COMMON),
    summary="Re-initialise the target (new box, optionally a new resolution)",
)
async def put_target(
    session_id: str,
    request: Request,
    seq: int = Query(..., ge=0, le=MAX_SEQ),
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    _, jpeg, box = await _frame_and_box(request, ctx)
    t_start = time.perf_counter()
    ctx.metrics.frames_received.labels("rest").inc()
    result, replayed = await ctx.manager.reinit(session_id, seq, jpeg, box, owner=owner, t_start=t_start)
    return _frame_response(ctx, result, replayed)


@router.post(
    "/{session_id}/targets",
    response_model=ResultModel,
    openapi_extra=_ADD_TARGET_DOC,
    responses=problem_responses(*_COMMON),
    summary="Add a target on frame seq (the other targets are tracked on it)",
)
async def add_target(
    session_id: str,
    request: Request,
    seq: int = Query(..., ge=0, le=MAX_SEQ),
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    form, jpeg, box = await _frame_and_box(request, ctx)
    label = form.get("label")
    if label is not None and not isinstance(label, str):
        raise ServiceError("bad_request", "`label` must be a text field")
    t_start = time.perf_counter()
    ctx.metrics.frames_received.labels("rest").inc()
    result, replayed = await ctx.manager.add_target(
        session_id, seq, jpeg, box, owner=owner, label=label or None, t_start=t_start
    )
    return _frame_response(ctx, result, replayed)


@router.put(
    "/{session_id}/targets/{target_id}",
    response_model=ResultModel,
    openapi_extra=_MULTIPART_DOC,
    responses=problem_responses(*_COMMON),
    summary="Re-initialise one target on frame seq (the others are tracked on it)",
)
async def put_one_target(
    session_id: str,
    target_id: str,
    request: Request,
    seq: int = Query(..., ge=0, le=MAX_SEQ),
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    _, jpeg, box = await _frame_and_box(request, ctx)
    t_start = time.perf_counter()
    ctx.metrics.frames_received.labels("rest").inc()
    result, replayed = await ctx.manager.reinit(
        session_id, seq, jpeg, box, owner=owner, target_id=target_id, t_start=t_start
    )
    return _frame_response(ctx, result, replayed)


@router.delete(
    "/{session_id}/targets/{target_id}",
    status_code=204,
    summary="Remove one target (its state is freed at once)",
    responses=problem_responses(401, 403, 404, 409, 410, 503),
)
async def delete_target(
    session_id: str,
    target_id: str,
    ctx: AppContext = Depends(get_ctx),
    owner: str | None = Depends(caller),
):
    await ctx.manager.remove_target(session_id, target_id, owner=owner)
    return Response(status_code=204)
