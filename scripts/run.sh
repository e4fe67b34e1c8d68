#!/usr/bin/env bash
# Set up, then run the default experiment (any Hydra overrides may follow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
exec .venv/bin/python -m pipeline "$@"
