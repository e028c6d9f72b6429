"""The deploy files (Dockerfile, docker-compose.yml, docker/nginx.conf) are valid and say what
the deployment needs. No Docker engine runs here: `docker compose config` and `nginx -t` are
used where those tools are installed, and a structural parse checks the rest everywhere."""

from __future__ import annotations

import re
import shutil
import subprocess
from fnmatch import fnmatch
from pathlib import Path

import pytest

from helpers.nginx import NGINX_CONF, NginxProxy, local_conf

yaml = pytest.importorskip("yaml", reason="PyYAML (dev extra) parses docker-compose.yml")

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"  # at the top level, where `docker build .` looks
DOCKERIGNORE = REPO / ".dockerignore"


def service_default(name: str) -> float:
    """A default of the service's settings (api.settings, where each is defined once)."""
    from api.settings import Settings

    return Settings.model_fields[name].default


def models_dir_env() -> str:
    try:
        from core.deep.registry import MODELS_ENV
    except ImportError:
        return "ASTABSCF_MODELS_DIR"
    return MODELS_ENV


# ------------------------------------------------------------------ docker-compose.yml
@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _command_list(service: dict) -> list[str]:
    command = service.get("command", [])
    return command.split() if isinstance(command, str) else [str(c) for c in command]


def _option(command: list[str], flag: str) -> str | None:
    return command[command.index(flag) + 1] if flag in command[:-1] else None


def test_compose_has_redis_api_nginx(compose):
    assert set(compose["services"]) >= {"redis", "api", "nginx"}


def test_compose_redis_is_a_capped_cache_without_persistence(compose):
    redis = compose["services"]["redis"]
    command = _command_list(redis)
    assert command[0] == "redis-server"
    assert _option(command, "--save") == ""
    assert _option(command, "--appendonly") == "no"
    assert _option(command, "--maxmemory-policy") == "noeviction"
    cap = _option(command, "--maxmemory")
    assert cap and re.fullmatch(r"\d+(kb|mb|gb)?", cap.lower()) and not cap.startswith("0")
    assert "redis-cli" in " ".join(redis["healthcheck"]["test"])
    assert "ports" not in redis, "Redis must not be published on the host"


def test_compose_api_replicas_env_and_dependencies(compose):
    api = compose["services"]["api"]
    assert api["deploy"]["replicas"] == 2
    env = api["environment"]
    env = dict(e.split("=", 1) for e in env) if isinstance(env, list) else env
    assert env["TRACKER_REDIS_URL"] == "redis://redis:6379/0"
    assert str(env["OMP_NUM_THREADS"]) == "1"
    assert api["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "ports" not in api, "replicas are reached through nginx only (a fixed port would clash)"
    assert "/healthz" in " ".join(api["healthcheck"]["test"])
    build = api["build"]
    assert (REPO / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE.resolve()


def test_compose_nginx_mounts_our_config(compose):
    nginx = compose["services"]["nginx"]
    mounts = [v.split(":") for v in nginx["volumes"]]
    sources = {(REPO / m[0]).resolve(): m[1] for m in mounts}
    assert sources.get(NGINX_CONF.resolve()) == "/etc/nginx/nginx.conf"
    assert nginx["ports"], "nginx is the published entry point"
    assert nginx["depends_on"]["api"]["condition"] == "service_healthy"


def _docker_compose_works() -> bool:
    if shutil.which("docker") is None:
        return False
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _docker_compose_works(), reason="docker client with the compose plugin not installed")
def test_docker_compose_config_accepts_the_file():
    done = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--quiet"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr


# ------------------------------------------------------------------ Dockerfile
def _dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    joined = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in joined.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_needs_no_registry_but_its_base_image():
    """No `# syntax=` parser directive: BuildKit would pull that frontend from Docker Hub, which
    air-gapped users cannot reach (the directive counts only before the first instruction)."""
    for line in DOCKERFILE.read_text().splitlines():
        if not line.startswith("#"):
            break
        assert not re.match(r"#\s*syntax\s*=", line, re.I), line
    assert not (REPO / "docker" / "Dockerfile").exists(), "one Dockerfile, at the top level"


def test_dockerfile_base_user_healthcheck_and_command():
    instructions = _dockerfile_instructions()
    froms = [args for word, args in instructions if word == "FROM"]
    assert froms and all(f.split()[0] == "python:3.11-slim" for f in froms)
    users = [args for word, args in instructions if word == "USER"]
    assert users and users[-1] not in ("root", "0"), "the service must not run as root"
    health = [args for word, args in instructions if word == "HEALTHCHECK"]
    assert health and "/healthz" in health[-1]
    cmd = [args for word, args in instructions if word == "CMD"][-1]
    assert '"-m", "api"' in cmd and '"0.0.0.0"' in cmd


def test_dockerfile_installs_the_project_and_builds_models_like_ci():
    runs = " ".join(args for word, args in _dockerfile_instructions() if word == "RUN")
    assert re.search(r"pip install '?\.(\[[a-z,]+\])?'?( |$)", runs), "the image installs this project"
    assert "python -m core.deep.build --out /app/models" in runs
    envs = " ".join(args for word, args in _dockerfile_instructions() if word == "ENV")
    assert f"{models_dir_env()}=/app/models" in envs, (
        "the service must look for the models where they were built"
    )
    # CI builds the models through `make models`; the image must use the same module.
    makefile = (REPO / "Makefile").read_text()
    assert "-m core.deep.build --out" in makefile


def _ignored(relative: str, patterns: list[str]) -> bool:
    ignored = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pattern = pattern.lstrip("!").rstrip("/")
        if (
            fnmatch(relative, pattern)
            or fnmatch(relative, pattern + "/*")
            or fnmatch(relative.split("/")[0], pattern)
        ):
            ignored = not negate
    return ignored


def test_dockerfile_copies_only_what_exists_and_is_not_dockerignored():
    patterns = [
        line.strip()
        for line in DOCKERIGNORE.read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    for word, args in _dockerfile_instructions():
        if word != "COPY" or "--from=" in args:
            continue
        sources = [a for a in args.split() if not a.startswith("--")][:-1]
        for source in sources:
            assert (REPO / source).exists(), f"COPY {source}: not in the repository"
            assert not _ignored(source, patterns), f"COPY {source}: excluded by .dockerignore"


# ------------------------------------------------------------------ docker/nginx.conf
def _nginx_tokens(text: str) -> list[str]:
    tokens, i = [], 0
    while i < len(text):
        c = text[i]
        if c.isspace():
            i += 1
        elif c == "#":
            i = text.find("\n", i) if "\n" in text[i:] else len(text)
        elif c in "{};":
            tokens.append(c)
            i += 1
        elif c in "'\"":
            end = text.index(c, i + 1)
            tokens.append(text[i + 1 : end])
            i = end + 1
        else:
            j = i
            while j < len(text) and not text[j].isspace() and text[j] not in "{};":
                j += 1
            tokens.append(text[i:j])
            i = j
    return tokens


def parse_nginx(text: str) -> list:
    """Nested [(directive, args, children)]; raises ValueError on unbalanced blocks."""
    stack: list[list] = [[]]
    words: list[str] = []
    for token in _nginx_tokens(text):
        if token == ";":
            if not words:
                raise ValueError("empty directive")
            stack[-1].append((words[0], words[1:], None))
            words = []
        elif token == "{":
            block: list = []
            stack[-1].append((words[0], words[1:], block))
            stack.append(block)
            words = []
        elif token == "}":
            if words or len(stack) == 1:
                raise ValueError("unbalanced '}' or unterminated directive")
            stack.pop()
        else:
            words.append(token)
    if len(stack) != 1 or words:
        raise ValueError("unbalanced braces or unterminated directive at end of file")
    return stack[0]


def _find(tree: list, name: str) -> list:
    found = []
    for directive, args, children in tree:
        if directive == name:
            found.append((directive, args, children))
        if children:
            found.extend(_find(children, name))
    return found


def _seconds(value: str) -> float:
    number, unit = re.fullmatch(r"(\d+)(ms|s|m|h)?", value).groups()
    return int(number) * {"ms": 0.001, None: 1, "s": 1, "m": 60, "h": 3600}[unit]


def _bytes(value: str) -> int:
    number, unit = re.fullmatch(r"(\d+)([kKmMgG])?", value).groups()
    return int(number) * {None: 1, "k": 1024, "m": 1024**2, "g": 1024**3}[unit.lower() if unit else None]


@pytest.fixture(scope="module")
def nginx_tree() -> list:
    return parse_nginx(NGINX_CONF.read_text())


def test_nginx_parser_rejects_unbalanced_blocks():
    with pytest.raises(ValueError):
        parse_nginx("http { server { listen 80; }")
    with pytest.raises(ValueError):
        parse_nginx("http { listen 80 }")


def _location_for(tree: list, path: str):
    """The location block nginx picks for `path`: exact, then regex (first match), then prefix."""
    locations = _find(tree, "location")
    for _, args, block in locations:
        if args[0] == "=" and args[1] == path:
            return block
    for _, args, block in locations:
        if args[0] in ("~", "~*") and re.search(args[1], path, re.I if args[0] == "~*" else 0):
            return block
    prefixes = [(args[0], block) for _, args, block in locations if not args[0].startswith(("=", "~", "@"))]
    matching = [(p, b) for p, b in prefixes if path.startswith(p)]
    return max(matching, key=lambda pb: len(pb[0]))[1] if matching else None


def _own_headers(block: list) -> dict[str, str]:
    return {args[0].lower(): args[1] for d, args, _ in block if d == "proxy_set_header"}


def _headers(tree: list, block: list) -> dict[str, str]:
    """The headers nginx sends for a location: its own proxy_set_header list if it has one, else
    the server's (nginx inherits the list only when the inner level defines none)."""
    own = _own_headers(block)
    if own:
        return own
    servers = [children for d, _, children in _find(tree, "server") if children]
    return _own_headers(servers[0]) if servers else {}


@pytest.mark.parametrize("path", ["/v1/stream", "/v1/sessions/s_1f3a9c/stream"])
def test_nginx_upgrades_websocket_paths(nginx_tree, path):
    block = _location_for(nginx_tree, path)
    assert block is not None, f"no location serves {path}"
    headers = _headers(nginx_tree, block)
    assert headers.get("upgrade") == "$http_upgrade"
    assert headers.get("host") == "$host" and "x-forwarded-for" in headers
    connection = headers.get("connection", "")
    if connection.startswith("$"):
        maps = [children for _, args, children in _find(nginx_tree, "map") if args[1] == connection]
        assert maps and any(d == "default" and a == ["upgrade"] for d, a, _ in maps[0])
    else:
        assert connection.lower() == "upgrade"
    assert any(d == "proxy_pass" for d, _, _ in block)
    read_timeouts = [_seconds(a[0]) for d, a, _ in block if d == "proxy_read_timeout"]
    assert read_timeouts and min(read_timeouts) > service_default("ws_ping_interval_s")


def test_nginx_rest_paths_are_proxied_without_upgrade(nginx_tree):
    block = _location_for(nginx_tree, "/v1/sessions/s_1/frames")
    assert block is not None and any(d == "proxy_pass" for d, _, _ in block)
    headers = _headers(nginx_tree, block)
    assert "upgrade" not in headers and headers.get("host") == "$host"
    assert headers.get("connection") == "", "REST keeps upstream keep-alive (Connection cleared)"


def test_nginx_body_limit_is_the_service_image_cap(nginx_tree):
    sizes = [_bytes(args[0]) for _, args, _ in _find(nginx_tree, "client_max_body_size")]
    assert sizes and set(sizes) == {int(service_default("max_image_bytes"))}


def test_nginx_upstream_points_at_the_api_service(nginx_tree, compose):
    servers = [args[0] for _, args, _ in _find(nginx_tree, "server") if args]
    host, port = next(s for s in servers if ":" in s).split(":")
    assert host in compose["services"]
    api_port = compose["services"][host]["expose"][0]
    assert str(api_port) == port


def test_nginx_keeps_a_session_on_one_replica(nginx_tree):
    """Consistent hash on the session id taken from the path; other requests spread at random."""
    upstream = next(children for _, args, children in _find(nginx_tree, "upstream") if args == ["api"])
    assert [args for d, args, _ in upstream if d == "hash"] == [["$affinity_key", "consistent"]]
    (_, (source, target), rules), *_ = [m for m in _find(nginx_tree, "map") if m[1][1] == "$affinity_key"]
    assert (source, target) == ("$uri", "$affinity_key")
    regexes = [(d[1:], args) for d, args, _ in rules if d.startswith("~")]
    assert len(regexes) == 1 and regexes[0][1] == ["$sid"]
    pattern = re.compile(regexes[0][0].replace("(?<", "(?P<"))  # nginx's PCRE names, in Python
    for path in (
        "/v1/sessions/s_1f3a",
        "/v1/sessions/s_1f3a/frames",
        "/v1/sessions/s_1f3a/frames:batch",
        "/v1/sessions/s_1f3a/stream",
        "/v1/sessions/s_1f3a/target",
    ):
        found = pattern.search(path)
        assert found and found.group("sid") == "s_1f3a", path
    assert pattern.search("/v1/sessions") is None and pattern.search("/v1/stream") is None
    assert [args for d, args, _ in rules if d == "default"] == [["$request_id"]]


def test_nginx_follows_the_replicas_and_fails_fast(nginx_tree):
    """Re-resolves `api` every few seconds (Docker's DNS), gives up on a silent replica after a
    short connect timeout and moves on to the next one; a frame (idempotent by seq) also when
    it had been sent already."""
    resolvers = [args for _, args, _ in _find(nginx_tree, "resolver")]
    assert resolvers and resolvers[0][0] == "127.0.0.11"
    valid = [a.split("=", 1)[1] for a in resolvers[0] if a.startswith("valid=")]
    assert valid and _seconds(valid[0]) <= 10
    upstream = next(children for _, args, children in _find(nginx_tree, "upstream") if args == ["api"])
    servers = [args for d, args, _ in upstream if d == "server"]
    assert servers and all("resolve" in args for args in servers)
    assert any(d == "zone" for d, _, _ in upstream), "`resolve` needs the upstream in shared memory"
    connect = [_seconds(args[0]) for _, args, _ in _find(nginx_tree, "proxy_connect_timeout")]
    assert connect and max(connect) <= 0.5
    assert {tuple(args[:2]) for _, args, _ in _find(nginx_tree, "proxy_next_upstream")} == {
        ("error", "timeout")
    }
    frames = _location_for(nginx_tree, "/v1/sessions/s_1/frames")
    assert ["error", "timeout", "non_idempotent"] in [a for d, a, _ in frames if d == "proxy_next_upstream"]
    create = _location_for(nginx_tree, "/v1/sessions")
    assert not any("non_idempotent" in a for d, a, _ in create if d == "proxy_next_upstream")


def test_compose_nginx_image_supports_upstream_resolve(compose):
    """`server ... resolve` in an upstream is in open-source nginx from 1.27.3 on."""
    image = compose["services"]["nginx"]["image"]
    found = re.fullmatch(r"nginx:(\d+)\.(\d+)(?:\.(\d+))?(-alpine)?", image)
    assert found, image
    major, minor, patch = (int(v or 0) for v in found.groups()[:3])
    assert (major, minor, patch) >= (1, 27, 3), "nginx:1.27 alone could be a release before 1.27.3"


@pytest.mark.skipif(
    shutil.which("nginx") is None, reason="nginx not installed; structural checks ran instead"
)
def test_nginx_t_accepts_the_config(tmp_path):
    # `api` resolves only inside compose's network (and Debian's nginx predates `resolve`):
    # the one change for this offline check is a loopback upstream (helpers.nginx.local_conf).
    conf = local_conf(["127.0.0.1:8000"])
    assert conf != NGINX_CONF.read_text()
    (tmp_path / "nginx.conf").write_text(conf)
    done = subprocess.run(
        ["nginx", "-t", "-c", str(tmp_path / "nginx.conf"), "-p", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 0, done.stderr


@pytest.mark.skipif(
    shutil.which("nginx") is None, reason="nginx not installed; structural checks ran instead"
)
def test_nginx_config_proxies_rest_and_websocket_to_two_replicas(
    tmp_path, service_factory, redis_url, redis_prefix, jpeg_sequence
):
    """Our nginx.conf in front of two real replicas sharing Redis, as compose runs them. Only the
    upstream addresses and the listen port differ from the shipped file. Every frame of a
    session reaches the one replica the hash picks; different sessions use both."""
    import httpx

    from client import PayloadTooLargeError, TrackerClient, TrackerStream

    from helpers.rest import FAST_CONFIG, create_sid, frame

    env = {"TRACKER_REDIS_URL": redis_url, "TRACKER_REDIS_PREFIX": redis_prefix}
    replicas = [service_factory(env), service_factory(env)]
    proxy = NginxProxy(tmp_path, [f"127.0.0.1:{r.port}" for r in replicas])
    url = proxy.url

    def processed() -> list[float]:
        return [
            _metric_total(httpx.get(r.url + "/metrics").text, "tracker_frames_processed_total")
            for r in replicas
        ]

    try:
        seq = jpeg_sequence
        with TrackerClient(url) as client:
            client.create_session(seq.frames[0], seq.first_box)
            results = [client.track(f) for f in seq.frames[1:8]]
            assert [r.seq for r in results] == list(range(1, 8)) and not any(r.recreated for r in results)
            with pytest.raises(PayloadTooLargeError) as too_big:
                client.track(b"\xff\xd8" + b"\x00" * int(service_default("max_image_bytes")))
            assert too_big.value.code == "payload_too_large"
        with TrackerStream(url, mode="lossless") as stream:
            assert stream.start(seq.frames[0], seq.first_box).state == "initialized"
            assert [stream.track(f).seq for f in seq.frames[1:4]] == [1, 2, 3]
            session_id = stream.session_id
        with TrackerStream(url, mode="lossless") as stream:
            stream.attach(session_id, last_box=seq.first_box)
            assert stream.track(seq.frames[4]).seq == 4
        page = httpx.get(url + "/")
        assert page.status_code == 200 and "demo.js" in page.text
        served_by = []
        for _ in range(16):
            sid = create_sid(url, seq.frames[0], seq.first_box, FAST_CONFIG)
            before = processed()
            for n in (1, 2, 3):
                assert frame(url, sid, n, seq.frames[n]).status_code == 200
            delta = [after - b for after, b in zip(processed(), before, strict=True)]
            assert sorted(delta) == [0, 3], f"{sid}: frames went to both replicas {delta}"
            served_by.append(delta.index(3))
        assert set(served_by) == {0, 1}, f"16 sessions should hash onto both replicas: {served_by}"
    finally:
        proxy.stop()


def _metric_total(text: str, name: str) -> float:
    """Sum of a Prometheus counter over all its label sets."""
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and not line.startswith("#"):
            metric, _, value = line.rpartition(" ")
            if metric == name or metric.startswith(name + "{"):
                total += float(value)
    return total


# ------------------------------------------------------------------ start-up
def test_image_and_make_run_start_from_a_warm_numba_cache(compose):
    """The kernels are compiled once, at image build time (and by `make warm` for `make run`),
    into the cache the service then reads: a fresh replica loads them instead of compiling."""
    instructions = _dockerfile_instructions()
    runs = [args for word, args in instructions if word == "RUN"]
    warm = [r for r in runs if "python -m service.warmup" in r]
    assert warm, "the image build runs the warm-up"
    built = re.search(r"NUMBA_CACHE_DIR=(\S+)", warm[0]).group(1)
    envs = " ".join(args for word, args in instructions if word == "ENV")
    assert f"NUMBA_CACHE_DIR={built}" in envs, "the runtime reads the cache the build filled"
    copies = [args for word, args in instructions if word == "COPY" and "--from=build" in args]
    assert any(args.split()[-2:] == [built, built] for args in copies), "the cache is copied into the image"
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"^run: .*\bwarm\b", makefile, re.M) and "-m service.warmup" in makefile
    run_recipe = makefile.split("\nrun:", 1)[1].split("\n\n", 1)[0]
    assert "NUMBA_CACHE_DIR=$(NUMBA_CACHE)" in run_recipe


def test_health_start_period_covers_the_start_and_agrees(compose):
    """Compose and the image give a replica the same start period, longer than the slowest warm
    start measured for two replicas at once on 2 cores (docs/BENCHMARKS.md, Start-up)."""
    compose_period = _seconds(compose["services"]["api"]["healthcheck"]["start_period"])
    health = next(args for word, args in _dockerfile_instructions() if word == "HEALTHCHECK")
    image_period = _seconds(re.search(r"--start-period=(\w+)", health).group(1))
    assert compose_period == image_period >= 30
