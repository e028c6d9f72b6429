"""The Python client against a real service process (uvicorn on a free port, real sockets)."""

from __future__ import annotations

import time

import httpx
import pytest

from client import (
    AsyncTrackerClient,
    AsyncTrackerStream,
    BadRequestError,
    ConflictError,
    SessionGoneError,
    SessionNotFoundError,
    TrackerAPIError,
    TrackerClient,
    TrackerStream,
)

N_FRAMES = 12


def _inside(box, width, height):
    x, y, w, h = box
    return w > 0 and h > 0 and -w < x < width and -h < y < height


def _flat(boxes):
    return [v for box in boxes for v in box]


def test_sync_rest_session_lifecycle(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url) as client:
        first = client.create_session(seq.frames[0], seq.first_box)
        assert first.seq == 0 and first.state == "initialized" and not first.recreated
        assert first.box == pytest.approx(seq.first_box, abs=1e-6)
        session_id = client.session_id
        assert session_id and first.session_id == session_id
        results = [client.track(frame) for frame in seq.frames[1:N_FRAMES]]
        assert [r.seq for r in results] == list(range(1, N_FRAMES))
        assert all(r.session_id == session_id and _inside(r.box, seq.width, seq.height) for r in results)
        assert all(0.0 <= r.confidence <= 1.0 for r in results)
        assert all(r.state in {"tracking", "uncertain", "lost"} for r in results)
        info = client.info()
        assert info["last_seq"] == N_FRAMES - 1
        reinit = client.reinit(seq.frames[N_FRAMES], seq.first_box)
        assert reinit.state == "reinitialized" and reinit.seq == N_FRAMES
        client.delete()
        assert client.session_id is None
        gone = httpx.get(f"{service_url}/v1/sessions/{session_id}")
        assert gone.status_code == 410


def test_server_info_and_health(service_url):
    with TrackerClient(service_url) as client:
        assert client.healthy()
        limits = client.server_info()
        assert limits["api"] == "v1" and limits["limits"]["max_image_bytes"] >= 1024
    with TrackerClient("http://127.0.0.1:9") as nowhere:
        assert not nowhere.healthy()


def test_track_recreates_a_deleted_session_from_the_last_box(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url) as client:
        client.create_session(seq.frames[0], seq.first_box)
        for frame in seq.frames[1:5]:
            last = client.track(frame)
        old_id = client.session_id
        httpx.delete(f"{service_url}/v1/sessions/{old_id}").raise_for_status()  # lost behind its back
        result = client.track(seq.frames[5])
        assert result.recreated and result.state == "initialized"
        assert client.session_id != old_id and result.session_id == client.session_id
        assert result.box == pytest.approx(last.box, abs=1e-3)
        assert client.session.recreations == 1
        after = client.track(seq.frames[6])
        assert after.seq == 1 and not after.recreated and after.session_id == client.session_id


def test_track_recreates_an_unknown_session(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url) as client:
        first = client.create_session(seq.frames[0], seq.first_box)
        client.session.session_id = "s_does_not_exist"  # e.g. the store was flushed
        result = client.track(seq.frames[1])
        assert result.recreated and result.box == pytest.approx(first.box, abs=1e-3)
        assert client.session_id != "s_does_not_exist"


def test_without_auto_recreate_the_typed_error_surfaces(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url, auto_recreate=False) as client:
        client.create_session(seq.frames[0], seq.first_box)
        httpx.delete(f"{service_url}/v1/sessions/{client.session_id}").raise_for_status()
        with pytest.raises(SessionGoneError) as gone:
            client.track(seq.frames[1])
        assert gone.value.status == 410 and gone.value.code in {"session_deleted", "session_expired"}
        client.session.session_id = "s_does_not_exist"
        with pytest.raises(SessionNotFoundError) as missing:
            client.track(seq.frames[1])
        assert missing.value.status == 404 and missing.value.code == "session_not_found"


def test_problem_codes_reach_the_caller(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url) as client:
        with pytest.raises(BadRequestError) as bad_box:
            client.create_session(seq.frames[0], (seq.width + 50, 10, 20, 20))
        assert bad_box.value.code == "invalid_box" and bad_box.value.status == 422
        with pytest.raises(BadRequestError) as bad_config:
            client.create_session(seq.frames[0], seq.first_box, {"no_such_knob": 1})
        assert bad_config.value.code == "invalid_config"
        client.create_session(seq.frames[0], seq.first_box)
        for frame in seq.frames[1:4]:
            client.track(frame)
        with pytest.raises(TrackerAPIError) as broken:
            client.track(b"\xff\xd8" + b"\x00" * 200)  # SOI marker, then garbage
        assert broken.value.code in {"invalid_image", "unsupported_media_type"}
        client.session.last_seq = 1  # rewind: the next seq (2) is older than the last applied (3)
        with pytest.raises(ConflictError) as stale:
            client.track(seq.frames[4])
        assert stale.value.code == "stale_frame" and stale.value.status == 409
        client.delete()


async def test_async_client_matches_the_sync_client(service_url, jpeg_sequence):
    seq = jpeg_sequence
    async with AsyncTrackerClient(service_url) as client:
        first = await client.create_session(seq.frames[0], seq.first_box)
        async_boxes = [first.box] + [(await client.track(f)).box for f in seq.frames[1:N_FRAMES]]
        assert (await client.info())["last_seq"] == N_FRAMES - 1
        await client.delete()
    with TrackerClient(service_url) as client:
        sync_boxes = [client.create_session(seq.frames[0], seq.first_box).box]
        sync_boxes += [client.track(f).box for f in seq.frames[1:N_FRAMES]]
        client.delete()
    # Same frames, same tracker, same config: the service is deterministic.
    assert _flat(async_boxes) == pytest.approx(_flat(sync_boxes), abs=1e-4)


async def test_async_stream_in_band_init_then_lossless_frames(service_url, jpeg_sequence):
    seq = jpeg_sequence
    async with AsyncTrackerStream(service_url, mode="lossless") as stream:
        first = await stream.start(seq.frames[0], seq.first_box)
        assert first.seq == 0 and first.state == "initialized" and stream.session_id
        assert stream.hello is not None and stream.hello.get("mode") == "lossless"
        results = [await stream.track(frame) for frame in seq.frames[1:N_FRAMES]]
        assert [r.seq for r in results] == list(range(1, N_FRAMES))
        session_id = stream.session_id
    with TrackerClient(service_url) as rest:  # the same boxes over REST
        rest_boxes = [rest.create_session(seq.frames[0], seq.first_box).box]
        rest_boxes += [rest.track(f).box for f in seq.frames[1:N_FRAMES]]
    assert _flat([first.box] + [r.box for r in results]) == pytest.approx(_flat(rest_boxes), abs=1e-4)
    info = httpx.get(f"{service_url}/v1/sessions/{session_id}").json()
    assert info["last_seq"] == N_FRAMES - 1


async def test_async_stream_realtime_pipelined_sends(service_url, jpeg_sequence):
    """Send frames without waiting: every seq is answered by a result or a drop, in order."""
    from client import DroppedFrame, FrameResult

    seq = jpeg_sequence
    async with AsyncTrackerStream(service_url, mode="realtime") as stream:
        await stream.start(seq.frames[0], seq.first_box)
        sent = [await stream.send_frame(f) for f in seq.frames[1:N_FRAMES]]
        answered: dict[int, str] = {}
        while sent[-1] not in answered:
            event = await stream.receive(timeout=30)
            if isinstance(event, FrameResult):
                answered[event.seq] = "result"
            elif isinstance(event, DroppedFrame):
                answered[event.seq] = "dropped"
        results = [s for s, kind in answered.items() if kind == "result"]
        assert results == sorted(results) and answered[sent[-1]] == "result"
        assert set(answered) == set(sent), "every frame is answered by a result or a drop"
        # the stats also count the init frame's result
        assert stream.stats.results - 1 + stream.stats.dropped == len(sent)


async def test_stream_into_an_existing_session_and_recreate_when_deleted(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerClient(service_url) as rest:
        rest.create_session(seq.frames[0], seq.first_box)
        last = rest.track(seq.frames[1])
        session_id = rest.session_id
    async with AsyncTrackerStream(service_url, mode="lossless") as stream:
        hello = await stream.attach(session_id, last_box=last.box)
        assert hello["session_id"] == session_id and stream.session.last_seq == 1
        result = await stream.track(seq.frames[2])
        assert result.seq == 2 and result.session_id == session_id and not result.recreated
        httpx.delete(f"{service_url}/v1/sessions/{session_id}").raise_for_status()
        again = await stream.track(seq.frames[3])
        assert again.recreated and again.state == "initialized"
        assert stream.session_id != session_id
        assert again.box == pytest.approx(result.box, abs=1e-3)
        after = await stream.track(seq.frames[4])
        assert after.seq == 1 and after.session_id == stream.session_id


def test_sync_stream(service_url, jpeg_sequence):
    seq = jpeg_sequence
    with TrackerStream(service_url, mode="lossless") as stream:
        first = stream.start(seq.frames[0], seq.first_box)
        results = [stream.track(f) for f in seq.frames[1:6]]
        assert first.state == "initialized" and [r.seq for r in results] == [1, 2, 3, 4, 5]
        assert all(_inside(r.box, seq.width, seq.height) for r in results)


def test_an_idle_blocking_stream_keeps_answering_the_servers_pings(service_factory, jpeg_sequence):
    """The blocking stream's loop runs between calls too. Before, it ran only during a call,
    so the server's pings went unanswered while the caller was elsewhere and the server closed
    the stream (1011 keepalive ping timeout) after its ping interval and timeout."""
    seq = jpeg_sequence
    url = service_factory({"TRACKER_REDIS_URL": "", "TRACKER_WS_PING_INTERVAL_S": "0.3"}).url
    with TrackerStream(url, mode="lossless") as stream:
        stream.start(seq.frames[0], seq.first_box)
        time.sleep(2.0)  # several ping intervals and timeouts, with no call in progress
        result = stream.track(seq.frames[1])
        assert result.seq == 1 and not result.recreated


def test_stream_open_to_unknown_session_is_a_typed_error(service_url):
    with TrackerStream(service_url) as stream:
        with pytest.raises((SessionNotFoundError, SessionGoneError)):
            stream.attach("s_does_not_exist")


def test_api_key_travels_on_rest_and_websocket(service_factory, jpeg_sequence):
    from client import AuthError

    seq = jpeg_sequence
    url = service_factory({"TRACKER_REDIS_URL": "", "TRACKER_API_KEYS": "key-one,key-two"}).url
    with TrackerClient(url) as anonymous:
        with pytest.raises(AuthError) as refused:
            anonymous.create_session(seq.frames[0], seq.first_box)
        assert refused.value.status == 401 and refused.value.code == "unauthenticated"
    with TrackerClient(url, api_key="key-one") as client:
        client.create_session(seq.frames[0], seq.first_box)
        assert client.track(seq.frames[1]).seq == 1
        with TrackerClient(url, api_key="key-two") as other:
            other.session.session_id = client.session_id
            other.session.last_seq = 1
            with pytest.raises(AuthError) as foreign:
                other.info()
            assert foreign.value.status == 403 and foreign.value.code == "forbidden"
    with TrackerStream(url, api_key="key-two", mode="lossless") as stream:
        assert stream.start(seq.frames[0], seq.first_box).state == "initialized"
        assert stream.track(seq.frames[1]).seq == 1
    with TrackerStream(url, api_key="wrong") as stream:
        with pytest.raises(TrackerAPIError):
            stream.start(seq.frames[0], seq.first_box)


def test_recreates_after_redis_lost_the_session(service_factory, redis_url, redis_prefix, jpeg_sequence):
    """The store forgets a session (Redis restarted or flushed): 404, and the client starts over
    from its last box on the current frame."""
    import redis

    seq = jpeg_sequence
    url = service_factory({"TRACKER_REDIS_URL": redis_url, "TRACKER_REDIS_PREFIX": redis_prefix}).url
    with TrackerClient(url) as client:
        client.create_session(seq.frames[0], seq.first_box)
        last = [client.track(f) for f in seq.frames[1:4]][-1]
        store = redis.Redis.from_url(redis_url)
        keys = list(store.scan_iter(match=f"{redis_prefix}:*"))
        assert keys, "the session should live in Redis under the test prefix"
        store.delete(*keys)
        store.close()
        result = client.track(seq.frames[4])
        assert result.recreated and result.state == "initialized"
        assert result.box == pytest.approx(last.box, abs=1e-3)
        assert client.track(seq.frames[5]).seq == 1


def test_an_unknown_target_is_not_a_lost_session(service_url, jpeg_sequence):
    """404 target_not_found leaves the session as it was: not a SessionNotFoundError (which
    tells a caller to re-create the session), over REST and over the stream alike."""
    from client import FrameError, NotFoundError

    seq = jpeg_sequence
    with TrackerClient(service_url) as client:
        client.create_session(seq.frames[0], seq.first_box)
        with pytest.raises(NotFoundError) as rest:
            client.remove_target("t9")
        assert not isinstance(rest.value, SessionNotFoundError) and rest.value.code == "target_not_found"
        assert client.track(seq.frames[1]).seq == 1
    with TrackerStream(service_url, mode="lossless") as stream:
        stream.start(seq.frames[0], seq.first_box)
        stream.send_remove_target("t9")
        event = stream.receive()
        assert isinstance(event, FrameError) and type(event.error) is NotFoundError
        assert event.error.status == 404
