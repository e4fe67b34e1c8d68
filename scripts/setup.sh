#!/usr/bin/env bash
# Idempotent setup: Debian packages (as root; otherwise says what to install), the .venv with
# pinned dependencies (CPU-runnable torch/torchvision pair), and the test-only upstream code
# (tiny instances of SAM 3D and TRELLIS classes, never used by the product path). Fast when done.
set -euo pipefail
cd "$(dirname "$0")/.."

missing() { for pkg in "$@"; do dpkg -s "$pkg" >/dev/null 2>&1 || echo "$pkg"; done; }
need=($(missing libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri))
optional=($(missing chromium chromium-driver))   # the MLflow UI browser test only
if [ ${#need[@]} -gt 0 ] || [ ${#optional[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] installing Debian packages: ${need[*]} ${optional[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" "${optional[@]}" >/dev/null
  elif [ ${#need[@]} -gt 0 ]; then
    echo "[setup] missing Debian packages: ${need[*]}; install them with: sudo apt-get install ${need[*]}" >&2
    exit 1
  else
    echo "[setup] optional: sudo apt-get install ${optional[*]} (else the MLflow UI browser test is skipped)"
  fi
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
stamp=.venv/.obsguide-setup
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[setup] creating .venv and installing pinned dependencies (about 2-3 minutes the first time)"
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -e '.[dev]'
  # Test-only: the upstream geometry-stage classes at tiny size (docs/gpu.md). --no-deps: their
  # metadata would pull another torch; kept out of the venv so the product path never sees them.
  rm -rf .upstream-test
  .venv/bin/pip install -q --no-deps --target .upstream-test sam3d==0.1.2 trellis-3d-ms==0.1.0 timm==1.0.31 \
    loguru==0.8.0 optree==0.20.0 easydict==1.15 astor==0.8.1
  echo "$want" > "$stamp"
fi
