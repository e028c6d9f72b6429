#!/usr/bin/env bash
# Install Debian's nginx (light build) so the tests can check docker/nginx.conf with `nginx -t`
# and run it in front of two real replicas. A failure is not fatal: those tests then skip.
set -uo pipefail
if command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ]; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx-light) >&2 \
        || echo "could not install nginx; the nginx tests will skip" >&2
    # The package starts a default server on port 80; the tests run their own instances.
    (command -v service >/dev/null 2>&1 && service nginx stop) >/dev/null 2>&1 || true
else
    echo "nginx missing and apt-get unavailable; the nginx tests will skip" >&2
fi
exit 0
