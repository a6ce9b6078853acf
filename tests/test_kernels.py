"""The compiled kernels against plain float64 numpy references written out in the test.

Every reference below is the textbook formula evaluated with numpy in float64
(``np.arctan2``, ``np.cross``, whole-array passes): the kernels must give the same
numbers, to the rounding of float64, not merely something close. Tolerances are
stated with the reason beside each.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numba import njit, prange

from fringescan.processing._kernels import SINCOS_POLY_MAX, atan2_poly, sincos_poly
from fringescan.processing.camera import PinholeModel, look_at
from fringescan.processing.geometry import (
    _triangulate_flat,
    discontinuity_mask,
    finite_median,
    organized_normals,
    triangulate,
)
from fringescan.processing.phase import (
    PhaseResult,
    phase_fit_residual,
    phase_from_equal_steps,
    phase_from_shifts,
)
from fringescan.processing.session import Session, SessionError, group_frames, read_image
from fringescan.processing.uncertainty import noise_from_residuals

# float64 rounding of an angle in (-pi, pi] is 4.4e-16; the polynomial and its octant
# reduction add a few such roundings (a Horner step each): 8 ulp of pi covers it.
ATAN_TOL = 8 * np.spacing(np.pi)


@njit(parallel=True)
def _atan2_array(y, x, out):  # pragma: no cover - compiled
    for i in prange(y.size):
        out[i] = atan2_poly(y[i], x[i])


def test_polynomial_atan2_matches_numpy_everywhere():
    rng = np.random.default_rng(3)
    n = 400_000
    # magnitudes over 20 decades: the octant reduction must hold at every scale
    y = rng.normal(size=n) * 10.0 ** rng.uniform(-10, 10, n)
    x = rng.normal(size=n) * 10.0 ** rng.uniform(-10, 10, n)
    # the octant boundaries and the reduction's switch point tan(pi/8)
    edge = np.tan(np.pi / 8)
    y = np.concatenate([y, [1, 1, 1, edge, np.nextafter(edge, 2), 1e-300, 5.0]])
    x = np.concatenate([x, [1, -1, 1e-300, 1, 1, 1.0, 5.0]])
    out = np.empty_like(y)
    _atan2_array(y, x, out)
    assert np.max(np.abs(out - np.arctan2(y, x))) <= ATAN_TOL


def test_polynomial_atan2_special_values_and_range():
    y = np.array([0.0, 0.0, 1.0, -1.0, np.nan, 0.0, np.nan, -1e-30])
    x = np.array([0.0, -1.0, 0.0, 0.0, 1.0, np.nan, np.nan, -1.0])
    out = np.empty_like(y)
    _atan2_array(y, x, out)
    assert out[0] == 0.0 and out[1] == np.pi  # (-pi, pi]: +0 on the negative axis is pi
    assert out[2] == pytest.approx(np.pi / 2, abs=ATAN_TOL)
    assert out[3] == pytest.approx(-np.pi / 2, abs=ATAN_TOL)
    assert np.isnan(out[4:7]).all()  # NaN in either argument is NaN out (never a value)
    assert out[7] == pytest.approx(-np.pi, abs=ATAN_TOL)


def _reference_phase(stack, shifts):
    """Eq. 3.18 solved per pixel with numpy in float64, atan2 by numpy."""
    alpha = np.asarray(shifts, float)
    a_mat = np.column_stack([np.ones_like(alpha), np.cos(alpha), np.sin(alpha)])
    sol = np.linalg.solve(a_mat.T @ a_mat, a_mat.T)
    x = np.tensordot(sol, stack.astype(np.float64), axes=(1, 0))  # a, u, v
    phase = np.arctan2(-x[2] + 0.0, x[1])
    return phase, np.hypot(x[1], x[2]), x[0]


def _wrap(d):
    return np.angle(np.exp(1j * d))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
@pytest.mark.parametrize("n", [3, 4, 16])
def test_phase_kernel_equals_the_float64_reference(dtype, n):
    rng = np.random.default_rng(n)
    h, w = 37, 53  # odd sizes: no row or column left out of the parallel loop
    omega = rng.uniform(-np.pi, np.pi, (h, w))
    alpha = 2 * np.pi * np.arange(n) / n
    top = 255 if dtype == np.uint8 else 16383
    stack = 0.5 * top + 0.4 * top * np.cos(omega[None] + alpha[:, None, None])
    stack = stack + rng.normal(0, 0.01 * top, stack.shape)
    stack = np.clip(stack, 0, top).astype(dtype)
    res = phase_from_equal_steps(stack)
    phase, mod, bg = _reference_phase(stack, alpha)
    # same sums in a different order (float64, |terms| < 16 * 16383): the phase agrees
    # to ~1e-13 rad where the modulation is not tiny; the target of issue 14 is 2e-4.
    assert np.max(np.abs(_wrap(res.wrapped_phase - phase))) < 1e-11
    np.testing.assert_allclose(res.modulation, mod, rtol=1e-12, atol=1e-9 * top)
    np.testing.assert_allclose(res.background, bg, rtol=1e-12, atol=1e-9 * top)
    assert res.wrapped_phase.max() <= np.pi and res.wrapped_phase.min() > -np.pi


def test_unequal_shifts_and_non_contiguous_stacks():
    rng = np.random.default_rng(5)
    shifts = np.array([0.0, 1.4, 3.3, 4.6, 5.5])
    omega = rng.uniform(-np.pi, np.pi, (20, 30))
    big = 100 + 60 * np.cos(omega[None] + shifts[:, None, None])
    stack = np.repeat(big, 2, axis=2)[:, :, ::2]  # a strided view, not a copy
    assert not stack.flags.c_contiguous
    res = phase_from_shifts(stack, shifts)
    phase, mod, bg = _reference_phase(stack, shifts)
    assert np.max(np.abs(_wrap(res.wrapped_phase - phase))) < 1e-12
    np.testing.assert_allclose(res.modulation, mod, rtol=1e-12)
    assert np.max(np.abs(_wrap(res.wrapped_phase - omega))) < 1e-12  # noise-free: exact


def test_nan_frames_are_refused_by_name():
    stack = np.ones((4, 8, 8))
    stack[2, 3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        phase_from_equal_steps(stack)
    with pytest.raises(ValueError, match="NaN or inf"):
        phase_from_shifts(stack, np.array([0.0, 1.0, 2.0, 3.0]))


@pytest.mark.parametrize("shifts", [2 * np.pi * np.arange(8) / 8,
                                    np.array([0.0, 1.1, 2.0, 3.5, 4.0, 5.9])])
def test_fit_residual_equals_the_direct_sum(shifts):
    rng = np.random.default_rng(11)
    n = shifts.size
    omega = rng.uniform(-np.pi, np.pi, (25, 31))
    stack = 8000 + 3000 * np.cos(omega[None] + shifts[:, None, None])
    stack += rng.normal(0, 5.0, stack.shape)
    res = phase_from_shifts(stack, shifts)
    model = res.background + res.modulation * np.cos(res.wrapped_phase + shifts[:, None, None])
    direct = ((stack - model) ** 2).sum(axis=0)
    # float64 sums of n terms of ~25 counts^2 each: relative 1e-9 is ample
    np.testing.assert_allclose(phase_fit_residual(stack, res, shifts), direct, rtol=1e-9)
    # under noise sigma = 5 the residual per degree of freedom is sigma^2 (chi^2, 775 px)
    assert np.mean(direct) / (n - 3) == pytest.approx(25.0, rel=0.1)
    # and the uncertainty module's estimate uses the same numbers
    if np.allclose(shifts, 2 * np.pi * np.arange(n) / n):
        s = noise_from_residuals(stack, res.wrapped_phase, res.modulation, res.background)
        np.testing.assert_allclose(s, np.sqrt(direct / (n - 3)), rtol=1e-9)


@njit(parallel=True)
def _sincos_array(x, s, c):  # pragma: no cover - compiled
    for i in prange(x.size):
        s[i], c[i] = sincos_poly(x[i])


def test_polynomial_sincos_matches_numpy():
    # sin and cos in [-1, 1] carry 1.1e-16 of rounding; the Cody-Waite reduction leaves
    # ~k * 1e-27 (k < 2^17 quadrants at 1e5 rad) and the omitted Taylor terms 5e-17:
    # 4 ulp of 1 covers the Horner steps, up to the largest argument the kernels give it.
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-np.pi, np.pi, 200_000),
                        rng.uniform(-SINCOS_POLY_MAX, SINCOS_POLY_MAX, 200_000),
                        np.pi / 4 * np.arange(-8, 9), [0.0, np.nan]])
    s, c = np.empty_like(x), np.empty_like(x)
    _sincos_array(x, s, c)
    ok = np.isfinite(x)
    tol = 4 * np.spacing(1.0)
    assert np.max(np.abs(s[ok] - np.sin(x[ok]))) <= tol
    assert np.max(np.abs(c[ok] - np.cos(x[ok]))) <= tol
    assert np.isnan(s[-1]) and np.isnan(c[-1])


@pytest.mark.parametrize("turns", [0, 1000, 10**5])
def test_fit_residual_of_an_unwrapped_phase_equals_the_direct_sum(turns):
    # The residual kernel takes any phase: a phase 2 pi * 1000 away takes the polynomial
    # path, one of 2 pi * 1e5 (beyond SINCOS_POLY_MAX) libm's; both must equal numpy's
    # sum. Relative 1e-9 as above, plus the reference's own rounding: numpy forms
    # phi + alpha_k first, which rounds it by up to ulp(|phi|) / 2; that moves the model
    # by b * ulp / 2 and each squared residual by twice |e| times that (n frames).
    rng = np.random.default_rng(12)
    shifts = np.array([0.0, 1.1, 2.0, 3.5])
    omega = rng.uniform(-np.pi, np.pi, (17, 23)) + 2 * np.pi * turns
    stack = 8000 + 3000 * np.cos(omega[None] + shifts[:, None, None])
    stack += rng.normal(0, 5.0, stack.shape)
    res = phase_from_shifts(stack, shifts)
    res = PhaseResult(res.wrapped_phase + 2 * np.pi * turns, res.modulation, res.background)
    model = res.background + res.modulation * np.cos(res.wrapped_phase + shifts[:, None, None])
    direct = ((stack - model) ** 2).sum(axis=0)
    e_max = float(np.abs(stack - model).max())
    atol = shifts.size * 2 * e_max * 3000 * 0.5 * np.spacing(np.abs(res.wrapped_phase).max() + 7)
    np.testing.assert_allclose(phase_fit_residual(stack, res, shifts), direct, rtol=1e-9,
                               atol=atol)


def test_fit_residual_refuses_mismatched_shapes():
    stack = np.ones((4, 6, 7))
    bad = PhaseResult(np.zeros((6, 6)), np.zeros((6, 7)), np.zeros((6, 7)))
    with pytest.raises(ValueError, match=r"result.wrapped_phase has shape \(6, 6\)"):
        phase_fit_residual(stack, bad, np.arange(4.0))
    with pytest.raises(ValueError, match=r"shifts must have shape \(4,\)"):
        phase_fit_residual(stack, bad, np.arange(3.0))


# ----------------------------------------------------------------------- organised clouds
def _reference_normals(p):
    """The numpy central-difference normals (the implementation before the kernel)."""
    n = np.full(p.shape, np.nan)
    du = p[1:-1, 2:] - p[1:-1, :-2]
    dv = p[2:, 1:-1] - p[:-2, 1:-1]
    c = np.cross(du, dv)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(norm > 0, c / norm, np.nan)
    flip = np.einsum("ijk,ijk->ij", c, -p[1:-1, 1:-1]) < 0
    c[flip] *= -1.0
    n[1:-1, 1:-1] = c
    n[~np.all(np.isfinite(n), axis=-1)] = np.nan
    return n


def _reference_keep(p, max_jump, max_angle_deg):
    finite = np.all(np.isfinite(p), axis=-1)
    dh = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=-1)
    dv = np.linalg.norm(p[1:] - p[:-1], axis=-1)
    if max_jump is None:
        d = np.concatenate([dh[np.isfinite(dh)], dv[np.isfinite(dv)]])
        max_jump = 5 * np.median(d)
    with np.errstate(invalid="ignore"):
        jh, jv = dh > max_jump, dv > max_jump
    jump = np.zeros(finite.shape, bool)
    jump[:, 1:] |= jh
    jump[:, :-1] |= jh
    jump[1:] |= jv
    jump[:-1] |= jv
    n = _reference_normals(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_a = np.einsum("ijk,ijk->ij", n, -p) / np.linalg.norm(p, axis=-1)
    return finite & ~jump & ~(cos_a < np.cos(np.deg2rad(max_angle_deg)))


def _rough_cloud(seed=0, h=61, w=83):
    """A wavy surface with a depth step, holes, a grazing band and NaN points."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    z = 1000 + 20 * np.sin(u / 7) * np.cos(v / 5) + np.where(u > 50, 80.0, 0.0)
    z[:, 20:24] += 40 * (u[:, 20:24] - 20)  # steep: grazing for a camera at the origin
    p = np.stack([(u - w / 2) * z / 900, (v - h / 2) * z / 900, z], axis=-1)
    p += rng.normal(0, 0.02, p.shape)
    p[rng.random((h, w)) < 0.03] = np.nan
    p[10:14, 30:35] = np.nan
    return p


@pytest.mark.parametrize("h, w", [(61, 83), (150, 40), (3, 3), (65, 7)])
def test_normals_kernel_equals_the_numpy_normals(h, w):
    # 61 rows: one row per block of the kernel; 150 and 65: blocks of several rows, whose
    # ring of de-interleaved rows must hand each row on to the next; 3 x 3: one interior
    # pixel. The seed's holes and NaN points reach the blocks' first and last rows.
    p = _rough_cloud(h=h, w=w)
    n = organized_normals(p)
    ref = _reference_normals(p)
    assert np.array_equal(np.isnan(n), np.isnan(ref))
    ok = np.isfinite(ref)
    # same cross product; the kernel multiplies by 1 / |c| from the float32 reciprocal
    # square root (LLVM's estimate with one float32 Newton step: relative error e <= 2^-22)
    # refined by one float64 Newton step, which leaves 1.5 e^2 = 8.5e-14 plus a few ulp:
    # each unit component within 2e-13
    np.testing.assert_allclose(n[ok], ref[ok], atol=2e-13)


@pytest.mark.parametrize("scale", [1e-18, 1e18])
def test_normals_kernel_outside_the_float32_range(scale):
    # |c|^2 scales as scale^4: 1e-72 and 1e72 lie outside float32, where the kernel redoes
    # the pixels with the exact square root and division (1 ulp, as the reference)
    p = _rough_cloud(h=40, w=30) * scale
    n = organized_normals(p)
    ref = _reference_normals(p)
    assert np.array_equal(np.isnan(n), np.isnan(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(n[ok], ref[ok], atol=1e-14)


@pytest.mark.parametrize("max_jump", [None, 3.0])
@pytest.mark.parametrize("angle", [80.0, 60.0, 90.0])
def test_discontinuity_mask_equals_the_image_reference(max_jump, angle):
    p = _rough_cloud(seed=2)
    keep = discontinuity_mask(p, max_jump_mm=max_jump, max_angle_deg=angle)
    ref = _reference_keep(p, max_jump, angle)
    assert keep.dtype == bool and keep.shape == p.shape[:2]
    assert np.array_equal(keep, ref)
    assert 0.2 < keep.mean() < 0.95  # the cloud has both kept and dropped points


def test_discontinuity_mask_on_degenerate_clouds():
    assert discontinuity_mask(np.full((4, 5, 3), np.nan)).sum() == 0
    one_row = np.stack([np.arange(6.0), np.zeros(6), np.full(6, 100.0)], axis=-1)[None]
    assert discontinuity_mask(one_row).all()  # no normal to judge: the jump test alone
    with pytest.raises(ValueError, match="max_jump_mm must be finite and positive"):
        discontinuity_mask(one_row, max_jump_mm=-1.0)


# ----------------------------------------------------------------------- triangulation
def test_compiled_triangulation_equals_the_general_path():
    cam = PinholeModel.from_fov((160, 128), fx=2835.0 / 8)
    cam.dist = np.array([-0.1, 0.05, 1e-3, 0.0, 0.0])  # camera distortion: in the rays
    r, t = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((1920, 1080), fx=3400.0, R=r, t=t)
    d = cam.rays(cam.pixel_grid())
    x = d * (1100.0 / d[..., 2:])
    coord = prj.project(x)[..., 0]
    coord[5:9, 40:60] = np.nan
    mask = np.ones(coord.shape, bool)
    mask[100:, :7] = False
    res = triangulate(cam, prj, coord, mask=mask)  # the compiled path (no projector dist)
    flat = np.where(mask, coord, np.nan).ravel()
    ref = _triangulate_flat(cam, prj, cam.pixel_grid().reshape(-1, 2), flat, 0, 3)
    ref = ref.reshape(res.points.shape)
    assert np.array_equal(res.valid, np.all(np.isfinite(ref), axis=-1))
    assert np.array_equal(np.isnan(res.points), np.isnan(ref))
    # same formula, summed in another order: float64 rounding at 1100 mm is ~1e-13 mm
    np.testing.assert_allclose(res.points[res.valid], ref[res.valid], atol=1e-9)
    np.testing.assert_allclose(res.points[res.valid], x[res.valid], atol=1e-8)
    # the cached rays are shared between calls and cannot be written to
    again = triangulate(cam, prj, coord, mask=mask)
    np.testing.assert_array_equal(again.points, res.points)


# ----------------------------------------------------------------------- decoding a view
def _mixed_session(tmp_path, size=(40, 24)):
    """A session by hand: white, black, two interleaved periods, Gray bits out of order."""
    import json

    root = tmp_path / "mixed"
    (root / "view_000" / "frames").mkdir(parents=True)
    rng = np.random.default_rng(0)
    specs = [{"kind": "white"}, {"kind": "black"}]
    for k in range(4):
        for period in (64.0, 16.0):  # interleaved on purpose: grouping is by key
            specs.append({"kind": "fringe", "axis": "x", "period_px": period,
                          "shift_rad": 2 * np.pi * k / 4})
    specs += [{"kind": "gray", "axis": "x", "bit": b} for b in (2, 0, 1)]
    for i, f in enumerate(specs):
        f["file"] = f"frames/{i:04d}.png"
        img = rng.integers(0, 4096, (size[1], size[0])).astype(np.uint16)
        if i == 5:  # one colour frame (other hardware): read as its luminance
            img = np.dstack([img, img // 2, img // 3])
        cv2.imwrite(str(root / "view_000" / f["file"]), img)
    manifest = {"format": "fringescan-session", "version": 1,
                "camera": {"width": size[0], "height": size[1], "bit_depth": 12},
                "views": [{"index": 0, "angle_deg": 30.0, "folder": "view_000",
                           "frames": specs}]}
    (root / "session.json").write_text(json.dumps(manifest))
    return root


def test_parallel_decode_equals_serial_read_and_group(tmp_path):
    root = _mixed_session(tmp_path)
    s = Session.open(root)
    view = s.load_view(0)
    v = s.manifest["views"][0]
    images = [read_image(root / v["folder"] / f["file"]) for f in v["frames"]]
    ref = group_frames(v["frames"], images, index=v["index"], angle_deg=30.0,
                       bit_depth=s.camera_bit_depth)
    assert list(view.stacks) == list(ref.stacks) == [("x", 64.0), ("x", 16.0)]
    for key in ref.stacks:
        assert view.stacks[key].dtype == np.float64
        np.testing.assert_array_equal(view.stacks[key], ref.stacks[key])
        np.testing.assert_array_equal(view.shifts[key], ref.shifts[key])
    for name in ("white", "black", "gray"):
        np.testing.assert_array_equal(getattr(view, name), getattr(ref, name))
    assert (view.gray_axis, view.angle_deg, view.bit_depth) == ("x", 30.0, 12)
    # the hash is of the content: the same frames give the same hash, a changed one not
    assert Session.open(root).load_view(0).content_hash == view.content_hash
    img = cv2.imread(str(root / "view_000/frames/0004.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / "view_000/frames/0004.png"), img + 1)
    assert Session.open(root).load_view(0).content_hash != view.content_hash


def test_unreadable_and_wrong_size_frames_are_named(tmp_path):
    root = _mixed_session(tmp_path)
    frame = root / "view_000/frames/0007.png"
    frame.write_bytes(b"\x89PNG truncated")
    with pytest.raises(SessionError, match=r"not a readable image .*0007\.png"):
        Session.open(root).load_view(0)
    frame.write_bytes(b"")
    with pytest.raises(SessionError, match=r"not a readable image .*0007\.png"):
        Session.open(root).load_view(0)
    cv2.imwrite(str(frame), np.zeros((10, 12), np.uint16))
    with pytest.raises(SessionError, match=r"0007\.png is 12x10, the manifest says 40x24"):
        Session.open(root).load_view(0)


# ----------------------------------------------------------------------- uncertainty
def test_organised_point_uncertainty_equals_the_flat_central_difference():
    from fringescan.processing.uncertainty import point_sigma, point_uncertainty

    cam = PinholeModel.from_fov((96, 80), fx=2835.0 / 12)
    r, t = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((1920, 1080), fx=3400.0, R=r, t=t)
    d = cam.rays(cam.pixel_grid())
    coord = prj.project(d * (1100.0 / d[..., 2:]))[..., 0]
    coord[3:7, 10:20] = np.nan
    b = np.full(coord.shape, 2000.0)
    pu = point_uncertainty(cam, prj, coord, b, 20.0, 16, 16.0)  # organised, compiled path
    ok = np.isfinite(coord)
    flat, _ = point_sigma(cam, prj, cam.pixel_grid()[ok], coord[ok], pu.sigma_coord_px[ok])
    assert np.array_equal(np.isfinite(pu.sigma_mm), ok)
    # the same two triangulations differenced: float64 rounding of 1100 mm over a 1 px step
    np.testing.assert_allclose(pu.sigma_mm[ok], flat, rtol=1e-9)


def test_smoothed_noise_is_unbiased_where_a_median_is_not():
    from scipy.ndimage import median_filter

    from fringescan.processing.uncertainty import smoothed_noise

    rng = np.random.default_rng(4)
    n, sigma = 4, 3.0
    alpha = 2 * np.pi * np.arange(n) / n
    omega = rng.uniform(-np.pi, np.pi, (120, 150))
    stack = 5000 + 2000 * np.cos(omega[None] + alpha[:, None, None])
    stack += rng.normal(0, sigma, stack.shape)
    res = phase_from_equal_steps(stack)
    s = noise_from_residuals(stack, res.wrapped_phase, res.modulation, res.background)
    smooth = smoothed_noise(s, 7)
    # 49 variances of 1 dof each: the mean variance has a relative sd of sqrt(2/49) = 0.2 per
    # pixel, the map's median of the root then lies within a few % of sigma (18000 px)
    assert np.median(smooth) == pytest.approx(sigma, rel=0.03)
    # the 7 x 7 median of sigma is 33 % low for 4 steps (median of chi^2_1 is 0.455)
    assert np.median(median_filter(s, size=7)) == pytest.approx(0.674 * sigma, rel=0.05)
    with pytest.raises(ValueError, match="size must be an odd integer"):
        smoothed_noise(s, 4)
    with pytest.raises(ValueError, match=r"must be an \(H, W\) map"):
        smoothed_noise(s[0], 3)


@pytest.mark.parametrize("dtype", [np.uint16, np.float64])
def test_clipped_pixels_equals_the_boolean_stack_reference(dtype):
    from fringescan.processing.phase import clipped_pixels, validity_mask

    rng = np.random.default_rng(9)
    stack = rng.integers(0, 4096, (5, 33, 47)).astype(dtype)
    stack[2, 4, 4], stack[0, 5, 6] = 4095, 0  # one saturated and one black pixel
    high = (stack >= 4000).any(axis=0)
    low = (stack <= 100).any(axis=0)
    assert np.array_equal(clipped_pixels(stack, 4000), high)
    assert np.array_equal(clipped_pixels(stack, None, 100), low)
    assert np.array_equal(clipped_pixels(stack, 4000, 100), high | low)
    assert not clipped_pixels(stack).any()
    mod = rng.uniform(0, 100, stack.shape[1:])
    expected = (mod >= 30) & ~high & ~low
    got = validity_mask(stack, mod, min_modulation=30, saturation_level=4000, dark_level=100)
    assert np.array_equal(got, expected)
    with pytest.raises(ValueError, match=r"stack \(n, H, W\)"):
        clipped_pixels(stack[0], 4000)


# ----------------------------------------------------------------------- exact selection
def _finite_ref(x):
    f = x[np.isfinite(x)]
    return float(np.median(f)) if f.size else float("nan")


@pytest.mark.parametrize("n", [1, 2, 7, 64, 1000, 4097, 300_001, 300_002])
def test_finite_median_is_exactly_numpys_median_of_the_finite_values(n):
    # Odd and even counts, one block and many (the kernel splits from 4096 * 2 values),
    # NaN and +-inf left out, negative values, ties: equal bit for bit, not close.
    rng = np.random.default_rng(n)
    x = rng.normal(5.0, 3.0, n)
    x[rng.random(n) < 0.1] = np.nan
    x[rng.random(n) < 0.01] = np.inf
    x[rng.random(n) < 0.01] = -np.inf
    x[rng.random(n) < 0.05] = 5.0  # ties at the middle
    assert finite_median(x) == _finite_ref(x) or (np.isnan(_finite_ref(x))
                                                  and np.isnan(finite_median(x)))


def test_finite_median_when_the_sample_misses_the_middle():
    # The bracket comes from every (n // 65536)-th value: make those all huge, so the
    # bracket holds none of the true middle; the counts must notice and the second
    # pass (every finite value) still give the exact median.
    rng = np.random.default_rng(3)
    n = 2 * 65536 * 3 + 1
    x = rng.random(n)
    x[:: n // 65536] = 1e9 + rng.random(x[:: n // 65536].size)
    assert finite_median(x) == np.median(x)
    x[::2] = np.nan  # and an even count of finite values
    assert finite_median(x) == _finite_ref(x)


def test_finite_median_degenerate_inputs():
    assert np.isnan(finite_median(np.array([np.nan, np.inf, -np.inf])))
    assert np.isnan(finite_median(np.empty(0)))
    assert finite_median(np.full(10_000, 2.5)) == 2.5
    assert finite_median(np.array([[1, 2], [3, 4]])) == 2.5  # any shape, integers too
    big = np.finfo(np.float64).max
    assert finite_median(np.array([-big, big, 0.0])) == 0.0  # a bracket that overflows


def test_square_threshold_decides_as_the_square_root():
    from fringescan.processing.geometry import _square_threshold

    rng = np.random.default_rng(4)
    for t in np.concatenate([rng.uniform(0, 10, 200), [1e-300, 1.0, 2.0, 1e150]]):
        q = _square_threshold(float(t))
        below = float(np.nextafter(q, 0.0))
        assert np.sqrt(q) > t and not np.sqrt(below) > t


def _rows_unlike_the_sample(h=300, w=257):
    """A wavy surface with a step, whose sampled rows mislead the bracket of the median.

    ``discontinuity_mask`` samples the distances along every ``h // 64``-th row (here
    every 4th, from row 0) and those between rows 2 and 3 (mod 4). A 3 mm zigzag in
    depth along rows 0 mod 4 and rows 3 mod 4 moved 3 mm sideways make every sampled
    distance long, while more than half of all of them stay short: the sample's
    middle lies far above the true median (3 mm stays below the 5x median jump).
    """
    rng = np.random.default_rng(8)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    z = 900 + 10 * np.sin(u / 9) + 5 * np.cos(v / 13) + np.where(u > 200, 80.0, 0.0)
    p = np.stack([(u - w / 2) * z / 900, (v - h / 2) * z / 900, z], axis=-1)
    p += rng.normal(0, 0.01, p.shape)
    p[::4, ::2, 2] += 3.0
    p[3::4, :, 0] += 3.0
    p[rng.random((h, w)) < 0.05] = np.nan
    return p


@pytest.mark.parametrize("cloud", ["rough", "large", "sample_misses"])
def test_discontinuity_mask_default_jump_equals_the_reference_on_larger_clouds(cloud):
    # The default threshold is 5x the exact median of the neighbour distances: on a cloud
    # of many row blocks, and on one whose sampled rows mislead the bracket (the second,
    # full pass), the mask equals the float64 reference pixel for pixel.
    if cloud == "rough":
        p = _rough_cloud(seed=5, h=61, w=83)
    elif cloud == "large":
        p = _rough_cloud(seed=6, h=400, w=333)
    else:
        p = _rows_unlike_the_sample()
    keep = discontinuity_mask(p)
    ref = _reference_keep(p, None, 80.0)
    assert np.array_equal(keep, ref)
    assert 0.2 < keep.mean() < 0.99
    if cloud == "sample_misses":  # the bracket's pass and the full one, both exact
        from fringescan.processing import geometry

        passes = []
        select = geometry._select_middle

        def counted(sample, gather):
            return select(sample, lambda c, r: passes.append(r) or gather(c, r))

        geometry._select_middle = counted
        try:
            assert np.array_equal(discontinuity_mask(p), ref)
        finally:
            geometry._select_middle = select
        assert len(passes) == 2 and passes[1] == np.finfo(np.float64).max


# ----------------------------------------------------------------------- the GIL
def _dispatchers():
    from numba.core.registry import CPUDispatcher

    import fringescan.processing._kernels as k

    return {name: f for name, f in vars(k).items() if isinstance(f, CPUDispatcher)}


def test_every_kernel_is_compiled_without_the_gil():
    kernels = _dispatchers()
    assert len(kernels) >= 14  # the module's kernels and their inline helpers
    held = sorted(name for name, f in kernels.items() if not f.targetoptions.get("nogil"))
    assert held == [], f"kernels that hold the GIL: {held}"


def _ticks_during(call):
    """Ticks a pure-Python thread makes while ``call()`` runs in this thread.

    The switch interval is made 10 s, so this thread keeps the GIL until it releases
    it itself: a kernel that holds the GIL lets the ticker make no tick at all, one
    that releases it lets it run at once. The ticker yields the GIL on every tick.
    """
    import sys
    import threading
    import time

    count = [0]
    stop = threading.Event()

    def ticker():
        while not stop.is_set():
            count[0] += 1
            time.sleep(0)

    old = sys.getswitchinterval()
    th = threading.Thread(target=ticker, daemon=True)
    th.start()
    try:
        time.sleep(0.05)
        sys.setswitchinterval(10.0)
        time.sleep(0.05)  # the ticker's next wait for the GIL takes the new interval
        before = count[0]
        call()
        during = count[0] - before
    finally:
        sys.setswitchinterval(old)
        stop.set()
        th.join()
    return during


def test_a_kernel_on_a_1_3_mp_stack_lets_a_python_thread_run():
    from fringescan.processing._kernels import phase_kernel

    rng = np.random.default_rng(0)
    stack = rng.integers(0, 16384, (16, 1024, 1280)).astype(np.uint16)
    w = np.ascontiguousarray(rng.normal(size=(3, 16)))
    out = np.empty((3, 1024, 1280))
    phase_kernel(stack, w, out[0], out[1], out[2])  # compiled (or loaded) before timing

    @njit
    def held(x):  # the control: the same kind of loop, compiled holding the GIL
        s = 0.0
        for _ in range(3):
            for i in range(x.size):
                s += np.sqrt(x.flat[i] + 1.0)
        return s

    held(stack[:1, :2])
    assert _ticks_during(lambda: held(stack)) == 0  # the test can fail: a GIL holder

    def three_calls():  # ~30 ms or more: the ticker gets a core even on a loaded machine
        for _ in range(3):
            phase_kernel(stack, w, out[0], out[1], out[2])

    assert _ticks_during(three_calls) > 0
    # numba's parallel launch lets other threads in during the parallel region even
    # without nogil (measured: 30-120 ticks on one thread), so this shows the property
    # the window needs; the nogil flag of every dispatcher is checked by the test above.


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32, np.float64])
def test_validity_mask_equals_numpy_for_levels_off_the_integer_grid(dtype):
    """Levels between integers, outside the dtype's range and NaN give numpy's answer."""
    from fringescan.processing.phase import clipped_pixels, validity_mask

    rng = np.random.default_rng(4)
    lo_v, hi_v = (-200, 200) if dtype == np.int16 else (0, 255)
    stack = rng.integers(lo_v, hi_v + 1, (7, 19, 41)).astype(dtype)
    mod = rng.uniform(0, 50, stack.shape[1:])
    mod[3, 3] = np.nan  # NaN modulation is never valid
    for sat, dark in ((250.5, 3.5), (254.0, None), (None, 0.0), (1e9, -1e9), (-1e9, 1e9),
                      (float("nan"), 2.0), (None, None)):
        ref_clip = np.zeros(stack.shape[1:], bool)
        with np.errstate(invalid="ignore"):
            if sat is not None:
                ref_clip |= (stack >= sat).any(axis=0)
            if dark is not None:
                ref_clip |= (stack <= dark).any(axis=0)
            ref = (mod >= 20.0) & ~ref_clip
        assert np.array_equal(clipped_pixels(stack, sat, dark), ref_clip), (sat, dark)
        got = validity_mask(stack, mod, min_modulation=20.0, saturation_level=sat,
                            dark_level=dark)
        assert np.array_equal(got, ref), (sat, dark)
    # a strided (non-contiguous) stack and modulation give the same answer
    got = validity_mask(stack[:, ::2, ::3], mod[::2, ::3], min_modulation=20.0,
                        saturation_level=250.5, dark_level=3.5)
    ref = (mod[::2, ::3] >= 20.0) & ~((stack[:, ::2, ::3] >= 250.5)
                                      | (stack[:, ::2, ::3] <= 3.5)).any(axis=0)
    assert np.array_equal(got, ref)
