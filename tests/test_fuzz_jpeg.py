"""Property-based tests (Hypothesis) of the JPEG path: the event-loop header check, the worker's
decode+track step, and a live REST session fed mutated JPEGs.

Properties:
- `check_jpeg` on any bytes either returns the header size (within the pixel cap) or raises a
  ServiceError with one of the four documented codes; nothing else escapes.
- a JPEG whose SOF header claims any size is reported with exactly that size or refused; a
  claim over the cap is never accepted (decompression bombs).
- the worker's `step` on any bytes that passed the check returns a result or a documented
  error code; it never raises.
- over a real socket, a mutated JPEG answers 200 (and the version rises by one) or a 4xx with
  the documented code (and nothing changes); never a 5xx.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from service.errors import ServiceError
from service.jpeg import check_jpeg
from service.step import decode_jpeg, step

from helpers.fuzz import BASE, BASE_BOX, SOF, base_session, mutated_jpegs, with_exif
from helpers.rest import FAST_CONFIG, frame, info

CHECK_CODES = {"payload_too_large", "unsupported_media_type", "invalid_image", "image_too_large"}
STEP_CODES = {"invalid_image", "image_too_large", "invalid_box", "frame_size_mismatch"}
MAX_PIXELS = 640 * 480


any_bytes = st.one_of(
    st.binary(max_size=4096),
    mutated_jpegs(),
    st.binary(max_size=512).map(lambda b: b"\xff\xd8" + b),
    st.binary(max_size=512).map(lambda b: b"\xff\xd8\xff" + b),
)


@settings(max_examples=400, deadline=None)
@given(data=any_bytes)
def test_header_check_never_escapes(data):
    try:
        info_ = check_jpeg(data, max_bytes=1 << 20, max_pixels=MAX_PIXELS)
    except ServiceError as err:
        assert err.code in CHECK_CODES, err.code
        return
    assert data.startswith(b"\xff\xd8")
    assert 0 < info_.width and 0 < info_.height and info_.pixels <= MAX_PIXELS


@settings(max_examples=300, deadline=None)
@given(width=st.integers(0, 65535), height=st.integers(0, 65535))
def test_claimed_size_is_reported_or_refused(width, height):
    data = bytearray(BASE)
    data[SOF : SOF + 4] = struct.pack(">HH", height, width)
    try:
        got = check_jpeg(bytes(data), max_bytes=1 << 20, max_pixels=MAX_PIXELS)
    except ServiceError as err:
        assert err.code in {"image_too_large", "invalid_image"}, err.code
        if err.code == "invalid_image":  # unreadable: zero sizes or beyond what libjpeg lays out
            # libjpeg refuses any side above JPEG_MAX_DIMENSION (65500) whatever the pixel count
            assert width == 0 or height == 0 or width * height > MAX_PIXELS or max(width, height) > 65500
        return
    assert (got.width, got.height) == (width, height)
    assert width * height <= MAX_PIXELS


# Both tests below keep only the inputs that pass the header check, as a worker only ever gets
# those; most mutations do not, so Hypothesis' filter health check would fail them at random.
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(data=mutated_jpegs(), orientation=st.sampled_from([None, 1, 2, 3, 4, 5, 6, 7, 8]))
def test_the_checked_size_is_the_decoded_frames(data, orientation):
    """What the API process's size checks (frame_size_mismatch, the pixel cap) rest on: a frame
    that passes the header check and decodes has the size the check reported, EXIF orientation
    included (OpenCV turns orientations 5-8 a quarter; phones write them)."""
    if orientation is not None:
        data = with_exif(data, orientation)
    try:
        checked = check_jpeg(data, max_bytes=1 << 20, max_pixels=MAX_PIXELS)
    except ServiceError:
        assume(False)
    frame = decode_jpeg(data)
    if frame is not None:
        assert (frame.shape[1], frame.shape[0]) == (checked.width, checked.height)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(data=mutated_jpegs())
def test_worker_step_never_raises(data):
    """What a worker process does with a frame that passed the header check."""
    try:
        check_jpeg(data, max_bytes=1 << 20, max_pixels=MAX_PIXELS)
    except ServiceError:
        assume(False)
    state, out = step(None, data, {"op": "init", "box": list(BASE_BOX), "config": FAST_CONFIG})
    if "error" in out:
        assert out["error"]["code"] in STEP_CODES, out
        assert state is None
    else:
        assert isinstance(state, bytes) and out["frame_size"]["w"] > 0


# ---------------------------------------------------------------- over a real socket


@pytest.fixture(scope="module")
def live(memory_replica):
    """One session on 128x96 frames; the test keeps the expected version and seq."""
    sid = base_session(memory_replica.url)
    return {"sid": sid, "version": 1, "seq": 0}


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=any_bytes)
def test_live_session_mutated_jpegs(memory_replica, live, data):
    next_seq = live["seq"] + 1
    r = frame(memory_replica.url, live["sid"], next_seq, data)
    assert r.status_code < 500, r.text
    if r.status_code == 200:
        live["version"] += 1
        live["seq"] = next_seq
    else:
        assert r.json()["code"] in CHECK_CODES | STEP_CODES, r.text
    body = info(memory_replica.url, live["sid"]).json()
    assert (body["version"], body["last_seq"]) == (live["version"], live["seq"])
