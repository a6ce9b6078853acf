"""The cutting-plane tool on a real viewport: a sphere mesh and a sphere cloud with known sections.

Tolerances (derivation as in tests/test_section.py): a section endpoint lies on a mesh edge
between two vertices at distances ``R +- delta`` from the centre (``delta``: the float32
rounding of pyvista's sphere points, measured from the mesh), so with ``e`` the longest edge,
``(R - delta)^2 - e^2 / 4 <= |p - c|^2 <= (R + delta)^2`` (chord sagitta). In the plane at
distance ``d`` from the centre the profile radius is ``rho^2 = |p - c|^2 - d^2``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from PySide6.QtWidgets import QApplication, QHBoxLayout, QWidget

R = 50.0
CENTRE = np.array([0.0, 0.0, 1100.0])


@pytest.fixture
def scene(qtbot):
    """A window holding a started Viewport and a SectionTool attached to it."""
    from fringescan.app.section_view import SectionTool
    from fringescan.app.viewport import Viewport

    box = QWidget()
    box.resize(1500, 760)
    vp = Viewport()
    tool = SectionTool(vp)
    row = QHBoxLayout(box)
    row.addWidget(vp, 3)
    row.addWidget(tool, 2)
    qtbot.addWidget(box)
    box.show()
    qtbot.waitExposed(box)
    vp.ensure_interactor()
    yield box, vp, tool
    tool.set_enabled(False)
    vp.close_interactor()


def _sphere_mesh(resolution: int = 60):
    import pyvista as pv

    return pv.Sphere(radius=R, center=tuple(CENTRE), theta_resolution=resolution,
                     phi_resolution=resolution)


def _tessellation(mesh):
    """``delta`` (vertex radius error, mm) and ``e`` (longest edge, mm) of a sphere mesh."""
    v = np.asarray(mesh.points, dtype=np.float64)
    f = mesh.triangulate().faces.reshape(-1, 4)[:, 1:]
    delta = float(np.abs(np.linalg.norm(v - CENTRE, axis=1) - R).max())
    e = float(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1).max())
    return delta, e


def _check_circle(sec, n, d, delta, e):
    """Every section point on the plane, at a profile radius inside the tessellation bounds."""
    assert sec.kind == "mesh" and sec.n_segments > 10
    pts = sec.segments.reshape(-1, 3)
    assert np.abs((pts - CENTRE) @ n - d).max() < 1e-9
    rho2 = np.sum((pts - CENTRE) ** 2, axis=1) - d**2
    assert rho2.max() <= (R + delta) ** 2 - d**2 + 1e-9
    assert rho2.min() >= (R - delta) ** 2 - e**2 / 4 - d**2 - 1e-9
    lines = sec.polylines()
    assert len(lines) == 1 and np.array_equal(lines[0][0], lines[0][-1])


def test_mesh_sphere_section_profile_and_actors(scene, qtbot, shots):
    box, vp, tool = scene
    sphere = _sphere_mesh()
    vp.show_mesh(sphere, name="sphere")
    vp.reset_view()
    delta, e = _tessellation(sphere)
    assert delta < 2e-4 and e < 6.0  # float32 points; 60 x 60 segments of a 50 mm sphere

    tool.set_enabled(True)
    # the offset's range is the span of the sphere along the normal
    lo, hi = tool.offset_range()
    assert abs(lo - (CENTRE[2] - R)) < 1e-3 and abs(hi - (CENTRE[2] + R)) < 1e-3
    d = 20.0
    tool.set_plane("z", CENTRE[2] + d)
    sec = tool.section()
    n = np.array([0.0, 0.0, 1.0])
    _check_circle(sec, n, d, delta, e)
    r = np.sqrt(R**2 - d**2)
    # the profile is centred on the foot of the scene centre: uv radius = the circle radius
    rho_uv = np.linalg.norm(sec.uv - sec.to_plane(CENTRE + d * n), axis=1)
    assert rho_uv.max() <= np.sqrt((R + delta) ** 2 - d**2) + 1e-9
    assert abs(np.linalg.norm(sec.to_plane(CENTRE + d * n))) < 1e-3  # bbox centre of float32
    w, h = sec.extent_mm()
    assert 2 * np.sqrt((R - delta) ** 2 - e**2 / 4 - d**2) - 1e-9 <= min(w, h)
    assert max(w, h) <= 2 * np.sqrt((R + delta) ** 2 - d**2) + 1e-9

    # the section actors are in the renderer, not among the viewport's datasets
    actors = vp.plotter.renderer.actors
    assert "section" in actors and "section_plane" in actors
    assert "section" not in vp.actor_names() and "section_plane" not in vp.actor_names()
    assert vp.actor_names() == ["sphere"]
    drawn = actors["section"].mapper.dataset
    assert drawn.n_lines == sec.n_segments
    assert np.allclose(np.asarray(drawn.points), sec.segments.reshape(-1, 3))
    # picking still reports the sphere only
    assert vp.pick(CENTRE + [r, 0, d]).startswith("sphere: ")

    # the 2D profile: one closed polyline in equal aspect, and the readout
    assert len(tool.plot.lines) == 1 and len(tool.plot.lines[0]) == sec.n_segments + 1
    px = tool.plot.to_pixels(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]))
    sx, sy = np.linalg.norm(px[1] - px[0]), np.linalg.norm(px[2] - px[0])
    assert sx > 1 and abs(sx - sy) < 1e-9 and px[2][1] < px[0][1]  # v drawn upwards
    text = tool.readout.text()
    assert f"length {sec.length_mm():.3f} mm" in text and f"{sec.n_points} points" in text
    assert abs(sec.length_mm() - 2 * np.pi * r) < 2 * np.pi * r * 0.01

    # dragging the slider recomputes after the 50 ms single-shot timer, not synchronously
    k = tool.slider.value() - 150
    tool.slider.setValue(k)
    assert tool.section() is sec
    qtbot.waitUntil(lambda: tool.section() is not sec, timeout=3000)
    off = lo + (hi - lo) * k / 1000
    assert tool.offset_mm() == pytest.approx(off, rel=1e-12)
    assert tool.offset.value() == pytest.approx(off, abs=5e-4)  # shown to 3 decimals
    _check_circle(tool.section(), n, tool.offset_mm() - CENTRE[2], delta, e)

    # a side cut (x normal) and a cut along the camera's view direction
    tool.set_plane("x", -15.0)
    _check_circle(tool.section(), np.array([1.0, 0, 0]), -15.0, delta, e)
    vp.set_standard_view("isometric")
    view = np.array([-1.0, 1.0, 1.0]) / np.sqrt(3)  # from the eye (0.9, -0.9, -0.9) d + c
    tool.set_plane("view direction", float(CENTRE @ view) + 10.0)
    sec = tool.section()
    assert np.allclose(sec.normal, view, atol=1e-9)
    _check_circle(sec, view, 10.0, delta, e)
    # the profile's v is the camera's up, projected onto the plane
    up = np.asarray(vp.plotter.camera.up, dtype=np.float64)
    up = up - view * (up @ view)
    assert np.allclose(sec.v, up / np.linalg.norm(up), atol=1e-9)

    # the screenshot: a cut across the upper half (y down), seen from above at an angle
    tool.set_plane("y", -20.0)
    _check_circle(tool.section(), np.array([0.0, 1, 0]), -20.0, delta, e)
    vp.plotter.render()
    QApplication.processEvents()
    box.grab().save(os.fspath(shots / "section.png"), "PNG")
    assert (shots / "section.png").stat().st_size > 10000

    tool.set_enabled(False)
    assert "section" not in vp.plotter.renderer.actors
    assert "section_plane" not in vp.plotter.renderer.actors
    assert tool.readout.text() == "section off"


def test_cloud_sphere_slab_section(scene, qtbot):
    box, vp, tool = scene
    rng = np.random.default_rng(11)
    x = rng.normal(size=(100_000, 3))
    pts = CENTRE + R * x / np.linalg.norm(x, axis=1, keepdims=True)
    vp.show_cloud("view_000", pts)
    tool.thickness.setValue(2.0)
    tool.plane_box.setChecked(False)
    tool.set_enabled(True)
    d, t = 5.0, 2.0
    tool.set_plane("y", d)  # the centre has y = 0
    sec = tool.section()
    assert sec.kind == "cloud" and sec.thickness_mm == t
    # exactly the points of the slab |y - d| <= t/2, projected onto y = d
    inside = np.flatnonzero(np.abs(pts[:, 1] - d) <= t / 2)
    assert np.array_equal(sec.source_index, inside)
    assert np.all(sec.points[:, 1] == d)
    # a sphere point at height d + delta (|delta| <= t/2) has rho^2 = R^2 - (d + delta)^2
    rho = np.hypot(sec.points[:, 0] - CENTRE[0], sec.points[:, 2] - CENTRE[2])
    assert rho.min() >= np.sqrt(R**2 - (d + t / 2) ** 2) - 1e-9
    assert rho.max() <= np.sqrt(R**2 - (d - t / 2) ** 2) + 1e-9
    drawn = vp.plotter.renderer.actors["section"].mapper.dataset
    assert drawn.n_points == sec.n_points and drawn.n_verts == sec.n_points
    assert "section_plane" not in vp.plotter.renderer.actors
    assert vp.actor_names() == ["view_000"]
    assert len(tool.plot.points) == sec.n_points and tool.plot.lines == []
    assert f"{sec.n_points} points" in tool.readout.text()

    # a thicker slab takes more points: the fraction t / (2R) of a uniform sphere (Archimedes),
    # binomial count within 5 standard deviations
    tool.thickness.setValue(10.0)
    qtbot.waitUntil(lambda: tool.section().thickness_mm == 10.0, timeout=3000)
    p = 10.0 / (2 * R)
    m = tool.section().n_points
    assert abs(m - len(pts) * p) < 5 * np.sqrt(len(pts) * p * (1 - p))

    # the tool follows the viewport (its contents_changed signal): a mesh shown next to the cloud
    # joins the section, a hidden cloud leaves it
    sphere = _sphere_mesh()
    sphere.translate((150.0, 0, 0), inplace=True)
    vp.show_mesh(sphere, name="sphere")
    qtbot.waitUntil(lambda: set(tool.sections()) == {"view_000", "sphere"}, timeout=3000)
    assert tool.section().kind == "mixed" and tool.section().n_segments > 10
    vp.show_clouds.setChecked(False)  # the "view clouds" box of the viewport
    qtbot.waitUntil(lambda: set(tool.sections()) == {"sphere"}, timeout=3000)
    assert tool.section().kind == "mesh"


def test_large_mesh_section_time(scene, capsys):
    # a 330k-triangle sphere: the tool's update (cut, chain, draw) is measured, not asserted
    box, vp, tool = scene
    sphere = _sphere_mesh(406)
    n_tri = sphere.triangulate().n_cells
    assert 320_000 < n_tri < 340_000
    vp.show_mesh(sphere, name="big")
    tool.set_enabled(True)
    delta, e = _tessellation(sphere)
    tool.set_plane([0.2, -0.3, 1.0], float(CENTRE @ np.array([0.2, -0.3, 1.0])
                                             / np.linalg.norm([0.2, -0.3, 1.0])) + 12.0)
    sec = tool.section()
    _check_circle(sec, np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0]), 12.0,
                  delta, e)
    import time

    from fringescan.processing.section import mesh_section

    v, f = tool._mesh_arrays("big", vp.dataset("big"))
    cut, update, total = [], [], []
    for k in range(5):  # the best of 5 (the machine is shared)
        t0 = time.perf_counter()
        mesh_section(v, f, sec.origin, sec.normal)
        cut.append(1000 * (time.perf_counter() - t0))
        tool.set_plane(sec.normal, sec.origin @ sec.normal + k)
        update.append(tool.last_time_ms)
        total.append(tool.last_update_ms)
    with capsys.disabled():
        print(f"\n{n_tri} triangles: mesh_section {min(cut):.1f} ms; tool update: cut of the "
              f"scene {min(update):.1f} ms, all (cut, chain, 2D, 3D render) {min(total):.1f} ms")
