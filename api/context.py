"""What every route needs, built once per app: settings, store, pool, manager, auth, metrics."""

from __future__ import annotations

from dataclasses import dataclass, field

from fastapi import Request

from api.auth import ApiKeyAuth
from api.metrics import ServiceMetrics
from api.quota import KeyRateLimit
from api.settings import Settings
from service.pool import WorkerPool
from service.sessions import SessionManager
from service.stores.base import SessionStore


@dataclass
class AppContext:
    settings: Settings
    store: SessionStore
    pool: WorkerPool
    manager: SessionManager
    auth: ApiKeyAuth
    metrics: ServiceMetrics
    rates: KeyRateLimit
    streams: dict = field(default_factory=dict)  # session id -> live StreamConnection
    draining: bool = False


def get_ctx(request: Request) -> AppContext:
    return request.app.state.ctx


def caller(request: Request) -> str | None:
    """The caller's owner fingerprint, or 401; the one auth check every REST route goes through."""
    ctx: AppContext = request.app.state.ctx
    return ctx.auth.authenticate(request.headers)
