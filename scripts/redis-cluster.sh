#!/usr/bin/env bash
# Start a local 3-master Redis Cluster for trying the service against one by hand
# (the tests start their own, tests/helpers/processes.py RedisClusterServers):
#   bash scripts/redis-cluster.sh [first_port]       (default 7001: nodes on 7001..7003)
#   TRACKER_REDIS_URL=redis+cluster://127.0.0.1:7001 make run
# Persistence off like production; data and logs in /tmp/redis-cluster-<port>.
# Stop with: for p in 7001 7002 7003; do redis-cli -p $p shutdown nosave; done
set -euo pipefail
first=${1:-7001}
ports=("$first" "$((first + 1))" "$((first + 2))")
for port in "${ports[@]}"; do
    dir=/tmp/redis-cluster-$port
    mkdir -p "$dir"
    rm -f "$dir/nodes.conf"
    redis-server --port "$port" --bind 127.0.0.1 --cluster-enabled yes \
        --cluster-config-file nodes.conf --dir "$dir" --save "" --appendonly no \
        --daemonize yes --logfile "$dir/redis.log"
done
for port in "${ports[@]}"; do
    for _ in $(seq 1 50); do redis-cli -p "$port" ping >/dev/null 2>&1 && break; sleep 0.1; done
done
redis-cli --cluster create "${ports[@]/#/127.0.0.1:}" --cluster-replicas 0 --cluster-yes >/dev/null
for _ in $(seq 1 100); do
    redis-cli -p "$first" cluster info | grep -q 'cluster_state:ok' && break
    sleep 0.1
done
echo "redis+cluster://127.0.0.1:$first"
