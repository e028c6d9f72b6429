"""WebSocket streams against real service processes with a real websockets client: lossless and
realtime modes, in-band init, per-frame errors, one live connection per session, close codes."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from service.framing import encode_message

from helpers.reference import library_boxes
from helpers.rest import FAST_CONFIG, create_sid


def ws_url(base: str, path: str) -> str:
    return base.replace("http://", "ws://") + path


def frame_msg(seq: int, jpeg: bytes) -> bytes:
    return encode_message({"type": "frame", "seq": seq}, jpeg)


async def recv_json(ws, timeout=30.0) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout))


async def collect_until(ws, last_seq: int, timeout=60.0) -> list[dict]:
    """Messages until a result/dropped/error for `last_seq` arrives."""
    out = []
    while True:
        msg = await recv_json(ws, timeout)
        out.append(msg)
        if msg.get("seq") == last_seq and msg["type"] in ("result", "dropped", "error"):
            return out


@pytest.mark.slow
async def test_lossless_tracks_every_frame_like_the_library(service_url, jpeg_sequence):
    seq = jpeg_sequence
    expected = library_boxes(seq.frames, seq.first_box)
    sid = create_sid(service_url, seq.frames[0], seq.first_box)
    async with connect(
        ws_url(service_url, f"/v1/sessions/{sid}/stream?mode=lossless"), compression=None
    ) as ws:
        hello = await recv_json(ws)
        assert hello["type"] == "hello" and hello["session_id"] == sid
        assert hello["mode"] == "lossless" and hello["last_seq"] == 0
        sender = asyncio.create_task(_send_all(ws, seq.frames, start=1))
        messages = await collect_until(ws, len(seq.frames) - 1)
        await sender
    results = [m for m in messages if m["type"] == "result"]
    assert [m["type"] for m in messages] == ["result"] * (len(seq.frames) - 1)  # no drops
    assert [r["seq"] for r in results] == list(range(1, len(seq.frames)))
    assert [seq.first_box] and [r["box"] for r in results] == expected[1:]
    assert all(r["dropped_since_last"] == 0 for r in results)


async def _send_all(ws, frames, start):
    for i in range(start, len(frames)):
        await ws.send(frame_msg(i, frames[i]))


@pytest.fixture(scope="module")
def slow_url(service_factory):
    return service_factory({"TRACKER_TEST_STEP_DELAY_MS": "250"}).url


async def test_realtime_latest_frame_wins_and_drops_are_reported(slow_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(slow_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(slow_url, f"/v1/sessions/{sid}/stream"), compression=None) as ws:
        hello = await recv_json(ws)
        assert hello["mode"] == "realtime"
        for i in range(1, 13):  # far faster than 250 ms per frame
            await ws.send(frame_msg(i, seq.frames[i]))
        messages = await collect_until(ws, 12)
    results = [m for m in messages if m["type"] == "result"]
    dropped = [m for m in messages if m["type"] == "dropped"]
    assert dropped and all(d["reason"] == "superseded" for d in dropped)
    assert results[-1]["seq"] == 12  # the newest frame was tracked
    assert [r["seq"] for r in results] == sorted(r["seq"] for r in results)
    tracked = {r["seq"] for r in results}
    assert not tracked & {d["seq"] for d in dropped}
    # every frame is either tracked or counted as dropped; `dropped` notices are best effort
    # (skipped when the bounded outbox is full), the counts in the results are exact
    n_dropped = 12 - len(results)
    assert len(dropped) <= n_dropped
    assert sum(r["dropped_since_last"] for r in results) == n_dropped
    info = httpx.get(f"{slow_url}/v1/sessions/{sid}").json()
    assert info["counters"]["dropped"] == n_dropped and info["last_seq"] == 12
    assert info["version"] == 1 + len(results)


@pytest.mark.slow
async def test_realtime_burst_on_an_idle_stream_tracks_its_first_frame_and_reports_every_drop(
    service_url, jpeg_sequence
):
    """API.md: a frame is replaced only "while a frame is being tracked". A burst sent to an idle
    stream starts tracking its first frame at once, and with the client reading, every frame
    superseded gets its `dropped` notice. Before, the whole burst reached the inbox before the
    processor ran (frame 1 dropped on an idle stream) and before the sender ran (the outbox
    filled up and notices were skipped)."""
    seq = jpeg_sequence
    sid = create_sid(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(service_url, f"/v1/sessions/{sid}/stream"), compression=None) as ws:
        await recv_json(ws)  # hello
        await asyncio.sleep(0.3)  # idle: nothing is being tracked
        for i in range(1, 13):
            await ws.send(frame_msg(i, seq.frames[i]))
        messages = await collect_until(ws, 12)
    results = [m["seq"] for m in messages if m["type"] == "result"]
    dropped = [m["seq"] for m in messages if m["type"] == "dropped"]
    assert results[0] == 1, messages
    assert results[-1] == 12
    assert sorted(results + dropped) == list(range(1, 13)), "every frame is a result or a notice"


async def test_frames_dropped_before_a_replayed_frame_are_counted_by_the_next_result(slow_url, jpeg_sequence):
    """docs/api.md: the `dropped_since_last` counts are exact. Frames superseded while the
    client resends the frame in flight (a retry) are counted by the next frame that commits,
    not lost with the replay, which commits nothing."""
    seq = jpeg_sequence
    sid = create_sid(slow_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(slow_url, f"/v1/sessions/{sid}/stream"), compression=None) as ws:
        await recv_json(ws)  # hello
        await ws.send(frame_msg(1, seq.frames[1]))
        await asyncio.sleep(0.1)  # frame 1 is being tracked (250 ms)
        for i in (2, 3, 1):  # 2 is replaced by 3, 3 by the resent 1
            await ws.send(frame_msg(i, seq.frames[i]))
        first = [m for m in await collect_until(ws, 1) if m["type"] == "result"]
        again = [m for m in await collect_until(ws, 1) if m["type"] == "result"]
        assert first and again and again[0]["box"] == first[0]["box"]
        await ws.send(frame_msg(4, seq.frames[4]))
        messages = await collect_until(ws, 4)
    result = next(m for m in messages if m["type"] == "result")
    assert result["dropped_since_last"] == 2
    info = httpx.get(f"{slow_url}/v1/sessions/{sid}").json()
    assert info["counters"]["dropped"] == 2


async def test_lossless_close_right_behind_a_waiting_frame_tracks_it_then_closes(slow_url, jpeg_sequence):
    """`close` sent while frame 1 is tracked and frame 2 waits in the one-slot inbox: frame 2
    is still tracked, then the stream closes 1000. (The inbox used to be an asyncio.Queue of one
    with no room left for its end marker: the stream then never closed.)"""
    seq = jpeg_sequence
    sid = create_sid(slow_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(slow_url, f"/v1/sessions/{sid}/stream?mode=lossless"), compression=None) as ws:
        assert (await recv_json(ws))["type"] == "hello"
        await ws.send(frame_msg(1, seq.frames[1]))
        await ws.send(frame_msg(2, seq.frames[2]))
        await ws.send(json.dumps({"type": "close"}))  # long before frame 1's 250 ms are over
        messages = []
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                messages.append(await recv_json(ws, 10))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1000
    assert [(m["type"], m["seq"]) for m in messages] == [("result", 1), ("result", 2)]
    assert httpx.get(f"{slow_url}/v1/sessions/{sid}").json()["last_seq"] == 2


async def test_inband_init_then_stream(service_url, jpeg_sequence):
    seq = jpeg_sequence
    expected = library_boxes(seq.frames[:6], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(service_url, "/v1/stream?mode=lossless"), compression=None) as ws:
        await ws.send(
            encode_message({"type": "init", "box": list(seq.first_box), "config": FAST_CONFIG}, seq.frames[0])
        )
        hello = await recv_json(ws)
        assert hello["type"] == "hello" and hello["session_id"].startswith("s_")
        first = await recv_json(ws)
        assert (first["type"], first["seq"], first["state"]) == ("result", 0, "initialized")
        for i in range(1, 6):
            await ws.send(frame_msg(i, seq.frames[i]))
        messages = await collect_until(ws, 5)
        await ws.send(json.dumps({"type": "close"}))
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1000
    assert [first["box"]] + [m["box"] for m in messages] == expected
    info = httpx.get(f"{service_url}/v1/sessions/{hello['session_id']}").json()
    assert info["last_seq"] == 5


async def test_inband_init_errors_close_the_stream(service_url, jpeg_frame):
    async with connect(ws_url(service_url, "/v1/stream"), compression=None) as ws:
        await ws.send(encode_message({"type": "init", "box": [0, 0, 0, 0]}, jpeg_frame))
        err = await recv_json(ws)
        assert (err["type"], err["code"]) == ("error", "invalid_box")
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1008


@pytest.mark.parametrize("path", ["/v1/stream", "/v1/sessions/{sid}/stream"])
async def test_unknown_mode_is_an_error_then_1008(service_url, jpeg_sequence, path):
    sid = create_sid(service_url, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG)
    url = ws_url(service_url, path.format(sid=sid) + "?mode=fastest")
    async with connect(url, compression=None) as ws:
        err = await recv_json(ws)
        assert (err["type"], err["code"], err["seq"]) == ("error", "bad_request", None)
        assert "realtime or lossless" in err["detail"]
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1008


async def test_bad_frames_are_errors_and_the_stream_goes_on(service_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(
        ws_url(service_url, f"/v1/sessions/{sid}/stream?mode=lossless"), compression=None
    ) as ws:
        await recv_json(ws)  # hello
        await ws.send(b"\x00\x00\x00\xffnot a header")
        assert (await recv_json(ws))["code"] == "bad_request"
        await ws.send(frame_msg(1, seq.frames[1][:500]))
        err = await recv_json(ws)
        assert (err["type"], err["code"], err["seq"]) == ("error", "invalid_image", 1)
        await ws.send(frame_msg(1, seq.frames[1]))  # the failed frame consumed no seq
        ok = await recv_json(ws)
        assert (ok["type"], ok["seq"]) == ("result", 1)
        await ws.send(frame_msg(1, seq.frames[2]))  # same seq again: the stored result
        assert (await recv_json(ws))["box"] == ok["box"]
        await ws.send(frame_msg(0, seq.frames[2]))
        assert (await recv_json(ws))["code"] == "stale_frame"
        await ws.send(json.dumps({"type": "nonsense"}))
        assert (await recv_json(ws))["code"] == "bad_request"


async def test_new_connection_supersedes_the_old_one(service_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    url = ws_url(service_url, f"/v1/sessions/{sid}/stream")
    async with connect(url, compression=None) as old:
        await recv_json(old)
        async with connect(url, compression=None) as new:
            assert (await recv_json(new))["type"] == "hello"
            with pytest.raises(ConnectionClosed) as closed:
                await asyncio.wait_for(old.recv(), 10)
            assert closed.value.rcvd.code == 4409
            await new.send(frame_msg(1, seq.frames[1]))
            assert (await recv_json(new))["seq"] == 1


async def test_unknown_and_deleted_sessions_close_4404_4410(service_url, jpeg_sequence):
    async with connect(ws_url(service_url, "/v1/sessions/s_nope/stream"), compression=None) as ws:
        assert (await recv_json(ws))["code"] == "session_not_found"
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 4404
    seq = jpeg_sequence
    sid = create_sid(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(ws_url(service_url, f"/v1/sessions/{sid}/stream"), compression=None) as ws:
        await recv_json(ws)
        assert httpx.delete(f"{service_url}/v1/sessions/{sid}").status_code == 204
        with pytest.raises(ConnectionClosed) as closed:  # deleting closes the live stream
            while True:
                await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 4410
    async with connect(ws_url(service_url, f"/v1/sessions/{sid}/stream"), compression=None) as ws:
        assert (await recv_json(ws))["code"] == "session_expired"
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 4410


async def test_oversized_message_closes_1009(service_url, jpeg_sequence):
    seq = jpeg_sequence
    limit = httpx.get(f"{service_url}/v1/info").json()["limits"]["ws_max_message_bytes"]
    sid = create_sid(service_url, seq.frames[0], seq.first_box, FAST_CONFIG)
    async with connect(
        ws_url(service_url, f"/v1/sessions/{sid}/stream"), compression=None, max_size=None
    ) as ws:
        await recv_json(ws)
        with pytest.raises(ConnectionClosed) as closed:
            await ws.send(frame_msg(1, b"\xff\xd8" + b"\0" * limit))
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1009


@pytest.fixture(scope="module")
def keyed_url(service_factory):
    return service_factory({"TRACKER_API_KEYS": "key-a,key-b"}).url


async def test_websocket_auth(keyed_url, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(
        keyed_url,
        seq.frames[0],
        seq.first_box,
        FAST_CONFIG,
        headers={"Authorization": "Bearer key-a"},
    )
    path = f"/v1/sessions/{sid}/stream"
    with pytest.raises(InvalidStatus) as refused:
        async with connect(ws_url(keyed_url, path), compression=None):
            pass
    assert refused.value.response.status_code == 401
    # a browser's way: the key as a subprotocol next to tracker.v1
    async with connect(
        ws_url(keyed_url, path), compression=None, subprotocols=["tracker.v1", "bearer.key-a"]
    ) as ws:
        assert ws.subprotocol == "tracker.v1"
        assert (await recv_json(ws))["type"] == "hello"
    async with connect(
        ws_url(keyed_url, path), compression=None, additional_headers={"Authorization": "Bearer key-b"}
    ) as ws:
        assert (await recv_json(ws))["code"] == "forbidden"
        with pytest.raises(ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1008


@pytest.mark.parametrize(
    ("code", "close"),
    [
        ("invalid_box", 1008),  # the client's request: do not send it again as it is
        ("bad_request", 1008),
        ("too_many_sessions", 1013),  # 429: later may work
        ("overloaded", 1013),
        ("state_store_unavailable", 1013),
        ("internal", 1011),  # the server's own failure (api.md: unexpected server error, 1011)
    ],
)
def test_a_failed_init_closes_with_the_code_its_problem_calls_for(code, close):
    from api.ws.messages import init_refusal_close_code
    from service.errors import ServiceError

    assert init_refusal_close_code(ServiceError(code, "x")) == close
