#!/usr/bin/env bash
# Scan with the emulated rig (examples/rigs/emulated.yml): the Basler driver against pylon's
# camera emulation, the screen projector on the second screen of a two-screen Xvfb, the GRBL
# driver against the built-in GRBL emulator; frames rendered by the virtual scene. Then process,
# stitch and mesh as `make demo` does.   Usage: bash scripts/emulated_rig.sh [SESSION] [VIEWS]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
OUT=${1:-emulated_session}
VIEWS=${2:-12}
STEP=$(python -c "print(360 / $VIEWS)")
export PYLON_CAMEMU=${PYLON_CAMEMU:-1}
Xvfb :87 -screen 0 1280x1024x24 -screen 1 1920x1080x24 -nolisten tcp >/dev/null 2>&1 &
XVFB_PID=$!
trap 'kill $XVFB_PID 2>/dev/null || true' EXIT
export DISPLAY=:87
sleep 1
if [ -f "$OUT/session.json" ]; then
  fringescan scan "$OUT" --resume
else
  fringescan scan "$OUT" --rig examples/rigs/emulated.yml --views "$VIEWS" --step-deg "$STEP" \
    --protocol demo
fi
fringescan process "$OUT"
fringescan stitch "$OUT"
fringescan mesh "$OUT"
echo "emulated rig: the mesh is $OUT/model/mesh.ply"
