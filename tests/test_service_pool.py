"""The worker pool with real worker processes: a real step, admission control, and recovery from
a crashed or hung worker."""
from __future__ import annotations

import asyncio

import pytest

from service.errors import ServiceError
from service.pool import WorkerPool


@pytest.fixture
async def pool():
    p = WorkerPool(1, max_inflight=1, max_pixels=10**7, step_timeout_s=5.0)
    await p.start()
    yield p
    await p.close()


async def test_step_runs_the_tracker_in_the_worker(pool, jpeg_sequence):
    seq = jpeg_sequence
    state, out = await pool.step(None, seq.frames[0], {"op": "init", "box": list(seq.first_box),
                                                       "config": {"preset": "baseline"}})
    assert out["state"] == "initialized" and len(state) == out["state_bytes"]
    state2, out2 = await pool.step(state, seq.frames[1], {"op": "update"})
    assert out2["state"] in ("tracking", "uncertain", "lost") and out2["age"] == 1
    assert {"queue", "decode", "track", "state_codec", "worker"} <= set(out2["latency_ms"])
    _, bad = await pool.step(state2, seq.frames[2][:300], {"op": "update"})
    assert bad["error"]["code"] == "invalid_image"


async def test_saturated_pool_refuses_instead_of_queueing(pool, jpeg_frame):
    slow = {"op": "init", "box": [200, 150, 17, 50], "config": {"preset": "baseline"},
            "delay_ms": 600}
    busy = asyncio.create_task(pool.step(None, jpeg_frame, slow))
    await asyncio.sleep(0.2)
    with pytest.raises(ServiceError) as err:
        await pool.ping(wait=False)
    assert err.value.code == "overloaded" and err.value.retry_after_s
    # a caller that may wait (a lossless stream) gets the slot once it frees up
    assert await pool.ping(wait=True) > 0
    assert (await busy)[1]["state"] == "initialized"


async def test_crashed_worker_answers_503_and_is_replaced(pool):
    before = await pool.ping()
    with pytest.raises(ServiceError) as err:
        await pool.call({"op": "crash"})
    assert err.value.code == "overloaded"
    assert not pool.alive  # readiness flips while the replacement starts
    after = await pool.ping(wait=True)
    assert after != before and pool.restarts == 1
    for _ in range(100):
        if pool.alive:
            break
        await asyncio.sleep(0.05)
    assert pool.alive


async def test_hung_step_times_out_and_the_worker_is_replaced(jpeg_frame):
    pool = WorkerPool(1, max_pixels=10**7, step_timeout_s=0.5)
    await pool.start()
    try:
        before = await pool.ping()
        hang = {"op": "init", "box": [200, 150, 17, 50], "delay_ms": 5000}
        with pytest.raises(ServiceError) as err:
            await pool.step(None, jpeg_frame, hang)
        assert err.value.code == "overloaded" and "longer than" in err.value.detail
        assert await pool.ping(wait=True) != before
    finally:
        await pool.close()


async def test_cancelled_caller_leaves_the_worker_usable(pool, jpeg_frame):
    slow = {"op": "init", "box": [200, 150, 17, 50], "config": {"preset": "baseline"},
            "delay_ms": 400}
    task = asyncio.create_task(pool.step(None, jpeg_frame, slow))
    await asyncio.sleep(0.1)
    task.cancel()
    pid = await pool.ping(wait=True)  # the orphaned reply was drained, not read by us
    assert pid > 0 and pool.restarts == 0
