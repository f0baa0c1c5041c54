#!/usr/bin/env bash
# Run the test suite. On a fresh clone this first makes .venv and installs the project.
# Extra arguments go to pytest, e.g. scripts/test.sh -k streams -x (add -n 0 to run in one process)
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
# The dashboard's browser tests drive Debian's chromium, the telemetry database's tests a private
# server of Debian's postgresql: as root, install what is missing (otherwise, or if apt fails,
# those tests skip and say why).
_missing=()
[ -x /usr/bin/chromium ] || _missing+=(chromium)
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || _missing+=(postgresql)
if [ ${#_missing[@]} -gt 0 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${_missing[@]}"; } >&2 \
        || echo "test.sh: could not install ${_missing[*]}; the tests that need them will skip" >&2
fi
# lint first (configured in pyproject.toml): a tree that does not pass ruff does not get tested
ruff check --quiet . || { echo "test.sh: ruff found problems (above); fix them or run: ruff check --fix ." >&2; exit 1; }
# Two workers (pytest-xdist) on this 2-core machine: most multi-process tests wait on their loops,
# so two run side by side in about half the time. Each module's tests go to one worker (its
# module-scoped loop starts once), as do the tests of one session fixture (the paper's experiments
# on reproduce --quick); the longest groups first (tests/conftest.py, from tests/durations.json:
# PLWFS_RECORD_DURATIONS=1 scripts/test.sh records it). `-n 0` runs serially.
python -m pytest -n "${PLWFS_TEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder "$@"
