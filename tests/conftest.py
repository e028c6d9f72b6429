"""Shared fixtures: a real Redis, real service processes on free ports, real JPEG frames.

- `redis_url` / `redis_prefix`: the Redis on 127.0.0.1:6379 (TRACKER_TEST_REDIS_URL overrides);
  every test gets its own key prefix, and its keys are deleted afterwards
  (`module_redis_prefix`: one per module, for replicas a whole module shares).
- `redis_cluster`: a private 3-master Redis Cluster on free ports, started once per test run
  (`RedisClusterServers`; `.url` is the `redis+cluster://` URL the service takes).
- `service_factory`: starts `python -m api` as a real uvicorn process on a free port with the given
  TRACKER_* settings, waits for /readyz and returns its base URL; the processes stop at module end.
- `service_url`: one such process with the embedded memory store, shared by a module.
- `jpeg_sequence`: the first frames of a real sequence of the shared data set, re-encoded as
  JPEG, with the 0-based first ground-truth box (skips when the data set is absent).

The classes and functions behind them are in `tests/helpers/`, which test modules import too.
"""

from __future__ import annotations

import os
import secrets

import pytest
from hypothesis import settings as hypothesis_settings

from helpers.data import JpegSequence, load_jpeg_sequence
from helpers.processes import RedisClusterServers, Replica, ServiceProcess

# CI replays the same examples every run (a red CI then means a regression, not a new random
# draw); local runs keep exploring new inputs and store what they find in .hypothesis/.
hypothesis_settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    hypothesis_settings.load_profile("ci")

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"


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


@pytest.fixture(scope="session")
def redis_cluster():
    """A private 3-master Redis Cluster for the whole run (skips when redis-server is missing);
    tests share it, so each keeps to its own key prefix."""
    cluster = RedisClusterServers(masters=3)
    yield cluster
    cluster.stop()


# ---------------------------------------------------------------- service processes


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
    """One `Replica` (own process group, so that a kill takes its workers too) with the embedded
    memory store, shared by a module."""
    replica = Replica({"TRACKER_REDIS_URL": ""})
    yield replica
    replica.stop()


@pytest.fixture(scope="module")
def service_url(service_factory) -> str:
    """A service with the embedded memory store and default limits."""
    return service_factory({"TRACKER_REDIS_URL": ""}).url


# ---------------------------------------------------------------- real JPEG frames


@pytest.fixture(scope="session")
def jpeg_sequence() -> JpegSequence:
    return load_jpeg_sequence()


@pytest.fixture(scope="session")
def jpeg_frame(jpeg_sequence) -> bytes:
    return jpeg_sequence.frames[0]
