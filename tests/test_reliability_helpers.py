"""Helpers for the reliability, security and fuzz tests (no tests of its own).

- `Replica`: `python -m api` in its own process group, so `kill9()` takes the API process and its
  worker processes down at once, the way a container kill or a lost machine does.
- `RedisServer`: a private `redis-server` on a free port, for tests that stop and restart Redis
  (the shared one on 6379 is never touched).
- small REST helpers and a Prometheus text parser.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import struct
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from conftest import ServiceProcess, free_port

# The speed of the tracker is not under test here; the cheapest preset keeps the suite short.
FAST_CONFIG = {"preset": "baseline"}


class Replica(ServiceProcess):
    """One service replica (uvicorn + its worker pool) on a free port, in its own process group."""

    log_prefix = "replica-"
    own_process_group = True  # kill9() reaches the workers too

    # ------------------------------------------------------------ processes

    def children(self) -> list[int]:
        """Direct children of the API process (workers and multiprocessing's resource tracker)."""
        pids = []
        task_dir = Path(f"/proc/{self.proc.pid}/task")
        for task in task_dir.glob("*"):
            try:
                pids += [int(p) for p in (task / "children").read_text().split()]
            except OSError:
                pass
        return sorted(set(pids))

    def worker_pids(self) -> list[int]:
        return [pid for pid in self.children() if "spawn_main" in cmdline(pid)]

    def process_rss_kib(self) -> dict[str, int]:
        """Resident memory of the API process and of each worker, in KiB."""
        out = {"api": rss_kib(self.proc.pid)}
        for i, pid in enumerate(self.worker_pids()):
            out[f"worker{i}"] = rss_kib(pid)
        return out

    def kill9(self) -> None:
        """SIGKILL the whole replica (API process and workers) with no chance to clean up."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=10)

    def _terminate(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        try:  # whatever is left of the group (workers of a killed or hung replica)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc.poll() is None:
            self.proc.wait(timeout=10)

    # ------------------------------------------------------------ observation

    def metrics(self) -> dict[str, float]:
        return parse_metrics(httpx.get(self.url + "/metrics", timeout=5).text)


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*(?:\{[^}]*\})?)\s+(\S+)$")


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {'name{label="v"}': value}; unlabelled samples keyed by bare name."""
    out = {}
    for line in text.splitlines():
        m = _SAMPLE.match(line.strip())
        if m and not line.startswith("#"):
            out[m.group(1)] = float(m.group(2))
    return out


class RedisServer:
    """A private redis-server on a free loopback port, persistence off like production."""

    def __init__(self):
        exe = shutil.which("redis-server")
        if exe is None:
            pytest.skip("redis-server is not installed (apt-get install redis-server)")
        self.exe = exe
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [
                self.exe,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--protected-mode",
                "yes",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        import redis

        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                redis.Redis(port=self.port, socket_connect_timeout=0.5).ping()
                return
            except redis.exceptions.RedisError:
                time.sleep(0.05)
        raise RuntimeError("private redis-server did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def one_slot_env(step_delay_ms: int, admission_wait_s: float, **extra) -> dict:
    """Settings of a replica whose pool is busy when the test says so: one worker, one slot, a
    test-only step delay, the admission wait the test needs, the memory store; plus `extra`."""
    return {
        "TRACKER_REDIS_URL": "",
        "TRACKER_POOL_SIZE": 1,
        "TRACKER_MAX_INFLIGHT": 1,
        "TRACKER_STEP_DELAY_MS": step_delay_ms,
        "TRACKER_ADMISSION_WAIT_S": admission_wait_s,
        **extra,
    }


class KeepAlive:
    """Another client keeping a session alive from a thread (a frame every `every_s`) until
    stopped: it holds the one session slot in tests of a full session table."""

    def __init__(self, url: str, sid: str, frames: list[bytes], every_s: float = 0.4):
        import threading

        self.url, self.sid, self.frames, self.every_s = url, sid, frames, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        n = 0
        while not self._stop.wait(self.every_s):
            n += 1
            frame(self.url, self.sid, n, self.frames[n % len(self.frames)])

    def __enter__(self) -> KeepAlive:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def __exit__(self, *exc) -> None:
        self.stop()


def in_background(fn, *args, **kw):
    """Run `fn(*args, **kw)` in a thread; returns its Future."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(1)
    future = pool.submit(fn, *args, **kw)
    pool.shutdown(wait=False)
    return future


# ---------------------------------------------------------------- REST helpers


def box_text(box) -> str:
    return ",".join(str(float(v)) for v in box)


def create(url, jpeg, box, *, config=FAST_CONFIG, headers=None, timeout=60):
    data = {"box": box if isinstance(box, str) else box_text(box)}
    if config is not None:
        data["config"] = json.dumps(config)
    return httpx.post(
        f"{url}/v1/sessions",
        files={"image": ("f.jpg", jpeg, "image/jpeg")},
        data=data,
        headers=headers,
        timeout=timeout,
    )


def create_sid(url, jpeg, box, **kw) -> str:
    r = create(url, jpeg, box, **kw)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def frame(url, sid, seq, jpeg, *, headers=None, content_type="image/jpeg", timeout=60):
    hdrs = {"content-type": content_type} if content_type else {}
    return httpx.post(
        f"{url}/v1/sessions/{sid}/frames",
        params={"seq": seq},
        content=jpeg,
        headers={**hdrs, **(headers or {})},
        timeout=timeout,
    )


def info(url, sid, *, headers=None):
    return httpx.get(f"{url}/v1/sessions/{sid}", headers=headers, timeout=10)


def assert_problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["code"] == code and body["status"] == status, body
    return body


# ---------------------------------------------------------------- a WS client that never reads


class RawWebSocket:
    """A minimal RFC 6455 client over a plain socket with a tiny receive buffer. Unlike a library
    client it has no background reader, so when the test does not read, nothing does: the
    server's sends back up exactly as with a stalled browser tab."""

    def __init__(self, port: int, path: str, *, rcvbuf: int = 4096, headers: dict | None = None):
        import base64
        import socket

        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\n{extra}\r\n".encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError(f"handshake failed: {head!r}")
            head += chunk
        self.status = int(head.split(b" ", 2)[1])

    def send(self, payload: bytes, opcode: int = 0x2) -> None:
        n = len(payload)
        if n < 126:
            header = bytes([0x80 | opcode, 0x80 | n])
        elif n < 65536:
            header = bytes([0x80 | opcode, 0x80 | 126]) + struct.pack(">H", n)
        else:
            header = bytes([0x80 | opcode, 0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = (
            bytes(b ^ mask[i % 4] for i, b in enumerate(payload)) if n < 4096 else _xor_mask(payload, mask)
        )
        self.sock.sendall(header + mask + masked)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def _xor_mask(payload: bytes, mask: bytes) -> bytes:
    import numpy as np

    data = np.frombuffer(payload, np.uint8)
    tiled = np.resize(np.frombuffer(mask, np.uint8), data.shape)
    return (data ^ tiled).tobytes()
