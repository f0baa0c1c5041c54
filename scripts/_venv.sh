# Sourced by the scripts: make .venv on a fresh clone and install the project into it.
# Idempotent: a stamp file keyed by pyproject.toml's hash skips the install when nothing changed.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
if [ ! -x "$PY" ]; then
    echo "setting up $VENV (first run; this takes a few minutes)" >&2
    python3 -m venv "$VENV" || { echo "error: could not create $VENV (is python3-venv installed?)" >&2; exit 1; }
fi
_stamp="$VENV/.plwfs-installed"
_want="$(sha256sum "$ROOT/pyproject.toml" | cut -c1-16)"
if [ "$(cat "$_stamp" 2>/dev/null)" != "$_want" ]; then
    "$PY" -m pip install -q --upgrade pip >&2 || true
    "$PY" -m pip install -q -e "$ROOT[test]" >&2 || { echo "error: pip install of the project failed" >&2; exit 1; }
    echo "$_want" > "$_stamp"
fi
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
