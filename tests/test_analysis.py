"""Tests for fringescan.processing.analysis against constructed truths."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import binom

from fringescan.processing.analysis import (
    appendix_e_budget,
    fit_cylinder,
    fit_plane,
    fit_sphere,
    histogram,
    line_profile,
    noise_spectrum,
    radius_of_curvature,
    saturated_fraction,
    uncertainty_budget,
)

# --- frame quality ----------------------------------------------------------------------------


def test_histogram_counts_codes_of_the_bit_depth():
    frame = np.zeros((10, 20), dtype=np.uint8)
    frame[:3] = 128
    frame[3, :7] = 255
    counts, edges = histogram(frame)
    assert edges.tolist()[:2] == [-0.5, 0.5] and edges[-1] == 255.5
    assert counts[0] == 200 - 60 - 7 and counts[128] == 60 and counts[255] == 7
    assert counts.sum() == 200

    # 14-bit camera in uint16, 256 bins of 64 codes each: 63 -> bin 0, 64 -> bin 1
    f14 = np.array([0, 63, 64, 16383, 16383], dtype=np.uint16)
    counts, edges = histogram(f14, bit_depth=14)
    assert counts[0] == 2 and counts[1] == 1 and counts[-1] == 2 and edges[-1] == 16383.5
    with pytest.raises(ValueError, match="outside the range"):
        histogram(np.array([16384], dtype=np.uint16), bit_depth=14)

    # normalised floats: range [0, 1], NaN ignored
    counts, edges = histogram(np.array([0.0, 0.5, 1.0, np.nan]), bins=2)
    assert counts.tolist() == [1, 2] and edges.tolist() == [0.0, 0.5, 1.0]
    with pytest.raises(ValueError, match="signed"):
        histogram(np.zeros(3, dtype=np.int16))


def test_saturated_fraction():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 4095, size=(100, 100), dtype=np.uint16)  # high is exclusive
    frame.ravel()[:137] = 4095
    assert saturated_fraction(frame, bit_depth=12) == 137 / 10_000
    assert saturated_fraction(frame, bit_depth=12, level=0) == 1.0
    assert saturated_fraction(np.array([1.0, 0.2, np.nan, 1.0])) == 2 / 3
    with pytest.raises(ValueError, match="no finite"):
        saturated_fraction(np.full(4, np.nan))


# --- profiles --------------------------------------------------------------------------------


def test_line_profile_of_a_linear_ramp_is_exact():
    H, W = 40, 60
    v, u = np.mgrid[0:H, 0:W].astype(float)
    img = 3.0 + 0.25 * u - 0.7 * v
    start, end = (2.3, 5.9), (57.1, 33.4)
    d, val = line_profile(img, start, end)
    length = np.hypot(57.1 - 2.3, 33.4 - 5.9)
    assert d.size == int(np.ceil(length)) + 1 and d[-1] == pytest.approx(length, rel=1e-15)
    t = d / length
    us, vs = 2.3 + t * (57.1 - 2.3), 5.9 + t * (33.4 - 5.9)
    # bilinear interpolation reproduces any function linear in (u, v) exactly; rounding of
    # values ~30 is ~1e-14
    assert np.allclose(val, 3.0 + 0.25 * us - 0.7 * vs, rtol=0, atol=1e-12)
    # the end points on pixel centres of the last row/column are handled
    d, val = line_profile(img, (0, H - 1), (W - 1, H - 1), n_samples=W)
    assert np.allclose(val, img[-1], rtol=0, atol=1e-12)


def test_line_profile_nan_aware_and_validated():
    img = np.ones((10, 10))
    img[5, 5] = np.nan
    d, val = line_profile(img, (0, 5), (9, 5), n_samples=19)  # samples every 0.5 px on row 5
    # u = 4.5, 5.0 and 5.5 touch pixel (5, 5) with non-zero weight; the rest are 1
    assert np.isnan(val[9:12]).all()
    assert np.all(val[np.r_[0:9, 12:19]] == 1.0)
    with pytest.raises(ValueError, match="outside the image"):
        line_profile(img, (0, 0), (10, 0))
    with pytest.raises(ValueError, match="2D"):
        line_profile(np.ones(5), (0, 0), (1, 0))
    with pytest.raises(ValueError, match="n_samples"):
        line_profile(img, (0, 0), (5, 0), n_samples=1)


def test_noise_spectrum_of_a_known_sine_is_exact():
    n, k, A = 1000, 50, 0.37
    x = np.arange(n) * 0.2  # 0.2 mm spacing
    y = 4.0 + A * np.sin(2 * np.pi * k * np.arange(n) / n)
    f, a = noise_spectrum(y, spacing=0.2, detrend="constant")
    assert f[k] == pytest.approx(k / (n * 0.2), rel=1e-15)
    # an integer number of cycles has no leakage; FFT rounding ~ n eps ~ 1e-13
    assert abs(a[k] - A) < 1e-12
    assert np.delete(a, k).max() < 1e-12
    assert x.size == n


def test_noise_spectrum_linear_detrend_matches_the_derived_value():
    # y = ramp + A sin(theta n), theta = 2 pi k / n. The linear detrend removes the ramp and
    # the sine's own least-squares line b n + c, with b = sum n s_n / (n (n^2 - 1) / 12)
    # (sum s_n = 0) and sum n s_n = Im(n / (e^{i theta} - 1)). At bin k the DFT of the sine
    # is -i A n / 2 and that of b n is b n / (e^{-i theta} - 1) (the constant adds nothing),
    # so the amplitude is |-i A - 2 b / (e^{-i theta} - 1)|.
    n, k, A = 512, 6, 1.3
    theta = 2 * np.pi * k / n
    i = np.arange(n)
    y = 10.0 - 0.02 * i + A * np.sin(theta * i)
    b = A * (n / (np.exp(1j * theta) - 1)).imag / (n * (n**2 - 1) / 12)
    expected = abs(-1j * A - 2 * b / (np.exp(-1j * theta) - 1))
    _, a = noise_spectrum(y)
    assert abs(a[k] - expected) < 1e-12  # rounding only
    assert abs(expected - A) > 1e-3  # the detrend bias (~6/(pi^2 k^2) A) is real


def test_noise_spectrum_nan_handling():
    i = np.arange(100, dtype=float)
    ramp = 2.0 + 0.5 * i
    y = ramp.copy()
    y[[10, 11, 40]] = np.nan  # interior: linear interpolation restores a ramp exactly
    _, a = noise_spectrum(y)
    assert a.max() < 1e-12  # a linear detrend leaves nothing of a ramp (rounding ~1e-13)
    z = np.sin(2 * np.pi * 5 * i / 100)
    padded = np.r_[np.nan, np.nan, z, np.nan]
    f1, a1 = noise_spectrum(padded, detrend="constant")
    f2, a2 = noise_spectrum(z, detrend="constant")
    assert np.array_equal(f1, f2) and np.array_equal(a1, a2)  # leading/trailing NaN dropped
    with pytest.raises(ValueError, match="at least 4 finite"):
        noise_spectrum(np.array([1.0, np.nan, 2.0, 3.0]))
    with pytest.raises(ValueError, match="detrend"):
        noise_spectrum(z, detrend="quadratic")


# --- radius of curvature (thesis Eq. 6.1) -------------------------------------------------------

R_CYL = 127.0  # the thesis's 254 mm calibrated cylinder
HALF_CHORD = 60.0  # a cross-section over +-60 mm about the apex (the visible front, ~+-28 deg)


def circle_arc(n=2401):
    x = np.linspace(-HALF_CHORD, HALF_CHORD, n)
    return x, 500.0 + np.sqrt(R_CYL**2 - x**2)


def parabola_fit_radius_series(x, terms=40):
    """Radius a least-squares parabola reports on the arc, from the series of the circle.

    z = R sqrt(1 - x^2/R^2) = sum_k g_k x^(2k) / R^(2k-1), g_k = binom(1/2, k) (-1)^k. The
    parabola's x^2 coefficient is sum_k g_k c_k / R^(2k-1), where c_k is the x^2 coefficient of
    the least-squares fit of x^(2k) by {1, x^2} on the sample points (x symmetric, so odd
    terms vanish): c_k = (<x^(2k+2)> - <x^(2k)><x^2>) / (<x^4> - <x^2>^2). Then r = 1/|f''|.
    The terms fall as (a/R)^(2k), so 40 terms are exact to rounding.
    """
    m = lambda p: np.mean(x**p)  # noqa: E731
    coef2 = 0.0
    for k in range(1, terms + 1):
        c_k = (m(2 * k + 2) - m(2 * k) * m(2)) / (m(4) - m(2) ** 2)
        coef2 += binom(0.5, k) * (-1) ** k * c_k / R_CYL ** (2 * k - 1)
    return 1.0 / abs(2 * coef2)


def test_radius_of_curvature_degree_2_bias_is_the_derived_one():
    x, z = circle_arc()
    r2 = radius_of_curvature(x, z, degree=2)
    expected = parabola_fit_radius_series(x)
    # Same least-squares problem solved two ways (normal equations of the series vs a
    # Chebyshev-domain fit); both are well conditioned, agreement to rounding (~1e-12).
    assert r2 == pytest.approx(expected, rel=1e-9)
    # Leading order: r = R / (1 + 3/14 e + 5/56 e^2 + ...), e = (a/R)^2 = 0.223: ~5 % low.
    e = (HALF_CHORD / R_CYL) ** 2
    assert (r2 - R_CYL) / R_CYL == pytest.approx(-0.0503, abs=5e-4)
    assert 1 / (1 + 3 / 14 * e + 5 / 56 * e**2) - 1 == pytest.approx((r2 - R_CYL) / R_CYL,
                                                                      abs=1.1e-3)  # 3rd term


def test_radius_of_curvature_higher_degree_converges():
    x, z = circle_arc()
    rel = {d: abs(radius_of_curvature(x, z, degree=d) - R_CYL) / R_CYL for d in (2, 4, 6, 8)}
    # The residual bias is the projection of the first unfitted even term, ~ e^(d/2): each
    # extra even degree gains roughly a factor 1/e ~ 4.5 or better (observed 5.0e-2, 3.5e-3,
    # 2.4e-4, 1.6e-5). Over +-60 mm degree 8 is the first below 0.01 %.
    assert rel[2] > rel[4] > rel[6] > rel[8]
    assert rel[6] < 1e-3
    assert rel[8] < 1e-4
    # A parabola is its own fit: r = 1/|f''| exactly at the vertex (rounding only).
    xp = np.linspace(-40, 20, 61)
    assert radius_of_curvature(xp, 3.0 + (xp + 7.0) ** 2 / 100.0) == pytest.approx(50.0,
                                                                                 rel=1e-12)
    # ... and Eq. 6.1 at an explicit abscissa: f' = 2 (x + 7)/100, f'' = 1/50
    fp = 2 * (10.0 + 7.0) / 100.0
    assert radius_of_curvature(xp, 3.0 + (xp + 7.0) ** 2 / 100.0, at=10.0) == pytest.approx(
        50.0 * (1 + fp**2) ** 1.5, rel=1e-12)


def test_radius_of_curvature_validates():
    with pytest.raises(ValueError, match="at least 5"):
        radius_of_curvature(np.arange(4.0), np.arange(4.0), degree=4)
    with pytest.raises(ValueError, match="degree"):
        radius_of_curvature(np.arange(4.0), np.arange(4.0), degree=1)
    with pytest.raises(ValueError, match="equal length"):
        radius_of_curvature(np.arange(4.0), np.arange(5.0))


# --- form fits --------------------------------------------------------------------------------


def test_fit_plane_flatness_of_a_known_form():
    # Plane through p0 with unit normal n (facing the camera at the origin), spanned by e1, e2;
    # add a bowl form f = A (s^2 + t^2) / S^2 - mean. f is even in s and t on a symmetric grid,
    # so it is uncorrelated with s and t, and var(f) << var(s): the TLS plane is the true one
    # and the residuals are f itself.
    n = np.array([0.2, -0.1, -1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    p0 = np.array([10.0, -20.0, 1100.0])
    s, t = np.meshgrid(np.linspace(-50, 50, 41), np.linspace(-40, 40, 31))
    A, S2 = 0.05, 50.0**2 + 40.0**2
    f = A * (s**2 + t**2) / S2
    f -= f.mean()
    pts = p0 + s[..., None] * e1 + t[..., None] * e2 + f[..., None] * n
    fit = fit_plane(pts)
    # Rounding: coordinates ~1e3 mm, SVD backward stable -> ~1e-12 mm; allow 1e-9.
    assert np.allclose(fit.normal, n, rtol=0, atol=1e-9)
    assert fit.offset == pytest.approx(n @ p0, abs=1e-9)
    assert np.allclose(fit.residuals, f, rtol=0, atol=1e-9)
    # the grid holds the centre (f = -mean) and the corners (f = A - mean): flatness = A
    assert fit.flatness == pytest.approx(A, abs=1e-9)
    assert fit.rms == pytest.approx(np.sqrt(np.mean(f**2)), abs=1e-9)
    assert fit.normal @ p0 < 0  # faces the camera
    pts[3, 4] = np.nan  # NaN points are ignored and keep their place in the residual map
    fit = fit_plane(pts)
    assert fit.residuals.shape == (31, 41) and np.isnan(fit.residuals[3, 4])
    assert np.isfinite(np.delete(fit.residuals.ravel(), 3 * 41 + 4)).all()


def test_fit_plane_exact_and_validation():
    rng = np.random.default_rng(3)
    st = rng.uniform(-100, 100, size=(200, 2))
    n = np.array([0.0, 0.6, -0.8])
    pts = np.array([0.0, 0.0, 900.0]) + st[:, :1] * [1.0, 0, 0] + st[:, 1:] * [0, 0.8, 0.6]
    fit = fit_plane(pts)
    assert np.allclose(fit.normal, n, atol=1e-12) and fit.offset == pytest.approx(n @ [0, 0, 900])
    assert fit.rms < 1e-9 and fit.flatness < 1e-9  # noiseless: rounding only
    with pytest.raises(ValueError, match="at least 3"):
        fit_plane(pts[:2])
    with pytest.raises(ValueError, match="all NaN"):
        fit_plane(np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_plane(np.zeros((5, 2)))


def unit_vectors(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_fit_sphere_noiseless_and_noisy():
    rng = np.random.default_rng(7)
    c, r = np.array([15.0, -30.0, 1050.0]), 63.5
    d = unit_vectors(rng, 3000)
    cap = d[d[:, 2] < -0.5]  # the part a camera at the origin sees (a 60-degree cap)
    fit = fit_sphere(c + r * cap)
    # noiseless: Gauss-Newton converges to rounding (~1e-13 mm on 1e3 mm coordinates)
    assert np.allclose(fit.center, c, atol=1e-9) and abs(fit.radius - r) < 1e-9
    assert fit.rms < 1e-9

    # Full sphere, radial noise sigma: the radius estimate is the mean radial residual,
    # std sigma/sqrt(N); each centre coordinate has information N/3 / sigma^2 (<u_x^2> = 1/3),
    # std sigma sqrt(3/N). Bounds at 5 std (false-failure odds ~6e-7 per check).
    N, sigma = 2000, 0.05
    d = unit_vectors(rng, N)
    pts = c + (r + sigma * rng.normal(size=N))[:, None] * d
    fit = fit_sphere(pts)
    assert abs(fit.radius - r) < 5 * sigma / np.sqrt(N)
    assert np.all(np.abs(fit.center - c) < 5 * sigma * np.sqrt(3 / N))
    assert fit.rms == pytest.approx(sigma, rel=5 / np.sqrt(2 * N))  # chi-square spread
    with pytest.raises(ValueError, match="coplanar"):
        fit_sphere(np.column_stack([rng.normal(size=(10, 2)), np.zeros(10)]))
    with pytest.raises(ValueError, match="at least 4"):
        fit_sphere(pts[:3])


def cylinder_points(rng, point, direction, radius, n_theta, n_h, theta_range, length):
    a = np.asarray(direction, float)
    a /= np.linalg.norm(a)
    e1 = np.cross(a, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    th = rng.uniform(*theta_range, size=n_theta * n_h)
    h = rng.uniform(-length / 2, length / 2, size=n_theta * n_h)
    radial = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    return point + h[:, None] * a, radial, a


def test_fit_cylinder_noiseless_partial_view():
    rng = np.random.default_rng(11)
    p, a = np.array([0.0, 10.0, 1150.0]), np.array([0.1, 1.0, 0.05])
    base, radial, a = cylinder_points(rng, p, a, 127.0, 40, 25, (-2.0, -1.0), 200.0)
    # e2 ~ -z here, so theta in (-2, -1) rad is the front ~57 degrees facing the camera
    pts = base + 127.0 * radial
    fit = fit_cylinder(pts)  # PCA seeds
    assert abs(fit.radius - 127.0) < 1e-9
    assert np.allclose(fit.direction, a * np.sign(a[np.argmax(np.abs(a))]), atol=1e-9)
    # the returned point lies on the true axis: distance to the line
    w = fit.point - p
    assert np.linalg.norm(w - (w @ a) * a) < 1e-9
    assert fit.rms < 1e-9
    fit_g = fit_cylinder(pts, axis_guess=[0.0, 1.0, 0.0])
    assert abs(fit_g.radius - 127.0) < 1e-9


def test_fit_cylinder_noisy_full_cylinder():
    # Full cylinder, radial noise sigma, N points uniform in angle and height h in [-l/2, l/2]:
    # radius std sigma/sqrt(N); each axis offset across the axis has information
    # sum cos^2 = N/2 -> std sigma sqrt(2/N) (the returned point sits at the centroid height,
    # decoupled from the tilt); each tilt has information N/2 <h^2> = N l^2 / 24 ->
    # std sigma sqrt(24/N)/l rad. Both are 2D (two offsets, two tilts): the norm of a 2D
    # Gaussian exceeds 5 std with probability exp(-12.5) ~ 4e-6 (Rayleigh).
    rng = np.random.default_rng(5)
    N, sigma, r, length = 3000, 0.05, 127.0, 300.0
    p, a = np.array([5.0, 0.0, 1200.0]), np.array([0.0, 1.0, 0.2])
    base, radial, a = cylinder_points(rng, p, a, r, 60, N // 60, (-np.pi, np.pi), length)
    pts = base + (r + sigma * rng.normal(size=N))[:, None] * radial
    fit = fit_cylinder(pts)
    assert abs(fit.radius - r) < 5 * sigma / np.sqrt(N)
    w = fit.point - p
    assert np.linalg.norm(w - (w @ a) * a) < 5 * sigma * np.sqrt(2 / N)
    angle = np.arccos(min(1.0, abs(fit.direction @ a)))
    assert angle < 5 * sigma * np.sqrt(24 / N) / length
    with pytest.raises(ValueError, match="at least 6"):
        fit_cylinder(pts[:5])
    with pytest.raises(ValueError, match="axis_guess"):
        fit_cylinder(pts, axis_guess=[0.0, 0.0, 0.0])


# --- uncertainty -------------------------------------------------------------------------------


def test_uncertainty_budget_linear_function_is_exact():
    c = {"a": 2.0, "b": -0.5, "c": 7.0}
    x = {"a": 3.0, "b": 40.0, "c": -1.5}
    u = {"a": 0.1, "b": 0.4, "c": 0.02}
    budget = uncertainty_budget(lambda a, b, c: 2.0 * a - 0.5 * b + 7.0 * c, x, u)
    exact = np.sqrt(sum((c[k] * u[k]) ** 2 for k in c))
    # Central differences are exact for a linear function; what is left is rounding of f
    # (|f| ~ 25, eps |f| ~ 6e-15) divided by the step 2 h = 2e-6 |x|: ~1e-9 relative at most.
    assert budget.uncertainty == pytest.approx(exact, rel=1e-8)
    for k in c:
        assert budget.contributions[k] == pytest.approx(abs(c[k]) * u[k], rel=1e-8)
        assert budget.shares[k] == pytest.approx((c[k] * u[k] / exact) ** 2, rel=1e-8)
    assert sum(budget.shares.values()) == pytest.approx(1.0, rel=1e-12)
    assert budget.value == pytest.approx(2.0 * 3.0 - 0.5 * 40.0 + 7.0 * -1.5, rel=1e-15)
    # an input without an uncertainty is exact; a zero nominal value uses an absolute step
    b2 = uncertainty_budget(lambda a, b: a * b + a, {"a": 0.0, "b": 2.0}, {"a": 0.1})
    assert b2.contributions == pytest.approx({"a": 0.3, "b": 0.0}, rel=1e-8)
    with pytest.raises(ValueError, match="unknown inputs"):
        uncertainty_budget(lambda a: a, {"a": 1.0}, {"z": 1.0})
    with pytest.raises(ValueError, match=">= 0"):
        uncertainty_budget(lambda a: a, {"a": 1.0}, {"a": -1.0})


def test_appendix_e_budget_reproduces_the_thesis():
    b = appendix_e_budget()
    # Z = L Omega lambda / (2 pi D) at Omega = pi: 1143 * 25.2 / 1220 = 23.6095 mm
    assert b.value == pytest.approx(1143.0 * 25.2 / (2 * 610.0), rel=1e-14)
    # Z is a power law, so |dZ/dx| u_x = Z u_x / x exactly: 10.328, 18.788, 4.684, 19.352 um.
    rel_u = {"L": 0.5 / 1143.0, "Omega": 0.0025 / np.pi, "lam": 0.005 / 25.2, "D": 0.5 / 610.0}
    for k, r in rel_u.items():
        # central-difference truncation ~h^2 f'''/6 relative ~ (1e-6)^2: rounding dominates
        assert b.contributions[k] == pytest.approx(b.value * r, rel=1e-8)
    assert round(b.uncertainty * 1e3, 2) == 29.26  # um
    assert round(b.uncertainty * 1e3, 3) == 29.259  # the thesis's 29.259 um
    shares = {k: round(v, 3) for k, v in b.shares.items()}
    assert shares == {"L": 0.125, "Omega": 0.412, "lam": 0.026, "D": 0.437}


def test_radius_of_curvature_averaged_over_the_chord():
    # On a noiseless circle arc r(x) is R everywhere, so the average over the middle
    # of a degree-8 fit equals R to the fit's bias (+0.0016 % over +-60 mm of R = 127).
    R = 127.0
    x = np.linspace(-60, 60, 2001)
    z = R - np.sqrt(R**2 - x**2)
    r = radius_of_curvature(x, z, degree=8, average_over=20.0)
    assert abs(r / R - 1) < 5e-5
    with pytest.raises(ValueError, match="average_over"):
        radius_of_curvature(x, z, degree=8, average_over=0.0)
