#!/usr/bin/env bash
# Make sure a Redis server answers on 127.0.0.1:6379 (the tests use a real one, never a fake).
set -euo pipefail
if redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
    exit 0
fi
if ! command -v redis-server >/dev/null 2>&1; then
    echo "redis-server not found; installing Debian's redis-server" >&2
    (apt-get update -qq && apt-get install -y -qq redis-server) >&2
fi
redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no \
    --dir /tmp --logfile /tmp/redis-test.log
for _ in $(seq 1 50); do
    redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 && exit 0
    sleep 0.1
done
echo "redis-server did not come up on 127.0.0.1:6379" >&2
exit 1
