"""Each limit is defined once, in api.settings, and reaches the part that enforces it.

And the test-only step delay is no production setting (api.faults).
"""

from __future__ import annotations

import time

import pytest

from api.faults import FaultInjection
from api.settings import Settings

from helpers.rest import FAST_CONFIG, create_sid

DELAY_MS = 1500

# ------------------------------------------------------------------ test-only fault injection


@pytest.fixture(scope="module")
def slow(service_factory):
    """One worker slot, every step sleeping DELAY_MS (test-only fault injection)."""
    return service_factory({"TRACKER_TEST_STEP_DELAY_MS": DELAY_MS, "TRACKER_MAX_INFLIGHT": 1})


@pytest.fixture(scope="module")
def plain(service_factory):
    """The old name of the step delay set, which must change nothing."""
    return service_factory({"TRACKER_REDIS_URL": "", "TRACKER_STEP_DELAY_MS": DELAY_MS})


def test_fault_injection_is_not_a_setting(monkeypatch):
    """The step delay has its own TRACKER_TEST_ prefix; the old production-looking name does
    nothing."""
    monkeypatch.setenv("TRACKER_STEP_DELAY_MS", "1500")
    assert "step_delay_ms" not in Settings.model_fields
    assert FaultInjection().step_delay_ms == 0 and not FaultInjection().active
    monkeypatch.setenv("TRACKER_TEST_STEP_DELAY_MS", "20")
    assert FaultInjection().step_delay_ms == 20 and FaultInjection().active


def test_fault_injection_slows_steps_and_says_so(slow, jpeg_sequence):
    seq = jpeg_sequence
    t0 = time.monotonic()
    create_sid(slow.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert time.monotonic() - t0 >= DELAY_MS / 1000
    assert "TEST-ONLY FAULT INJECTION is on" in slow.log_tail(20_000)


def test_old_step_delay_name_is_ignored(plain, jpeg_sequence):
    seq = jpeg_sequence
    t0 = time.monotonic()
    create_sid(plain.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert time.monotonic() - t0 < DELAY_MS / 1000
    assert "FAULT INJECTION" not in plain.log_tail(20_000)
