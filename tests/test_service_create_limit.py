"""The session limit is decided before any tracker work, counting the creates under way: a burst
of creates larger than the room gets its 429s at once, not after an init each (a real worker
pool and the embedded memory store)."""

from __future__ import annotations

import asyncio
import time

from api.settings import Settings
from service.errors import ServiceError
from service.pool import WorkerPool
from service.sessions import SessionManager
from service.stores.memory import MemoryStore

STEP_DELAY_MS = 400


async def test_creates_beyond_the_room_are_refused_at_once_while_the_others_queue(jpeg_sequence):
    seq = jpeg_sequence
    settings = Settings(max_sessions=2)
    pool = WorkerPool(
        1,
        max_inflight=1,
        max_pixels=settings.max_pixels,
        max_tasks_per_child=None,
        step_timeout_s=settings.step_timeout_s,
        queue_max=settings.admission_queue,
        queue_wait_s=10.0,
    )
    await pool.start()
    try:
        manager = SessionManager(
            MemoryStore(tombstone_grace_ms=int(settings.tombstone_grace_s * 1000)),
            pool,
            settings.session_limits(),
            step_delay_ms=STEP_DELAY_MS,
        )

        async def create():
            t0 = time.monotonic()
            try:
                await manager.create(seq.frames[0], list(seq.first_box), {"preset": "baseline"}, owner=None)
                return "created", time.monotonic() - t0
            except ServiceError as err:
                return err.code, time.monotonic() - t0

        outcomes = await asyncio.gather(*(create() for _ in range(5)))
    finally:
        await pool.close()
    codes = sorted(code for code, _ in outcomes)
    assert codes == ["created"] * 2 + ["too_many_sessions"] * 3, outcomes
    # the two that fit queued for the one worker; the refused ones never waited for it
    assert all(s < STEP_DELAY_MS / 1000 / 2 for code, s in outcomes if code == "too_many_sessions"), outcomes
    assert max(s for code, s in outcomes if code == "created") >= 2 * STEP_DELAY_MS / 1000, outcomes
    assert await manager.store.count() == 2
