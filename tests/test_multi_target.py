"""Several targets in one session, against real service processes on the real Redis: every
target's boxes equal a single-target library run on the same frames; targets added, re-initialised
and removed mid-stream over REST and over the WebSocket; limits and errors that name the target;
a removed target's state blob freed at once."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
import redis
from websockets.asyncio.client import connect

from service.framing import encode_message

from helpers.reference import library_results
from helpers.rest import FAST_CONFIG, assert_problem, box_text, frame, info

pytestmark = pytest.mark.slow

MAX_TARGETS = 4
# Three boxes on Crossing's first frame (360x240): the ground-truth walker and two others.
EXTRA_BOXES = [(100.0, 90.0, 40.0, 40.0), (280.0, 60.0, 30.0, 36.0)]
NEW_BOX = (40.0, 120.0, 36.0, 48.0)


@pytest.fixture(scope="module")
def url(service_factory, redis_url, module_redis_prefix):
    """Two workers (so a frame's targets are split between them) on the real Redis."""
    env = {
        "TRACKER_REDIS_URL": redis_url,
        "TRACKER_REDIS_PREFIX": module_redis_prefix,
        "TRACKER_POOL_SIZE": 2,
        "TRACKER_MAX_TARGETS_PER_SESSION": MAX_TARGETS,
    }
    return service_factory(env).url


def create_multi(url, jpeg, boxes, labels=None, *, as_json=False, config=FAST_CONFIG) -> httpx.Response:
    """POST /v1/sessions with `box` once per target (or `boxes` as JSON)."""
    data: dict = {"config": json.dumps(config)}
    if as_json:
        data["boxes"] = json.dumps([list(b) for b in boxes])
    else:
        data["box"] = [box_text(b) for b in boxes]
    if labels is not None:
        data["labels"] = json.dumps(labels)
    return httpx.post(
        f"{url}/v1/sessions", files={"image": ("f.jpg", jpeg, "image/jpeg")}, data=data, timeout=60
    )


def add_target(url, sid, seq, jpeg, box, label=None) -> httpx.Response:
    data = {"box": box_text(box), **({"label": label} if label else {})}
    return httpx.post(
        f"{url}/v1/sessions/{sid}/targets",
        params={"seq": seq},
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data=data,
        timeout=60,
    )


def reinit_target(url, sid, tid, seq, jpeg, box) -> httpx.Response:
    return httpx.put(
        f"{url}/v1/sessions/{sid}/targets/{tid}",
        params={"seq": seq},
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data={"box": box_text(box)},
        timeout=60,
    )


def assert_boxes_equal(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        for k in "xywh":
            assert g[k] == pytest.approx(w[k], abs=0.01), (got, want)


def by_target(results: list[dict]) -> dict[str, list[dict]]:
    """{target id: [its entries, frame by frame]} from a list of frame results."""
    out: dict[str, list[dict]] = {}
    for r in results:
        for entry in r["targets"]:
            out.setdefault(entry["target_id"], []).append(entry)
    return out


def test_targets_added_reinit_and_removed_mid_stream_equal_the_library(url, jpeg_sequence):
    """t0, t1 from frame 0; t2 added on frame 10; t1 re-initialised on frame 15; t0 removed
    after frame 20. Every target's boxes equal a library tracker run on its own frames."""
    seq = jpeg_sequence
    frames = seq.frames[:30]
    boxes = [seq.first_box, EXTRA_BOXES[0]]
    r = create_multi(url, frames[0], boxes, ["walker", "tree"])
    assert r.status_code == 201, r.text
    sid, first = r.json()["session_id"], r.json()["result"]
    assert [(t["target_id"], t["label"], t["state"]) for t in first["targets"]] == [
        ("t0", "walker", "initialized"),
        ("t1", "tree", "initialized"),
    ]
    assert "box" not in first  # the v1 top-level fields are there for one-target sessions only
    results = [first]
    for i in range(1, len(frames)):
        if i == 10:
            resp = add_target(url, sid, i, frames[i], NEW_BOX, "car")
        elif i == 15:
            resp = reinit_target(url, sid, "t1", i, frames[i], EXTRA_BOXES[1])
        else:
            resp = frame(url, sid, i, frames[i])
        assert resp.status_code == 200, resp.text
        results.append(resp.json())
        if i == 20:
            assert httpx.delete(f"{url}/v1/sessions/{sid}/targets/t0").status_code == 204
    tracks = by_target(results)
    ref_t0 = library_results(frames[:21], boxes[0], FAST_CONFIG)
    ref_t1 = library_results(frames, boxes[1], FAST_CONFIG, reinit_at=(15, EXTRA_BOXES[1]))
    ref_t2 = library_results(frames[10:], NEW_BOX, FAST_CONFIG)
    assert_boxes_equal([e["box"] for e in tracks["t0"]], [x["box"] for x in ref_t0])
    assert_boxes_equal([e["box"] for e in tracks["t1"]], [x["box"] for x in ref_t1])
    assert_boxes_equal([e["box"] for e in tracks["t2"]], [x["box"] for x in ref_t2])
    assert tracks["t2"][0]["state"] == "initialized" and tracks["t2"][0]["label"] == "car"
    assert tracks["t1"][15]["state"] == "reinitialized" and tracks["t1"][15]["age"] == 0
    assert [e["age"] for e in tracks["t0"]] == [x["age"] for x in ref_t0]
    assert [t["target_id"] for t in results[-1]["targets"]] == ["t1", "t2"]
    body = info(url, sid).json()
    assert [t["target_id"] for t in body["targets"]] == ["t1", "t2"]
    assert (body["last_seq"], body["version"]) == (len(frames) - 1, len(frames) + 1)  # + the removal


def test_one_target_session_keeps_the_v1_fields_equal_to_targets0(url, jpeg_sequence):
    seq = jpeg_sequence
    r = create_multi(url, seq.frames[0], [seq.first_box], as_json=True)
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    got = frame(url, sid, 1, seq.frames[1]).json()
    (only,) = got["targets"]
    for key in ("box", "confidence", "psr", "state", "lost", "age", "scale"):
        assert got[key] == only[key], key
    assert only["target_id"] == "t0" and only["label"] is None
    # adding a second target turns the top-level fields off; removing it turns them on again
    two = add_target(url, sid, 2, seq.frames[2], NEW_BOX).json()
    assert "box" not in two and len(two["targets"]) == 2
    assert httpx.delete(f"{url}/v1/sessions/{sid}/targets/t1").status_code == 204
    back = frame(url, sid, 3, seq.frames[3]).json()
    assert back["box"] == back["targets"][0]["box"] and back["targets"][0]["target_id"] == "t0"


def test_replay_returns_the_whole_frame_and_a_repeated_add_adds_nothing(url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_multi(url, seq.frames[0], [seq.first_box, EXTRA_BOXES[0]]).json()["session_id"]
    first = frame(url, sid, 1, seq.frames[1])
    again = frame(url, sid, 1, seq.frames[1])
    assert again.headers.get("x-replayed") == "true"
    assert again.json()["targets"] == first.json()["targets"]
    # an add on the frame already applied: the others keep their entries, the new one starts
    added = add_target(url, sid, 1, seq.frames[1], NEW_BOX)
    assert added.status_code == 200 and "x-replayed" not in added.headers, added.text
    entries = added.json()["targets"]
    assert entries[:2] == first.json()["targets"] and entries[2]["state"] == "initialized"
    repeated = add_target(url, sid, 1, seq.frames[1], NEW_BOX)
    assert repeated.headers.get("x-replayed") == "true" and len(repeated.json()["targets"]) == 3
    assert len(info(url, sid).json()["targets"]) == 3


def test_a_create_with_a_box_field_per_target_is_read_whole(url, jpeg_sequence):
    """`box` once per target, with labels, config and durability beside it: up to twice the
    target limit the body is read, and the answer is the limit's 422, never an unreadable 400."""
    seq = jpeg_sequence
    boxes = [seq.first_box] * (2 * MAX_TARGETS)
    data = {
        "box": [box_text(b) for b in boxes],
        "labels": json.dumps([f"t{i}" for i in range(len(boxes))]),
        "config": json.dumps(FAST_CONFIG),
        "durability": "checkpoint",
    }
    r = httpx.post(
        f"{url}/v1/sessions", files={"image": ("f.jpg", seq.frames[0], "image/jpeg")}, data=data, timeout=60
    )
    assert_problem(r, 422, "too_many_targets")
    data["box"] = data["box"][:MAX_TARGETS]
    data["labels"] = json.dumps([f"t{i}" for i in range(MAX_TARGETS)])
    r = httpx.post(
        f"{url}/v1/sessions", files={"image": ("f.jpg", seq.frames[0], "image/jpeg")}, data=data, timeout=60
    )
    assert r.status_code == 201, r.text
    assert len(r.json()["result"]["targets"]) == MAX_TARGETS


def test_limits_and_errors_name_the_target(url, jpeg_sequence):
    seq = jpeg_sequence
    jpeg = seq.frames[0]
    body = assert_problem(
        create_multi(url, jpeg, [seq.first_box] * (MAX_TARGETS + 1)), 422, "too_many_targets"
    )
    assert body["limit"] == MAX_TARGETS
    body = assert_problem(create_multi(url, jpeg, [seq.first_box, (5000, 10, 20, 20)]), 422, "invalid_box")
    assert body["target"] == "1" and "target 1" in body["detail"]
    assert_problem(create_multi(url, jpeg, [seq.first_box], ["a", "b"]), 400, "bad_request")
    assert_problem(create_multi(url, jpeg, [seq.first_box], [7]), 400, "bad_request")
    sid = create_multi(url, jpeg, [seq.first_box] * MAX_TARGETS).json()["session_id"]
    assert_problem(add_target(url, sid, 1, seq.frames[1], NEW_BOX), 422, "too_many_targets")
    body = assert_problem(reinit_target(url, sid, "t9", 1, seq.frames[1], NEW_BOX), 404, "target_not_found")
    assert body["target"] == "t9"
    assert_problem(httpx.delete(f"{url}/v1/sessions/{sid}/targets/t9"), 404, "target_not_found")
    body = assert_problem(
        reinit_target(url, sid, "t2", 1, seq.frames[1], (-500, 0, 10, 10)), 422, "invalid_box"
    )
    assert body["target"] == "t2"
    # nothing of the refused calls was applied
    got = info(url, sid).json()
    assert (got["last_seq"], got["version"], len(got["targets"])) == (0, 1, MAX_TARGETS)


def test_removing_a_target_frees_its_state_blob_at_once(url, jpeg_sequence, redis_url, module_redis_prefix):
    seq = jpeg_sequence
    sid = create_multi(url, seq.frames[0], [seq.first_box, *EXTRA_BOXES]).json()["session_id"]
    client = redis.Redis.from_url(redis_url)
    try:

        def blobs():
            return sorted(k.decode() for k in client.scan_iter(match=f"{module_redis_prefix}:{{{sid}}}:b:*"))

        assert len(blobs()) == 3
        assert frame(url, sid, 1, seq.frames[1]).status_code == 200
        assert len(blobs()) == 3  # one per target, the previous frame's gone
        assert httpx.delete(f"{url}/v1/sessions/{sid}/targets/t1").status_code == 204
        left = blobs()
        assert len(left) == 2 and not any(":b:t1." in k for k in left)
        got = info(url, sid).json()
        assert got["counters"]["processed"] == 2 and got["last_seq"] == 1
        assert frame(url, sid, 2, seq.frames[2]).json()["seq"] == 2
    finally:
        client.close()


def ws_url(base: str, path: str) -> str:
    return base.replace("http://", "ws://") + path


async def _recv(ws, timeout=60.0) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout))


async def test_websocket_init_with_boxes_add_and_remove_equal_the_library(url, jpeg_sequence):
    """In-band init with two boxes, `add_target` on frame 5, `remove_target` of t0 after frame
    10 (lossless): every target's boxes equal the library's."""
    seq = jpeg_sequence
    frames = seq.frames[:16]
    boxes = [list(seq.first_box), list(EXTRA_BOXES[0])]
    results = []
    async with connect(ws_url(url, "/v1/stream?mode=lossless"), compression=None) as ws:
        init = {"type": "init", "boxes": boxes, "labels": ["walker", "tree"], "config": FAST_CONFIG}
        await ws.send(encode_message(init, frames[0]))
        hello = await _recv(ws)
        assert hello["type"] == "hello"
        results.append(await _recv(ws))
        for i in range(1, len(frames)):
            if i == 5:
                header = {"type": "add_target", "seq": i, "box": list(NEW_BOX), "label": "car"}
            else:
                header = {"type": "frame", "seq": i}
            await ws.send(encode_message(header, frames[i]))
            msg = await _recv(ws)
            assert msg["type"] == "result", msg
            results.append(msg)
            if i == 10:
                await ws.send(json.dumps({"type": "remove_target", "target_id": "t0"}))
                removed = await _recv(ws)
                assert removed == {"type": "target_removed", "target_id": "t0"}
        await ws.send(encode_message({"type": "remove_target", "target_id": "nope"}, b""))
        err = await _recv(ws)
        assert (err["type"], err["code"]) == ("error", "target_not_found")
    tracks = by_target(results)
    assert_boxes_equal(
        [e["box"] for e in tracks["t0"]],
        [x["box"] for x in library_results(frames[:11], seq.first_box, FAST_CONFIG)],
    )
    assert_boxes_equal(
        [e["box"] for e in tracks["t1"]],
        [x["box"] for x in library_results(frames, EXTRA_BOXES[0], FAST_CONFIG)],
    )
    assert_boxes_equal(
        [e["box"] for e in tracks["t2"]],
        [x["box"] for x in library_results(frames[5:], NEW_BOX, FAST_CONFIG)],
    )
    assert [t["target_id"] for t in results[-1]["targets"]] == ["t1", "t2"]


def test_python_client_creates_adds_and_removes_targets(url, jpeg_sequence):
    """The project's own client: create with boxes and labels, add a target, remove one."""
    from client import TrackerClient

    seq = jpeg_sequence
    with TrackerClient(url) as c:
        first = c.create_session(
            seq.frames[0], config=FAST_CONFIG, boxes=[seq.first_box, EXTRA_BOXES[0]], labels=["walker", None]
        )
        assert first.box is None and [t.target_id for t in first.targets] == ["t0", "t1"]
        assert first.targets[0].label == "walker" and first.targets[1].label is None
        assert len(c.track(seq.frames[1]).targets) == 2
        added = c.add_target(seq.frames[2], NEW_BOX, label="car")
        assert added.seq == 2 and [t.state for t in added.targets][-1] == "initialized"
        c.remove_target("t0")
        one = c.track(seq.frames[3])
        assert [t.target_id for t in one.targets] == ["t1", "t2"]
        c.remove_target("t2")
        last = c.track(seq.frames[4])
        assert last.box == last.targets[0].box and last.targets[0].target_id == "t1"
        again = c.reinit(seq.frames[5], NEW_BOX, target_id="t1")
        assert again.state == "reinitialized" and again.seq == 5


async def test_stream_client_starts_with_two_targets_adds_and_removes_equal_the_library(url, jpeg_sequence):
    """The project's stream client over a lossless WebSocket: `start` with two boxes, a target
    added on frame 10 and t0 removed after frame 20; every target's boxes equal the library's.
    Then the session is lost: `track` re-creates it from the live targets' last boxes, labels
    kept, the removed target not brought back."""
    from client import AsyncTrackerStream, FrameResult, TargetRemoved

    seq = jpeg_sequence
    frames = seq.frames[:30]
    results: list[FrameResult] = []
    async with AsyncTrackerStream(url, mode="lossless") as stream:
        first = await stream.start(
            frames[0], boxes=[seq.first_box, EXTRA_BOXES[0]], labels=["walker", "tree"], config=FAST_CONFIG
        )
        assert first.box is None and [(t.target_id, t.label) for t in first.targets] == [
            ("t0", "walker"),
            ("t1", "tree"),
        ]
        results.append(first)
        for i in range(1, len(frames)):
            if i == 10:
                assert await stream.send_add_target(frames[i], NEW_BOX, label="car") == i
                event = await stream.receive()
                assert isinstance(event, FrameResult) and event.seq == i, event
                results.append(event)
            else:
                results.append(await stream.track(frames[i]))
            if i == 20:
                await stream.send_remove_target("t0")
                assert await stream.receive() == TargetRemoved("t0")
        last = results[-1]
        assert [t.target_id for t in last.targets] == ["t1", "t2"]

        session_id = stream.session_id
        assert httpx.delete(f"{url}/v1/sessions/{session_id}").status_code == 204
        again = await stream.track(seq.frames[30])
        assert again.recreated and stream.session_id != session_id
        assert [(t.target_id, t.label, t.state) for t in again.targets] == [
            ("t0", "tree", "initialized"),
            ("t1", "car", "initialized"),
        ]
        for new, old in zip(again.targets, last.targets):
            assert new.box == pytest.approx(old.box, abs=1e-3)
        after = await stream.track(seq.frames[31])
        assert after.seq == 1 and len(after.targets) == 2 and not after.recreated

    tracks: dict[str, list] = {}
    for r in results:
        for t in r.targets:
            tracks.setdefault(t.target_id, []).append(t)
    assert tracks["t2"][0].state == "initialized" and tracks["t2"][0].label == "car"
    for target_id, want in (
        ("t0", library_results(frames[:21], seq.first_box, FAST_CONFIG)),
        ("t1", library_results(frames, EXTRA_BOXES[0], FAST_CONFIG)),
        ("t2", library_results(frames[10:], NEW_BOX, FAST_CONFIG)),
    ):
        got = [dict(zip("xywh", t.box)) for t in tracks[target_id]]
        assert_boxes_equal(got, [x["box"] for x in want])


def test_sync_stream_client_adds_waits_and_reports_an_unknown_target(url, jpeg_sequence):
    """The blocking stream: `add_target` waits for its frame's result; removing a target that
    is not there is a per-message error and the stream goes on."""
    from client import FrameError, FrameResult, TargetRemoved, TrackerStream

    seq = jpeg_sequence
    with TrackerStream(url, mode="lossless") as stream:
        first = stream.start(seq.frames[0], seq.first_box, FAST_CONFIG)  # the one-box form
        assert first.state == "initialized" and first.box is not None
        added = stream.add_target(seq.frames[1], NEW_BOX)
        assert added.seq == 1 and added.box is None
        assert [t.target_id for t in added.targets] == ["t0", "t1"]
        assert added.targets[0].state != "initialized" and added.targets[1].state == "initialized"
        stream.send_remove_target("t7")
        event = stream.receive()
        assert isinstance(event, FrameError) and event.error.code == "target_not_found", event
        stream.send_remove_target("t0")
        assert stream.receive() == TargetRemoved("t0")
        only = stream.track(seq.frames[2])
        assert [t.target_id for t in only.targets] == ["t1"] and only.box == only.targets[0].box
        assert stream.send_reinit(seq.frames[3], EXTRA_BOXES[0], target_id="t1") == 3
        event = stream.receive()
        assert isinstance(event, FrameResult) and event.seq == 3, event
        assert event.targets[0].state == "reinitialized"


def test_rest_client_recreates_a_lost_session_with_its_live_targets(url, jpeg_sequence):
    """A several-target session the server lost is re-created from every live target's last box
    and label; a target removed before is not brought back."""
    from client import TrackerClient

    seq = jpeg_sequence
    with TrackerClient(url) as c:
        c.create_session(
            seq.frames[0], config=FAST_CONFIG, boxes=[seq.first_box, *EXTRA_BOXES], labels=["a", "b", "c"]
        )
        c.track(seq.frames[1])
        c.remove_target("t1")
        last = c.track(seq.frames[2])
        assert httpx.delete(f"{url}/v1/sessions/{c.session_id}").status_code == 204
        again = c.track(seq.frames[3])
        assert again.recreated and again.seq == 0
        assert [(t.target_id, t.label) for t in again.targets] == [("t0", "a"), ("t1", "c")]
        for new, old in zip(again.targets, last.targets):
            assert new.box == pytest.approx(old.box, abs=1e-3)
