#!/usr/bin/env bash
# The whole test suite on a fresh machine: set up, lint (ruff), install what the browser tests need, run pytest.
# Extra arguments go to pytest (e.g. `-m "not slow"` for the quick subset).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
echo "[test] ruff check and ruff format --check"
"$root/.venv/bin/ruff" check "$root"
"$root/.venv/bin/ruff" format --check "$root"
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "[test] installing Debian's chromium for the viewer tests"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
      || echo "[test] chromium could not be installed; browser tests will be skipped"
  else
    echo "[test] chromium is missing and this user cannot install it; browser tests will be skipped"
  fi
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
cd "$root"
exec "$root/.venv/bin/python" -m pytest "$@"
