"""Frame times of the 3D viewport: what decides whether drawing stalls the window.

Not a test: it prints a table. Run under a display (``xvfb-run -a python
benchmarks/bench_viewport.py``; software OpenGL without a GPU). Each row is the
median of 5 renders of one scene in a 1100 x 800 ``Viewport``, with 4x
multisampling (pyvista's default) and without it (fringescan's default,
``FRINGESCAN_MULTISAMPLES``). Scenes: the empty view with its axes, a 17k-point
cloud (one view at the former display budget of 12 views), 100k points (the
whole software budget, ``DISPLAY_BUDGET``), 200k points (the former budget), a
40k-triangle textured sphere (the size of the viewing copy of a stitched model, with a
1024 px texture), and that sphere with a tenth of it (its bottom cap) flagged as filled,
not measured: drawn as the viewport draws a model (``_textured_model``: the measured
triangles textured, the filled ones an opaque actor of their own) and, for comparison,
as it was drawn before 2026-12-25 (the whole sphere textured, the cap again on top as a
translucent overlay, opacity 0.85).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

SCENES = ("empty + axes", "17k points", "100k points", "200k points", "40k triangles textured",
          "  + filled cap, split", "  + filled cap, translucent")


def _child(multisamples: int) -> None:
    os.environ["QT_API"] = "pyside6"
    os.environ["FRINGESCAN_MULTISAMPLES"] = str(multisamples)
    from PySide6.QtWidgets import QApplication

    app = QApplication([])
    import pyvista as pv

    from fringescan.app.viewport import FILLED_COLOUR, Viewport, _textured_model

    vp = Viewport()
    vp.resize(1100, 800)
    vp.show()
    app.processEvents()
    p = vp.ensure_interactor()
    for _ in range(20):
        app.processEvents()
        time.sleep(0.02)

    def median_render() -> float:
        times = []
        for _ in range(5):
            t = time.perf_counter()
            p.render()
            times.append(time.perf_counter() - t)
        return 1000 * float(np.median(times))

    rng = np.random.default_rng(0)
    out = [median_render()]
    for n in (17_000, 100_000, 200_000):
        pts = rng.normal(size=(n, 3)) * 50 + [0, 0, 1100]
        vp.show_cloud("c", pts, render=False)
        p.reset_camera()
        out.append(median_render())
    vp.remove("c")
    s = pv.Sphere(radius=60, center=(0, 0, 1100), theta_resolution=200, phi_resolution=102)
    s = s.texture_map_to_sphere()
    tex = (rng.random((1024, 1024, 3)) * 255).astype(np.uint8)
    vp.show_mesh(s, name="m", texture=tex, render=False)
    p.reset_camera()
    out.append(median_render())
    vp.remove("m", render=False)
    faces = np.asarray(s.triangulate().faces).reshape(-1, 4)[:, 1:]
    cap = np.asarray(s.points)[faces].mean(axis=1)[:, 2] < 1100 - 48  # 10 % of the sphere
    arrays = {"vertices": np.asarray(s.points), "triangles": faces,
              "uvs": np.asarray(s.active_texture_coordinates), "triangle_filled": cap}
    built = _textured_model(arrays, tex)
    style = {"scalars": None, "texture": None, "cmap": "viridis", "unit": "mm",
             "color": FILLED_COLOUR}
    for whole in (False, True):
        if whole:  # as before: every triangle textured, the cap again, translucent
            vp.remove("m", render=False)
            vp.remove("m_filled", render=False)
            vp.show_mesh(s, name="m", texture=tex, render=False)
        else:
            vp.show_mesh(built["mesh"], name="m", texture=built["texture"], render=False)
        vp._data["m_filled"], vp._kinds["m_filled"] = built["filled"], "mesh"
        vp._mesh_style["m_filled"] = dict(style)
        vp._draw("m_filled", render=False)
        if whole:
            p.renderer.actors["m_filled"].GetProperty().SetOpacity(0.85)
        out.append(median_render())
    print(" ".join(f"{x:.1f}" for x in out), s.n_cells, flush=True)
    vp.close_interactor()


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        _child(int(sys.argv[2]))
        return
    rows = {}
    for ms in (4, 1):
        res = subprocess.run([sys.executable, __file__, "--child", str(ms)],
                             capture_output=True, text=True, check=True)
        vals = res.stdout.strip().splitlines()[-1].split()
        rows[ms] = [float(v) for v in vals[:len(SCENES)]]
        n_tri = int(vals[len(SCENES)])
    print(f"median frame time, ms (1100 x 800, {os.cpu_count()} cores; sphere {n_tri} "
          "triangles)")
    print(f"{'scene':26s} {'4x MSAA':>9s} {'no MSAA':>9s} {'ratio':>6s}")
    for i, name in enumerate(SCENES):
        a, b = rows[4][i], rows[1][i]
        print(f"{name:26s} {a:9.1f} {b:9.1f} {a / b:6.1f}")


if __name__ == "__main__":
    main()
