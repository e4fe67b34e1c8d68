#!/usr/bin/env bash
# Set up, then run the default test suite (slow tests excluded; add `-m slow` for those).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export OBSGUIDE_TEST_UPSTREAM=${OBSGUIDE_TEST_UPSTREAM:-$PWD/.upstream-test}
exec .venv/bin/python -m pytest -q "$@"
