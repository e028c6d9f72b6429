"""Durability `checkpoint` against real replicas and a real Redis (docs/api.md "Durability").

A `checkpoint` session commits its full tracker state every K frames (here K = 10) and only a
small record in between, so:
- while its frames go to the replica that holds the live tracker, the boxes are the library's;
- the frames between checkpoints write a few hundred bytes to Redis each, not the state;
- after a SIGKILL, another replica resumes from the last checkpoint, re-centred on the last
  committed box, and says so (`resumed_from_seq`); replay of the last frame still answers;
- after a clean stop (SIGTERM), or once the stream has been idle for T, the live state has been
  saved, and another replica carries on exactly.

Each test's first replica is its own (it is killed or stopped); the survivor is shared. All use a
private redis-server, so its INFO counters see only this module's traffic.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
import redis

from core import Tracker, TrackerConfig

from helpers.processes import RedisServer, Replica
from helpers.rest import FAST_CONFIG, create, create_sid, frame, info

pytestmark = pytest.mark.slow

K = 10
IDLE_T_MS = 1500


def _env(redis_url: str, **extra) -> dict:
    return {
        "TRACKER_REDIS_URL": redis_url,
        "TRACKER_POOL_SIZE": 1,
        "TRACKER_CHECKPOINT_FRAMES": K,
        "TRACKER_CHECKPOINT_MS": 600_000,  # K decides, not T (except in the idle test)
        **extra,
    }


@pytest.fixture(scope="module")
def cluster():
    """A private Redis, the shared survivor and three replicas to lose, started together."""
    server = RedisServer()
    with ThreadPoolExecutor(5) as ex:
        futures = {
            "survivor": ex.submit(Replica, _env(server.url, TRACKER_POOL_SIZE=2)),
            "killed": ex.submit(Replica, _env(server.url)),
            "stopped": ex.submit(Replica, _env(server.url)),
            "idle": ex.submit(Replica, _env(server.url, TRACKER_CHECKPOINT_MS=IDLE_T_MS)),
            "peer": ex.submit(Replica, _env(server.url)),
        }
        replicas = {name: f.result() for name, f in futures.items()}
    yield server, replicas
    for replica in replicas.values():
        replica.stop()
    server.stop()


def _library_boxes(seq, n: int) -> list[tuple[float, ...]]:
    """The library's boxes on frames 1..n-1 of `seq`, decoded as the service decodes them."""
    tracker = Tracker(TrackerConfig(**FAST_CONFIG))
    frames = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in seq.frames[:n]]
    tracker.init(frames[0], seq.first_box)
    return [tuple(tracker.update(f).box) for f in frames[1:]]


def _create(url: str, seq, durability: str = "checkpoint") -> str:
    return create_sid(url, seq.frames[0], seq.first_box, FAST_CONFIG, durability=durability)


def _push(url: str, sid: str, seq, first: int, last: int) -> list[dict]:
    out = []
    for i in range(first, last + 1):
        r = frame(url, sid, i, seq.frames[i])
        assert r.status_code == 200, r.text
        out.append(r.json())
    return out


def _box(result: dict) -> tuple[float, ...]:
    b = result["box"]
    return (b["x"], b["y"], b["w"], b["h"])


def _iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    w = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    h = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    return w * h / (aw * ah + bw * bh - w * h)


def _redis_input_bytes(server) -> int:
    return int(redis.Redis.from_url(server.url).info("stats")["total_net_input_bytes"])


def test_checkpoint_tracks_as_the_library_and_writes_the_state_every_k_frames(cluster, jpeg_sequence):
    server, replicas = cluster
    seq, url = jpeg_sequence, replicas["survivor"].url
    expected = _library_boxes(seq, 31)
    sid = _create(url, seq)
    assert info(url, sid).json()["durability"] == "checkpoint"
    early_before = replicas["survivor"].metrics().get("tracker_pool_early_answers", 0)

    results = _push(url, sid, seq, 1, 20)  # checkpoints on frames 10 and 20
    assert info(url, sid).json()["checkpoint_seq"] == 20
    before = _redis_input_bytes(server)
    results += _push(url, sid, seq, 21, 29)  # nine frames between checkpoints
    small = (_redis_input_bytes(server) - before) / 9
    body = info(url, sid).json()
    assert body["checkpoint_seq"] == 20 and body["last_seq"] == 29
    results += _push(url, sid, seq, 30, 30)
    assert info(url, sid).json()["checkpoint_seq"] == 30

    # the live tracker on the replica's worker: exactly the library's boxes, no resume
    assert [_box(r) for r in results] == [pytest.approx(b, abs=1e-6) for b in expected]
    assert not any("resumed_from_seq" in r for r in results)
    # every frame but the three checkpoints was answered before the worker learned from it
    early = replicas["survivor"].metrics()["tracker_pool_early_answers"] - early_before
    assert early == 27, early
    # each frame between checkpoints sent the record, not the ~0.5 MB state (the lease, the
    # commit script's arguments and the last result: a few KB at most)
    print(f"Redis input per frame between checkpoints: {small:.0f} bytes")
    assert small < 4096, small


def test_checkpoint_resumes_from_the_last_checkpoint_after_a_sigkill(cluster, jpeg_sequence):
    _, replicas = cluster
    seq = jpeg_sequence
    victim, survivor = replicas["killed"], replicas["survivor"]
    expected = _library_boxes(seq, 20)
    sid = _create(victim.url, seq)
    before = _push(victim.url, sid, seq, 1, 15)  # checkpoint at 10; 11..15 only on the victim
    victim.kill9()

    replay = frame(survivor.url, sid, 15, seq.frames[15])
    assert replay.status_code == 200 and replay.headers.get("x-replayed") == "true"
    assert _box(replay.json()) == _box(before[-1])

    after = _push(survivor.url, sid, seq, 16, 19)
    assert after[0]["resumed_from_seq"] == 10
    assert not any("resumed_from_seq" in r for r in after[1:])
    # re-centred on frame 15's box, the resumed tracker follows the target: close to the
    # library's boxes, not equal (it lost five frames of learning)
    for r, b in zip(after, expected[15:19]):
        assert _iou(_box(r), b) > 0.7, (_box(r), b)
    assert info(survivor.url, sid).json()["checkpoint_seq"] >= 16  # the resumed state was saved


def test_a_clean_stop_saves_the_live_state_and_another_replica_carries_on_exactly(cluster, jpeg_sequence):
    _, replicas = cluster
    seq = jpeg_sequence
    leaving, survivor = replicas["stopped"], replicas["survivor"]
    expected = _library_boxes(seq, 21)
    sid = _create(leaving.url, seq)
    results = _push(leaving.url, sid, seq, 1, 15)
    leaving.stop()  # SIGTERM: drain, flush the checkpoint sessions' live state, exit
    assert info(survivor.url, sid).json()["checkpoint_seq"] == 15
    results += _push(survivor.url, sid, seq, 16, 20)
    assert not any("resumed_from_seq" in r for r in results)
    assert [_box(r) for r in results] == [pytest.approx(b, abs=1e-6) for b in expected]


def test_an_idle_stream_has_its_state_saved_after_t(cluster, jpeg_sequence):
    _, replicas = cluster
    seq = jpeg_sequence
    victim, survivor = replicas["idle"], replicas["survivor"]
    expected = _library_boxes(seq, 18)
    sid = _create(victim.url, seq)
    results = _push(victim.url, sid, seq, 1, 13)
    deadline = time.monotonic() + 10 * IDLE_T_MS / 1000
    while info(survivor.url, sid).json()["checkpoint_seq"] != 13:
        assert time.monotonic() < deadline, "the idle session's state was never saved"
        time.sleep(0.2)
    victim.kill9()
    results += _push(survivor.url, sid, seq, 14, 17)
    assert not any("resumed_from_seq" in r for r in results)
    assert [_box(r) for r in results] == [pytest.approx(b, abs=1e-6) for b in expected]


def test_every_frame_stays_the_rest_default_and_durability_is_checked(cluster, jpeg_sequence):
    _, replicas = cluster
    seq, url = jpeg_sequence, replicas["survivor"].url
    sid = _create(url, seq, durability="")
    body = info(url, sid).json()
    assert body["durability"] == "every_frame" and body["checkpoint_seq"] == 0
    _push(url, sid, seq, 1, 3)
    assert info(url, sid).json()["checkpoint_seq"] == 3
    # also accepted inside `config`, and refused when unknown or given twice differently
    sid = create_sid(url, seq.frames[0], seq.first_box, {**FAST_CONFIG, "durability": "checkpoint"})
    assert info(url, sid).json()["durability"] == "checkpoint"
    for config, durability in ((None, "sometimes"), ({"durability": "checkpoint"}, "every_frame")):
        r = create(url, seq.frames[0], seq.first_box, config, durability=durability)
        assert r.status_code == 422 and r.json()["code"] == "invalid_config", r.text


def _redis_calls(server, command: str) -> int:
    stats = redis.Redis.from_url(server.url).info("commandstats")
    return int(stats.get(f"cmdstat_{command}", {}).get("calls", 0))


@pytest.mark.parametrize("durability", ["every_frame", "checkpoint"])
def test_a_frame_on_the_replica_that_holds_the_session_is_one_store_call(cluster, jpeg_sequence, durability):
    """The replica knows the record it committed and its worker holds the tracker: no lease
    and no read, one compare-and-set script per frame (the lease + read script is gone)."""
    server, replicas = cluster
    seq, url = jpeg_sequence, replicas["survivor"].url
    sid = _create(url, seq, durability)
    _push(url, sid, seq, 1, 2)
    before = _redis_calls(server, "evalsha")
    _push(url, sid, seq, 3, 12)
    assert _redis_calls(server, "evalsha") - before == 10


@pytest.mark.parametrize("durability", ["every_frame", "checkpoint"])
def test_frames_alternating_between_two_replicas_stay_exact(cluster, jpeg_sequence, durability):
    """No affinity at all: each replica's own last record is stale by the time its next frame
    comes, its unleased commit is refused, and the frame is done again from the store, under
    the lease: the boxes are still the library's, in both modes, and nothing resumes."""
    _, replicas = cluster
    seq = jpeg_sequence
    urls = [replicas["survivor"].url, replicas["peer"].url]
    expected = _library_boxes(seq, 13)
    sid = _create(urls[0], seq, durability)
    results = []
    for i in range(1, 13):
        results += _push(urls[i % 2], sid, seq, i, i)
    assert not any("resumed_from_seq" in r for r in results)
    assert [_box(r) for r in results] == [pytest.approx(b, abs=1e-6) for b in expected]
    body = info(urls[0], sid).json()
    assert body["last_seq"] == 12 and body["version"] == 13
