"""Edits before meshing (crop box, lasso eraser, plane cut) and the deviation map, as data.

Ground truth is constructed: points on known shapes, a pinhole camera whose
projection of each point is computed independently (by the pinhole equation,
not by the code under test), a plane with known tilt.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.processing import cloud_edit as ce


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_oriented_crop_box_keeps_inside_or_outside():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-100, 100, size=(20000, 3))
    axes = _rot_z(30.0)  # rows: the box axes
    box = ce.crop_box([10, -5, 0], [40, 20, 30], axes=axes)
    keep = ce.apply_edits(pts, [box])
    local = (pts - [10, -5, 0]) @ axes.T
    truth = np.all(np.abs(local) <= [40, 20, 30], axis=1)
    assert np.array_equal(keep, truth) and 0 < keep.sum() < len(pts)
    out = ce.apply_edits(pts, [ce.crop_box([10, -5, 0], [40, 20, 30], axes=axes,
                                           keep="outside")])
    assert np.array_equal(out, ~truth)


def _look_at_camera(eye, target, up, fov_deg, size):
    """OpenGL-style P @ V for a pinhole camera, and the pixel of a point by the pinhole equation."""
    eye, target, up = (np.asarray(x, float) for x in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    V = np.eye(4)
    V[0, :3], V[1, :3], V[2, :3] = s, u, -f
    V[:3, 3] = -V[:3, :3] @ eye
    W, H = size
    t = 1.0 / np.tan(np.radians(fov_deg) / 2)
    near, far = 1.0, 10000.0
    P = np.zeros((4, 4))
    P[0, 0], P[1, 1] = t * H / W, t
    P[2, 2], P[2, 3] = -(far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = -1.0

    def pixel(x):
        c = V[:3, :3] @ x + V[:3, 3]  # camera coordinates: x right, y up, looking down -z
        fy = t * H / 2  # focal length in pixels from the vertical field of view
        return np.array([W / 2 + fy * c[0] / -c[2], H / 2 - fy * c[1] / -c[2]])

    return P @ V, pixel


def test_projection_matches_the_pinhole_equation():
    M, pixel = _look_at_camera([0, 0, 0], [0, 0, 1000], [0, -1, 0], 40, (800, 600))
    pts = np.array([[0.0, 0, 1000], [100, 50, 900], [-80, 120, 1200]])
    px, front = ce.project_points(pts, M, (800, 600))
    assert front.all()
    for p, q in zip(pts, px, strict=True):
        np.testing.assert_allclose(q, pixel(p), atol=1e-9)
    _, behind = ce.project_points(np.array([[0.0, 0, -500]]), M, (800, 600))
    assert not behind[0]


def test_lasso_erases_through_the_depth_and_not_behind_the_camera():
    M, pixel = _look_at_camera([0, 0, 0], [0, 0, 1000], [0, -1, 0], 40, (800, 600))
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-200, 200, 5000), rng.uniform(-150, 150, 5000),
                           rng.uniform(800, 1400, 5000)])
    poly = np.array([[300, 200], [500, 200], [500, 400], [300, 400]], float)
    keep = ce.apply_edits(pts, [ce.lasso(poly, M, (800, 600))])
    px = np.array([pixel(p) for p in pts])
    truth_inside = ((px[:, 0] > 300) & (px[:, 0] < 500) & (px[:, 1] > 200) & (px[:, 1] < 400))
    assert np.array_equal(keep, ~truth_inside) and truth_inside.sum() > 100
    # the same polygon does not erase points behind the camera (their projection flips)
    behind = pts * [1, 1, -1]
    assert ce.apply_edits(behind, [ce.lasso(poly, M, (800, 600))]).all()


def test_base_plane_is_found_and_cut():
    rng = np.random.default_rng(3)
    up = np.array([0.0, np.sin(np.radians(10)), np.cos(np.radians(10))])  # a tilted axis
    e1 = np.cross(up, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    base_c = np.array([0.0, 0, 50])
    g = rng.uniform(-150, 150, size=(20000, 2))
    noise = 0.1  # mm, the plane's measurement noise
    plane = base_c + g[:, :1] * e1 + g[:, 1:] * e2 + rng.normal(0, noise, (20000, 1)) * up
    d = rng.normal(size=(20000, 3))
    sphere = base_c + 60 * up + 55 * d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.vstack([plane, sphere])
    for hint in (up, None):
        n, off, share = ce.fit_base_plane(pts, hint, threshold_mm=0.5)
        # 20k inliers with 0.1 mm noise over 300 mm: the normal is good to ~1e-5 rad
        assert np.degrees(np.arccos(min(1.0, n @ up))) < 0.05
        assert abs(off - up @ base_c) < 0.05 and 0.45 < share < 0.55
        keep = ce.apply_edits(pts, [ce.plane_cut(n, off, margin_mm=1.0)])
        # every plane point goes (10 sigma below the margin); the sphere (5 mm above) stays
        assert not keep[:20000].any() and keep[20000:].all()


def test_deviation_of_an_offset_plane_and_sphere_samples():
    v = np.array([[-100.0, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]])
    t = np.array([[0, 1, 2], [0, 2, 3]])
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-90, 90, 1000), rng.uniform(-90, 90, 1000),
                           np.full(1000, 0.75)])
    dev = ce.deviation(pts, v, t)
    np.testing.assert_allclose(dev, 0.75, atol=1e-5)  # float32 inside Open3D: 1e-5 mm
    np.testing.assert_allclose(ce.deviation(pts * [1, 1, -1], v, t), -0.75, atol=1e-5)
    s = ce.sample_surface(v, t, 4000, seed=1)
    assert np.allclose(s[:, 2], 0) and abs(s[:, 0].mean()) < 5 and abs(s[:, 1].mean()) < 5


def test_edits_round_trip_and_bad_files_are_refused_by_name(tmp_path):
    edits = [ce.crop_box([0, 0, 1000], [50, 60, 70]), ce.plane_cut([0, -1, 0], -40.0)]
    path = ce.save_edits(tmp_path, edits)
    assert path == tmp_path / "model" / "edits.json"
    doc = json.loads(path.read_text())
    assert doc["units"] == "mm" and "view 0" in doc["frame"]
    assert ce.load_edits(tmp_path) == edits
    ce.save_edits(tmp_path, [])
    assert not path.exists() and ce.load_edits(tmp_path) == []
    path.parent.mkdir(exist_ok=True)
    path.write_text('{"edits": [{"op": "crop", "center": [0, 0, 0], "axes": '
                    '[[1,0,0],[0,1,0],[0,0,1]], "half_size": [1, -2, 3]}]}')
    with pytest.raises(ce.EditError, match=r"edits\.json: edit 0 \(crop\): half_size"):
        ce.load_edits(tmp_path)
    path.write_text('{"edits": [{"op": "smooth"}]}')
    with pytest.raises(ce.EditError, match="op must be one of crop, erase, plane"):
        ce.load_edits(tmp_path)
    path.write_text("not json")
    with pytest.raises(ce.EditError, match="cannot read the edits"):
        ce.load_edits(tmp_path)
    with pytest.raises(ce.EditError, match="at least 3 points"):
        ce.lasso([[0, 0], [1, 1]], np.eye(4), (10, 10))
