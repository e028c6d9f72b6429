# Redis + two API replicas + nginx in front.
#   TRACKER_API_KEYS=key1,key2 docker compose up --build     then open http://127.0.0.1:8080/
# Any replica can serve any session: tracker state lives in Redis as explicit arrays.
name: astabscf

services:
  redis:
    image: redis:7-alpine
    # A cache of live sessions, not a database: no snapshots, no AOF, a hard memory cap, and
    # noeviction so that a full Redis refuses new sessions instead of silently dropping live ones.
    command: ["redis-server", "--save", "", "--appendonly", "no",
              "--maxmemory", "512mb", "--maxmemory-policy", "noeviction"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: .
      dockerfile: Dockerfile
    image: astabscf-tracking:latest
    environment:
      TRACKER_REDIS_URL: redis://redis:6379/0
      # Shared deployments always authenticate: compose refuses to start without keys.
      TRACKER_API_KEYS: ${TRACKER_API_KEYS:?set TRACKER_API_KEYS to a comma-separated list of API keys}
      OMP_NUM_THREADS: "1"
    depends_on:
      redis:
        condition: service_healthy
    # nginx publishes the port; the replicas are reached only through it.
    expose: ["8000"]
    deploy:
      replicas: 2
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      retries: 3
      # Longer than the slowest warm start measured: 24.5 s for two replicas at once on 2 cores
      # shared with other jobs (load average 8; docs/BENCHMARKS.md, Start-up). The image ships
      # its numba kernels compiled; without them a start took 90-110 s.
      start_period: 40s
    stop_grace_period: 25s
    restart: unless-stopped

  nginx:
    # >= 1.27.3: `server ... resolve` in the upstream (docker/nginx.conf)
    image: nginx:1.28-alpine
    volumes:
      - ./docker/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:80"
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped
