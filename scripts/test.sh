#!/usr/bin/env bash
# The whole test suite, as CI runs it: setup, the layer contracts, lint, then pytest
# (fast and slow cases). Extra arguments go to pytest (e.g. -m "not slow").
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
# GUI tests need a display: start a virtual one when there is none.
if [ -z "${DISPLAY:-}" ] && command -v Xvfb >/dev/null; then
  Xvfb :99 -screen 0 1600x1000x24 -nolisten tcp >/dev/null 2>&1 &
  XVFB_PID=$!
  trap 'kill $XVFB_PID 2>/dev/null || true' EXIT
  export DISPLAY=:99
fi
echo "== ruff"
ruff check .
echo "== pytest"
python -m pytest "$@"
