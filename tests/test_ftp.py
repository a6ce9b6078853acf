"""The planned single-frame FFT phase (processing/ftp.py) against analytic phase."""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.processing.ftp import FTPPlan, ftp_phase, ftp_plan, wrapped_difference
from fringescan.processing.phase import phase_fft

H, W = 96, 320


def wrap(x):
    return np.angle(np.exp(1j * x))


def grid():
    return np.arange(W, dtype=np.float64)[None, :], np.arange(H, dtype=np.float64)[:, None]


def test_plain_tilted_pattern_is_exact_to_the_ends():
    # A plain pattern with a non-integer number of periods and a tilt is what the end
    # correction solves exactly; what remains is float32 rounding (~1e-6 rad) and the
    # background's leakage through the high-pass at the ends. The target for every
    # kernel is a largest phase error under 2e-4 rad; that is the bound here.
    u, v = grid()
    omega = 2 * np.pi * u / 13.7 + 0.03 * v + 0.4
    img = 1500.0 + 900.0 * np.cos(omega)
    res = ftp_phase(img, (1 / 13.7, 0.03 / (2 * np.pi)))
    assert res.wrapped_phase.dtype == np.float32
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 2e-4
    # Modulation b = 900: the same relative bound.
    assert np.abs(res.modulation / 900.0 - 1).max() < 2e-4


def test_noise_matches_the_filter_prediction():
    # White noise sigma_I through the band-pass H along the rows (one-sided, rfft bins)
    # leaves complex noise of variance sigma_I^2 sum|H|^2 / W in the lobe c = b/2 exp(i
    # Omega), still white along the columns; the triangle across (two boxes of k) then
    # multiplies the variance by sum(tri^2). The phase part is sqrt(var / 2) / |c|. The
    # measured RMS must agree within 10 % (the sampling error of an RMS over the 25k
    # interior pixels is under 1 %, but neighbouring pixels are correlated by both filters,
    # which leaves fewer independent samples; the reflecting border changes the top and
    # bottom k rows).
    rng = np.random.default_rng(3)
    u, v = grid()
    omega = 2 * np.pi * u / 16 + 0.02 * v
    b, sigma = 800.0, 40.0
    img = 2000.0 + b * np.cos(omega) + rng.normal(0, sigma, (H, W))
    plan = FTPPlan((H, W), (1 / 16, 0.02 / (2 * np.pi)))
    res = plan.phase(img)
    band = np.abs(plan._band) ** 2
    box = np.ones(plan.across_px) / plan.across_px
    tri = np.convolve(box, box)
    predicted = np.sqrt(sigma**2 * band.sum() / W * np.sum(tri**2) / 2) / (b / 2)
    inner = slice(plan.taper_px + 2, W - plan.taper_px - 2)
    k = plan.across_px
    err = wrap(res.wrapped_phase - omega)[k:-k, inner]
    measured = float(np.sqrt(np.mean(err**2)))
    assert measured == pytest.approx(predicted, rel=0.10)


def test_at_least_as_accurate_as_phase_fft_on_an_object():
    # A smooth object (a Gaussian dome of 3 rad) on the carrier: both methods truncate its
    # spectrum with the same Butterworth band; the planned one must not be worse anywhere
    # (its 1-D band is narrower only along the columns, where the dome is smooth).
    u, v = grid()
    omega = 2 * np.pi * u / 16 + 3.0 * np.exp(-((u - 150) ** 2 + (v - 48) ** 2) / (2 * 30.0**2))
    img = 1000.0 + 600.0 * np.cos(omega)
    ours = wrap(ftp_phase(img, (1 / 16, 0.0)).wrapped_phase - omega)
    ref = wrap(phase_fft(img, carrier=(1 / 16, 0.0)).wrapped_phase - omega)
    assert np.sqrt(np.mean(ours**2)) <= np.sqrt(np.mean(ref**2))
    assert np.abs(ours).max() <= np.abs(ref).max()


def test_float32_agrees_with_float64():
    # float32 carries 24 bits: the phase of a unit lobe is resolved to ~6e-8 rad; after
    # two transforms of length 320 (log2 = 8.3 stages of rounding) 1e-5 rad is generous.
    rng = np.random.default_rng(0)
    u, _ = grid()
    img = 1000 + 500 * np.cos(2 * np.pi * u / 11.3) + rng.normal(0, 10, (H, W))
    p32 = ftp_phase(img, (1 / 11.3, 0.0), dtype=np.float32).wrapped_phase
    p64 = ftp_phase(img, (1 / 11.3, 0.0), dtype=np.float64).wrapped_phase
    assert p64.dtype == np.float64
    assert np.abs(wrap(p32.astype(np.float64) - p64)).max() < 1e-5


def test_carrier_along_columns_and_negative_sign():
    u, v = grid()
    omega = 2 * np.pi * v / 9.0
    img = np.broadcast_to(500 + 200 * np.cos(omega), (H, W))
    res = ftp_phase(img, (0.0, 1 / 9.0))
    assert np.abs(wrap(res.wrapped_phase - omega)).max() < 2e-4
    # The negative carrier picks the other lobe: the phase grows along -v.
    neg = ftp_phase(img, (0.0, -1 / 9.0))
    assert np.abs(wrap(neg.wrapped_phase + omega)).max() < 2e-4


def test_plan_is_cached_and_shape_checked():
    plan = ftp_plan((H, W), (1 / 16, 0.0))
    assert plan is ftp_plan((H, W), (1 / 16, 0.0))
    with pytest.raises(ValueError, match=r"frame shape \(10, 10\) does not match"):
        plan.phase(np.zeros((10, 10)))


def test_wrapped_difference_equals_subtraction():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-np.pi, np.pi, (2, 50))
    d = wrapped_difference(np.exp(1j * a) * 3, np.exp(1j * b) * 0.5)
    np.testing.assert_allclose(d, wrap(a - b), atol=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    ({"shape": (8, 320), "carrier": (1 / 16, 0)}, "at least 16 x 16"),
    ({"shape": (H, W), "carrier": (1 / 2.2, 0)}, "above 0.4"),
    ({"shape": (H, W), "carrier": (1 / 200, 0)}, "at least 4 are needed"),
    ({"shape": (H, W), "carrier": "fast"}, "carrier must be"),
    ({"shape": (H, W), "carrier": (np.nan, 0)}, "finite"),
    ({"shape": (H, W), "carrier": (1 / 16, 0), "order": 0}, "order"),
    ({"shape": (H, W), "carrier": (1 / 16, 0), "dtype": np.int32}, "dtype"),
])
def test_refusals_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FTPPlan(**kwargs)


def test_nan_image_refused():
    img = np.ones((H, W))
    img[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        ftp_phase(img, (1 / 16, 0.0))


def _noise_rms(plan, b, sigma, rng, shape):
    """Measured and predicted (see test_noise_matches_the_filter_prediction) phase noise RMS."""
    h, w = shape
    u = np.arange(w, dtype=np.float64)[None, :]
    omega = np.broadcast_to(2 * np.pi * u / 16, (h, w))
    img = 2000.0 + b * np.cos(omega) + rng.normal(0, sigma, (h, w))
    box = np.ones(plan.across_px) / plan.across_px
    tri = np.convolve(box, box)
    band = np.abs(plan._band) ** 2
    predicted = np.sqrt(sigma**2 * band.sum() / w * np.sum(tri**2) / 2) / (b / 2)
    k, t = plan.across_px, plan.taper_px + 2
    err = wrap(plan.phase(img).wrapped_phase - omega)[k:-k, t:-t]
    return float(np.sqrt(np.mean(err**2))), float(predicted)


def test_band_on_a_long_side_is_fixed_per_frame_and_halves_the_noise():
    # At 1280 px and 16 px fringes the default band is DETAIL_BINS = 20 cycles per frame
    # side (not 0.5 k0 = 40) and the triangle across follows it (0.1375 n / D0 -> 19 px
    # instead of 9): both filters halve their width in cycles/px, so the noise variance is
    # divided by ~4 (RMS ~0.49x from sum|H|^2 and sum(tri^2)). Each measured RMS must agree
    # with the filter prediction within 10 % (as test_noise_matches_the_filter_prediction),
    # which makes the ratio a consequence of the filters, not of the seed.
    shape = (96, 1280)
    wide = FTPPlan(shape, (1 / 16, 0.0), cutoff=40.0)
    capped = FTPPlan(shape, (1 / 16, 0.0))
    assert (wide.across_px, capped.cutoff, capped.across_px) == (9, 20.0, 19)
    m_wide, p_wide = _noise_rms(wide, 800.0, 40.0, np.random.default_rng(5), shape)
    m_cap, p_cap = _noise_rms(capped, 800.0, 40.0, np.random.default_rng(5), shape)
    assert m_wide == pytest.approx(p_wide, rel=0.10)
    assert m_cap == pytest.approx(p_cap, rel=0.10)
    assert 0.45 < p_cap / p_wide < 0.55


def test_sides_up_to_640_px_keep_the_widest_band():
    # The cap binds only beyond 0.5 k0 = 20 bins: 16 px fringes up to 640 px, or a coarser
    # carrier on a longer side (32 px fringes at 1280 px) keep the band and the 9 px triangle.
    for shape, period in (((32, 320), 16.0), ((32, 640), 16.0), ((32, 1280), 32.0)):
        plan = FTPPlan(shape, (1 / period, 0.0))
        assert plan.cutoff == pytest.approx(0.5 * shape[1] / period)
        assert plan.across_px == 2 * round(0.275 * period) + 1


def test_a_finer_sampled_scene_keeps_its_detail():
    # The same scene at twice the pixels (a dome of twice the px, the same 16 px fringes):
    # the capped band at 1280 px holds the dome's spectrum exactly as the 0.5 k0 band does
    # at 640 px (the same bins around the carrier), so its truncation error must not grow.
    # A noise-free frame: what is measured is the deterministic loss of detail. 10 % margin
    # for the different DC high-pass distance (40 vs 20 bins from the lobe's edge).
    def dome_error(w, h, sigma_px):
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        omega = 2 * np.pi * u / 16 + 3.0 * np.exp(
            -((u - w / 2) ** 2 + (v - h / 2) ** 2) / (2 * sigma_px**2))
        err = wrap(ftp_phase(1000.0 + 600.0 * np.cos(omega), (1 / 16, 0.0)).wrapped_phase
                   - omega)
        return float(np.sqrt(np.mean(err[h // 4: -h // 4, w // 4: -w // 4] ** 2)))

    assert dome_error(1280, 192, 60.0) <= 1.1 * dome_error(640, 96, 30.0)
