"""The rig's geometry for the 3D view (app/rig_view.py), against the pinhole model analytically.

The truths: the optical centre ``-R^T t`` of a pose built by hand, the corner
rays ``K^-1 (u, v, 1)`` of the image's outer corners, and the full model's
projection (distortion included) taking each far corner back onto its image
corner. No Qt, no VTK: the functions tested are numpy only.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.app.rig_view import (
    DEFAULT_DEPTH_MM,
    frustum,
    image_corners,
    rig_geometry,
    session_rig,
)
from fringescan.processing.camera import PinholeModel, look_at


def _rotation(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


# a camera with skew, an off-centre principal point and a pose off every axis
R = _rotation([0.3, -1.0, 0.2], 23.0)
T = np.array([-410.0, 35.0, 120.0])
K = np.array([[1500.0, 2.5, 700.0], [0.0, 1480.0, 500.0], [0.0, 0.0, 1.0]])
CAM = PinholeModel(K=K, size=(1280, 1024), R=R, t=T)


def test_apex_is_the_optical_centre_and_corners_follow_the_intrinsics():
    f = frustum(CAM, 850.0, label="c")
    np.testing.assert_allclose(f.apex, -R.T @ T, atol=1e-12)
    uv = image_corners(CAM.size)
    np.testing.assert_array_equal(uv, [[-0.5, -0.5], [1279.5, -0.5], [1279.5, 1023.5],
                                       [-0.5, 1023.5]])
    # K^-1 (u, v, 1) scaled to z = depth in the camera frame, then into the world
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(4)]).T).T
    expected = (rays * 850.0 - T) @ R  # X_w = R^T (X_c - t)
    np.testing.assert_allclose(f.corners, expected, atol=1e-9)
    # each corner is 850 mm deep along the optical axis and projects onto its image corner
    np.testing.assert_allclose(CAM.to_device(f.corners)[:, 2], 850.0, atol=1e-9)
    np.testing.assert_allclose(CAM.project(f.corners), uv, atol=1e-9)
    # segments: apex to each corner, then the rim in order
    assert f.segments.shape == (8, 2, 3)
    np.testing.assert_allclose(f.segments[:4, 0], np.tile(f.apex, (4, 1)))
    np.testing.assert_allclose(f.segments[:4, 1], f.corners)
    np.testing.assert_allclose(f.segments[4:, 0], f.corners)
    np.testing.assert_allclose(f.segments[4:, 1], np.roll(f.corners, -1, axis=0))


def test_distorted_corners_project_back_through_the_full_model():
    cam = PinholeModel(K=K, size=(1280, 1024), dist=[-0.21, 0.08, 1e-3, -5e-4, 0.0], R=R, t=T)
    f = frustum(cam, 600.0)
    # the fixed-point undistortion converges to ~1e-9 px on these coefficients
    np.testing.assert_allclose(cam.project(f.corners), image_corners(cam.size), atol=1e-6)
    assert not np.allclose(f.corners, frustum(CAM, 600.0).corners, atol=1.0)  # it matters


@pytest.mark.parametrize("depth", [0.0, -5.0, np.nan, np.inf])
def test_a_depth_that_is_not_in_front_is_refused(depth):
    with pytest.raises(ValueError, match="finite and > 0 mm"):
        frustum(CAM, depth)


def test_rig_frustums_reach_the_turntable_axis_and_the_axis_is_drawn_through_its_point():
    cam1 = PinholeModel.from_fov((640, 512), 1400.0)
    Rp, tp = look_at(np.array([300.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((1920, 1080), 2400.0, R=Rp, t=tp)
    Rc, tc = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    cam2 = PinholeModel.from_fov((640, 512), 1400.0, R=Rc, t=tc)
    axis_point, axis_dir = np.array([0.0, 0, 1100.0]), np.array([0.0, -2.0, 0])
    g = rig_geometry([cam1, cam2], prj, axis_point=axis_point, axis_direction=axis_dir)
    assert [f.label.split(" (")[0] for f in g.frustums] == ["camera 1", "camera 2", "projector"]
    for f, m in zip(g.frustums, (cam1, cam2, prj), strict=True):
        np.testing.assert_allclose(f.apex, m.center, atol=1e-9)
        # the far rectangle passes through the axis point's depth in that device's frame
        assert f.depth_mm == pytest.approx(m.to_device(axis_point)[2], abs=1e-9)
    # the axis: a segment on the axis line, centred on the point, 0.4 x 1100 mm long
    a, b = g.axis
    np.testing.assert_allclose((a + b) / 2, axis_point, atol=1e-9)
    assert np.linalg.norm(a - b) == pytest.approx(440.0)
    np.testing.assert_allclose(np.cross(a - b, axis_dir), 0, atol=1e-9)
    assert a[1] < b[1]  # the labelled end is up (camera y points down)
    pts, texts = g.labels()
    assert texts[-1] == "turntable axis" and pts.shape == (4, 3)


def test_rig_without_axis_uses_the_working_point_or_the_stated_default_depth():
    cam1 = PinholeModel.from_fov((64, 48), 100.0)
    g = rig_geometry([cam1], None, working_point=np.array([10.0, 5.0, 730.0]))
    assert g.axis is None and g.frustums[0].depth_mm == pytest.approx(730.0)
    assert any("no projector" in n for n in g.notes)
    g = rig_geometry([cam1])
    assert g.frustums[0].depth_mm == DEFAULT_DEPTH_MM


def test_rig_refusals_name_the_problem():
    cam1 = PinholeModel.from_fov((64, 48), 100.0)
    moved = PinholeModel.from_fov((64, 48), 100.0, t=np.array([5.0, 0, 0]))
    with pytest.raises(ValueError, match="camera 1 must be the world frame"):
        rig_geometry([moved])
    with pytest.raises(ValueError, match="at least one camera"):
        rig_geometry([])
    with pytest.raises(ValueError, match="behind camera 1"):
        rig_geometry([cam1], working_point=np.array([0.0, 0, -100.0]))
    with pytest.raises(ValueError, match="no length"):
        rig_geometry([cam1], axis_point=np.zeros(3) + [0, 0, 900], axis_direction=np.zeros(3))


def test_session_rig_of_a_two_camera_session_has_both_cameras_and_the_projector(tmp_path):
    from fringescan.devices.virtual import RigConfig, VirtualRig, render_two_camera_session
    from fringescan.processing.patterns import PROTOCOLS

    rig = VirtualRig("sphere", RigConfig(camera_size=(80, 64), camera_f_px=2835.0 / 16,
                                         second_camera={"center_mm": [1200.0, 0.0, 0.0]}),
                     rng=0)
    render_two_camera_session(rig, tmp_path / "s", PROTOCOLS["fast-4step"], seed=1)
    g = session_rig(tmp_path / "s")
    truth = (rig.camera_model(0), rig.camera_model(1), rig.projector_model())
    assert len(g.frustums) == 3
    for f, m in zip(g.frustums, truth, strict=True):
        # the calibration file stores the models in float64 text: centres to 1e-6 mm
        np.testing.assert_allclose(f.apex, m.center, atol=1e-6)
        assert f"{m.width}x{m.height} px" in f.label
    np.testing.assert_allclose(g.frustums[1].apex, [1200.0, 0.0, 0.0], atol=1e-6)
