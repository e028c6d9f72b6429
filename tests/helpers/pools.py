"""A real worker pool for the tests that drive `SessionManager` in-process."""

from __future__ import annotations

import contextlib

from api.settings import Settings
from service.pool import WorkerPool


@contextlib.asynccontextmanager
async def one_worker_pool(settings: Settings | None = None):
    """One started worker, two frames in flight, a 10 s step limit, a short admission queue;
    closed afterwards."""
    settings = settings or Settings()
    pool = WorkerPool(
        1, max_inflight=2, max_pixels=settings.max_pixels, max_tasks_per_child=None,
        step_timeout_s=10.0, queue_max=8, queue_wait_s=5.0,
    )  # fmt: skip
    await pool.start()
    try:
        yield pool
    finally:
        await pool.close()
