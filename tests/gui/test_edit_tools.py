"""Editing and measuring in a real 3D view: crop box, lasso eraser, base plane, distance, deviation.

The scene is constructed, so every figure has a truth: a sphere of radius 40 mm standing on a
plane, both sampled as clouds; a box, a polygon and two picks whose expected effect is computed
independently of the code under test (VTK's own world-to-display transform for the lasso).
"""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from PySide6.QtWidgets import QHBoxLayout, QWidget

R = 40.0
C = np.array([0.0, 0.0, 1000.0])  # sphere centre, model frame (camera frame of view 0; y down)


def _scene_points(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(6000, 3))
    sphere = C + R * d / np.linalg.norm(d, axis=1, keepdims=True)
    g = rng.uniform(-80, 80, size=(4000, 2))
    # the base plane y = C_y + R (below the sphere: y is down), 0.05 mm noise
    plane = np.column_stack([g[:, 0], np.full(4000, C[1] + R) + rng.normal(0, 0.05, 4000),
                             C[2] + g[:, 1]])
    return sphere, plane


@pytest.fixture
def scene(qtbot, tmp_path):
    from fringescan.app.edit_tools import EditTools
    from fringescan.app.viewport import Viewport

    box = QWidget()
    box.resize(1200, 700)
    vp = Viewport()
    tools = EditTools(vp)
    row = QHBoxLayout(box)
    row.addWidget(vp, 3)
    row.addWidget(tools, 2)
    qtbot.addWidget(box)
    box.show()
    qtbot.waitExposed(box)
    vp.ensure_interactor()
    sphere, plane = _scene_points()
    vp.show_cloud("view_000", sphere, {"intensity": np.ones(len(sphere))}, render=False)
    vp.show_cloud("view_001", plane, {"intensity": np.ones(len(plane))}, render=False)
    vp.reset_view()
    tools.set_session(tmp_path)
    yield box, vp, tools, sphere, plane
    vp.close_interactor()


def test_crop_box_from_the_widget_keeps_what_is_inside(scene, shots, tmp_path):
    from fringescan.processing import cloud_edit as ce

    _, vp, tools, sphere, plane = scene
    tools.crop_button.setChecked(True)
    w = tools._box_widget
    assert w is not None
    # fit the box around the upper half of the sphere (y < C_y: up), as a user drags the faces
    w.SetPlaceFactor(1.0)
    lo, hi = C - [50, 50, 50], C + [50, 0, 50]
    w.PlaceWidget([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]])
    vp.plotter.render()
    vp.screenshot(shots / "edit-crop.png")
    tools.apply_crop()
    allp = np.vstack([sphere, plane])
    truth = np.all((allp >= lo - 1e-6) & (allp <= hi + 1e-6), axis=1)
    kept, total = tools.counts()
    assert total == len(allp) and kept == int(truth.sum())
    assert np.asarray(vp.dataset("view_001").points).shape[0] == 0  # the plane is outside
    assert "crop box" in tools.status.text() and "saved" in tools.status.text()
    assert ce.load_edits(tmp_path) == tools.edits  # what `fringescan mesh` will apply
    tools.undo()
    assert tools.counts() == (len(allp), len(allp)) and ce.load_edits(tmp_path) == []


def test_lasso_drawn_with_the_mouse_erases_through_the_depth(scene, qtbot):
    _, vp, tools, sphere, plane = scene
    tools.lasso_button.setChecked(True)
    widget = vp.plotter.interactor
    w, h = widget.width(), widget.height()
    poly = [(0.45 * w, 0.35 * h), (0.6 * w, 0.35 * h), (0.6 * w, 0.55 * h), (0.45 * w, 0.55 * h)]
    # truth first: VTK's own world-to-display transform of every shown point
    ren = vp.plotter.renderer
    ratio = widget.devicePixelRatioF()
    allp = np.vstack([sphere, plane])
    disp = []
    for x in allp:
        ren.SetWorldPoint(*x, 1.0)
        ren.WorldToDisplay()
        dx, dy, _ = ren.GetDisplayPoint()
        disp.append((dx / ratio, h - dy / ratio))
    disp = np.array(disp)
    inside = ((disp[:, 0] > poly[0][0]) & (disp[:, 0] < poly[1][0])
              & (disp[:, 1] > poly[0][1]) & (disp[:, 1] < poly[2][1]))
    qtbot.mousePress(widget, Qt.MouseButton.LeftButton, pos=QPoint(*map(int, poly[0])))
    for x, y in poly[1:]:
        qtbot.mouseMove(widget, QPoint(int(x), int(y)))
    qtbot.mouseRelease(widget, Qt.MouseButton.LeftButton, pos=QPoint(*map(int, poly[-1])))
    assert [e["op"] for e in tools.edits] == ["erase"]
    kept, total = tools.counts()
    # the drawn polygon is the integer-rounded one; points within a pixel of its edge may go
    # either way (the sphere's density: ~0.3 points per pixel of edge length)
    edge = np.zeros(len(disp), dtype=bool)
    for (x0, y0), (x1, _y1) in zip(poly, poly[1:] + poly[:1], strict=True):
        if x0 == x1:
            edge |= (np.abs(disp[:, 0] - x0) < 1.5)
        else:
            edge |= (np.abs(disp[:, 1] - y0) < 1.5)
    assert inside.sum() > 300
    assert abs((total - kept) - int(inside.sum())) <= int(edge.sum())
    # erased through the depth: front and back of the sphere alike
    assert total - kept > 0.9 * inside.sum()


def test_base_plane_is_removed_and_distance_is_measured(scene, shots):
    _, vp, tools, sphere, plane = scene
    tools.remove_base_plane(up=[0.0, -1.0, 0.0])
    kept, total = tools.counts()
    # the plane (0.05 mm noise, 1 mm margin: 20 sigma) goes; the sphere touches it at one
    # point: its points within 1 mm of the plane are a cap of height 1 mm, area 2 pi R 1
    cap = int(np.sum(sphere[:, 1] > C[1] + R - 1.0))
    plane_edit = tools.edits[-1]
    assert plane_edit["op"] == "plane"
    # 4000 points with 0.05 mm noise: normal good to ~1e-5 rad, offset to ~1e-3 mm (robust
    # refit; the sphere's touching cap biases it by less than 0.01 mm)
    assert np.degrees(np.arccos(-plane_edit["normal"][1])) < 0.05
    # the plane's height where the sphere touches it (the offset alone mixes in the tilt times
    # the 1 m distance to the origin)
    touch = C + [0, R, 0]
    assert abs(np.dot(plane_edit["normal"], touch) - plane_edit["offset"]) < 0.01
    # an offset error of 0.01 mm moves the sphere's cap by 75 points/mm x 0.01: under 1 point
    assert abs((total - kept) - (len(plane) + cap)) <= 1
    # markers on two picked points: the top and the front of the sphere
    tools.marker_button.setChecked(True)
    top = C + [0, -R, 0]
    front = C + [0, 0, -R]
    vp.pick(top)
    vp.pick(front)
    assert len(vp.markers) == 2
    d = tools.measure_distance()
    a, b = vp.markers[0][0], vp.markers[1][0]
    assert d == pytest.approx(float(np.linalg.norm(b - a)), abs=1e-9)
    # the picks snap to the nearest sampled point: within the sampling spacing of the truth
    spacing = np.sqrt(4 * np.pi * R ** 2 / len(sphere)) * 2
    assert abs(d - R * np.sqrt(2)) < 2 * spacing
    assert "mm" in tools.status.text()
    vp.screenshot(shots / "edit-distance.png")


def test_deviation_map_against_a_reference_mesh(scene, shots, tmp_path):
    import pyvista as pv

    _, vp, tools, sphere, plane = scene
    ref = pv.Sphere(radius=R - 0.5, center=tuple(C), theta_resolution=90, phi_resolution=90)
    path = tmp_path / "reference.ply"
    ref.triangulate().save(str(path))
    tools.load_reference(path)
    vp.remove("view_001")  # the sphere's cloud only
    text = tools.show_deviation()
    dev = tools.last_deviation
    f = ref.triangulate().faces.reshape(-1, 4)[:, 1:]
    v = np.asarray(ref.points, dtype=np.float64)
    e = float(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1).max())
    # a flat facet lies inside the sphere it samples by at most its sagitta <= e^2 / (2 R)
    sag = e ** 2 / (2 * (R - 0.5)) + 1e-4  # + float32 rounding in pyvista and Open3D
    assert dev.min() >= 0.5 - 1e-4 and dev.max() <= 0.5 + sag
    assert "RMS" in text and vp.color_by.currentText() == "deviation"
    vp.screenshot(shots / "deviation.png")


def test_vtk_surprise_keys_are_off_and_view_keys_work(scene, qtbot):
    _, vp, tools, *_ = scene
    widget = vp.plotter.interactor
    widget.setFocus()
    qtbot.keyClick(widget, "3")  # VTK: red-blue stereo; here: look from the left
    assert not vp.plotter.render_window.GetStereoRender()
    pos, focal, _ = vp.plotter.camera_position
    assert pos[0] < focal[0] and abs(pos[2] - focal[2]) < 1e-6  # looking along +x
    qtbot.keyClick(widget, "w")  # VTK: wireframe
    actor = vp.plotter.renderer.actors["view_000"]
    assert actor.GetProperty().GetRepresentation() != 1  # 1 = VTK_WIREFRAME
    qtbot.keyClick(widget, "e")  # VTK: exit the interactor
    assert vp.plotter is not None and widget.isVisible()


def test_export_options_say_what_will_be_written(qtbot, tmp_path):
    import json

    from fringescan.app.export_dialog import ExportOptions, export_result_text

    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "mesh.json").write_text(json.dumps(
        {"triangles": 331000, "filled_area_mm2": 1234.0, "filled_share": 0.042}))
    dlg = ExportOptions(tmp_path, "step")
    qtbot.addWidget(dlg)
    assert dlg.options() == {"triangles": 20000, "frame": "object", "texture_px": 0}
    text = dlg.summary.text()
    assert "331,000 triangles" in text and "20,000 (decimated)" in text
    assert "+Z along the turntable axis" in text and "units: mm" in text
    assert "1,234 mm² (4.2% of the surface)" in text
    dlg.triangles.setValue(0)  # "all"
    dlg.frame.setCurrentIndex(1)
    assert "all of them" in dlg.summary.text() and "camera frame" in dlg.summary.text()
    glb = ExportOptions(tmp_path, "glb")
    qtbot.addWidget(glb)
    assert glb.options()["texture_px"] == 2048 and "metres, +Y up" in glb.summary.text()
    side = tmp_path / "mesh.step.json"
    side.write_text(json.dumps({"extra": {
        "resolution": {"triangles_in_mesh": 331000, "triangles_written": 20000},
        "frame": {"name": "object"},
        "step_check": {"solids": 2, "volume_mm3": 10.0, "mesh_volume_mm3": 10.0}}}))
    line = export_result_text([str(tmp_path / "mesh.step"), str(side)])
    assert "20,000 of 331,000 triangles, object frame" in line and "2 solid(s)" in line


def test_filled_surface_is_drawn_apart_and_the_lighter_copy_is_said(scene, qtbot, tmp_path):
    import json

    import cv2

    from fringescan.processing.model import model_paths

    _, vp, *_ = scene
    s = tmp_path / "session"
    paths = model_paths(s)
    paths["textured"].parent.mkdir(parents=True)
    v = np.array([[0, 0, 1000], [10, 0, 1000], [0, 10, 1000], [10, 10, 1000]], np.float32)
    t = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    np.savez(paths["textured"].with_suffix(".npz"), vertices=v, triangles=t,
             uvs=np.zeros((4, 2), np.float32), triangle_filled=np.array([False, True]))
    cv2.imwrite(str(paths["textured"].with_suffix(".png")), np.full((4, 4, 3), 128, np.uint8))
    paths["mesh_info"].write_text(json.dumps({"triangles": 331000}))
    with qtbot.waitSignal(vp.model_shown, timeout=10000):
        assert vp.show_model(s)
    assert "model_filled" in vp.actor_names()
    # each triangle drawn once: the measured one textured, the filled one opaque in one colour
    assert vp.dataset("model_filled").n_cells == 1 and vp.dataset("model").n_cells == 1
    assert np.asarray(vp.dataset("model").faces).tolist() == [3, 0, 1, 2]
    actors = vp.plotter.renderer.actors
    assert actors["model"].texture is not None and actors["model_filled"].texture is None
    assert actors["model_filled"].GetProperty().GetOpacity() == 1.0
    # the measured part keeps every vertex: its bounds are the whole model's
    assert np.allclose(np.asarray(vp.dataset("model").bounds), [0, 10, 0, 10, 1000, 1000])
    text = vp.info.text()
    assert "2 triangles" in text and "Export writes the full mesh, 331,000 triangles" in text
    assert "1 filled (not measured) triangles" in text


def test_views_are_placed_by_the_registration_once_stitched(tmp_path):
    import json

    from fringescan.app.viewport import _load_view, _registered_poses, _ViewJob
    from fringescan.processing.session import write_ply

    assert _registered_poses(tmp_path) == {}  # not stitched: the turntable prior places them
    T = np.eye(4)
    T[:3, 3] = [5.0, -2.0, 1.0]
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "registration.json").write_text(json.dumps(
        {"views": [0, 3], "poses": [np.eye(4).tolist(), T.tolist()],
         "diagnostics": [{"merged": True}, {"merged": True}]}))
    poses = _registered_poses(tmp_path)
    assert sorted(poses) == [0, 3] and np.allclose(poses[3], T)
    ply = tmp_path / "p.ply"
    write_ply(ply, np.array([[1.0, 2.0, 1000.0]]))
    # the pose wins over the turntable axis and angle
    _, pts, _ = _load_view(_ViewJob("view_003", ply, 90.0, np.zeros(3), np.array([0, -1.0, 0]),
                                    pose=poses[3]))
    assert np.allclose(pts, [[6.0, 0.0, 1001.0]])
