#!/usr/bin/env bash
# Install Debian's Chromium for the headless demo-page test, if it is not there yet.
# A failure here is not fatal: the browser test then skips and says why.
set -uo pipefail
if command -v chromium >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >&2 \
        || echo "could not install chromium; the browser test will skip" >&2
else
    echo "chromium missing and apt-get unavailable; the browser test will skip" >&2
fi
exit 0
