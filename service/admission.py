"""Admission to the worker pool's slots: who runs now, who waits, for how long, and when to retry.

A pool has `slots` places for frames (running, or about to run on the next idle worker). A caller
that finds them all taken either

- is refused at once (`wait=False`: realtime WebSocket frames, where a newer frame will replace
  this one anyway: drop, do not queue), or
- waits in one FIFO queue shared by every session (`wait=True`: REST calls, session creates,
  lossless streams, batches). The queue is bounded in entries (`queue_max`; a caller finding it
  full is refused at once) and in time (`wait_s`; a caller still waiting then is refused).

A freed slot is handed straight to the oldest waiter, so a newcomer can never overtake the queue.
Every refusal is a 503 `overloaded` whose Retry-After is the time the queue in front of a retry
needs at the drain rate measured over the last few seconds of completed frames.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable

from service.errors import ServiceError

RATE_WINDOW_S = 5.0  # completions older than this say nothing about the drain rate now
RATE_SAMPLES = 256  # completions remembered for the drain rate (bounded memory)
MAX_RETRY_AFTER_S = 60.0

# observe(outcome, waited_s): "admitted" (waited_s may be 0), "timed_out", "queue_full", "busy",
# "closed". The API layer turns these into Prometheus metrics.
Observer = Callable[[str, float], None]


class Admission:
    def __init__(self, slots: int, *, queue_max: int, wait_s: float, observe: Observer | None = None):
        if slots < 1:
            raise ValueError("an admission needs at least one slot")
        self.slots = slots
        self.queue_max = queue_max
        self.wait_s = wait_s
        self._observe = observe if observe is not None else (lambda outcome, waited_s: None)
        self._free = slots
        # Each waiter is a future resolved exactly once: True = handed a slot, False = refused
        # (deadline, shutdown). A cancelled caller's future is cancelled and skipped.
        self._waiters: deque[asyncio.Future[bool]] = deque()
        self._completed_at: deque[float] = deque(maxlen=RATE_SAMPLES)
        self._closed = False

    # ------------------------------------------------------------------ state

    @property
    def queued(self) -> int:
        """Callers waiting for a slot now."""
        return len(self._waiters)

    @property
    def busy(self) -> int:
        """Slots taken now."""
        return self.slots - self._free

    def drain_rate(self) -> float | None:
        """Completed frames per second over the last RATE_WINDOW_S, or None without two samples."""
        now = time.monotonic()
        while self._completed_at and now - self._completed_at[0] > RATE_WINDOW_S:
            self._completed_at.popleft()
        if len(self._completed_at) < 2:
            return None
        span = self._completed_at[-1] - self._completed_at[0]
        return (len(self._completed_at) - 1) / span if span > 0 else None

    def retry_after_s(self) -> float:
        """How long a caller refused now should wait: the queue now, plus itself, at the
        measured drain rate (the configured wait when there is no rate to go by yet)."""
        rate = self.drain_rate()
        if rate is None:
            return max(1.0, self.wait_s)
        return min(MAX_RETRY_AFTER_S, (len(self._waiters) + 1) / rate)

    # ------------------------------------------------------------------ entering and leaving

    async def enter(self, *, wait: bool) -> float:
        """Take a slot (call `leave()` after); returns the seconds waited for it. Raises
        ServiceError `overloaded` when refused."""
        if self._closed:
            raise self._refuse("closed", "the worker pool is shut down")
        if self._free > 0 and not self._waiters:
            self._free -= 1
            self._observe("admitted", 0.0)
            return 0.0
        if not wait:
            raise self._refuse("busy", f"all {self.slots} worker slots are busy")
        if len(self._waiters) >= self.queue_max:
            raise self._refuse(
                "queue_full", f"all {self.slots} worker slots are busy and {self.queue_max} requests wait"
            )
        return await self._wait_in_queue()

    async def _wait_in_queue(self) -> float:
        loop = asyncio.get_running_loop()
        granted: asyncio.Future[bool] = loop.create_future()
        self._waiters.append(granted)
        started = time.monotonic()
        deadline = loop.call_later(self.wait_s, self._expire, granted)
        try:
            ok = await granted
        except asyncio.CancelledError:
            # The caller went away (client disconnected). If the slot was handed over in the
            # same instant, pass it on; otherwise just leave the queue.
            if granted.done() and not granted.cancelled() and granted.result():
                self.leave(completed=False)
            else:
                self._discard(granted)
            raise
        finally:
            deadline.cancel()
        waited = time.monotonic() - started
        if ok:
            self._observe("admitted", waited)
            return waited
        if self._closed:
            raise self._refuse("closed", "the worker pool is shut down")
        raise self._refuse("timed_out", f"no worker slot freed within {self.wait_s:g} s", waited_s=waited)

    def leave(self, *, completed: bool = True) -> None:
        """Give a slot back: to the oldest caller still waiting, else to the free pool.
        `completed`: a frame finished in it (counts toward the drain rate)."""
        if completed:
            self._completed_at.append(time.monotonic())
        while self._waiters:
            granted = self._waiters.popleft()
            if not granted.done():
                granted.set_result(True)
                return
        self._free = min(self.slots, self._free + 1)

    def close(self) -> None:
        """Refuse every waiter and every later caller (pool shutdown)."""
        self._closed = True
        while self._waiters:
            granted = self._waiters.popleft()
            if not granted.done():
                granted.set_result(False)

    # ------------------------------------------------------------------ helpers

    def _expire(self, granted: asyncio.Future[bool]) -> None:
        if not granted.done():
            self._discard(granted)
            granted.set_result(False)

    def _discard(self, granted: asyncio.Future[bool]) -> None:
        try:
            self._waiters.remove(granted)
        except ValueError:
            pass  # already handed a slot or expired

    def _refuse(self, outcome: str, detail: str, waited_s: float = 0.0) -> ServiceError:
        self._observe(outcome, waited_s)
        return ServiceError("overloaded", detail, retry_after_s=self.retry_after_s())
