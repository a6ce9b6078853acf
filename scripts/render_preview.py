"""Render a session's per-view point clouds, placed by the turntable, to a PNG.

Usage: ``python scripts/render_preview.py SESSION OUT.png`` (run under a display;
``scripts/test.sh`` and the README's demo start Xvfb when there is none).

Each view's cloud is in its camera frame; the turntable axis and angle from
the session (calibration.yml and session.json) bring it back to the object
frame at 0 degrees, X_0 = R(-angle) (X - c) + c, so the views overlap as the
initial poses of a stitching would. Colour is the fringe background (albedo).
This is a preview of the turntable prior, not a registration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("output", type=Path)
    ap.add_argument("--every", type=int, default=4, help="keep every n-th point (default 4)")
    args = ap.parse_args(argv)

    import pyvista as pv

    from fringescan.devices.virtual import rotation_about_axis
    from fringescan.processing.session import Session, read_ply

    s = Session.open(args.session)
    calib = s.calibration
    if calib.turntable_axis_point is None:
        print("render_preview: the calibration has no turntable axis", file=sys.stderr)
        return 2
    c = np.asarray(calib.turntable_axis_point, dtype=float)
    axis = np.asarray(calib.turntable_axis_direction, dtype=float)
    pv.OFF_SCREEN = True
    plotter = pv.Plotter(off_screen=True, window_size=(1200, 900))
    plotter.set_background("white")
    for view in s.views:
        ply_path = s.results_dir(view["index"]) / "points.ply"
        if not ply_path.is_file():
            continue
        ply = read_ply(ply_path)
        pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)[:: args.every]
        R = rotation_about_axis(axis, -float(view["angle_deg"]))
        obj = (pts - c) @ R.T + c
        cloud = pv.PolyData(obj)
        cloud["albedo"] = ply["intensity"][:: args.every]
        plotter.add_mesh(cloud, scalars="albedo", cmap="gray", point_size=2.0,
                         render_points_as_spheres=False, show_scalar_bar=False)
    plotter.add_text(f"{args.session.name}: {len(s.views)} turntable views (mm)",
                     font_size=12, color="black")
    # Look from the camera's side, y down in the camera frame: flip the view up vector.
    plotter.camera_position = [(c[0] + 350, c[1] - 250, c[2] - 650), tuple(c), (0, -1, 0)]
    plotter.show_axes()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    plotter.screenshot(str(args.output))
    plotter.close()
    print(f"render_preview: wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
