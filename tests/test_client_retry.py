"""Client retries (client/retry.py) against real service processes: a 503 from the admission
queue is retried after its Retry-After and the call succeeds; a Retry-After beyond the deadline
is not waited for; a refused connection is retried until the deadline; a connection that breaks
after the request went out (the replica is killed mid-call) is retried for a frame push but not
for a create; a lossless stream sends a refused frame again; the CLI says that it retries.

The replica has one worker and one slot, a test-only step delay longer than its admission wait:
a request queued behind a frame in progress is refused (503) when its wait runs out.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from client import (
    NO_RETRY,
    RateLimitedError,
    RetryNotice,
    RetryPolicy,
    TrackerClient,
    TrackerStream,
    TransportError,
    UnavailableError,
)

from helpers.processes import Replica, free_port, one_slot_env
from helpers.rest import FAST_CONFIG, KeepAlive, create_sid, frame, in_background

pytestmark = pytest.mark.slow

DELAY_MS = 600
WAIT_S = 0.3
ENV = one_slot_env(DELAY_MS, WAIT_S, TRACKER_MAX_SESSIONS=8)


@pytest.fixture(scope="module")
def svc():
    replica = Replica(ENV)
    yield replica
    replica.stop()


class Notices(list):
    def __call__(self, notice: RetryNotice) -> None:
        self.append(notice)


def test_503_from_the_queue_is_retried_after_retry_after(svc, jpeg_sequence):
    seq = jpeg_sequence
    busy = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    notices = Notices()
    with TrackerClient(svc.url, retry=RetryPolicy(on_retry=notices)) as client:
        running = in_background(frame, svc.url, busy, 1, seq.frames[1])
        time.sleep(0.2)  # the slot is taken for another ~0.4 s, longer than WAIT_S
        t0 = time.monotonic()
        first = client.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
        elapsed = time.monotonic() - t0
        assert running.result(timeout=30).status_code == 200
        assert first.state == "initialized" and client.session_id
        [notice] = notices
        assert isinstance(notice.error, UnavailableError) and notice.error.code == "overloaded"
        assert notice.error.retry_after_s >= 1 and notice.delay_s >= notice.error.retry_after_s
        assert notice.call == "POST /v1/sessions" and notice.attempt == 1
        assert elapsed >= WAIT_S + notice.error.retry_after_s  # it waited as told, then went through
        client.delete()


def test_without_retries_the_503_reaches_the_caller(svc, jpeg_sequence):
    seq = jpeg_sequence
    busy = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    with TrackerClient(svc.url, retry=NO_RETRY) as client:
        running = in_background(frame, svc.url, busy, 1, seq.frames[1])
        time.sleep(0.2)
        with pytest.raises(UnavailableError) as err:
            client.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
        assert err.value.code == "overloaded" and err.value.retry_after_s >= 1
        assert running.result(timeout=30).status_code == 200


def test_retry_after_beyond_the_deadline_is_not_waited_for(svc, jpeg_sequence):
    """A full session table: 429 with Retry-After = the session TTL (300 s), far beyond the 5 s
    deadline: the client raises at once instead of sleeping."""
    seq = jpeg_sequence
    with TrackerClient(svc.url) as probe:
        room = probe.server_info()["limits"]["max_sessions"]
    existing = [TrackerClient(svc.url) for _ in range(room)]
    notices = Notices()
    try:
        for c in existing:
            try:
                c.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
            except RateLimitedError:
                break  # sessions of the tests before fill some of the room
        with TrackerClient(svc.url, retry=RetryPolicy(deadline_s=5.0, on_retry=notices)) as client:
            t0 = time.monotonic()
            with pytest.raises(RateLimitedError) as err:
                client.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
            assert time.monotonic() - t0 < 2.0
        assert err.value.code == "too_many_sessions" and err.value.retry_after_s >= 300
        assert notices == []
    finally:
        for c in existing:
            if c.session_id:
                c.delete()
            c.close()


def test_refused_connections_are_retried_until_the_deadline(jpeg_sequence):
    """Nothing listens on the port: a create is retried too (nothing was sent), with growing
    jittered waits, and the transport error surfaces once the 1.5 s deadline is spent."""
    seq = jpeg_sequence
    notices = Notices()
    policy = RetryPolicy(deadline_s=1.5, backoff_s=0.1, on_retry=notices)
    with TrackerClient(f"http://127.0.0.1:{free_port()}", retry=policy) as client:
        t0 = time.monotonic()
        with pytest.raises(TransportError) as err:
            client.create_session(seq.frames[0], seq.first_box)
        elapsed = time.monotonic() - t0
    assert not err.value.request_sent
    assert len(notices) >= 2 and elapsed < 1.5 + 0.5, (len(notices), elapsed)
    assert all(isinstance(n.error, TransportError) for n in notices)
    assert sum(n.delay_s for n in notices) < 1.5  # no wait past the deadline was taken


def test_a_connection_broken_after_sending_is_retried_for_frames_not_for_creates(jpeg_sequence):
    """The replica is killed (API process and workers) while a create and a frame are in
    flight: the create is not sent again (it may have created a session), the frame push is
    (the same seq can only be applied once) and gives up at its deadline."""
    seq = jpeg_sequence
    replica = Replica({**ENV, "TRACKER_TEST_STEP_DELAY_MS": 1500, "TRACKER_MAX_INFLIGHT": 2})
    try:
        frame_notices, create_notices = Notices(), Notices()
        framer = TrackerClient(replica.url, retry=RetryPolicy(deadline_s=2.0, on_retry=frame_notices))
        creator = TrackerClient(replica.url, retry=RetryPolicy(deadline_s=2.0, on_retry=create_notices))
        framer.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
        pushed = in_background(framer.track, seq.frames[1])
        created = in_background(creator.create_session, seq.frames[0], seq.first_box, FAST_CONFIG)
        time.sleep(0.6)  # both requests are with the server now
        replica.kill9()
        with pytest.raises(TransportError) as create_err:
            created.result(timeout=30)
        with pytest.raises(TransportError) as frame_err:
            pushed.result(timeout=30)
        assert create_err.value.request_sent and create_notices == []
        assert frame_err.value.request_sent is False  # the last try found nothing listening
        assert frame_notices and frame_notices[0].error.request_sent  # the first broke mid-call
        assert all(n.call.endswith("/frames") for n in frame_notices)
        framer.close()
        creator.close()
    finally:
        replica.stop()


def test_lossless_stream_sends_a_refused_frame_again(svc, jpeg_sequence):
    seq = jpeg_sequence
    busy = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    notices = Notices()
    with TrackerStream(svc.url, mode="lossless", retry=RetryPolicy(on_retry=notices)) as stream:
        stream.start(seq.frames[0], seq.first_box, FAST_CONFIG)
        running = in_background(frame, svc.url, busy, 1, seq.frames[1])
        time.sleep(0.2)
        result = stream.track(seq.frames[1])
        assert running.result(timeout=30).status_code == 200
    assert result.seq == 1 and result.state in ("tracking", "uncertain", "lost")
    [notice] = notices
    assert notice.call == "frame 1" and notice.error.code == "overloaded"
    assert notice.error.retry_after_s >= 1


def test_cli_shows_that_it_retries(jpeg_sequence, tmp_path):
    """Room for one session, held by another client that keeps it alive: the CLI's create gets
    429 with Retry-After = the 3 s TTL and says it retries; once the other client stops, its
    session expires and the CLI's retry goes through."""
    seq = jpeg_sequence
    replica = Replica({"TRACKER_REDIS_URL": "", "TRACKER_MAX_SESSIONS": 1, "TRACKER_SESSION_TTL_S": 3})
    try:
        holder = create_sid(replica.url, seq.frames[0], seq.first_box, FAST_CONFIG)
        folder = tmp_path / "frames"
        folder.mkdir()
        for i, jpeg in enumerate(seq.frames[:3]):
            (folder / f"{i:04d}.jpg").write_bytes(jpeg)
        box = ",".join(f"{v:.2f}" for v in seq.first_box)
        cmd = [sys.executable, "-m", "client.cli", str(folder), "--box", box, "--server", replica.url]
        cmd += ["--preset", "baseline", "--no-progress", "--retry-deadline", "60"]
        with KeepAlive(replica.url, holder, seq.frames):
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            first_line = proc.stderr.readline()  # blocks until the CLI reports its first retry
        out, rest = proc.communicate(timeout=120)
    finally:
        replica.stop()
    assert proc.returncode == 0, first_line + rest
    assert first_line.startswith("astabscf-track: POST /v1/sessions: 429 too_many_sessions"), first_line
    assert "retrying in" in first_line and "(attempt 2)" in first_line
    assert len(out.strip().splitlines()) == 1 + 3  # header + one row per frame


def test_a_create_slower_than_the_deadline_is_waited_for_not_abandoned(svc, jpeg_sequence):
    """The deadline bounds the retries. A create is never sent twice, so its one try keeps the
    client's whole HTTP timeout: cut to the deadline, it gave up while the server was still
    creating (every step takes DELAY_MS here), leaving a session nobody knew of."""
    seq = jpeg_sequence
    with TrackerClient(svc.url, retry=RetryPolicy(deadline_s=0.2)) as client:
        t0 = time.monotonic()
        result = client.create_session(seq.frames[0], seq.first_box, FAST_CONFIG)
        assert time.monotonic() - t0 > DELAY_MS / 1000.0
        assert result.state == "initialized" and client.session_id
        client.delete()
