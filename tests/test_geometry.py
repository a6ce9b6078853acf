"""Tests for fringescan.processing.geometry against analytic surfaces ray-cast through a rig.

The rig mirrors the thesis's: a 1280 x 1024 camera (fx ~ 2835 px) at the origin
and a 1920 x 1080 projector (fx ~ 3400 px) 600 mm to the right, looking at
(0, 0, 1100) mm. The truth is built independently of the code under test: each
camera pixel's ray is intersected with the analytic surface in closed form and
the point is projected into the projector with ``PinholeModel.project``.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.processing.camera import PinholeModel, look_at
from fringescan.processing.geometry import (
    TriangulationResult,
    depth_map,
    discontinuity_mask,
    height_from_phase,
    organized_normals,
    points_to_cloud,
    projector_from_phase,
    triangulate,
    triangulate_points,
)

CAM_SIZE = (1280, 1024)
PRJ_SIZE = (1920, 1080)
TARGET = np.array([0.0, 0.0, 1100.0])


def make_rig(*, distorted: bool = False, baseline=(600.0, 0.0, 0.0), cam_size=CAM_SIZE):
    cam = PinholeModel.from_fov(cam_size, fx=2835.0)
    R, t = look_at(np.asarray(baseline), TARGET)
    prj = PinholeModel.from_fov(PRJ_SIZE, fx=3400.0, R=R, t=t)
    if distorted:
        cam.dist = np.array([-0.1, 0.05, 1e-3, 0.0, 0.0])
        prj.dist = np.array([0.05, 0.0, 0.0, 0.0, 0.0])
    return cam, prj


def cast_plane(cam, tilt_deg=20.0, z0=1100.0):
    """Camera-pixel points on the plane through (0, 0, z0) tilted about the y axis."""
    d = cam.rays(cam.pixel_grid())
    a = np.deg2rad(tilt_deg)
    n = np.array([np.sin(a), 0.0, np.cos(a)])
    s = (n @ np.array([0.0, 0.0, z0])) / (d @ n)
    return d * s[..., None]


def cast_sphere(cam, center=(20.0, -10.0, 1050.0), radius=120.0):
    """First intersection of each camera ray with a sphere; NaN where missed."""
    c = np.asarray(center)
    d = cam.rays(cam.pixel_grid())
    b = d @ c
    disc = b * b - (c @ c - radius**2)
    with np.errstate(invalid="ignore"):
        s = b - np.sqrt(disc)
    X = d * s[..., None]
    X[disc <= 0] = np.nan
    return X


def projector_truth(prj, X, axis="x"):
    """Exact projector coordinate of each point, NaN outside the projector image."""
    uv = prj.project(X)
    inside = ((uv[..., 0] >= -0.5) & (uv[..., 0] <= prj.width - 0.5)
              & (uv[..., 1] >= -0.5) & (uv[..., 1] <= prj.height - 0.5))
    return np.where(inside, uv[..., 0 if axis == "x" else 1], np.nan)


def point_errors(result: TriangulationResult, X, u_p):
    expected_valid = np.isfinite(u_p)
    assert np.array_equal(result.valid, expected_valid)
    return np.linalg.norm(result.points[expected_valid] - X[expected_valid], axis=-1)


# --- projector_from_phase -----------------------------------------------------------------

def test_projector_from_phase_matches_the_fringe_convention():
    # I = cos(2 pi u / P): the absolute phase of column u is 2 pi u / P exactly.
    P = 16.0
    u = np.arange(0.0, 1920.0, 7.5)
    assert np.allclose(projector_from_phase(2 * np.pi * u / P, P), u, rtol=0, atol=1e-9)
    assert np.isnan(projector_from_phase(np.array([np.nan]), P)[0])
    with pytest.raises(ValueError, match="period_px"):
        projector_from_phase(np.zeros(3), 0.0)


# --- triangulation ------------------------------------------------------------------------

@pytest.mark.parametrize("surface", ["plane", "sphere"])
def test_triangulate_exact_without_distortion(surface):
    cam, prj = make_rig()
    X = cast_plane(cam) if surface == "plane" else cast_sphere(cam)
    u_p = projector_truth(prj, X)
    res = triangulate(cam, prj, u_p)
    err = point_errors(res, X, u_p)
    assert err.size > 100_000
    # No approximation: one ray-plane intersection. Rounding: coordinates ~1e3 mm carry
    # ~1e-13 mm error per operation, amplified by 1/sin(triangulation angle ~ 28 deg) and
    # by the conditioning of the projection round trip (~1e2): << 1e-6 mm.
    assert err.max() < 1e-6


def test_triangulate_with_distortion_in_both_devices():
    cam, prj = make_rig(distorted=True)
    X = cast_sphere(cam)
    u_p = projector_truth(prj, X)
    err0 = point_errors(triangulate(cam, prj, u_p, iterations=0), X, u_p)
    err = point_errors(triangulate(cam, prj, u_p, iterations=3), X, u_p)
    # Ignoring projector distortion (k1 = 0.05, r^2 <= 0.1 on the sphere's part of the image)
    # shifts x_n by k1 r^2 x ~ 1e-5 .. 1e-3, i.e. 0.01 .. 1 mm in depth (observed 0.14 mm):
    # the iterations must matter. Each iteration contracts the error by ~|2 k1 x y| times the
    # lever of the row on the depth, ~1e-3 .. 1e-4 (observed 0.14 -> 3e-6 -> 8e-11 -> 5e-13 mm),
    # so three iterations leave < 1e-3 mm with a wide margin.
    assert err0.max() > 0.01
    assert err.max() < 1e-3


def test_triangulate_axis_y_with_vertical_baseline():
    cam, prj = make_rig(baseline=(0.0, -600.0, 0.0))
    X = cast_plane(cam, tilt_deg=-15.0)
    v_p = projector_truth(prj, X, axis="y")
    err = point_errors(triangulate(cam, prj, v_p, axis="y"), X, v_p)
    assert err.max() < 1e-6  # exact maths, same rounding argument as above

    cam, prj = make_rig(distorted=True, baseline=(0.0, -600.0, 0.0))
    X = cast_sphere(cam)
    v_p = projector_truth(prj, X, axis="y")
    err = point_errors(triangulate(cam, prj, v_p, axis="y"), X, v_p)
    assert err.max() < 1e-3  # same contraction argument as for axis "x"


def test_triangulate_axis_y_on_horizontal_baseline_is_valid_but_ill_conditioned():
    # Rows of a projector beside the camera are nearly epipolar planes: the geometry is still
    # exact, but a 0.01 px row error moves the depth much more than a column error. The camera
    # centre lies B |y_n| sin(yaw) from the plane of a row (y_n = (v - cy)/fy <= 540/3400 =
    # 0.16, yaw = atan(600/1100) = 28.6 deg) against ~B from a column plane, so the row
    # sensitivity is at least 1/(0.16 * 0.48) ~ 13x worse everywhere (observed median ~90x).
    cam, prj = make_rig(cam_size=(320, 256))
    X = cast_plane(cam)
    for axis in ("x", "y"):
        c = projector_truth(prj, X, axis)
        base = triangulate(cam, prj, c, axis=axis).points[..., 2]
        moved = triangulate(cam, prj, c + 0.01, axis=axis).points[..., 2]
        dz = np.nanmedian(np.abs(moved - base))
        if axis == "x":
            dz_x = dz
        else:
            assert dz > 10 * dz_x


def test_triangulate_points_agrees_with_the_organised_version():
    cam, prj = make_rig(distorted=True, cam_size=(160, 128))
    X = cast_sphere(cam, center=(0.0, 0.0, 1100.0), radius=300.0)
    u_p = projector_truth(prj, X)
    dense = triangulate(cam, prj, u_p).points
    sparse = triangulate_points(cam, prj, cam.pixel_grid().reshape(-1, 2), u_p.ravel())
    assert np.array_equal(np.isnan(sparse), np.isnan(dense.reshape(-1, 3)))
    assert np.nanmax(np.abs(sparse - dense.reshape(-1, 3))) == 0.0  # same code path


def test_triangulate_mask_nan_and_behind_camera_are_invalid():
    cam, prj = make_rig(cam_size=(40, 32))
    X = cast_plane(cam)
    u_p = projector_truth(prj, X)
    u_p[0, 0] = np.nan
    mask = np.ones(u_p.shape, bool)
    mask[5, 5] = False
    res = triangulate(cam, prj, u_p, mask=mask)
    assert not res.valid[0, 0] and not res.valid[5, 5]
    assert np.all(np.isnan(res.points[~res.valid]))
    # The column plane of a point behind the camera meets that pixel's ray at s < 0.
    uv = np.array([[10.0, 12.0]])
    Y = -500.0 * cam.rays(uv)[0]
    Yp = prj.to_device(Y)
    u_behind = prj.K[0, 0] * Yp[0] / Yp[2] + prj.K[0, 2]  # pinhole formula, no z > 0 check
    assert np.all(np.isnan(triangulate_points(cam, prj, uv, np.array([u_behind]))))
    # the same pixel with the column of a point in front is valid
    Yf = prj.to_device(-Y)
    u_front = prj.K[0, 0] * Yf[0] / Yf[2] + prj.K[0, 2]
    assert np.allclose(triangulate_points(cam, prj, uv, np.array([u_front])), -Y)


def test_triangulate_validates_input():
    cam, prj = make_rig(cam_size=(40, 32))
    with pytest.raises(ValueError, match=r"shape \(camera.height, camera.width\) = \(32, 40\)"):
        triangulate(cam, prj, np.zeros((40, 32)))
    with pytest.raises(ValueError, match="axis"):
        triangulate(cam, prj, np.zeros((32, 40)), axis="z")
    with pytest.raises(ValueError, match="mask"):
        triangulate(cam, prj, np.zeros((32, 40)), mask=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        triangulate_points(cam, prj, np.zeros((5, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="match camera_uv"):
        triangulate_points(cam, prj, np.zeros((5, 2)), np.zeros(4))


def test_depth_sensitivity_to_phase_error_matches_the_plane_derivative():
    """A phase error delta at period P moves u_p by delta P / (2 pi); predict dz analytically."""
    cam, prj = make_rig(cam_size=(64, 48))
    X = cast_plane(cam)
    u_p = projector_truth(prj, X)
    delta, P = 0.0025, 64.0  # the thesis's phase uncertainty (Appendix E) and a 64 px period
    du = delta * P / (2 * np.pi)
    # Independent derivation: ray X = s d (camera at the origin), column plane
    # n(u) . (R X + t) = 0 with n = (fx, 0, cx - u). s = -N/M, N = n.t, M = n.(R d);
    # dN/du = -t_z, dM/du = -(R d)_z, so ds/du = (t_z M - N (R d)_z) / M^2 and dz/du = d_z ds/du.
    d = cam.rays(cam.pixel_grid())
    Rd = d @ prj.R.T
    fx, cx = prj.K[0, 0], prj.K[0, 2]
    N = fx * prj.t[0] + (cx - u_p) * prj.t[2]
    M = fx * Rd[..., 0] + (cx - u_p) * Rd[..., 2]
    dz_du = d[..., 2] * (prj.t[2] * M - N * Rd[..., 2]) / M**2
    z0 = triangulate(cam, prj, u_p).points[..., 2]
    z1 = triangulate(cam, prj, u_p + du).points[..., 2]
    predicted = dz_du * du
    # s(u) is a linear fractional function of u, so s(u + h) - s(u) = s'(u) h / (1 + M' h / M)
    # exactly: the relative linearisation error is |M' h / M| (~1e-5 here). Rounding of the two
    # ~1100 mm depths adds ~1e-12 mm; allow 1e-10 mm.
    bound = np.abs(predicted) * 1.01 * np.abs(Rd[..., 2] * du / M) + 1e-10
    assert np.all(np.abs((z1 - z0) - predicted) <= bound)
    # Order of magnitude for the uncertainty budget: a rectified pair gives
    # dz/du ~ z^2 / (f_p B) = 1100^2 / (3400 * 600) = 0.59 mm/px; verging changes it by tens
    # of percent, so check within a factor 2.
    assert 0.3 < np.median(np.abs(dz_du)) < 1.2


# --- crossed-axes height (thesis Eq. 2.5 / 2.6) --------------------------------------------

def test_height_from_phase_thesis_numbers():
    L, D, lam = 1143.0, 610.0, 25.2  # thesis 6.2 / Appendix E, in mm
    z_lin = height_from_phase(np.pi, L, D, 1 / lam, linear=True)
    # Eq. 2.6: Z = L pi lambda / (2 pi D) = 1143 * 25.2 / 1220 = 23.6095 mm
    assert z_lin == pytest.approx(L * lam / (2 * D), rel=1e-14)
    assert round(float(z_lin), 2) == 23.61
    # Eq. 2.5: Z = L Omega / (2 pi f0 D + Omega) = 1143 / (2 * 610 / 25.2 + 1) = 23.1317 mm
    assert height_from_phase(np.pi, L, D, 1 / lam) == pytest.approx(1143 / (1220 / 25.2 + 1))


def test_height_eq_2_5_tends_to_eq_2_6_for_small_phase():
    L, D, f0 = 1143.0, 610.0, 1 / 25.2
    omega = np.array([1e-6, 1e-3, 0.1, 1.0])
    lin = height_from_phase(omega, L, D, f0, linear=True)
    full = height_from_phase(omega, L, D, f0)
    # full / lin = 1 / (1 + Omega / (2 pi f0 D)) exactly, so the relative gap is
    # Omega / (2 pi f0 D + Omega) -> 0 linearly in Omega. (lin - full) / lin cancels: its
    # absolute rounding error is a few ulp of 1 (~1e-15), hence atol; rtol covers the rest.
    gap = (lin - full) / lin
    assert np.allclose(gap, omega / (2 * np.pi * f0 * D + omega), rtol=1e-12, atol=2e-15)
    assert gap[0] < 1e-8
    with pytest.raises(ValueError, match="D must be"):
        height_from_phase(omega, L, -1.0, f0)


# --- organised-cloud geometry ---------------------------------------------------------------

def test_depth_map_and_points_to_cloud():
    cam, prj = make_rig(cam_size=(40, 32))
    X = cast_sphere(cam, center=(0.0, 0.0, 1100.0), radius=8.0)
    z = depth_map(X)
    assert np.array_equal(np.isnan(z), np.isnan(X[..., 2]))
    n = organized_normals(X)
    valid = np.isfinite(z) & (X[..., 0] > 0)
    cloud = points_to_cloud(X, valid, attributes={"normals": n, "depth": z})
    idx = np.flatnonzero(valid.ravel())
    assert np.array_equal(cloud["index"], idx)
    assert np.array_equal(cloud["points"], X.reshape(-1, 3)[idx])
    assert cloud["normals"].shape == (idx.size, 3) and cloud["depth"].shape == (idx.size,)
    with pytest.raises(ValueError, match="reserved"):
        points_to_cloud(X, attributes={"index": z})
    with pytest.raises(ValueError, match="attribute 'depth'"):
        points_to_cloud(X, attributes={"depth": z[:-1]})
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        depth_map(X[..., :2])


def test_organized_normals_of_a_sphere():
    cam, _ = make_rig(cam_size=(320, 256))
    c, r = np.array([0.0, 0.0, 1100.0]), 100.0
    X = cast_sphere(cam, center=c, radius=r)
    n = organized_normals(X)
    ok = np.all(np.isfinite(n), axis=-1)
    truth = (X - c) / r  # outward normal, which faces the camera on the visible cap
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", n[ok], truth[ok]), -1, 1))
    # Central differences are chords: tangent error ~ h^2/6 |X'''| relative to |X'|, i.e.
    # ~(h/R)^2 with h = 1100/2835 = 0.39 mm, R = 100 mm -> ~1.5e-5 rad in the centre; near the
    # limb the pixel footprint grows as 1/cos(incidence), so allow the 1e-3 rad of the brief
    # on the points seen at less than 80 degrees.
    cos_inc = np.einsum("ijk,ijk->ij", truth, -X / np.linalg.norm(X, axis=-1, keepdims=True))
    central = cos_inc[ok] > np.cos(np.deg2rad(80))
    assert central.sum() > 10_000
    assert ang[central].max() < 1e-3
    assert np.median(ang) < 1e-4
    # border pixels have a missing neighbour
    assert np.all(np.isnan(n[0])) and np.all(np.isnan(n[:, -1]))


def test_discontinuity_mask_drops_steps_and_grazing_points():
    # A fronto-parallel plane at 1000 mm with a 20 mm step, plus a strip tilted to 85 degrees.
    H, W, f = 60, 80, 1000.0
    v, u = np.mgrid[0:H, 0:W].astype(float)
    x, y = (u - W / 2) / f, (v - H / 2) / f
    z = np.where(u < 40, 1000.0, 1020.0)
    pts = np.stack([x * z, y * z, z], axis=-1)
    keep = discontinuity_mask(pts)
    # neighbour spacing ~1 mm, the step is 20 mm > 5 x median: columns 39 and 40 go
    assert not keep[1:-1, 39:41].any()
    assert keep[1:-1, 2:38].all() and keep[1:-1, 42:-2].all()
    # a plane seen at 80 +- 2.3 degrees incidence: normal (sin 80, 0, -cos 80)
    a = np.deg2rad(80.0)
    nrm = np.array([np.sin(a), 0.0, -np.cos(a)])
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    s = (nrm @ np.array([0.0, 0.0, 1000.0])) / (d @ nrm)
    graze = d * s[..., None]
    m = discontinuity_mask(graze, max_jump_mm=1e6)  # isolate the angle test
    inc = np.degrees(np.arccos(np.abs((d / np.linalg.norm(d, axis=-1, keepdims=True)) @ nrm)))
    inner = np.zeros((H, W), bool)
    inner[1:-1, 1:-1] = True
    # the normal of a plane is exact (differences are in-plane); +-0.5 deg margin
    assert (inner & (inc > 80.5)).sum() > 100 and (inner & (inc < 79.5)).sum() > 100
    assert not m[inner & (inc > 80.5)].any()
    assert m[inner & (inc < 79.5)].all()
    nan_pts = pts.copy()
    nan_pts[10, 10] = np.nan
    assert not discontinuity_mask(nan_pts)[10, 10]
    with pytest.raises(ValueError, match="max_angle_deg"):
        discontinuity_mask(pts, max_angle_deg=120.0)


@pytest.mark.parametrize("dist", [[-0.0425, -0.660, -6.9e-4, 1.06e-3, 3.457],  # SLMaster's D4
                                  [0.2, -1.5, 2e-3, 1e-3, 6.0]])
def test_triangulation_converges_with_strong_projector_distortion(dist):
    # A plain fixed-point undistortion diverges when |J - I| > 1 (large k3 at the corners);
    # the Newton steps must still return the exact points (noiseless: float64 rounding).
    from fringescan.processing.geometry import triangulate_points

    R, t = look_at([600, 0, 0], [0, 0, 1100])
    cam = PinholeModel.from_fov((1280, 1024), 2835.0)
    prj = PinholeModel(K=[[2400, 0, 959.5], [0, 2400, 539.5], [0, 0, 1]], size=(1920, 1080),
                       dist=dist, R=R, t=t)
    X = np.random.default_rng(0).uniform([-200, -150, 950], [200, 150, 1250], (2000, 3))
    u_p = prj.project(X)[:, 0]
    keep = (u_p > 0) & (u_p < 1920)
    Y = triangulate_points(cam, prj, cam.project(X)[keep], u_p[keep], iterations=6)
    assert np.all(np.isfinite(Y))
    assert np.abs(Y - X[keep]).max() < 1e-6
