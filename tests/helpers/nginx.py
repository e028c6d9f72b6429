"""The shipped docker/nginx.conf, run by the real nginx binary in front of local replicas.

`local_conf` changes only what cannot hold outside compose: the upstream's one `server api:8000
resolve ...;` line becomes one line per local address (same parameters, minus `resolve`: Debian's
nginx 1.22 predates it, and loopback addresses need no DNS), and `listen 80` a loopback port.
`NginxProxy` runs that file in the foreground (`daemon off`) and waits until it answers.
`SilentServer` is an address that accepts no connection and refuses none, like a container that
is gone while its address is still in nginx's upstream.
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from helpers.processes import REPO, free_port

NGINX_CONF = REPO / "docker" / "nginx.conf"
_UPSTREAM_SERVER = re.compile(r"^(\s*)server api:8000 resolve( [^;]*)?;$", re.M)


def nginx_or_skip() -> str:
    exe = shutil.which("nginx")
    if exe is None:
        pytest.skip("nginx not installed (make nginx installs Debian's nginx-light)")
    return exe


def local_conf(servers: list[str], port: int | None = None) -> str:
    """docker/nginx.conf with the upstream pointing at `servers` ("host:port") and, when `port`
    is given, listening on 127.0.0.1:port."""
    text = NGINX_CONF.read_text()
    found = _UPSTREAM_SERVER.search(text)
    assert found, "docker/nginx.conf: no `server api:8000 resolve ...;` line in the upstream"
    indent, params = found.group(1), found.group(2) or ""
    lines = "\n".join(f"{indent}server {s}{params};" for s in servers)
    text = text[: found.start()] + lines + text[found.end() :]
    if port is not None:
        assert "listen 80;" in text
        text = text.replace("listen 80;", f"listen 127.0.0.1:{port};")
    return text


class NginxProxy:
    """nginx on a free loopback port in front of `servers`, with the shipped configuration."""

    def __init__(self, workdir: Path, servers: list[str]):
        exe = nginx_or_skip()
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"
        conf = workdir / "nginx.conf"
        conf.write_text(local_conf(servers, self.port))
        self.proc = subprocess.Popen(
            [exe, "-c", str(conf), "-p", str(workdir), "-g", f"daemon off; pid {workdir / 'nginx.pid'};"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + 10
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"nginx exited: {self.proc.stderr.read().decode(errors='replace')}")
            try:
                httpx.get(self.url + "/healthz", timeout=1)
                return
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise RuntimeError("nginx did not answer within 10 s") from None
                time.sleep(0.05)

    def stop(self) -> str:
        """Stop nginx gracefully; its error log (stderr). Raises if it did not exit cleanly."""
        self.proc.terminate()
        _, errors = self.proc.communicate(timeout=10)
        text = errors.decode(errors="replace")
        assert self.proc.returncode == 0, text[-2000:]
        return text


class SilentServer:
    """A loopback address whose SYNs go unanswered: a listening socket with a full accept queue
    (backlog 0, filled by two connections nobody accepts), so a connect neither succeeds nor is
    refused and only a connect timeout ends it, as for a container whose address has vanished."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(0)
        self.address = f"127.0.0.1:{self.sock.getsockname()[1]}"
        self._fillers = []
        for _ in range(2):
            filler = socket.socket()
            filler.setblocking(False)
            filler.connect_ex(self.sock.getsockname())
            self._fillers.append(filler)
        time.sleep(0.05)
        probe = socket.socket()
        probe.settimeout(0.3)
        try:
            probe.connect(self.sock.getsockname())
            silent = False
        except TimeoutError:
            silent = True
        finally:
            probe.close()
        if not silent:
            self.close()
            pytest.skip("this kernel answered a connect to a full accept queue; cannot make a silent address")

    def close(self) -> None:
        for s in [*self._fillers, self.sock]:
            s.close()
