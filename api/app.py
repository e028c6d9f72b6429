"""The FastAPI app factory: routes, WebSocket, problem+json errors, lifespan of store and pool."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse

from api import __version__, routes_ops, routes_sessions
from api.auth import ApiKeyAuth
from api.context import AppContext
from api.faults import FaultInjection
from api.metrics import ServiceMetrics
from api.problems import install_problem_handlers
from api.quota import KeyRateLimit
from api.settings import Settings
from api.ws import routes as ws_routes
from api.ws.messages import CLOSE_GOING_AWAY
from api.ws.transport import KeepServerSend
from service.pool import WorkerPool
from service.sessions import SessionManager
from service.stores import open_store

log = logging.getLogger(__name__)
STATIC_DIR = Path(__file__).resolve().parent / "static"


def create_app(
    settings: Settings | None = None,
    faults: FaultInjection | None = None,
    launched_workers: list | None = None,
) -> FastAPI:
    """`launched_workers`: worker processes `python -m api` started before importing this
    (`service.pool.launch_worker`), for the pool to take instead of starting its own."""
    settings = settings or Settings()
    faults = faults or FaultInjection()
    metrics = ServiceMetrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        import core  # noqa: F401 - import the tracker once now, not inside the first request

        store = open_store(
            settings.redis_url,
            tombstone_grace_ms=int(settings.tombstone_grace_s * 1000),
            prefix=settings.redis_prefix,
            socket_timeout_s=settings.redis_timeout_s,
        )
        pool = WorkerPool(
            settings.pool_size,
            max_inflight=settings.effective_max_inflight,
            max_pixels=settings.max_pixels,
            max_tasks_per_child=settings.max_tasks_per_child or None,
            step_timeout_s=settings.step_timeout_s,
            queue_max=settings.admission_queue,
            queue_wait_s=settings.admission_wait_s,
            on_admission=metrics.observe_admission,
        )
        await pool.start(launched_workers)
        manager = SessionManager(store, pool, settings.session_limits(), step_delay_ms=faults.step_delay_ms)
        ctx = AppContext(
            settings=settings,
            store=store,
            pool=pool,
            manager=manager,
            auth=ApiKeyAuth(settings.api_key_list),
            metrics=metrics,
            rates=KeyRateLimit(settings.key_frame_rate, settings.key_frame_burst),
        )
        app.state.ctx = ctx
        log.info(
            "tracker service %s: store=%s pool=%d auth=%s",
            __version__,
            store.kind,
            settings.pool_size,
            ctx.auth.mode,
        )
        if settings.redis_url and not ctx.auth.enabled:
            # A shared Redis means several replicas, i.e. a deployment others can reach; auth off
            # is meant only for the embedded single-machine mode.
            log.warning(
                "AUTHENTICATION IS OFF with a shared state store (TRACKER_REDIS_URL set, "
                "TRACKER_API_KEYS empty): anyone who reaches this port can create, read "
                "and delete every session. Set TRACKER_API_KEYS for a shared deployment."
            )
        if faults.active:
            log.warning(
                "TEST-ONLY FAULT INJECTION is on: every step sleeps %d ms (TRACKER_TEST_STEP_DELAY_MS)",
                faults.step_delay_ms,
            )
        flusher = asyncio.get_running_loop().create_task(
            _flush_idle_checkpoints(manager, settings.checkpoint_ms)
        )
        try:
            yield
        finally:
            ctx.draining = True
            flusher.cancel()
            for conn in list(ctx.streams.values()):
                await conn.stop(CLOSE_GOING_AWAY, "server shutting down")
            await asyncio.sleep(0)
            # the frames the streams had started run to their commit: flushed after them, a
            # session's live tracker is the one its last commit names
            await manager.settle(settings.step_timeout_s + 2.0)
            # `checkpoint` sessions: what the workers hold beyond the last checkpoint is saved
            # before they go, so a clean restart or scale-down resumes every session exactly.
            flushed = await manager.flush_checkpoints(0)
            if flushed:
                log.info("saved the live state of %d checkpoint sessions", flushed)
            await pool.close()
            await store.close()

    app = FastAPI(
        title="ASTABSCF tracking service",
        version=__version__,
        lifespan=lifespan,
        description="Single-object tracking sessions over REST and WebSocket. Wire contract: "
        "docs/api.md. Errors are application/problem+json with a stable `code`.",
    )
    install_problem_handlers(app, on_error=lambda code: metrics.errors.labels(code).inc())
    app.add_middleware(KeepServerSend)  # lets a stalled WebSocket client be disconnected
    app.include_router(routes_ops.router)
    app.include_router(routes_sessions.router)
    app.include_router(ws_routes.router)

    add_demo_page_routes(app)
    return app


async def _flush_idle_checkpoints(manager: SessionManager, checkpoint_ms: int) -> None:
    """Durability `checkpoint` promises a full-state commit every T ms; a stream that stops
    sending frames between checkpoints gets it here, once it has been idle for T."""
    while True:
        await asyncio.sleep(max(0.05, checkpoint_ms / 2000.0))
        try:
            await manager.flush_checkpoints(checkpoint_ms)
        except Exception:  # never let the loop die; the next round tries again
            log.exception("flushing idle checkpoints failed")


def add_demo_page_routes(app: FastAPI) -> None:
    """One GET (and HEAD, as StaticFiles had) route per file of the demo page, `/` for index.html.

    Not a StaticFiles mount at `/`: a mount there matches every path, so a wrong method on an
    API path (TRACE, PATCH /v1/sessions, ...) would reach the mount and get its 405 with a wrong
    `Allow: GET, HEAD` instead of the router's 405 for that path."""
    if not (STATIC_DIR / "index.html").is_file():
        return
    for file in sorted(p for p in STATIC_DIR.rglob("*") if p.is_file()):
        relative = file.relative_to(STATIC_DIR).as_posix()
        for path in ["/", "/index.html"] if relative == "index.html" else [f"/{relative}"]:
            app.add_api_route(path, _file_endpoint(file), methods=["GET", "HEAD"], include_in_schema=False)


def _file_endpoint(file: Path):
    async def serve_file():
        return FileResponse(file)

    return serve_file
