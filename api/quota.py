"""Fair sharing between API keys: a frame-rate limit per key, on this replica.

A token bucket per API key (its owner fingerprint): `rate` frames per second on average, bursts of
up to `burst` frames. A frame that finds the bucket empty is refused with 429 `rate_limited` and a
Retry-After of the time until the next token, before it reaches the store or a worker, so one
key's flood costs the others almost nothing. Realtime WebSocket streams drop such a frame instead
(`dropped`, reason `rate_limited`), as they drop frames the pool has no room for.

The limit is per replica: behind nginx a key's sessions hash over the replicas, so with N
replicas a key gets at most N x rate. The other half of fair sharing, the live-session quota per
key, is exact across replicas: the store counts it (TRACKER_KEY_MAX_SESSIONS). Without API keys
(auth off) every caller is the same anonymous one and neither limit applies.
"""

from __future__ import annotations

import math
import time

from service.errors import ServiceError


class KeyRateLimit:
    def __init__(self, rate: float, burst: int):
        """`rate`: frames per second per key, 0 = off; `burst`: bucket size, 0 = one second's worth."""
        self.rate = rate
        self.burst = float(burst or max(1, math.ceil(rate)))
        # owner -> (tokens, monotonic time of the last update); one entry per configured key
        self._buckets: dict[str, tuple[float, float]] = {}

    def take(self, owner: str | None, frames: int = 1) -> None:
        """Spend `frames` tokens of `owner`'s bucket, or raise 429 rate_limited (nothing spent)."""
        if self.rate <= 0 or owner is None:
            return
        now = time.monotonic()
        tokens, last = self._buckets.get(owner, (self.burst, now))
        tokens = min(self.burst, tokens + (now - last) * self.rate)
        if tokens < frames:
            self._buckets[owner] = (tokens, now)
            raise ServiceError(
                "rate_limited",
                f"this API key sends more than {self.rate:g} frames/s (TRACKER_KEY_FRAME_RATE)",
                retry_after_s=(frames - tokens) / self.rate,
            )
        self._buckets[owner] = (tokens - frames, now)
