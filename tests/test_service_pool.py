"""The worker pool with real worker processes: admission control and recovery from a crash."""
from __future__ import annotations

import asyncio
import time

import pytest

from service import step as step_module
from service.errors import ServiceError
from service.pool import WorkerPool


def _sleep_then_pid(seconds: float) -> int:
    import os
    time.sleep(seconds)
    return os.getpid()


@pytest.fixture
async def pool():
    p = WorkerPool(1, max_inflight=1, max_pixels=10**7)
    await p.start()
    yield p
    await p.close()


async def test_saturated_pool_refuses_instead_of_queueing(pool):
    busy = asyncio.create_task(pool.run(_sleep_then_pid, 0.5))
    await asyncio.sleep(0.1)
    with pytest.raises(ServiceError) as err:
        await pool.run(_sleep_then_pid, 0.0)
    assert err.value.code == "overloaded" and err.value.retry_after_s
    # a caller that may wait (a lossless stream) gets the slot once it frees up
    waited = await pool.run(_sleep_then_pid, 0.0, wait=True)
    assert waited == await busy


async def test_crashed_worker_answers_503_and_the_pool_is_rebuilt(pool):
    before = await pool.run(step_module.worker_pid)
    with pytest.raises(ServiceError) as err:
        await pool.run(step_module.crash_worker)
    assert err.value.code == "overloaded"
    for _ in range(200):  # the rebuild runs in the background
        if pool.alive and pool.restarts == 1:
            break
        await asyncio.sleep(0.05)
    after = await pool.run(step_module.worker_pid, wait=True)
    assert pool.restarts == 1 and after != before
