#!/usr/bin/env bash
# Idempotent set-up: creates .venv at the repository root and installs the project into it.
# Torch goes in first, pinned, so that no requirement can pull a multi-GB CUDA build by itself;
# every step is skipped when what it installs is already there.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"
py="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv"
  "$py" -m venv "$venv"
fi
vpy="$venv/bin/python"

torch_ok=$("$vpy" - <<'PY' 2>/dev/null || true
import importlib.metadata as m
try:
    print(m.version("torch").startswith("2.14.1") and m.version("torchvision").startswith("0.29.1"))
except m.PackageNotFoundError:
    print(False)
PY
)
if [ "$torch_ok" != "True" ]; then
  echo "[setup] installing torch==2.14.1 torchvision==0.29.1"
  "$vpy" -m pip install -q --disable-pip-version-check torch==2.14.1 torchvision==0.29.1
fi

# open3d's CPU build links Debian's libusb-1.0 (it ships no copy): installed as root, as test.sh does chromium.
if ! { ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -q 'libusb-1\.0\.so\.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "[setup] installing Debian's libusb-1.0-0 for open3d"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null) \
      || echo "[setup] libusb-1.0-0 could not be installed; open3d (ICP, PLY, ...) will not import"
  else
    echo "[setup] libusb-1.0 is missing and this user cannot install it; open3d will not import"
  fi
fi

# Reinstall the project only when its requirements changed.
stamp="$venv/.fp3-installed"
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing the project (editable) and its test tools"
  "$vpy" -m pip install -q --disable-pip-version-check -e ".[test]"
  echo "$want" > "$stamp"
fi
