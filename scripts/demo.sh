#!/usr/bin/env bash
# The main job on a fresh machine: set up, then `fp3 demo` (pass --headless where there is no browser).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec "$root/.venv/bin/fp3" demo "$@"
