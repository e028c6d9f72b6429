"""REST against a real `python -m api` process (embedded memory store) over a real socket:
session lifecycle, idempotent replay, re-init, batch, ops endpoints, and boxes identical to
core.Tracker run on the same decoded JPEG frames."""

from __future__ import annotations

import cv2
import httpx
import numpy as np
import pytest

from core import TrackState

from helpers.fuzz import with_exif
from helpers.reference import library_results
from helpers.rest import FAST_CONFIG, create, frame

RESULT_FIELDS = {
    "session_id",
    "seq",
    "box",
    "frame_size",
    "confidence",
    "psr",
    "state",
    "lost",
    "age",
    "scale",
    "frames_since_confident",
    "dropped_since_last",
    "latency_ms",
}


def test_ops_endpoints(service_url):
    assert httpx.get(f"{service_url}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{service_url}/readyz").json()
    assert ready["status"] == "ready" and all(ready["checks"].values())
    info = httpx.get(f"{service_url}/v1/info").json()
    assert info["store"] == "memory" and info["version"]
    assert {"max_image_bytes", "max_pixels", "ws_max_message_bytes"} <= set(info["limits"])
    spec = httpx.get(f"{service_url}/openapi.json").json()
    for path in (
        "/v1/sessions",
        "/v1/sessions/{session_id}/frames",
        "/v1/sessions/{session_id}/frames:batch",
        "/v1/sessions/{session_id}/target",
        "/v1/sessions/{session_id}/targets",
        "/v1/sessions/{session_id}/targets/{target_id}",
    ):
        assert path in spec["paths"]
    # a target's `state` is core's TrackState, so the document lists every state a client can get
    result_state = spec["components"]["schemas"]["TargetModel"]["properties"]["state"]
    assert spec["components"]["schemas"][result_state["$ref"].rsplit("/", 1)[1]]["enum"] == [
        s.value for s in TrackState
    ]
    assert httpx.get(f"{service_url}/docs").status_code == 200


def test_lifecycle_and_replay(service_url, jpeg_sequence):
    seq = jpeg_sequence
    r = create(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert r.status_code == 201, r.text
    body = r.json()
    sid = body["session_id"]
    assert r.headers["location"] == f"/v1/sessions/{sid}"
    assert body["stream_url"] == f"/v1/sessions/{sid}/stream" and body["expires_at"].endswith("Z")
    first = body["result"]
    assert RESULT_FIELDS <= set(first)
    assert first["state"] == "initialized" and first["seq"] == 0
    assert first["frame_size"] == {"w": seq.width, "h": seq.height}

    r1 = frame(service_url, sid, 1, seq.frames[1])
    assert r1.status_code == 200, r1.text
    res1 = r1.json()
    assert RESULT_FIELDS <= set(res1) and res1["seq"] == 1 and res1["age"] == 1
    assert 0.0 <= res1["confidence"] <= 1.0 and res1["lost"] == (res1["state"] == "lost")
    assert {"decode", "track", "state_io", "queue", "total"} <= set(res1["latency_ms"])

    again = frame(service_url, sid, 1, seq.frames[1])  # same seq: stored result, not re-tracked
    assert again.status_code == 200 and again.headers.get("x-replayed") == "true"
    strip = lambda d: {k: v for k, v in d.items() if k != "latency_ms"}  # noqa: E731
    assert strip(again.json()) == strip(res1)

    stale = frame(service_url, sid, 0, seq.frames[2])
    assert stale.status_code == 409 and stale.json()["code"] == "stale_frame"
    assert stale.headers["content-type"] == "application/problem+json"

    info = httpx.get(f"{service_url}/v1/sessions/{sid}").json()
    assert info["last_seq"] == 1 and info["version"] == 2
    assert info["counters"]["processed"] == 2
    assert info["config"]["preset"] == "baseline" and info["frame_size"]["w"] == seq.width
    assert strip(info["last_result"]) == strip(res1)

    assert httpx.delete(f"{service_url}/v1/sessions/{sid}").status_code == 204
    for resp in (
        httpx.get(f"{service_url}/v1/sessions/{sid}"),
        frame(service_url, sid, 2, seq.frames[2]),
        httpx.delete(f"{service_url}/v1/sessions/{sid}"),
    ):
        assert resp.status_code == 410
        assert (resp.json()["code"], resp.json()["reason"]) == ("session_expired", "deleted")


@pytest.mark.slow
def test_rest_boxes_equal_library(service_url, jpeg_sequence):
    """40 frames: 0 creates, 1..19 one by one, 20 re-inits on the ground-truth-ish box, 21..39
    in one frames:batch call. Every box equals the library's on the same decoded frames."""
    seq = jpeg_sequence
    reinit_box = (seq.first_box[0] - 2.0, seq.first_box[1] - 1.0, seq.first_box[2], seq.first_box[3])
    expected = library_results(seq.frames, seq.first_box, reinit_at=(20, reinit_box))
    r = create(service_url, seq.frames[0], seq.first_box)  # default config
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    got = [r.json()["result"]]
    for i in range(1, 20):
        resp = frame(service_url, sid, i, seq.frames[i])
        assert resp.status_code == 200, resp.text
        got.append(resp.json())
    resp = httpx.put(
        f"{service_url}/v1/sessions/{sid}/target",
        params={"seq": 20},
        files={"image": ("f.jpg", seq.frames[20], "image/jpeg")},
        data={"box": ",".join(map(str, reinit_box))},
        timeout=60,
    )
    assert resp.status_code == 200, resp.text
    assert resp.json()["state"] == "reinitialized"
    got.append(resp.json())
    files = [("image", (f"{i}.jpg", seq.frames[i], "image/jpeg")) for i in range(21, 40)]
    resp = httpx.post(
        f"{service_url}/v1/sessions/{sid}/frames:batch", params={"start_seq": 21}, files=files, timeout=120
    )
    assert resp.status_code == 200, resp.text
    assert resp.json()["error"] is None
    got.extend(resp.json()["results"])
    assert [g["seq"] for g in got] == list(range(40))
    assert [g["box"] for g in got] == [e["box"] for e in expected]
    assert [g["state"] for g in got] == [e["state"] for e in expected]
    assert [g["confidence"] for g in got] == [e["confidence"] for e in expected]
    info = httpx.get(f"{service_url}/v1/sessions/{sid}").json()
    assert info["version"] == 40 and info["last_seq"] == 39


def test_reinit_may_change_resolution(service_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create(service_url, seq.frames[0], seq.first_box, FAST_CONFIG).json()["session_id"]
    img = cv2.imdecode(np.frombuffer(seq.frames[1], np.uint8), cv2.IMREAD_COLOR)
    big = cv2.imencode(".jpg", cv2.resize(img, (seq.width * 2, seq.height * 2)))[1].tobytes()
    mismatch = frame(service_url, sid, 1, big)
    assert mismatch.status_code == 409 and mismatch.json()["code"] == "frame_size_mismatch"
    box = [2 * v for v in seq.first_box]
    resp = httpx.put(
        f"{service_url}/v1/sessions/{sid}/target",
        params={"seq": 1},
        files={"image": ("f.jpg", big, "image/jpeg")},
        data={"box": ",".join(map(str, box))},
        timeout=60,
    )
    assert resp.status_code == 200, resp.text
    assert resp.json()["frame_size"] == {"w": seq.width * 2, "h": seq.height * 2}
    assert frame(service_url, sid, 2, big).status_code == 200
    assert frame(service_url, sid, 3, seq.frames[3]).json()["code"] == "frame_size_mismatch"


def test_phone_photos_turned_by_exif_are_tracked_in_the_frame_opencv_shows(service_url, jpeg_sequence):
    """A JPEG stored landscape with EXIF orientation 6 (a phone held upright) decodes turned a
    quarter, as cv2.imread shows it: the session's frame size is the turned one, and the next
    frames of the same kind are tracked (they used to be 409 frame_size_mismatch: the check read
    the stored width and height), with the library's boxes on the turned frames."""
    seq = jpeg_sequence
    stored = [
        cv2.imencode(
            ".jpg", cv2.rotate(cv2.imdecode(np.frombuffer(j, np.uint8), 1), cv2.ROTATE_90_COUNTERCLOCKWISE)
        )[1].tobytes()
        for j in seq.frames[:4]
    ]
    photos = [with_exif(j, 6) for j in stored]  # 6: turn 90 degrees clockwise to show
    created = create(service_url, photos[0], seq.first_box, FAST_CONFIG)
    assert created.status_code == 201, created.text
    body = created.json()
    assert body["result"]["frame_size"] == {"w": seq.width, "h": seq.height}
    replies = [frame(service_url, body["session_id"], i, photos[i]) for i in (1, 2, 3)]
    assert [r.status_code for r in replies] == [200, 200, 200], replies[0].text
    turned = library_results(photos, seq.first_box, FAST_CONFIG)  # cv2.imdecode turns them too
    assert [r.json()["box"] for r in replies] == [t["box"] for t in turned[1:]]


def test_metrics_count_frames_without_session_labels(service_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create(service_url, seq.frames[0], seq.first_box, FAST_CONFIG).json()["session_id"]
    frame(service_url, sid, 1, seq.frames[1])
    text = httpx.get(f"{service_url}/metrics").text
    assert 'tracker_frames_processed_total{transport="rest"}' in text
    assert 'tracker_stage_latency_ms_bucket{le="1.0",stage="track"}' in text
    hits = [line for line in text.splitlines() if line.startswith("tracker_pool_affinity_hits ")]
    assert hits and float(hits[0].split()[1]) >= 1  # frame 1 went to the worker holding seq 0
    assert sid not in text and "session_id" not in text


def test_demo_page_served_at_root(service_url):
    from pathlib import Path

    index = Path(__file__).resolve().parents[1] / "api" / "static" / "index.html"
    if not index.is_file():
        pytest.skip("api/static/index.html is not there (the demo page is shipped separately)")
    r = httpx.get(f"{service_url}/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.text == index.read_text()
