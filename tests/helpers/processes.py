"""Real processes for the tests: the service (`python -m api`) and a private redis-server.

- `ServiceProcess`: `python -m api` on a free port with the given TRACKER_* settings, ready once
  `/readyz` (or another path) answers 200.
- `Replica`: the same in its own process group, so `kill9()` takes the API process and its
  worker processes down at once, the way a container kill or a lost machine does.
- `RedisServer`: a private `redis-server` on a free port, for tests that stop and restart Redis
  (the one on 6379 that the other tests use is never touched).
- `RedisClusterServers`: a private 3-master Redis Cluster (`redis-server --cluster-enabled yes`,
  joined by `redis-cli --cluster create`), for the store contract suite and `scripts/redis-cluster.sh`.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from tools.ports import free_port
from tools.redis_server import PrivateRedis

from helpers.rest import parse_metrics

REPO = Path(__file__).resolve().parents[2]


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


def one_slot_env(step_delay_ms: int, admission_wait_s: float, **extra) -> dict:
    """Settings of a replica whose pool is busy when the test says so: one worker, one slot, a
    test-only step delay, the admission wait the test needs, the memory store; plus `extra`."""
    return {
        "TRACKER_REDIS_URL": "",
        "TRACKER_POOL_SIZE": 1,
        "TRACKER_MAX_INFLIGHT": 1,
        "TRACKER_TEST_STEP_DELAY_MS": step_delay_ms,
        "TRACKER_ADMISSION_WAIT_S": admission_wait_s,
        **extra,
    }


class RedisServer(PrivateRedis):
    """tools.redis_server.PrivateRedis, skipping the test when redis-server is not installed."""

    def __init__(self):
        if shutil.which("redis-server") is None:
            pytest.skip("redis-server is not installed (apt-get install redis-server)")
        super().__init__()


class RedisClusterServers:
    """A private Redis Cluster: `masters` redis-servers with `--cluster-enabled yes` on free
    loopback ports (bus ports chosen too, so port + 10000 never has to be free), joined by
    `redis-cli --cluster create --cluster-replicas 0`; persistence off like production.
    `url` is the service's cluster URL (`redis+cluster://`), `node_url` a plain URL of one node."""

    def __init__(self, masters: int = 3):
        exe, cli = shutil.which("redis-server"), shutil.which("redis-cli")
        if exe is None or cli is None:
            pytest.skip("redis-server / redis-cli are not installed (apt-get install redis-server)")
        self.dir = tempfile.TemporaryDirectory(prefix="redis-cluster-")
        self.ports = [free_port() for _ in range(masters)]
        self.procs: list[subprocess.Popen] = []
        try:
            for port in self.ports:
                node_dir = Path(self.dir.name) / str(port)
                node_dir.mkdir()
                self.procs.append(
                    subprocess.Popen(
                        [
                            *(exe, "--port", str(port), "--bind", "127.0.0.1"),
                            *("--cluster-enabled", "yes", "--cluster-port", str(free_port())),
                            *("--cluster-config-file", "nodes.conf", "--dir", str(node_dir)),
                            *("--save", "", "--appendonly", "no"),
                        ],
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
            self._wait(lambda r: r.ping())
            nodes = [f"127.0.0.1:{port}" for port in self.ports]
            subprocess.run(
                [cli, "--cluster", "create", *nodes, "--cluster-replicas", "0", "--cluster-yes"],
                check=True,
                capture_output=True,
                timeout=60,
            )
            self._wait(lambda r: r.cluster("info")["cluster_state"] == "ok")
        except BaseException:
            self.stop()
            raise
        self.url = f"redis+cluster://127.0.0.1:{self.ports[0]}"
        self.node_url = f"redis://127.0.0.1:{self.ports[0]}"

    def _wait(self, check, timeout_s: float = 30.0) -> None:
        """Until `check(client)` holds on every node."""
        import redis

        deadline = time.monotonic() + timeout_s
        pending = list(self.ports)
        while pending:
            port = pending[0]
            try:
                with redis.Redis(port=port, socket_connect_timeout=0.5, decode_responses=True) as r:
                    if check(r):
                        pending.pop(0)
                        continue
            except redis.exceptions.RedisError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"redis cluster node {port} not ready after {timeout_s} s")
            time.sleep(0.05)

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        self.procs = []
        self.dir.cleanup()
