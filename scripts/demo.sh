#!/usr/bin/env bash
# The main job on the built-in virtual rig: set up, capture a short turntable session of the
# Stanford bunny (4 views x 90 degrees, 4-step fringes at 2048/128/16 px), process it to
# per-view point clouds, stitch the views, fuse them into a watertight mesh and export it for
# CAD. Output: demo_session/ (frames, manifest, calibration, view_*/results/points.ply,
# model/registration.json, model/mesh.ply, model/mesh.stl, model/mesh.step + provenance JSON).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
OUT=${1:-demo_session}
if [ -f "$OUT/session.json" ]; then
  fringescan scan "$OUT" --resume
else
  fringescan scan "$OUT" --object bunny --views 4 --step-deg 90 --protocol demo
fi
fringescan process "$OUT"
echo "demo: point clouds are in $OUT/view_*/results/points.ply"
fringescan stitch "$OUT"
fringescan mesh "$OUT"
fringescan export "$OUT" --format stl
fringescan export "$OUT" --format step
echo "demo: the stitched mesh is $OUT/model/mesh.ply (STL and STEP beside it)"
# A picture of the result: the views placed by the turntable (needs a display: Xvfb if none).
if [ -z "${DISPLAY:-}" ] && command -v Xvfb >/dev/null; then
  Xvfb :97 -screen 0 1600x1000x24 -nolisten tcp >/dev/null 2>&1 &
  XVFB_PID=$!
  trap 'kill $XVFB_PID 2>/dev/null || true' EXIT
  export DISPLAY=:97
  sleep 1
fi
python scripts/render_preview.py "$OUT" "$OUT/preview.png" \
  || echo "demo: the preview picture could not be rendered (the point clouds are fine)"
