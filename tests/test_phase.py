"""Tests of fringescan.processing.phase (thesis chapter 3, Fig. 4.12)."""

import numpy as np
import pytest

from fringescan.processing.patterns import fringe_patterns, phase_shifts
from fringescan.processing.phase import (
    butterworth_highpass,
    butterworth_lowpass,
    detect_carrier,
    phase_fft,
    phase_from_equal_steps,
    phase_from_shifts,
    phase_noise_std,
    validity_mask,
)


def wrap(x):
    return np.angle(np.exp(1j * x))


def scene(shape=(48, 64), seed=0):
    """Random truth maps: phase anywhere in (-pi, pi], background and modulation."""
    rng = np.random.default_rng(seed)
    omega = rng.uniform(-np.pi, np.pi, shape)
    a = rng.uniform(0.3, 0.7, shape)
    b = rng.uniform(0.05, 0.3, shape)
    return omega, a, b


def render(omega, a, b, shifts):
    return a + b * np.cos(omega[None] + np.asarray(shifts)[:, None, None])


# ----------------------------------------------------------------- phase shifting
@pytest.mark.parametrize("n", [3, 4, 8, 16])
def test_equal_steps_noiseless(n):
    omega, a, b = scene()
    res = phase_from_equal_steps(render(omega, a, b, phase_shifts(n)))
    # Noiseless float64: rounding only, ~1e-16 / b ~ 1e-15 rad; 1e-6 is the brief's bound.
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 1e-6
    np.testing.assert_allclose(res.modulation, b, atol=1e-12)
    np.testing.assert_allclose(res.background, a, atol=1e-12)
    assert res.wrapped_phase.min() > -np.pi and res.wrapped_phase.max() <= np.pi


@pytest.mark.parametrize(
    "shifts",
    [[0.0, 0.4, 1.9, 3.0], [0.2, 2.1, 4.4], [0.0, 0.1, 0.3, 0.5, 1.0, 5.5, 6.0]],
)
def test_least_squares_unequal_shifts(shifts):
    omega, a, b = scene(seed=1)
    res = phase_from_shifts(render(omega, a, b, shifts), np.array(shifts))
    # The 3 x 3 normal equations are well conditioned for these sets (cond < 1e3),
    # so rounding stays ~1e-13; 1e-6 rad is the brief's bound.
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 1e-6
    np.testing.assert_allclose(res.modulation, b, atol=1e-10)
    np.testing.assert_allclose(res.background, a, atol=1e-10)


@pytest.mark.parametrize("n", [3, 4, 5, 8])
def test_least_squares_equals_closed_form(n):
    # For equal shifts Eq. 3.18 reduces to Eq. 3.20: both must agree on any data.
    rng = np.random.default_rng(n)
    stack = rng.uniform(0, 1, (n, 30, 40))
    ls = phase_from_shifts(stack, phase_shifts(n))
    cf = phase_from_equal_steps(stack)
    assert np.abs(wrap(ls.wrapped_phase - cf.wrapped_phase)).max() < 1e-9
    np.testing.assert_allclose(ls.modulation, cf.modulation, atol=1e-12)
    np.testing.assert_allclose(ls.background, cf.background, atol=1e-12)
    # Literal Eq. 3.20.
    alpha = phase_shifts(n)
    s = np.tensordot(np.sin(alpha), stack, axes=(0, 0))
    c = np.tensordot(np.cos(alpha), stack, axes=(0, 0))
    assert np.abs(wrap(cf.wrapped_phase - np.arctan2(-s, c))).max() < 1e-12
    np.testing.assert_allclose(cf.modulation, 2 / n * np.hypot(s, c), atol=1e-12)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_integer_and_float32_input(dtype):
    omega, a, b = scene(seed=2)
    stack = render(omega, a, b, phase_shifts(4)) * 200
    typed = np.rint(stack).astype(dtype)
    res = phase_from_equal_steps(typed)
    ref = phase_from_equal_steps(typed.astype(np.float64))
    for x, y in zip(res, ref, strict=True):
        assert x.dtype == np.float64
        np.testing.assert_allclose(x, y, atol=1e-12)


def test_large_image_threaded_path_matches():
    # 600 x 512 > 2**18 pixels takes the two-thread chunked path.
    omega, a, b = scene(shape=(600, 512), seed=3)
    res = phase_from_equal_steps(render(omega, a, b, phase_shifts(8)))
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 1e-6


@pytest.mark.parametrize("n", [4, 8, 16])
def test_noise_std_matches_theory(n):
    # M = 200k pixels, sigma / b = 0.01. The relative standard error of a
    # sample std is 1 / sqrt(2 M) = 0.16 %; the first-order formula
    # sqrt(2/N) sigma / b is exact up to O((sigma/b)^2) = 1e-4 relative. A
    # bound of 6 standard errors + 3 (sigma/b)^2 (1.0 %) is far tighter than
    # the brief's 10 % and still fails only with probability ~1e-9.
    m, b, sigma = 200_000, 0.4, 0.004
    rng = np.random.default_rng(10 + n)
    omega = rng.uniform(-np.pi, np.pi, (1, m))
    stack = render(omega, np.full((1, m), 0.5), np.full((1, m), b), phase_shifts(n))
    stack = stack + rng.normal(0.0, sigma, stack.shape)
    err = wrap(phase_from_equal_steps(stack).wrapped_phase - omega)
    theory = phase_noise_std(b, sigma, n)
    tol = 6 / np.sqrt(2 * m) + 3 * (sigma / b) ** 2
    assert abs(err.std() / theory - 1) < tol


def test_noise_falls_with_steps():
    # Thesis Fig. 4.12: 4 -> 8 -> 16 steps. Theory ratios are sqrt(2) each,
    # far above the 0.3 % sampling error of each estimate (M = 100k).
    m, b, sigma = 100_000, 0.4, 0.004
    rng = np.random.default_rng(7)
    omega = rng.uniform(-np.pi, np.pi, (1, m))
    stds = []
    for n in (4, 8, 16):
        stack = render(omega, np.full((1, m), 0.5), np.full((1, m), b), phase_shifts(n))
        stack = stack + rng.normal(0.0, sigma, stack.shape)
        stds.append(wrap(phase_from_equal_steps(stack).wrapped_phase - omega).std())
    assert stds[0] > stds[1] > stds[2]
    np.testing.assert_allclose(np.array(stds[:-1]) / stds[1:], np.sqrt(2), rtol=0.02)


def test_phase_noise_std_formula():
    assert phase_noise_std(0.5, 0.01, 8) == pytest.approx(0.01)
    np.testing.assert_allclose(
        phase_noise_std(np.array([0.1, 0.2]), 0.01, 4), [0.0707107, 0.0353553], rtol=1e-5
    )
    with pytest.raises(ValueError, match="modulation"):
        phase_noise_std(0.0, 0.01, 4)
    with pytest.raises(ValueError, match="n_steps"):
        phase_noise_std(0.5, 0.01, 2)


def test_phase_shift_bad_input():
    good = np.zeros((4, 8, 8))
    with pytest.raises(ValueError, match=r"\(n, H, W\)"):
        phase_from_equal_steps(np.zeros((8, 8)))
    with pytest.raises(ValueError, match="at least 3"):
        phase_from_equal_steps(np.zeros((2, 8, 8)))
    bad = good.copy()
    bad[2, 3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        phase_from_equal_steps(bad)
    with pytest.raises(ValueError, match="NaN"):
        phase_from_shifts(bad, phase_shifts(4))
    with pytest.raises(ValueError, match="dtype"):
        phase_from_equal_steps(good.astype(bool))
    with pytest.raises(ValueError, match="shape"):
        phase_from_shifts(good, phase_shifts(3))
    with pytest.raises(ValueError, match="singular"):
        phase_from_shifts(good, np.zeros(4))
    with pytest.raises(ValueError, match="singular"):
        phase_from_shifts(good, np.array([0.0, np.pi, 0.0, np.pi]))
    with pytest.raises(ValueError, match="at least 3"):
        phase_from_shifts(good[:2], np.array([0.0, 1.0]))


# ----------------------------------------------------------------- filters
def test_butterworth_formulas():
    shape, d0, n, centre = (33, 48), 5.5, 3, (10.25, 30.5)
    lp = butterworth_lowpass(shape, d0, n, center=centre)
    hp = butterworth_highpass(shape, d0, n, center=centre)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    d = np.hypot(rows - centre[0], cols - centre[1])
    np.testing.assert_allclose(lp, 1 / (1 + (d / d0) ** (2 * n)), rtol=1e-14)
    np.testing.assert_allclose(hp, 1 / (1 + (d0 / d) ** (2 * n)), rtol=1e-14)
    np.testing.assert_allclose(lp + hp, 1.0, atol=1e-15)
    # Default centre: the DC bin of fftshift, where the high-pass is exactly 0.
    hp0 = butterworth_highpass((8, 9), 2.0, 2)
    assert hp0[4, 4] == 0.0 and hp0.min() == 0.0
    assert butterworth_lowpass((8, 9), 2.0, 2)[4, 4] == 1.0
    for bad in ({"cutoff": 0.0, "order": 2}, {"cutoff": 1.0, "order": 0}):
        with pytest.raises(ValueError):
            butterworth_lowpass((8, 8), **bad)


# ----------------------------------------------------------------- FFT method
def test_detect_carrier_sub_bin():
    # W = 500: 1/16 cycles/px is 31.25 bins, between bins, so refinement matters.
    for shape, truth, axis in (
        ((120, 500), (1 / 16, 0.0), None),
        ((500, 120), (0.0, 1 / 16), "y"),
        ((256, 300), (1 / 16, 1 / 40), "x"),
    ):
        v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
        img = 0.5 + 0.4 * np.cos(2 * np.pi * (truth[0] * u + truth[1] * v) + 0.4)
        f_u, f_v = detect_carrier(img, axis=axis)
        # Spectral resolution 1/W along u, 1/H along v (the brief's bound).
        assert abs(f_u - truth[0]) < 1 / shape[1] and abs(f_v - truth[1]) < 1 / shape[0]
        # Log-parabolic refinement of the Hann lobe: a few hundredths of a bin.
        assert abs(f_u - truth[0]) < 0.1 / shape[1] and abs(f_v - truth[1]) < 0.1 / shape[0]


def test_fft_plain_pattern_exact_to_the_border():
    # The conjugate lobe and the taper are divided out exactly for a plain
    # carrier (see phase_fft Notes): only rounding and the 1.5e-5 residual
    # after the 2 x 2 solve remain; 1e-6 rad leaves a decade of margin above the
    # observed 3e-9 rad and still catches a missing correction (~1e-3 rad).
    shape, period = (96, 160), 16.0
    omega = 2 * np.pi * np.arange(shape[1])[None, :] / period + np.zeros(shape) + 0.9
    img = 0.5 + 0.35 * np.cos(omega)
    res = phase_fft(img, carrier=(1 / period, 0.0))
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 1e-6
    np.testing.assert_allclose(res.modulation, 0.35, atol=1e-6)
    flat = phase_fft(img, carrier=(1 / period, 0.0), remove_carrier=True)
    assert np.abs(wrap(flat.wrapped_phase - 0.9)).max() < 1e-6


@pytest.mark.parametrize("window", ["butterworth", "square"])
def test_fft_gaussian_bump(window):
    # Smooth object: a Gaussian phase bump (A = 2 rad, s = 30 px) on a
    # 16 px/fringe carrier. Measured inner RMS error (32 px = 2 periods
    # excluded at each border): 9.2e-4 rad (butterworth), 2.8e-4 rad (square).
    #
    # Bound, derived from the documented filter and taper (rebuilt here from
    # Eq. 3.9/3.10 and phase_fft's Notes). Write exp(i Omega) =
    # exp(i psi) z0 (1 + d), psi the carrier phase, d = exp(i bump) - 1.
    # (1) Band-pass truncation of the object's lobe: with Z the spectrum of
    #     exp(i Omega) (periodic here: 20 periods over W and a bump ~0 at the
    #     borders) Parseval gives rms|z - Hz| = delta,
    #     delta^2 = sum |1 - H|^2 |Z|^2 / sum |Z|^2, and the conjugate lobe leaks
    #     delta_c^2 = sum |H|^2 |Z_conj|^2 / sum |Z|^2. The phase error is at
    #     most |dz|/|z| (first order); over the inner region the RMS exceeds the
    #     full-image RMS by at most sqrt(H W / n_inner).
    # (2) Taper ringing: the filtered taper is r+ = exp(i psi) (taper + eps);
    #     the carrier part is divided out exactly, but the object term keeps
    #     the error eps * filt(d) / (taper + eps) (taper = 1 inside), computed
    #     here pointwise from the rebuilt filter and taper.
    shape, period, amp, width = (256, 320), 16.0, 2.0, 30.0
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    bump = amp * np.exp(-((u - shape[1] / 2) ** 2 + (v - shape[0] / 2) ** 2) / (2 * width**2))
    omega = 2 * np.pi * u / period + bump + 0.3
    img = 0.5 + 0.4 * np.cos(omega)
    res = phase_fft(img, window=window)
    inner = (slice(32, -32), slice(32, -32))
    err = wrap(res.wrapped_phase - omega)[inner]
    rms = np.sqrt(np.mean(err**2))

    f_u, f_v = res.carrier
    dist = np.hypot(f_u * shape[1], f_v * shape[0])
    d0 = dist / 2
    centre = (shape[0] // 2 + f_v * shape[0], shape[1] // 2 + f_u * shape[1])
    if window == "butterworth":
        lp = butterworth_lowpass(shape, d0, 4, center=centre)
        band = lp * butterworth_highpass(shape, d0, 4) / (1 / (1 + (d0 / dist) ** 8))
    else:
        rows = np.abs(np.arange(shape[0])[:, None] - centre[0]) <= d0
        cols = np.abs(np.arange(shape[1])[None, :] - centre[1]) <= d0
        band = (rows & cols).astype(float)
    z = np.fft.fftshift(np.fft.fft2(np.exp(1j * omega)))
    zc = np.fft.fftshift(np.fft.fft2(np.exp(-1j * omega)))
    energy = np.sum(np.abs(z) ** 2)
    delta = np.sqrt(np.sum(np.abs(1 - band) ** 2 * np.abs(z) ** 2) / energy)
    delta_c = np.sqrt(np.sum(np.abs(band) ** 2 * np.abs(zc) ** 2) / energy)

    def ramp(n):  # documented taper: raised cosine over 4 periods, <= n // 4
        length = min(int(np.ceil(4 * period)), n // 4)
        w = np.ones(n)
        r = 0.5 * (1 - np.cos(np.pi * (np.arange(length) + 0.5) / length))
        w[:length], w[n - length :] = r, r[::-1]
        return w

    taper = ramp(shape[0])[:, None] * ramp(shape[1])[None, :]
    psi = np.exp(2j * np.pi * (f_u * u + f_v * v))
    filtered = np.fft.ifft2(np.fft.ifftshift(band) * np.fft.fft2(taper * psi))
    eps = filtered * np.conj(psi) - taper
    d = np.exp(1j * bump) - 1
    filt_d = np.fft.ifft2(np.fft.ifftshift(band) * np.fft.fft2(psi * d)) * np.conj(psi)
    e_max = np.abs(eps[inner]).max()
    ringing = np.sqrt(np.mean((np.abs(eps) * np.abs(filt_d))[inner] ** 2)) / (1 - e_max)
    bound = (delta + delta_c) * np.sqrt(img.size / err.size) + ringing
    assert rms < bound
    assert bound < 3e-3  # the bound itself is meaningful (1.9e-3 / 6.5e-4)
    # Modulation: the same complex error, relative to b = 0.4.
    assert np.sqrt(np.mean((res.modulation[inner] / 0.4 - 1) ** 2)) < bound


def test_fft_agrees_with_phase_shifting():
    # Same scene, both conventions: phase_fft on frame 0 equals the 4-step
    # phase up to the filter truncation of the (smooth) object, bounded as above
    # by ~2e-3 rad RMS for this bump; 1e-2 rad separates agreement from any
    # sign or convention error (which would give errors ~ 1 rad).
    shape, period = (128, 192), 16.0
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    obj = 1.5 * np.exp(-((u - 96) ** 2 + (v - 64) ** 2) / (2 * 20.0**2))
    stack = 0.5 + 0.4 * np.cos(2 * np.pi * u / period + obj + phase_shifts(4)[:, None, None])
    ps = phase_from_equal_steps(stack).wrapped_phase
    ft = phase_fft(stack[0]).wrapped_phase  # carrier detected
    d = wrap(ft - ps)[32:-32, 32:-32]
    assert np.sqrt(np.mean(d**2)) < 1e-2
    # And on a projected pattern straight from patterns.fringe_patterns.
    pat = fringe_patterns(period, 4, size=(192, 64))
    ft2 = phase_fft(pat[0], carrier=(1 / period, 0.0)).wrapped_phase
    d2 = wrap(ft2 - phase_from_equal_steps(pat).wrapped_phase)
    assert np.abs(d2).max() < 1e-6  # exact for a plain pattern (see the test above)


def test_fft_bad_input():
    img = np.ones((32, 32))
    with pytest.raises(ValueError, match="2-D"):
        phase_fft(np.ones((2, 32, 32)))
    nan = img.copy()
    nan[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        phase_fft(nan, carrier=(0.1, 0.0))
    with pytest.raises(ValueError, match="DC"):
        phase_fft(img, carrier=(0.01, 0.0))
    with pytest.raises(ValueError, match="Nyquist"):
        phase_fft(img, carrier=(0.7, 0.0))
    with pytest.raises(ValueError, match="window"):
        phase_fft(img, carrier=(0.1, 0.0), window="hann")
    with pytest.raises(ValueError, match="axis"):
        detect_carrier(img, axis="z")


# ----------------------------------------------------------------- validity
def test_validity_mask():
    rng = np.random.default_rng(5)
    stack = rng.uniform(20, 200, (4, 10, 12))
    mod = np.full((10, 12), 50.0)
    mod[0, 0] = 5.0  # low modulation
    mod[1, 1] = np.nan
    stack[2, 3, 4] = 255  # saturated in one frame only
    stack[1, 5, 6] = 0  # clipped black
    mask = validity_mask(stack, mod, min_modulation=10, saturation_level=255, dark_level=0)
    expected = np.ones((10, 12), bool)
    expected[0, 0] = expected[1, 1] = expected[3, 4] = expected[5, 6] = False
    assert np.array_equal(mask, expected)
    # Without the levels only the modulation decides.
    assert validity_mask(stack, mod, min_modulation=10).sum() == 120 - 2
    with pytest.raises(ValueError, match="shape"):
        validity_mask(stack, mod[:5], min_modulation=10)
