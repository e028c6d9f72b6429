"""The Redis store end to end: real redis-server, real service processes.

- REST and WebSocket boxes equal core.Tracker's on the same decoded frames.
- Horizontal scaling: two processes on two ports share one Redis; one session's frames alternate
  between them and the boxes equal a single process's; the same `seq` sent to both at once is
  applied exactly once; the version rises by one per applied frame.
- The same two-replica run on a real 3-master Redis Cluster (`redis+cluster://`).
"""

from __future__ import annotations

import asyncio
import json
import threading

import httpx
import pytest
import redis
from websockets.asyncio.client import connect

from service.framing import encode_message

from helpers.reference import library_boxes
from helpers.rest import FAST_CONFIG, create, create_sid, frame

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def replicas(service_factory, redis_url, module_redis_prefix):
    env = {"TRACKER_REDIS_URL": redis_url, "TRACKER_REDIS_PREFIX": module_redis_prefix}
    return service_factory(env).url, service_factory(env).url


def test_redis_store_is_used(replicas, redis_url, module_redis_prefix, jpeg_sequence):
    a, _ = replicas
    assert httpx.get(f"{a}/v1/info").json()["store"] == "redis"
    sid = create_sid(a, jpeg_sequence.frames[0], jpeg_sequence.first_box, FAST_CONFIG)
    client = redis.Redis.from_url(redis_url)
    stored = client.hmget(f"{module_redis_prefix}:{{{sid}}}:s", "ver", "seq")
    assert stored == [b"1", b"0"]
    assert 0 < client.pttl(f"{module_redis_prefix}:{{{sid}}}:s") <= 300_000  # sliding TTL is set
    client.close()


def test_frames_alternating_between_replicas_equal_the_library(replicas, jpeg_sequence):
    seq = jpeg_sequence
    expected = library_boxes(seq.frames, seq.first_box)
    r = create(replicas[0], seq.frames[0], seq.first_box)
    assert r.status_code == 201, r.text
    body = r.json()
    sid, boxes = body["session_id"], [body["result"]["box"]]
    for i in range(1, len(seq.frames)):
        resp = frame(replicas[i % 2], sid, i, seq.frames[i])
        assert resp.status_code == 200, resp.text
        boxes.append(resp.json()["box"])
    assert boxes == expected
    info = httpx.get(f"{replicas[1]}/v1/sessions/{sid}").json()
    assert (info["version"], info["last_seq"]) == (len(seq.frames), len(seq.frames) - 1)


def test_replicas_on_a_redis_cluster_equal_the_library(service_factory, redis_cluster, jpeg_sequence):
    """TRACKER_REDIS_URL=redis+cluster://...: sessions on a real cluster, frames alternating
    between two replicas, boxes equal to the library's."""
    env = {"TRACKER_REDIS_URL": redis_cluster.url, "TRACKER_REDIS_PREFIX": "test-api-cluster"}
    replicas = service_factory(env).url, service_factory(env).url
    seq = jpeg_sequence
    frames = seq.frames[:6]
    r = create(replicas[0], frames[0], seq.first_box)
    assert r.status_code == 201, r.text
    sid, boxes = r.json()["session_id"], [r.json()["result"]["box"]]
    for i in range(1, len(frames)):
        resp = frame(replicas[i % 2], sid, i, frames[i])
        assert resp.status_code == 200, resp.text
        boxes.append(resp.json()["box"])
    assert boxes == library_boxes(frames, seq.first_box)
    raw = redis.RedisCluster.from_url(redis_cluster.node_url)
    assert raw.hget(f"test-api-cluster:{{{sid}}}:s", "ver") == str(len(frames)).encode()
    raw.close()


def test_a_replica_answers_replays_and_stale_frames_from_the_store(replicas, jpeg_sequence):
    """After a session's frames moved to the other replica, the first one's own copy of the last
    record is out of date: a resent old seq there is stale (409), the other replica's last frame
    replays its result, and a session deleted on the other replica is gone (410) for a replay."""
    a, b = replicas
    seq = jpeg_sequence
    sid = create_sid(a, seq.frames[0], seq.first_box, FAST_CONFIG)
    assert frame(a, sid, 1, seq.frames[1]).status_code == 200
    on_b = frame(b, sid, 2, seq.frames[2])
    assert on_b.status_code == 200
    stale = frame(a, sid, 1, seq.frames[1])
    assert stale.status_code == 409 and stale.json()["code"] == "stale_frame", stale.text
    assert stale.json()["last_seq"] == 2
    replay = frame(a, sid, 2, seq.frames[2])
    assert replay.status_code == 200 and replay.headers.get("x-replayed") == "true"
    mine, theirs = replay.json(), on_b.json()
    mine.pop("latency_ms"), theirs.pop("latency_ms")
    assert mine == theirs
    assert frame(a, sid, 3, seq.frames[3]).status_code == 200  # a holds the session again
    assert httpx.delete(f"{b}/v1/sessions/{sid}").status_code == 204
    gone = frame(a, sid, 3, seq.frames[3])
    assert gone.status_code == 410 and gone.json()["reason"] == "deleted", gone.text


def test_same_seq_to_both_replicas_is_applied_once(replicas, jpeg_sequence):
    seq = jpeg_sequence
    sid = create_sid(replicas[0], seq.frames[0], seq.first_box, FAST_CONFIG)
    for n in range(1, 9):
        responses = [None, None]
        barrier = threading.Barrier(2)

        def send(k, n=n, barrier=barrier, responses=responses):
            barrier.wait()
            responses[k] = frame(replicas[k], sid, n, seq.frames[n])

        threads = [threading.Thread(target=send, args=(k,)) for k in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        ok = [r for r in responses if r.status_code == 200]
        assert ok, [r.text for r in responses]
        for r in responses:  # the loser either waited and got the stored result, or was told
            if r.status_code != 200:
                assert (r.status_code, r.json()["code"]) == (409, "session_busy")
        assert len({json.dumps(r.json()["box"]) for r in ok}) == 1
        info = httpx.get(f"{replicas[n % 2]}/v1/sessions/{sid}").json()
        assert (info["version"], info["last_seq"]) == (n + 1, n)  # exactly one commit per seq
        assert info["counters"]["processed"] == n + 1


async def test_websocket_on_redis_equals_the_library(replicas, jpeg_sequence):
    seq = jpeg_sequence
    expected = library_boxes(seq.frames[:20], seq.first_box, FAST_CONFIG)
    url = replicas[1].replace("http://", "ws://")
    async with connect(f"{url}/v1/stream?mode=lossless", compression=None) as ws:
        await ws.send(
            encode_message({"type": "init", "box": list(seq.first_box), "config": FAST_CONFIG}, seq.frames[0])
        )
        hello = json.loads(await asyncio.wait_for(ws.recv(), 30))
        results = [json.loads(await asyncio.wait_for(ws.recv(), 30))]
        for i in range(1, 20):
            await ws.send(encode_message({"type": "frame", "seq": i}, seq.frames[i]))
        while len(results) < 20:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 30))
            assert msg["type"] == "result", msg
            results.append(msg)
    assert [r["box"] for r in results] == expected
    # the other replica sees the same session, state and version
    info = httpx.get(f"{replicas[0]}/v1/sessions/{hello['session_id']}").json()
    assert (info["version"], info["last_seq"]) == (20, 19)
