"""Shared fixtures: a real Redis, real service processes on free ports, real JPEG frames.

- `redis_url` / `redis_prefix`: the Redis on 127.0.0.1:6379 (TRACKER_TEST_REDIS_URL overrides);
  every test gets its own key prefix, and its keys are deleted afterwards
  (`module_redis_prefix`: one per module, for replicas a whole module shares).
- `service_factory`: starts `python -m api` as a real uvicorn process on a free port with the given
  TRACKER_* settings, waits for /readyz and returns its base URL; the processes stop at module end.
- `service_url`: one such process with the embedded memory store, shared by a module.
- `jpeg_sequence`: the first frames of a real shared sequence, re-encoded as JPEG, with the
  0-based first ground-truth box. Tests that need ../shared/data skip when it is absent.
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings as hypothesis_settings

# CI replays the same examples every run (a red CI then means a regression, not a new random
# draw); local runs keep exploring new inputs and store what they find in .hypothesis/.
hypothesis_settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    hypothesis_settings.load_profile("ci")

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = REPO.parent / "shared" / "data"
SEQUENCES_DIR = DATA_DIR / "sequences"
DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"


def require_data() -> Path:
    if not SEQUENCES_DIR.is_dir():
        pytest.skip(f"shared data not found at {SEQUENCES_DIR} (clone shared/ beside the repo)")
    return DATA_DIR


# ---------------------------------------------------------------- Redis


@pytest.fixture(scope="session")
def redis_url() -> str:
    import redis

    url = os.environ.get("TRACKER_TEST_REDIS_URL", DEFAULT_REDIS_URL)
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1).ping()
    except redis.exceptions.RedisError as exc:
        pytest.skip(f"no Redis at {url} ({exc}); run `make redis`")
    return url


def _private_prefix(redis_url: str, tag: str):
    """Yield a fresh key prefix, then delete every key under it."""
    import redis

    prefix = f"{tag}-{secrets.token_hex(4)}"
    yield prefix
    client = redis.Redis.from_url(redis_url)
    keys = list(client.scan_iter(match=f"{prefix}:*", count=500))
    if keys:
        client.delete(*keys)
    client.close()


@pytest.fixture
def redis_prefix(redis_url):
    """A key prefix private to this test; all its keys are removed afterwards."""
    yield from _private_prefix(redis_url, "test")


@pytest.fixture(scope="module")
def module_redis_prefix(redis_url, request):
    """A key prefix shared by one module's replicas (named after the module); its keys are
    removed when the module is done."""
    yield from _private_prefix(redis_url, "test-" + request.module.__name__.removeprefix("test_"))


# ---------------------------------------------------------------- service processes


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServiceProcess:
    """`python -m api` in a child process on a free port, with TRACKER_* settings from `env`;
    waits until `ready_path` answers 200 (and stops the process if it never does)."""

    log_prefix = "service-"
    own_process_group = False  # Replica: API process and workers in one group, killed at once

    def __init__(self, env: dict[str, str], ready_timeout_s: float = 90.0, ready_path: str = "/readyz"):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"
        self.log = tempfile.NamedTemporaryFile(prefix=self.log_prefix, suffix=".log", delete=False)
        full_env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "TRACKER_POOL_SIZE": "1",
            **{k: str(v) for k, v in env.items()},
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "api", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=REPO,
            env=full_env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=self.own_process_group,
        )
        try:
            self.wait_ready(ready_timeout_s, ready_path)
        except RuntimeError:
            self.stop()
            raise

    def wait_ready(self, timeout_s: float = 30.0, path: str = "/readyz") -> None:
        import httpx

        name = type(self).__name__
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(self.url + path, timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"{name} not ready after {timeout_s} s:\n{self.log_tail()}")

    def log_tail(self, n: int = 4000) -> str:
        return Path(self.log.name).read_text(errors="replace")[-n:]

    def _terminate(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def stop(self) -> None:
        self._terminate()
        self.log.close()
        Path(self.log.name).unlink(missing_ok=True)


@pytest.fixture(scope="module")
def service_factory():
    """Call with a dict of TRACKER_* settings; returns the ServiceProcess (use `.url`).
    `ready_path="/healthz"` for a service that is meant never to become ready."""
    started: list[ServiceProcess] = []

    def start(env: dict[str, str] | None = None, ready_path: str = "/readyz") -> ServiceProcess:
        proc = ServiceProcess(env or {}, ready_path=ready_path)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.stop()


@pytest.fixture(scope="module")
def memory_replica():
    """One `Replica` (own process group, see test_reliability_helpers) with the embedded memory
    store, shared by a module."""
    from test_reliability_helpers import Replica  # imported late: that module imports this one

    replica = Replica({"TRACKER_REDIS_URL": ""})
    yield replica
    replica.stop()


@pytest.fixture(scope="module")
def service_url(service_factory) -> str:
    """A service with the embedded memory store and default limits."""
    return service_factory({"TRACKER_REDIS_URL": ""}).url


# ---------------------------------------------------------------- real JPEG frames


@dataclass
class JpegSequence:
    name: str
    frames: list[bytes]  # JPEG bytes, as a client would send them
    first_box: tuple[float, float, float, float]  # 0-based x, y, w, h
    width: int
    height: int


def load_jpeg_sequence(
    name: str = "Crossing", n: int = 40, size: tuple[int, int] | None = None, quality: int = 90
) -> JpegSequence:
    """First `n` frames of a shared sequence re-encoded as JPEG (optionally resized to `size`,
    with the ground-truth box scaled along)."""
    import cv2

    seq_dir = require_data() / "sequences" / name
    paths = sorted((seq_dir / "img").glob("*.jpg"))[:n]
    gt_line = (seq_dir / "groundtruth_rect.txt").read_text().splitlines()[0]
    x, y, w, h = (float(v) for v in gt_line.replace("\t", ",").replace(" ", ",").split(",")[:4])
    box = (x - 1.0, y - 1.0, w, h)  # OTB is 1-based
    frames = []
    width = height = 0
    for path in paths:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if size is not None:
            sx, sy = size[0] / img.shape[1], size[1] / img.shape[0]
            if not frames:
                box = (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        height, width = img.shape[:2]
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        frames.append(buf.tobytes())
    return JpegSequence(name, frames, box, width, height)


@pytest.fixture(scope="session")
def jpeg_sequence() -> JpegSequence:
    return load_jpeg_sequence()


@pytest.fixture(scope="session")
def jpeg_frame(jpeg_sequence) -> bytes:
    return jpeg_sequence.frames[0]
