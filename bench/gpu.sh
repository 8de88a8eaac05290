#!/usr/bin/env bash
# The one prepared GPU benchmark of FP3 (issue 18): prints one table (bench/gpu.py says what is in it).
#
#   here, once, on a machine with the network:  bash bench/gpu.sh --prepare
#       downloads into .whl/ (git-ignored) the wheels the GPU image lacks: diffusers (the DDIM scheduler),
#       importlib_metadata (its dependency) and fpsample (the CPU perception baseline), for CPython 3.12
#   on the GPU machine, from the repo root:     bash bench/gpu.sh [--quick]
#       (with the device tool: carry [".whl"]); installs only the wheels whose module does not import, into
#       /tmp/fp3site (nothing else is installed), and runs bench/gpu.py under a 470 s limit (< 8 minutes);
#       PYTHON=... picks the interpreter (default python3, which holds torch on the GPU image)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [[ "${1:-}" == "--prepare" ]]; then
  mkdir -p .whl
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl diffusers==0.43.0 importlib_metadata fpsample==0.3.3
  ls -la .whl
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
if ! "$PY" -c "import torch" 2>/dev/null; then
  echo "bench/gpu.sh: $PY has no torch (set PYTHON=/path/to/the/python/with/torch)" >&2
  exit 2
fi
missing=()
for mod in diffusers importlib_metadata fpsample; do
  if ! "$PY" -c "import $mod" 2>/dev/null; then
    whl=$(ls .whl/"$mod"-*.whl 2>/dev/null | head -n 1 || true)
    if [[ -n "$whl" ]]; then
      missing+=("$whl")
    else
      echo "bench/gpu.sh: $mod does not import and .whl/ has no wheel of it (bash bench/gpu.sh --prepare)" >&2
    fi
  fi
done
if (( ${#missing[@]} )); then
  echo "installing into /tmp/fp3site: ${missing[*]}"
  if "$PY" -m pip --version >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/fp3site \
      "${missing[@]}"
  else  # no pip: a wheel is a zip of the package folders
    for w in "${missing[@]}"; do "$PY" -m zipfile -e "$w" /tmp/fp3site; done
  fi
  export PYTHONPATH=/tmp/fp3site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
# without diffusers no model can be built (the chunk rows fail, perception still runs); without fpsample the
# CPU perception baseline is left out
"$PY" -c "from diffusers import DDIMScheduler" 2>/dev/null ||
  echo "bench/gpu.sh: WARNING: diffusers does not import: every chunk row will fail" >&2
# SIGTERM at 470 s: bench/gpu.py prints the rows measured so far; SIGKILL 10 s later if it cannot (< 8 min)
timeout -k 10 470 "$PY" bench/gpu.py "$@"
