"""The pool's admission (service.admission) on its own: FIFO hand-over across callers, the bounds
in entries and in time, realtime refusal, cancellation, shutdown, and a Retry-After that follows
the measured drain rate."""

from __future__ import annotations

import asyncio
import time

import pytest

from service.admission import Admission
from service.errors import ServiceError


class Outcomes(list):
    def __call__(self, outcome: str, waited_s: float) -> None:
        self.append((outcome, waited_s))


def admission(slots=1, queue_max=8, wait_s=1.0):
    seen = Outcomes()
    return Admission(slots, queue_max=queue_max, wait_s=wait_s, observe=seen), seen


async def test_free_slots_are_taken_at_once_then_callers_queue():
    adm, seen = admission(slots=2)
    assert await adm.enter(wait=True) == 0.0
    assert await adm.enter(wait=False) == 0.0
    assert adm.busy == 2 and adm.queued == 0
    waiter = asyncio.create_task(adm.enter(wait=True))
    await asyncio.sleep(0.05)
    assert adm.queued == 1 and not waiter.done()
    adm.leave()
    waited = await waiter
    assert 0.04 < waited < 0.5 and adm.busy == 2 and adm.queued == 0
    assert [o for o, _ in seen] == ["admitted"] * 3


async def test_the_queue_is_fifo_and_a_newcomer_cannot_overtake_it():
    adm, _ = admission(slots=1)
    await adm.enter(wait=True)
    order: list[int] = []

    async def caller(i):
        await adm.enter(wait=True)
        order.append(i)

    tasks = []
    for i in range(5):
        tasks.append(asyncio.create_task(caller(i)))
        await asyncio.sleep(0.01)
    # a realtime caller arriving now is refused although a slot is about to free
    with pytest.raises(ServiceError) as err:
        await adm.enter(wait=False)
    assert err.value.code == "overloaded" and "busy" in err.value.detail
    for _ in range(5):
        adm.leave()
        await asyncio.sleep(0.01)
    await asyncio.gather(*tasks)
    assert order == [0, 1, 2, 3, 4]


async def test_a_full_queue_refuses_at_once():
    adm, seen = admission(slots=1, queue_max=2)
    await adm.enter(wait=True)
    waiters = [asyncio.create_task(adm.enter(wait=True)) for _ in range(2)]
    await asyncio.sleep(0.01)
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as err:
        await adm.enter(wait=True)
    assert time.monotonic() - t0 < 0.05
    assert err.value.code == "overloaded" and err.value.retry_after_s >= 1
    assert seen[-1][0] == "queue_full"
    for _ in range(3):
        adm.leave()
    await asyncio.gather(*waiters)


async def test_a_waiter_is_refused_at_its_deadline_and_leaves_the_queue():
    adm, seen = admission(slots=1, wait_s=0.2)
    await adm.enter(wait=True)
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as err:
        await adm.enter(wait=True)
    elapsed = time.monotonic() - t0
    assert 0.19 < elapsed < 0.4, elapsed
    assert err.value.code == "overloaded" and "0.2 s" in err.value.detail
    assert adm.queued == 0 and seen[-1][0] == "timed_out" and seen[-1][1] >= 0.19
    adm.leave()  # the slot goes back to the free pool, not to the expired waiter
    assert adm.busy == 0


async def test_a_cancelled_waiter_gives_up_its_place_and_never_holds_a_slot():
    adm, _ = admission(slots=1)
    await adm.enter(wait=True)
    gone = asyncio.create_task(adm.enter(wait=True))
    stays = asyncio.create_task(adm.enter(wait=True))
    await asyncio.sleep(0.01)
    gone.cancel()
    await asyncio.sleep(0.01)
    assert adm.queued == 1
    adm.leave()
    await stays
    adm.leave()
    assert adm.busy == 0


async def test_a_slot_handed_to_a_caller_cancelled_in_the_same_instant_is_passed_on():
    adm, _ = admission(slots=1)
    await adm.enter(wait=True)
    first = asyncio.create_task(adm.enter(wait=True))
    second = asyncio.create_task(adm.enter(wait=True))
    await asyncio.sleep(0.01)
    adm.leave()  # resolves `first`'s future ...
    first.cancel()  # ... and its caller goes away before it ran again
    with pytest.raises(asyncio.CancelledError):
        await first
    await asyncio.wait_for(second, 1.0)
    adm.leave()
    assert adm.busy == 0 and adm.queued == 0


async def test_close_refuses_waiters_and_later_callers():
    adm, seen = admission(slots=1)
    await adm.enter(wait=True)
    waiter = asyncio.create_task(adm.enter(wait=True))
    await asyncio.sleep(0.01)
    adm.close()
    with pytest.raises(ServiceError, match="shut down"):
        await waiter
    with pytest.raises(ServiceError, match="shut down"):
        await adm.enter(wait=True)
    assert [o for o, _ in seen][-2:] == ["closed", "closed"]


async def test_retry_after_follows_the_drain_rate():
    adm, _ = admission(slots=1, queue_max=64, wait_s=2.0)
    assert adm.drain_rate() is None and adm.retry_after_s() == 2.0  # nothing measured yet
    await adm.enter(wait=True)
    waiters = [asyncio.create_task(adm.enter(wait=True)) for _ in range(40)]
    for _ in range(10):  # 10 completions 20 ms apart: ~50 per second
        await asyncio.sleep(0.02)
        adm.leave()
    await asyncio.sleep(0)
    rate = adm.drain_rate()
    assert 25 < rate < 60, rate
    queued = adm.queued
    assert queued == 30
    assert adm.retry_after_s() == pytest.approx((queued + 1) / rate)
    for _ in range(31):
        adm.leave()
    await asyncio.gather(*waiters)
