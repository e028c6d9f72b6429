"""Operations: /healthz (liveness), /readyz (store, pool, not draining), /metrics, /v1/info."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from starlette.responses import Response

from api import __version__
from api.context import AppContext, get_ctx
from api.responses import JSONBody

router = APIRouter(tags=["operations"])


class PrometheusText(Response):
    """The Prometheus text exposition format; as the response class it also puts this media
    type (not application/json) into the OpenAPI document."""

    media_type = "text/plain; version=0.0.4"
    charset = "utf-8"


@router.get("/healthz", summary="Liveness: the event loop runs (never touches the store)")
async def healthz():
    return JSONBody({"status": "ok"})


@router.get("/readyz", summary="Readiness: state store answers, worker pool alive, not draining")
async def readyz(ctx: AppContext = Depends(get_ctx)):
    checks = {"store": await ctx.store.ping(), "pool": ctx.pool.alive, "accepting": not ctx.draining}
    ready = all(checks.values())
    return JSONBody(
        {"status": "ready" if ready else "not_ready", "checks": checks},
        status_code=200 if ready else 503,
        headers=None if ready else {"Retry-After": "1"},
    )


@router.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=PrometheusText)
async def metrics(ctx: AppContext = Depends(get_ctx)):
    m = ctx.metrics
    m.inflight.set(ctx.pool.inflight)
    m.queued.set(ctx.pool.admission.queued)
    m.drain_rate.set(ctx.pool.admission.drain_rate() or 0.0)
    m.pool_size.set(ctx.pool.size)
    m.pool_restarts.set(ctx.pool.restarts)
    m.pool_affinity_hits.set(ctx.pool.affinity_hits)
    m.pool_early_answers.set(ctx.pool.early_answers)
    m.pool_queued_behind_learning.set(ctx.pool.queued_behind_learning)
    m.ws_connections.set(len(ctx.streams))
    return PrometheusText(m.render())


@router.get("/v1/info", summary="Version, store kind, limits")
async def info(ctx: AppContext = Depends(get_ctx)):
    s = ctx.settings
    return JSONBody(
        {
            "service": "astabscf-tracking",
            "version": __version__,
            "api": "v1",
            "store": ctx.store.kind,
            "pool_size": s.pool_size,
            "auth": ctx.auth.enabled,
            "auth_mode": ctx.auth.mode,
            "limits": s.public_limits(),
            "ws_modes": ["realtime", "lossless"],
            "ws_ping_interval_s": s.ws_ping_interval_s,
        }
    )
