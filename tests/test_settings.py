"""Each limit is defined once, in api.settings, and reaches the part that enforces it.

These are the four places where a second definition used to disagree with the settings:
- the memory store kept its own tombstone grace and ignored TRACKER_TOMBSTONE_GRACE_S;
- SessionLimits had its own max_pixels default (1920·1080·2, the settings say 3840·2160);
- the service's box rule was w, h > 0 where the tracker's is w, h >= 1 (core.boxes);
- the worker thread variables were set in the pool (changing the API process's own
  environment) and again in the worker (tests/test_service_pool.py checks the worker's side).
And the test-only step delay is no production setting (api.faults).
"""

from __future__ import annotations

import threading
import time

import cv2
import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from api.faults import FaultInjection
from api.settings import Settings
from core.boxes import parse_box as core_parse_box
from core.errors import InvalidBoxError
from service.errors import ServiceError
from service.framing import encode_message
from service.pool import WorkerPool
from service.sessions import SessionLimits, parse_box
from service.stores.memory import MemoryStore
from service.stores.redis import RedisStore

from helpers.rest import FAST_CONFIG, assert_problem, create, create_sid, frame

DELAY_MS = 1500

# ------------------------------------------------------------------ no second default


def test_service_parts_take_their_limits_from_the_settings_only():
    """None of the parts the settings configure has a default of its own to fall back on."""
    for make in (
        lambda: SessionLimits(),
        lambda: WorkerPool(1),
        lambda: MemoryStore(),
        lambda: RedisStore("redis://127.0.0.1:6379/0"),
    ):
        with pytest.raises(TypeError):
            make()
    settings = Settings()
    limits = settings.session_limits()
    assert limits.max_pixels == settings.max_pixels == 3840 * 2160
    assert (limits.max_sessions, limits.session_ttl_s, limits.max_image_bytes) == (
        settings.max_sessions,
        settings.session_ttl_s,
        settings.max_image_bytes,
    )
    assert (limits.lease_ms, limits.lease_wait_ms) == (settings.lease_ms, settings.lease_wait_ms)


def _gradient_jpeg(width: int, height: int) -> bytes:
    """A smooth frame (a small file even at 4K) with a square to track."""
    ramp = np.linspace(0, 255, width, dtype=np.float32)
    img = np.repeat(np.tile(ramp, (height, 1))[:, :, None], 3, axis=2).astype(np.uint8)
    img[100:160, 100:160] = (20, 200, 60)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])[1].tobytes()


def test_default_pixel_cap_is_the_settings_one(service_url):
    """A service started with no settings takes a 3840x2160 frame (the settings' max_pixels) and
    refuses one pixel row more, from the header."""
    cap_w, cap_h = 3840, 2160
    assert cap_w * cap_h == Settings().max_pixels
    sid = create_sid(service_url, _gradient_jpeg(cap_w, cap_h), (100, 100, 60, 60), FAST_CONFIG, timeout=120)
    assert httpx.get(f"{service_url}/v1/sessions/{sid}").json()["frame_size"] == {"w": cap_w, "h": cap_h}
    over = create(service_url, _gradient_jpeg(cap_w, cap_h + 1), (100, 100, 60, 60), FAST_CONFIG)
    assert_problem(over, 422, "image_too_large")


# ------------------------------------------------------------------ one box rule


@pytest.mark.parametrize(
    "box", [(1, 2, 1, 1), (1, 2, 0.999, 5), (1, 2, 5, 0.5), (1, 2, 1e-9, 1e-9), (0, 0, 0, 4), (1, 2, 1.0, 30)]
)
def test_service_box_rule_is_the_trackers(box):
    """The service accepts exactly the boxes core accepts (w, h >= 1 px), with core's reason."""
    try:
        expected = core_parse_box(box)
    except InvalidBoxError as exc:
        with pytest.raises(ServiceError) as err:
            parse_box(",".join(map(str, box)))
        assert (err.value.code, err.value.detail) == ("invalid_box", str(exc))
        with pytest.raises(ServiceError):
            parse_box(list(box))
    else:
        assert parse_box(",".join(map(str, box))) == parse_box(list(box)) == expected


@pytest.fixture(scope="module")
def slow(service_factory):
    """One worker slot, every step sleeping DELAY_MS (test-only fault injection)."""
    return service_factory({"TRACKER_TEST_STEP_DELAY_MS": DELAY_MS, "TRACKER_MAX_INFLIGHT": 1})


def test_sub_pixel_box_is_refused_before_it_reaches_a_worker(slow, jpeg_sequence):
    """While the one worker slot is busy, a box of w = 0.5 px is answered 422 invalid_box at
    once: the service checks the tracker's rule itself instead of queueing the frame for a
    worker (where the old w > 0 rule sent it) to find out."""
    seq = jpeg_sequence
    sid = create_sid(slow.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    busy = threading.Thread(target=frame, args=(slow.url, sid, 1, seq.frames[1]))
    busy.start()
    time.sleep(0.3)  # the frame holds the one slot for DELAY_MS
    try:
        x, y = seq.first_box[:2]
        t0 = time.monotonic()
        r = create(slow.url, seq.frames[0], (x, y, 0.5, 20), FAST_CONFIG)
        elapsed = time.monotonic() - t0
        body = assert_problem(r, 422, "invalid_box")
        assert "at least 1x1" in body["detail"]
        assert elapsed < 0.8, f"answered after {elapsed:.2f} s: it waited for the busy worker"
        with connect(slow.ws_url + "/v1/stream") as ws:
            ws.send(encode_message({"type": "init", "box": [x, y, 20, 0.5]}, seq.frames[0]))
            err = ws.recv(timeout=0.8)
        assert '"invalid_box"' in err
    finally:
        busy.join()


# ------------------------------------------------------------------ test-only fault injection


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


# ------------------------------------------------------------------ memory store tombstones


@pytest.fixture(scope="module")
def short_grace(service_factory):
    """The embedded memory store with a one-second tombstone grace; the old name of the step
    delay set too, which must change nothing."""
    return service_factory(
        {"TRACKER_REDIS_URL": "", "TRACKER_TOMBSTONE_GRACE_S": 1, "TRACKER_STEP_DELAY_MS": DELAY_MS}
    )


def test_memory_store_keeps_tombstones_for_the_configured_grace(short_grace, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(short_grace.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert httpx.delete(f"{short_grace.url}/v1/sessions/{sid}").status_code == 204
    gone = httpx.get(f"{short_grace.url}/v1/sessions/{sid}")
    assert assert_problem(gone, 410, "session_expired")["reason"] == "deleted"
    time.sleep(1.3)
    assert_problem(httpx.get(f"{short_grace.url}/v1/sessions/{sid}"), 404, "session_not_found")


def test_old_step_delay_name_is_ignored(short_grace, jpeg_sequence):
    seq = jpeg_sequence
    t0 = time.monotonic()
    create_sid(short_grace.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert time.monotonic() - t0 < DELAY_MS / 1000
    assert "FAULT INJECTION" not in short_grace.log_tail(20_000)
