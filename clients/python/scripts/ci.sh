#!/usr/bin/env bash
# CI for clients/python: venv, pinned deps, package install, stub freshness, lint, types, pytest,
# then every runnable command of clients/python/README.md, as written, in a fresh venv.
#   clients/python/scripts/ci.sh [VENV]      (default VENV: <repo>/.venv-py; franky-sim: VENV-sim)
# Server-backed tests use $IMLE_VLA_BIN (default <repo>/target/debug/imle-vla). Under CI (CI set,
# as .ci/run has it) nothing skips: a missing server binary or franky-sim fails the run. The
# README's commands use target/debug/imle-vla (cargo's default target dir) and ports 50051, 8080,
# 8000, 1337, 1338; README_CI=0 leaves them out (local iteration only).
set -euo pipefail
PKG="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
REPO="$(cd "$PKG/../.." && pwd)"
VENV="${1:-$REPO/.venv-py}"
SIM_VENV="${VENV}-sim"
PYTHON="${PYTHON:-python3}"

"$PYTHON" -c 'import sys; assert sys.version_info >= (3, 10), sys.version' \
  || { echo "clients/python needs Python >= 3.10" >&2; exit 1; }
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q -r "$PKG/requirements-test.txt"
# A real (non-editable) install, so the tests see exactly what `pip install ./clients/python` gives.
"$VENV/bin/pip" install -q --force-reinstall --no-deps "$PKG"

if [ ! -x "$SIM_VENV/bin/franky-sim" ]; then
  if "$PYTHON" -m venv "$SIM_VENV" && "$SIM_VENV/bin/pip" install -q -r "$PKG/requirements-sim.txt"; then
    echo "franky-sim installed in $SIM_VENV"
  else
    echo "error: franky-sim could not be installed (requirements-sim.txt)" >&2
    [ -n "${CI:-}" ] && exit 1
    echo "warning: its tests will skip (not under CI)" >&2
  fi
fi
if [ -x "$SIM_VENV/bin/franky-sim" ]; then
  export FRANKY_SIM_BIN="$SIM_VENV/bin/franky-sim"
fi

"$VENV/bin/python" "$PKG/scripts/gen_proto.py" --check
"$VENV/bin/ruff" check "$PKG"
"$VENV/bin/ruff" format --check "$PKG"
"$VENV/bin/mypy" --config-file "$PKG/pyproject.toml" "$PKG/src/imle_vla_client"

cd "$PKG"
set +e
"$VENV/bin/python" -m pytest -rs tests
rc=$?
set -e
# Exit code 5 means no tests were collected; that is not a failure of this package.
if [ "$rc" -eq 5 ]; then rc=0; fi
if [ "$rc" -ne 0 ]; then exit "$rc"; fi

if [ "${README_CI:-1}" != 0 ]; then
  echo "README commands (fresh venv $REPO/.venv-client):"
  "$PYTHON" "$PKG/scripts/readme_ci.py"
fi
