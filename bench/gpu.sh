#!/usr/bin/env bash
# The one prepared GPU benchmark of FP3 (issue 18): prints one table (bench/gpu.py says what is in it).
#
#   here, once, on a machine with the network:  bash bench/gpu.sh --prepare
#       downloads into .whl/ (git-ignored) the wheels the GPU image lacks: diffusers (the DDIM scheduler),
#       importlib_metadata (its dependency) and fpsample (the CPU perception baseline), for CPython 3.12
#   on the GPU machine, from the repo root:     bash bench/gpu.sh [--quick]
#       (with the device tool: carry [".whl"]); installs only the wheels whose module does not import, into
#       /tmp/fp3site (nothing else is installed), and runs bench/gpu.py under a 470 s limit (< 8 minutes)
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
missing=()
for pair in diffusers:diffusers importlib_metadata:importlib_metadata fpsample:fpsample; do
  mod=${pair%%:*}; whl=${pair##*:}
  if ! "$PY" -c "import $mod" 2>/dev/null; then
    missing+=(.whl/"$whl"-*.whl)
  fi
done
if (( ${#missing[@]} )); then
  echo "installing into /tmp/fp3site: ${missing[*]}"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/fp3site \
    "${missing[@]}"
  export PYTHONPATH=/tmp/fp3site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
timeout 470 "$PY" bench/gpu.py "$@"
