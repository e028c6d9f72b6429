#!/usr/bin/env bash
# Install Debian's Chromium for the headless demo-page test, if it is not there yet.
# The test drives /usr/bin/chromium through Playwright (pip package, dev extra); it never runs
# `playwright install`, which would download a browser build of its own.
# A failure here is not fatal: the browser test then skips and says why.
set -uo pipefail
if [ -x /usr/bin/chromium ]; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    # With its recommended packages, as verified with the test (fonts for readable screenshots).
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-liberation) >&2 \
        || echo "could not install chromium; the browser test will skip" >&2
else
    echo "chromium missing at /usr/bin/chromium and apt-get unavailable (or not root); the browser test will skip" >&2
fi
exit 0
