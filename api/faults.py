"""Test-only fault injection, kept out of the service's settings (`api.settings`).

The reliability tests need a frame that is reliably "in flight" (a replica killed mid-frame, an
overloaded pool, two replicas racing), so they make every step sleep inside the worker. That knob
must never be mistaken for a tuning setting, so it has its own prefix, TRACKER_TEST_, appears in
no settings table, and the service logs a warning at startup whenever it is on.

    TRACKER_TEST_STEP_DELAY_MS=1000   every step sleeps 1 s in the worker (0 = off, the default)
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class FaultInjection(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRACKER_TEST_", extra="ignore")

    step_delay_ms: int = Field(0, ge=0)

    @property
    def active(self) -> bool:
        return self.step_delay_ms > 0
