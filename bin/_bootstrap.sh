# Sourced by bin/camless and bin/test: make sure .venv exists and holds this checkout, installed.
# Re-installs when pyproject.toml is newer than the last install. Needs only python3 (>= 3.11) and pip.
set -euo pipefail
CAMLESS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CAMLESS_VENV:-$CAMLESS_ROOT/.venv}"
PY="${PYTHON:-python3}"
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
  echo "camless needs Python >= 3.11; '$PY' is $("$PY" --version 2>&1 || echo missing). Set PYTHON=/path/to/python3.11." >&2
  exit 2
fi
if [ ! -x "$VENV/bin/python" ] || [ ! -f "$VENV/.camless-installed" ] || [ "$CAMLESS_ROOT/pyproject.toml" -nt "$VENV/.camless-installed" ]; then
  echo "camless: setting up $VENV (first run only) ..." >&2
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e "$CAMLESS_ROOT[test]"
  touch "$VENV/.camless-installed"
fi
