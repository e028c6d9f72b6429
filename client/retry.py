"""When the clients retry a call, and how long they wait between tries (tenacity does the rest).

What is retried:
- `503` (overloaded, state store unavailable) and `429` (too many sessions): the server says so
  only for work it did not apply, so any call may be sent again, a create included;
- a connection that could not be opened (refused, connect timeout): nothing reached the server;
- a connection that broke after the request went out (reset, read timeout) only for idempotent
  calls: a frame push or re-init (the same `seq` again is answered from the stored result, never
  tracked twice) and GETs. A create is not retried then: the server may have created the
  session, and a second create would make a second one;
- `502` / `504` from a proxy in front of the service (no replica answered, or not in time): as
  a broken connection, idempotent calls only.

How long between tries: never sooner than the server's Retry-After, plus full jitter over an
exponential ceiling (uniform in [0, min(max_backoff_s, backoff_s * 2**(n-1))] before try n+1),
so clients refused together do not all come back in the same instant. No try starts past the
total deadline: a wait that would end beyond it is not taken and the last error is raised.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tenacity import RetryCallState, retry_if_exception, stop_after_attempt, stop_before_delay

from .errors import GatewayError, RateLimitedError, TrackerClientError, TransportError, UnavailableError

log = logging.getLogger("client.retry")


@dataclass(frozen=True)
class RetryNotice:
    """One retry about to happen (what `on_retry` is given)."""

    call: str  # e.g. "POST /v1/sessions"
    attempt: int  # the attempt that failed; 1 = the first call
    delay_s: float  # the wait before the next attempt
    error: BaseException

    def __str__(self) -> str:
        error = str(self.error)  # transport errors already start with the call
        what = error if error.startswith(self.call) else f"{self.call}: {error}"
        return f"{what}; retrying in {self.delay_s:.1f} s (attempt {self.attempt + 1})"


@dataclass(frozen=True)
class RetryPolicy:
    """Retry settings of a client; `RetryPolicy(max_attempts=1)` (NO_RETRY) turns retries off."""

    deadline_s: float = 30.0  # total time for one call, every try and wait included
    max_attempts: int = 10
    backoff_s: float = 0.25  # ceiling of the first jittered wait; doubles per retry
    max_backoff_s: float = 4.0
    on_retry: Callable[[RetryNotice], None] | None = None  # e.g. show it to a person

    @staticmethod
    def retryable(exc: BaseException, *, idempotent: bool) -> bool:
        if isinstance(exc, (UnavailableError, RateLimitedError)):
            return True
        if isinstance(exc, TransportError):
            return idempotent or not exc.request_sent
        if isinstance(exc, GatewayError):  # a proxy found no replica: as a broken connection
            return idempotent
        return False

    def delay_s(self, attempt: int, exc: BaseException | None) -> float:
        """The wait after failed attempt number `attempt` (1-based)."""
        ceiling = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        retry_after = getattr(exc, "retry_after_s", None) or 0.0
        return retry_after + random.uniform(0.0, ceiling)

    def attempt_timeout(self, started: float, timeout: float, *, idempotent: bool = True) -> float:
        """The HTTP timeout for a try starting now: the client's, cut to what the deadline leaves
        for a call that may be sent again. A call that may not (a create) keeps the client's
        whole timeout: given up on while the server works on it, it would leave a session behind
        that nobody knows of (it counts against the quotas until its TTL)."""
        if not idempotent:
            return timeout
        return max(0.1, min(timeout, self.deadline_s - (time.monotonic() - started)))

    def tenacity_options(self, call: str, *, idempotent: bool) -> dict[str, Any]:
        """Keyword arguments for tenacity.Retrying / AsyncRetrying around one call."""

        def wait(state: RetryCallState) -> float:
            return self.delay_s(state.attempt_number, _error(state))

        def before_sleep(state: RetryCallState) -> None:
            delay = state.next_action.sleep if state.next_action is not None else 0.0
            notice = RetryNotice(call, state.attempt_number, delay, _error(state))
            log.info("%s", notice)
            if self.on_retry is not None:
                self.on_retry(notice)

        return {
            "stop": stop_after_attempt(self.max_attempts) | stop_before_delay(self.deadline_s),
            "wait": wait,
            "retry": retry_if_exception(lambda exc: self.retryable(exc, idempotent=idempotent)),
            "before_sleep": before_sleep,
            "reraise": True,  # the caller sees the last typed error, not tenacity's RetryError
        }


def _error(state: RetryCallState) -> TrackerClientError | BaseException | None:
    return state.outcome.exception() if state.outcome is not None else None


DEFAULT_RETRY = RetryPolicy()
NO_RETRY = RetryPolicy(max_attempts=1)
