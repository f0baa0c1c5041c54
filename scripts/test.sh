#!/usr/bin/env bash
# Run the test suite. On a fresh clone this first makes .venv and installs the project.
# Extra arguments go to pytest, e.g. scripts/test.sh -k streams -x
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
python -m pytest "$@"
