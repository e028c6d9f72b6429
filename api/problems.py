"""RFC 9457 problem+json responses with a stable `code`, and the handlers that produce them."""

from __future__ import annotations

import logging
import secrets

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import iter_route_contexts
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match

from service.errors import PROBLEM_CODES, ServiceError

log = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
_STATUS_CODES = {
    404: "not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
    415: "unsupported_media_type",
    400: "bad_request",
    401: "unauthenticated",
    403: "forbidden",
    503: "overloaded",
}


def problem_body(err: ServiceError, instance: str) -> dict:
    body = {
        "type": f"urn:astabscf:problem:{err.code}",
        "title": err.title,
        "status": err.status,
        "detail": err.detail,
        "instance": instance,
        "code": err.code,
    }
    body.update({k: v for k, v in err.extra.items() if v is not None})
    return body


def problem_response(err: ServiceError, instance: str, headers: dict | None = None) -> Response:
    headers = dict(headers or {})
    if err.retry_after_header is not None:
        headers["Retry-After"] = str(err.retry_after_header)
    if err.code == "unsupported_media_type":
        headers["Accept"] = "image/jpeg"
    if err.code == "unauthenticated":
        headers["WWW-Authenticate"] = 'Bearer realm="tracker"'
    return Response(
        orjson.dumps(problem_body(err, instance)),
        status_code=err.status,
        media_type=PROBLEM_MEDIA_TYPE,
        headers=headers,
    )


def install_problem_handlers(app: FastAPI, on_error=None) -> None:
    """Every error leaves as problem+json; `on_error(code)` counts them (metrics)."""

    def respond(err: ServiceError, request: Request, headers: dict | None = None) -> Response:
        if on_error is not None:
            on_error(err.code)
        return problem_response(err, request.url.path, headers)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return respond(exc, request)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        parts = []
        for e in exc.errors():
            where = ".".join(str(p) for p in e.get("loc", ()))
            parts.append(f"{where}: {e.get('msg')}")
        return respond(ServiceError("bad_request", "; ".join(parts)), request)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        code = _STATUS_CODES.get(exc.status_code)
        if code is None:
            code = "bad_request" if exc.status_code < 500 else "internal"
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        headers = None
        if exc.status_code == 405:  # RFC 9110: a 405 names the methods the path does allow
            headers = {"Allow": ", ".join(allowed_methods(request))}
        return respond(ServiceError(code, detail), request, headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        incident = secrets.token_hex(8)
        log.exception("internal error %s on %s", incident, request.url.path)
        err = ServiceError("internal", f"unexpected server error (incident {incident})")
        if on_error is not None:
            on_error(err.code)
        return problem_response(err, f"{request.url.path}#incident-{incident}")


def allowed_methods(request: Request) -> list[str]:
    """Every method some HTTP route declares for the request's path (the router's own 405 names
    only the first route matching the path, and FastAPI makes one route per method)."""
    methods: set[str] = set()
    for route in iter_route_contexts(request.app.routes):  # included routers flattened
        if route.methods and route.matches(request.scope)[0] != Match.NONE:
            methods |= route.methods
    return sorted(methods)


assert set(_STATUS_CODES.values()) <= set(PROBLEM_CODES)
