#!/usr/bin/env bash
# Run the test suite. On a fresh clone this first makes .venv and installs the project.
# Extra arguments go to pytest, e.g. scripts/test.sh -k streams -x
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
# The dashboard's browser tests drive Debian's chromium: as root, install it when missing
# (otherwise, or if apt fails, those tests skip and say why).
if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; } >&2 \
        || echo "test.sh: could not install chromium; the browser tests will skip" >&2
fi
# lint first (configured in pyproject.toml): a tree that does not pass ruff does not get tested
ruff check --quiet . || { echo "test.sh: ruff found problems (above); fix them or run: ruff check --fix ." >&2; exit 1; }
python -m pytest "$@"
