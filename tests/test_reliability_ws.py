"""WebSocket clients that send fast and never read: flow control (docs/RELIABILITY.md rows 4-5).

The clients here are raw sockets with a 4 KiB receive buffer and no background reader, so a
"stalled" client really reads nothing. What must hold: the server's memory stays bounded, the
frames it could not track are counted as dropped, the connection is closed after a timeout
(protocol ping timeout, or the sender's send timeout once the socket is full), and another
session on the same replica keeps being served meanwhile.
"""

from __future__ import annotations

import json
import socket
import statistics
import threading
import time

import pytest

from service.framing import encode_message

from helpers.processes import Replica
from helpers.rest import FAST_CONFIG, create_sid, frame
from helpers.ws import RawWebSocket

pytestmark = pytest.mark.slow

SEND_TIMEOUT_S = 2
PING_S = 3


@pytest.fixture(scope="module")
def svc():
    replica = Replica(
        {
            "TRACKER_REDIS_URL": "",
            "TRACKER_WS_SEND_TIMEOUT_S": SEND_TIMEOUT_S,
            "TRACKER_WS_PING_INTERVAL_S": PING_S,
            "TRACKER_POOL_SIZE": 1,
        }
    )
    yield replica
    replica.stop()


class RestProbe(threading.Thread):
    """Another session tracked over REST while the flood runs: latencies and status codes."""

    def __init__(self, url, sid, frames):
        super().__init__(daemon=True)
        self.url, self.sid, self.frames = url, sid, frames
        self.stop_flag = threading.Event()
        self.latencies, self.statuses = [], []

    def run(self):
        n = 0
        while not self.stop_flag.is_set():
            n += 1
            t0 = time.perf_counter()
            r = frame(self.url, self.sid, n, self.frames[1 + n % (len(self.frames) - 1)])
            self.latencies.append(time.perf_counter() - t0)
            self.statuses.append(r.status_code)
            time.sleep(0.1)


def _flood(svc, ws: RawWebSocket, make_message, max_s: float) -> tuple[int, int, float, str]:
    """Send until the server has torn the stream down (or max_s). Returns (messages, bytes,
    seconds, how it ended). A send that blocks means the server stopped reading: keep trying."""
    ws.sock.settimeout(0.2)
    n = sent_bytes = 0
    t0 = last_poll = time.monotonic()
    ended = "timeout"
    while time.monotonic() - t0 < max_s:
        msg = make_message(n + 1)
        try:
            ws.send(msg)
            n += 1
            sent_bytes += len(msg)
        except TimeoutError:
            pass  # our send buffer is full: the server is not reading us right now
        except OSError as exc:  # reset / broken pipe: the server closed the socket
            ended = type(exc).__name__
            break
        if time.monotonic() - last_poll > 0.5:
            last_poll = time.monotonic()
            if svc.metrics().get("tracker_ws_connections", 0) == 0:
                ended = "stream torn down"
                break
    return n, sent_bytes, time.monotonic() - t0, ended


def _peer_closed(sock: socket.socket) -> bool:
    """True once the server has closed or reset the connection, read from /proc/net/tcp so that
    no data is read from the socket (FIN: we are no longer ESTABLISHED; RST: we left the table)."""
    local = f"{int.from_bytes(socket.inet_aton('127.0.0.1'), 'little'):08X}:{sock.getsockname()[1]:04X}"
    with open("/proc/net/tcp") as fh:
        for line in fh.readlines()[1:]:
            parts = line.split()
            if parts[1] == local:
                return parts[3] != "01"  # 01 = ESTABLISHED
    return True


def _wait_ws_gone(svc, deadline_s=20.0):
    deadline = time.monotonic() + deadline_s
    while svc.metrics().get("tracker_ws_connections", 0) != 0:
        assert time.monotonic() < deadline, "stream still registered after the close"
        time.sleep(0.1)


def test_realtime_client_that_never_reads(svc, jpeg_sequence):
    """Valid frames, as fast as the socket takes them, never reading a result."""
    seq = jpeg_sequence
    victim = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    other = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    before = svc.metrics()
    rss_before = svc.process_rss_kib()["api"]
    probe = RestProbe(svc.url, other, seq.frames[:20])
    probe.start()
    ws = RawWebSocket(svc.port, f"/v1/sessions/{victim}/stream")
    assert ws.status == 101
    try:
        n, sent, took, ended = _flood(
            svc,
            ws,
            lambda i: encode_message({"type": "frame", "seq": i}, seq.frames[1 + i % 19]),
            max_s=4 * PING_S + 10,
        )
        rss_peak = svc.process_rss_kib()["api"]
    finally:
        ws.close()
        probe.stop_flag.set()
        probe.join(timeout=30)
    assert ended != "timeout", f"server never dropped a client that does not read ({n} frames)"
    assert took < 4 * PING_S + 5  # ping timeout (2 x PING_S) or send timeout, plus slack
    after = svc.metrics()
    received = after['tracker_frames_received_total{transport="ws"}'] - before.get(
        'tracker_frames_received_total{transport="ws"}', 0
    )
    processed = after.get('tracker_frames_processed_total{transport="ws"}', 0) - before.get(
        'tracker_frames_processed_total{transport="ws"}', 0
    )
    dropped = after['tracker_frames_dropped_total{reason="superseded"}'] - before.get(
        'tracker_frames_dropped_total{reason="superseded"}', 0
    )
    assert received > 50 and dropped > 0.5 * received, (received, processed, dropped)
    # every received frame is either tracked or counted as dropped (at most one in the mailbox
    # and one in the worker when the connection went away)
    assert received - 2 <= processed + dropped <= received, (received, processed, dropped)
    # bounded memory: the server did not keep what it could not track
    assert rss_peak - rss_before < 40_000, (rss_before, rss_peak, sent)
    # the other session was served all along, at a normal pace
    assert probe.statuses and set(probe.statuses) == {200}, probe.statuses
    assert statistics.median(probe.latencies) < 2.0, probe.latencies
    print(
        f"\nflood: {n} frames / {sent / 1e6:.1f} MB in {took:.1f} s, ended: {ended}; "
        f"received {received:.0f} processed {processed:.0f} dropped {dropped:.0f}; api RSS "
        f"{rss_before} -> {rss_peak} KiB; other session p50 "
        f"{1000 * statistics.median(probe.latencies):.0f} ms over {len(probe.latencies)}"
    )


def test_client_whose_socket_fills_is_dropped_by_send_timeout(svc, jpeg_sequence):
    """Tiny malformed messages each earn an error reply, so the replies fill the socket within a
    second; the sender then blocks, and after ws_send_timeout_s the server gives up on the
    client: the stream is torn down (counted as ws_send_timeout), the session is free again.

    The close frame cannot be sent either, so the server aborts the TCP connection: the socket
    and its kernel buffers do not outlive the stream."""
    seq = jpeg_sequence
    victim = create_sid(svc.url, seq.frames[0], seq.first_box, FAST_CONFIG)
    before = svc.metrics().get('tracker_errors_total{code="ws_send_timeout"}', 0)
    rss_before = svc.process_rss_kib()["api"]
    ws = RawWebSocket(svc.port, f"/v1/sessions/{victim}/stream")
    try:
        ws.sock.settimeout(0.2)
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2 * SEND_TIMEOUT_S + 1:  # flood past the send timeout
            try:
                ws.send(b"\x00\x00")
                n += 1
            except TimeoutError:
                pass  # the server stopped reading us: its replies back up
            except OSError:  # reset: the server gave up on us and aborted the connection
                break
        deadline = time.monotonic() + 10
        while svc.metrics().get('tracker_errors_total{code="ws_send_timeout"}', 0) == before:
            assert time.monotonic() < deadline, f"send timeout never fired ({n} messages)"
            time.sleep(0.2)
        rss_peak = svc.process_rss_kib()["api"]
        _wait_ws_gone(svc)
        deadline = time.monotonic() + 10  # the 2 s close attempt, then the abort
        while not _peer_closed(ws.sock):
            assert time.monotonic() < deadline, "the server kept the TCP connection open"
            time.sleep(0.2)
        assert svc.metrics()['tracker_errors_total{code="ws_send_timeout"}'] - before == 1
        assert rss_peak - rss_before < 40_000, (rss_before, rss_peak)
        # the session is not held by the dead stream: REST and a new stream both work
        assert frame(svc.url, victim, 1, seq.frames[1]).status_code == 200
        from websockets.sync.client import connect

        with connect(f"{svc.ws_url}/v1/sessions/{victim}/stream?mode=lossless") as live:
            assert json.loads(live.recv(timeout=10))["type"] == "hello"
            live.send(encode_message({"type": "frame", "seq": 2}, seq.frames[2]))
            result = json.loads(live.recv(timeout=30))
            assert result["type"] == "result" and result["seq"] == 2, result
    finally:
        ws.close()
