"""Tests of fringescan.processing.unwrap (thesis 3.4).

Every test builds a synthetic truth (absolute phase), wraps it with seeded noise
and compares. Tolerances are derived in the comments. Gaussian tail helper:
Q(z) = P(N(0, 1) > z) = erfc(z / sqrt(2)) / 2.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import erfc

from fringescan.processing.unwrap import (
    SpatialResult,
    TemporalResult,
    remove_plane,
    subtract_reference,
    temporal_error_term,
    threshold_gray_code,
    unwrap_floodfill,
    unwrap_gray_code,
    unwrap_quality_guided,
    unwrap_temporal,
    wrap,
)

TWO_PI = 2 * np.pi
EXTENT = 1920.0  # projector columns (1920 x 1080 DMD)


def Q(z: float) -> float:
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def projector_columns(h: int, w: int, lo: float, hi: float) -> np.ndarray:
    """Projector column u_p seen by each camera pixel: monotonic in the column with a
    smooth row-dependent warp (a tilted, curved surface), spanning [lo, hi]."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    s = u / (w - 1)
    s = s + 0.03 * np.sin(np.pi * s) * np.cos(2 * np.pi * v / h)  # stays monotonic in s
    return lo + (hi - lo) * s


def wrapped_stack(up: np.ndarray, periods, sigma: float, rng) -> list[np.ndarray]:
    return [wrap(TWO_PI * up / p + rng.normal(0.0, sigma, up.shape)) for p in periods]


def order_errors(res: TemporalResult, up: np.ndarray, finest: np.ndarray, p_fine: float):
    """Boolean map of wrong fringe orders: the true order of the noisy finest map is
    round((Phi_true - phi_finest) / 2 pi) (the noise is << pi)."""
    k_true = np.rint((TWO_PI * up / p_fine - finest) / TWO_PI).astype(np.int64)
    return res.fringe_order != k_true


# --------------------------------------------------------------------------- wrap


def test_wrap_interval_and_congruence():
    x = np.linspace(-50, 50, 10001)
    w = wrap(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    # congruent modulo 2 pi: (x - w) / 2 pi is an integer up to float rounding of |x| <= 50
    assert np.allclose((x - w) / TWO_PI, np.rint((x - w) / TWO_PI), atol=1e-12)
    assert wrap(-np.pi) == np.pi and wrap(np.pi) == np.pi
    assert np.isnan(wrap(np.array([np.nan]))[0])


# --------------------------------------------------------------------------- temporal

PERIODS_9 = [2048.0, 512.0, 256.0, 128.0, 64.0, 32.0, 16.0, 8.0, 4.0]


def test_temporal_nine_periods_well_exposed_no_order_errors():
    rng = np.random.default_rng(1)
    up = projector_columns(96, 640, 0.0, EXTENT - 1)  # the whole DMD, column 0 included
    # Phase noise of an N = 16 step capture with sigma/b = 0.02:
    # sigma_phi = sqrt(2/N) sigma/b = 0.00707 rad.
    sigma = math.sqrt(2 / 16) * 0.02
    maps = wrapped_stack(up, PERIODS_9, sigma, rng)
    res = unwrap_temporal(maps, PERIODS_9, extent_px=EXTENT, eps=3 * sigma)
    assert isinstance(res, TemporalResult)
    assert res.fringe_order.dtype == np.int32 and res.ambiguous.dtype == bool
    # Rounding at step i fails when |r e_{i-1} - e_i| > pi; its std is
    # sigma sqrt(r^2 + 1) <= 0.00707 * sqrt(17) = 0.029 rad for the worst ratio 4
    # (2048 -> 512), a z-score of pi / 0.029 = 108: P(error) = 2 Q(108) ~ 0. The
    # coarsest cut lies delta = pi (1 - 1920/2048) = 0.196 rad = 28 sigma outside the
    # used phase range, so column 0 is safe too.
    errors = order_errors(res, up, maps[-1], PERIODS_9[-1])
    assert errors.sum() == 0
    # Absolute phase = truth + noise of the finest map only; max over 61k pixels of
    # |N(0, sigma)| is < 6 sigma (P(>6 sigma) = 2e-9 per pixel).
    assert np.abs(res.unwrapped_phase - TWO_PI * up / 4.0).max() < 6 * sigma
    # Nothing near the decision boundary: P(|residual| > pi - eps) = 2 Q(107) ~ 0.
    assert not res.ambiguous.any()
    # The (n, H, W) stack form gives the same result.
    res2 = unwrap_temporal(np.stack(maps), PERIODS_9, extent_px=EXTENT)
    assert np.array_equal(res2.fringe_order, res.fringe_order)


def test_temporal_more_periods_and_exponential_beat_fewer_and_linear():
    # Thesis Fig. 3.13. All sequences run 2048 -> 4 px, noise sigma = 0.12 rad per map.
    # Step i fails with p_i = 2 Q(pi / (sigma sqrt(r_i^2 + 1))), r_i = P_{i-1}/P_i
    # (the scaled reference error r e_{i-1} plus e_i, independent Gaussians):
    #   exp3 (2048, 90.5, 4; r = 22.6): p = 0.248 per step, 43 % of pixels wrong;
    #   exp4 (2048, 256, 32, 4; r = 8): p = 1.17e-3 per step, 0.349 % wrong;
    #   exp6 (r = 3.48): p = 5e-13, ~0 wrong;
    #   lin4 (2048, 1366.7, 685.3, 4): the last ratio 171 gives 88 % wrong;
    #   lin6 (..., 412.8, 4; last ratio 103): 80 % wrong.
    # With 81 920 pixels these counts differ by many binomial standard deviations.
    rng = np.random.default_rng(2)
    sigma = 0.12
    # Columns 256..1664: the coarsest cut is >= 0.98 rad = 8 sigma away (no cut errors).
    up = projector_columns(128, 640, 256.0, 1664.0)
    counts = {}
    for name, periods in {
        "exp3": np.geomspace(2048, 4, 3),
        "exp4": np.geomspace(2048, 4, 4),
        "exp6": np.geomspace(2048, 4, 6),
        "lin4": np.linspace(2048, 4, 4),
        "lin6": np.linspace(2048, 4, 6),
    }.items():
        maps = wrapped_stack(up, periods, sigma, rng)
        res = unwrap_temporal(maps, periods, extent_px=EXTENT)
        counts[name] = int(order_errors(res, up, maps[-1], periods[-1]).sum())
    n = up.size
    assert counts["exp6"] < counts["exp4"] < counts["exp3"]  # more periods, fewer errors
    assert counts["exp4"] < counts["lin4"] and counts["exp6"] < counts["lin6"]
    # The exp4 count matches the model: expected n (1 - (1 - p)^3) = 286, binomial
    # std 17; 5 std either side.
    p = 2 * Q(math.pi / (sigma * math.sqrt(8.0**2 + 1)))
    expected = n * (1 - (1 - p) ** 3)
    assert abs(counts["exp4"] - expected) < 5 * math.sqrt(expected)


def test_temporal_error_term_recovers_three_sigma():
    rng = np.random.default_rng(3)
    h, w = 256, 256
    truth = np.linspace(0, 40 * np.pi, h * w).reshape(h, w)  # many wraps
    sigma = 0.05
    a = wrap(truth + rng.normal(0, sigma, truth.shape))
    b = wrap(truth + 0.3 + rng.normal(0, sigma, truth.shape))  # plus a drift of 0.3 rad
    eps = temporal_error_term(a, b)
    # The sample std of n = 65536 Gaussian values has relative standard error
    # 1/sqrt(2 (n - 1)) = 0.28 %; allow 5 of them (1.4 %). Wrapping is negligible
    # (the difference has std 0.07 rad << pi) and the drift is removed by the mean.
    rel_se = 1 / math.sqrt(2 * (h * w - 1))
    assert abs(eps - 3 * sigma) < 5 * rel_se * 3 * sigma
    # With a mask: half the pixels, sqrt(2) larger standard error.
    m = np.zeros((h, w), bool)
    m[:, : w // 2] = True
    b2 = b.copy()
    b2[:, w // 2 :] = 0.0  # garbage outside the mask must not count
    eps2 = temporal_error_term(a, b2, mask=m)
    assert abs(eps2 - 3 * sigma) < 5 * math.sqrt(2) * rel_se * 3 * sigma
    with pytest.raises(ValueError, match="shape"):
        temporal_error_term(a, b[:, :10])


def test_temporal_ambiguity_flag_catches_the_errors():
    # Ratio-2 sequence 4096 -> 4 px (11 maps; 4096 > 1920 leaves a cut margin of
    # pi (1 - 1920/4096) = 1.67 rad = 4.9 sigma: no coarse cut errors).
    periods = 4096.0 / 2.0 ** np.arange(11)
    sigma = 0.34
    eps = 3 * sigma  # what temporal_error_term returns; (2 + 1) eps = 3.06 < pi is allowed
    rng = np.random.default_rng(4)
    up = projector_columns(256, 1280, 0.0, EXTENT - 1)
    maps = wrapped_stack(up, periods, sigma, rng)
    res = unwrap_temporal(maps, periods, extent_px=EXTENT, eps=eps)
    err = order_errors(res, up, maps[-1], periods[-1])
    n_err = int(err.sum())
    # Residual std per step s = sigma sqrt(5) = 0.76 rad: p = 2 Q(pi/s) = 3.6e-5 per
    # step, 10 steps, 327 680 pixels -> 118 expected errors (std 11); require 50.
    assert n_err >= 50
    # An error at a step means |e| > pi; its residual 2 pi - |e| is flagged unless
    # |e| > pi + Delta with Delta = 5 s^2 / pi = 0.92 rad. For a Gaussian,
    # Q(x + y)/Q(x) <= exp(-x y - y^2/2), so P(unflagged | error) <=
    # exp(-(pi Delta + Delta^2/2)/s^2) = exp(-5.7) = 0.3 %: >= 99.7 % of the errors
    # are flagged (a later step adds no error: the ratio 2 is an integer).
    # Require 90 %.
    assert err[res.ambiguous].sum() >= 0.9 * n_err
    # Correct pixels are flagged where |residual| > pi - Delta = 2.22 rad at some step:
    # 1 - (1 - 2 Q(2.22/s))^10 = 3.5 %; require < 8 % (binomial std 0.03 %).
    assert res.ambiguous.mean() < 0.08
    # So errors are concentrated among the flagged pixels.
    rate_flagged = err[res.ambiguous].mean()
    rate_other = err[~res.ambiguous].mean()
    assert rate_flagged > 100 * rate_other


def test_temporal_rejects_bad_input():
    up = projector_columns(8, 32, 0.0, EXTENT - 1)
    maps = wrapped_stack(up, PERIODS_9[1:], 0.0, np.random.default_rng(0))
    # The thesis's 512 px period holds 3.75 fringes over 1920 px: cannot unwrap.
    with pytest.raises(ValueError, match="cannot unwrap"):
        unwrap_temporal(maps, PERIODS_9[1:], extent_px=EXTENT)
    with pytest.raises(ValueError, match="strictly decreasing"):
        unwrap_temporal(maps[:2], [256.0, 512.0])
    with pytest.raises(ValueError, match="periods"):
        unwrap_temporal(maps, PERIODS_9)  # 8 maps, 9 periods
    with pytest.raises(ValueError, match="shape"):
        unwrap_temporal([maps[0], maps[1][:, :10]], [512.0, 256.0])
    with pytest.raises(ValueError, match="shape"):
        unwrap_temporal(maps[0], [512.0])  # a single 2-D map is not a stack
    # eps too large for the ratio 4: (4 + 1) * 0.7 = 3.5 >= pi
    with pytest.raises(ValueError, match="eps"):
        unwrap_temporal(maps[:3], [512.0, 128.0, 64.0], eps=0.7)
    with pytest.raises(ValueError, match="mask"):
        unwrap_temporal(maps[:2], [512.0, 256.0], mask=np.ones((3, 3), bool))


def test_temporal_nan_and_mask_give_nan_and_ambiguous():
    rng = np.random.default_rng(5)
    up = projector_columns(32, 64, 0.0, EXTENT - 1)
    maps = wrapped_stack(up, PERIODS_9, 0.001, rng)
    maps[3][5, 7] = np.nan  # a middle map
    maps[0][6, 8] = np.nan  # the coarsest
    maps[-1][7, 9] = np.nan  # the finest
    mask = np.ones(up.shape, bool)
    mask[10, 11] = False
    res = unwrap_temporal(maps, PERIODS_9, extent_px=EXTENT, mask=mask)
    bad = np.zeros(up.shape, bool)
    bad[5, 7] = bad[6, 8] = bad[7, 9] = bad[10, 11] = True
    assert np.array_equal(np.isnan(res.unwrapped_phase), bad)
    assert res.ambiguous[bad].all()
    assert not res.ambiguous[~bad].any()  # noise 0.001 rad: residuals ~0
    assert (res.fringe_order[bad] == 0).all()
    good = ~bad
    assert np.allclose(res.unwrapped_phase[good], (TWO_PI * up / 4.0)[good], atol=0.01)


def test_temporal_single_coarse_map_and_cut_position():
    # One period >= extent: the wrapped phase is made absolute on [0, 2 pi E/P0).
    u = np.arange(1920.0)[None, :]
    phi = wrap(TWO_PI * u / 2048.0)
    res = unwrap_temporal([phi], [2048.0], extent_px=EXTENT)
    assert np.allclose(res.unwrapped_phase, TWO_PI * u / 2048.0, atol=1e-12)
    # Noise pushing column 0 below zero is kept near 0 (the cut is at -delta):
    res = unwrap_temporal([np.full((1, 1), -0.1)], [2048.0], extent_px=EXTENT)
    assert np.isclose(res.unwrapped_phase[0, 0], -0.1)


# --------------------------------------------------------------------------- spatial


def smooth_surface(h: int = 256, w: int = 320) -> np.ndarray:
    """Tilted plane + two Gaussian bumps: ~14 fringes across, max gradient ~0.3 rad/px."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    phi = TWO_PI * (u / 40.0 + v / 80.0)
    phi += 10.0 * np.exp(-((u - 100) ** 2 + (v - 90) ** 2) / (2 * 40.0**2))
    phi -= 8.0 * np.exp(-((u - 230) ** 2 + (v - 170) ** 2) / (2 * 35.0**2))
    return phi


def fraction_consistent(out: np.ndarray, truth: np.ndarray, sel: np.ndarray) -> float:
    """Fraction of sel whose 2 pi offset to the truth equals the most common one."""
    k = np.rint((out[sel] - truth[sel]) / TWO_PI)
    if k.size == 0:
        return 0.0
    _, counts = np.unique(k, return_counts=True)
    return counts.max() / k.size


SIGMA_SPATIAL = 0.2


def cut_flip_fraction(truth: np.ndarray, sigma: float) -> float:
    """Expected fraction of pixels whose noise carries them across the +-pi cut."""
    d = np.pi - np.abs(wrap(truth))
    return float(np.mean(0.5 * erfc(d / (sigma * math.sqrt(2)))))


def test_floodfill_smooth_noisy_surface():
    truth = smooth_surface()
    gy, gx = np.gradient(truth)
    assert max(np.abs(gx).max(), np.abs(gy).max()) < 0.32  # precondition of the bounds
    rng = np.random.default_rng(6)
    wrapped = wrap(truth + rng.normal(0, SIGMA_SPATIAL, truth.shape))
    res = unwrap_floodfill(wrapped, threshold=1.0, min_group_size=50,
                           refill_small_groups=False)  # the thesis's algorithm exactly
    assert isinstance(res, SpatialResult) and res.labels.dtype == np.int32
    assert np.array_equal(res.mask, np.isfinite(res.unwrapped_phase))
    assert np.array_equal(res.mask, res.labels >= 0)
    # Kept pixels: a group never straddles a 2 pi jump (a jump differs by ~2 pi - 0.3
    # >> t = 1) and borders are long, so the mean border difference is within
    # ~0.3 + noise/sqrt(len) of 0 or +-2 pi; wrong joins need > pi. Require 99.9 %.
    assert fraction_consistent(res.unwrapped_phase, truth, res.mask) >= 0.999
    # Null pixels are those carried across the cut by noise into a small island
    # (expected fraction <= mean Q(d/sigma), d the distance to the cut: ~2.5 % for
    # phase uniform on the circle) plus groups enclosed by noise elsewhere (a single
    # pixel needs its 4 edges broken: 7e-5 at t = 1, sigma = 0.2, gradient 0.3).
    null_bound = cut_flip_fraction(truth, SIGMA_SPATIAL) + 1e-3
    assert (~res.mask).mean() <= null_bound
    # With g = 1 nothing is discarded: a flipped pixel is its own group whose border
    # to its neighbours differs by ~2 pi -/+ (0.32 + 0.28 z) and attaches with the
    # right N unless the mean border difference errs by pi (z > 10). So >= 99.9 % of
    # ALL pixels equal the truth up to one global 2 pi k.
    res1 = unwrap_floodfill(wrapped, threshold=1.0, min_group_size=1)
    assert res1.mask.all()
    assert fraction_consistent(res1.unwrapped_phase, truth, res1.mask) >= 0.999
    # The default refills the discarded groups from their unwrapped neighbours: a
    # flipped pixel gets the 2 pi multiple nearest its neighbours' mean, wrong only if
    # its noise plus the neighbours' exceeds pi (z > 8). So >= 99.9 % of ALL valid
    # pixels equal the truth up to one global 2 pi k, as the issue asks.
    resd = unwrap_floodfill(wrapped, threshold=1.0, min_group_size=50)
    everything = np.ones(truth.shape, bool)
    assert fraction_consistent(resd.unwrapped_phase, truth, everything) >= 0.999
    assert np.array_equal(resd.mask, resd.labels >= 0)


def test_floodfill_islands_and_hole():
    truth = smooth_surface()
    h, w = truth.shape
    rng = np.random.default_rng(7)
    wrapped = wrap(truth + rng.normal(0, SIGMA_SPATIAL, truth.shape))
    v, u = np.mgrid[0:h, 0:w]
    mask = np.ones((h, w), bool)
    mask[(v - 128) ** 2 + (u - 160) ** 2 < 45**2] = False  # a hole in the middle
    mask[:, 260:] = False  # a masked band holding isolated islands
    islands = np.zeros((h, w), bool)
    for r0 in (20, 80, 140):
        islands[r0 : r0 + 3, 280:283] = True  # 9 px < g = 50: must come back null
    big = np.zeros((h, w), bool)
    big[200:230, 275:305] = True  # 900 px: unwrapped on its own
    mask |= islands | big
    res = unwrap_floodfill(wrapped, mask)
    assert np.isnan(res.unwrapped_phase[islands]).all()
    assert (res.labels[islands] == -1).all()
    assert not res.mask[~mask].any()
    main = res.mask & ~big
    assert fraction_consistent(res.unwrapped_phase, truth, main) >= 0.999
    # The big island is its own component: consistent internally (own 2 pi offset).
    assert res.mask[big].mean() > 0.9
    assert fraction_consistent(res.unwrapped_phase, truth, res.mask & big) >= 0.999
    # The seed's group has N = 0: its pixels are the wrapped values themselves.
    seed = (10, 10)
    res_s = unwrap_floodfill(wrapped, mask, seed=seed)
    g = res_s.labels == res_s.labels[seed]
    assert np.array_equal(res_s.unwrapped_phase[g], wrapped[g])
    with pytest.raises(ValueError, match="null"):
        unwrap_floodfill(wrapped, mask, seed=(128, 160))  # in the hole


def test_floodfill_connectivity8_and_validation():
    truth = smooth_surface(128, 160)
    rng = np.random.default_rng(8)
    wrapped = wrap(truth + rng.normal(0, SIGMA_SPATIAL, truth.shape))
    res = unwrap_floodfill(wrapped, connectivity=8)
    assert fraction_consistent(res.unwrapped_phase, truth, res.mask) >= 0.999
    # 8-neighbours can only join more pixels: the null bound of the 4-connected case holds.
    assert (~res.mask).mean() <= cut_flip_fraction(truth, SIGMA_SPATIAL) + 1e-3
    for kw in ({"threshold": 0.0}, {"min_group_size": 0}, {"connectivity": 6}):
        with pytest.raises(ValueError):
            unwrap_floodfill(wrapped, **kw)
    with pytest.raises(ValueError, match="2-D"):
        unwrap_floodfill(wrapped[None])


def test_quality_guided_smooth_surface_with_hole_and_islands():
    truth = smooth_surface()
    h, w = truth.shape
    rng = np.random.default_rng(9)
    wrapped = wrap(truth + rng.normal(0, SIGMA_SPATIAL, truth.shape))
    # No mask: every pixel. Herraez's reliability order integrates along the most
    # reliable edges; the wrapped neighbour difference is right while |true diff +
    # noise diff| < pi: 0.32 + 0.28 z < pi needs z > 10, so along the tree no edge fails.
    out = unwrap_quality_guided(wrapped)
    assert np.isfinite(out).all()
    assert fraction_consistent(out, truth, np.ones_like(out, bool)) >= 0.999
    v, u = np.mgrid[0:h, 0:w]
    mask = np.ones((h, w), bool)
    mask[(v - 128) ** 2 + (u - 160) ** 2 < 45**2] = False
    mask[:, 260:] = False
    island = np.zeros((h, w), bool)
    island[200:230, 275:305] = True
    mask |= island
    out = unwrap_quality_guided(wrapped, mask)
    assert np.array_equal(np.isfinite(out), mask)
    assert fraction_consistent(out, truth, mask & ~island) >= 0.999
    assert fraction_consistent(out, truth, island) >= 0.999  # its own offset
    # A user quality map (the modulation, here uniform) works too.
    out_q = unwrap_quality_guided(wrapped, quality=np.ones((h, w)))
    assert fraction_consistent(out_q, truth, np.ones_like(out, bool)) >= 0.999
    with pytest.raises(ValueError, match="quality"):
        unwrap_quality_guided(wrapped, quality=np.ones((3, 3)))


# --------------------------------------------------------------------------- Gray code

P_GRAY = 16.0
N_BITS = 7  # 2**7 = 128 >= 1920 / 16 = 120 periods


def gray_bits(index: np.ndarray, n_bits: int) -> np.ndarray:
    """Binary-reflected Gray code of an integer index, (n_bits, ...) bool, MSB first."""
    g = index ^ (index >> 1)
    return np.stack([(g >> (n_bits - 1 - i)) & 1 for i in range(n_bits)]).astype(bool)


def gray_scene(shift_px: float, sigma: float, rng):
    """Camera sees projector columns u; the code is read as if at u - shift_px."""
    u = np.linspace(0.0, EXTENT - 1e-6, 24_001)[None, :]  # ~12.5 samples per px
    wrapped = wrap(TWO_PI * u / P_GRAY + rng.normal(0, sigma, u.shape))
    uc = np.clip(u - shift_px, 0, None)
    k = np.floor(uc / P_GRAY).astype(np.int64)
    j = np.floor(2 * uc / P_GRAY).astype(np.int64)
    comp = gray_bits(j, N_BITS + 1)[-1]  # LSB of the (n+1)-bit code of j
    return u, wrapped, gray_bits(k, N_BITS), comp


def test_gray_code_exact_without_noise():
    u, wrapped, bits, comp = gray_scene(0.0, 0.0, np.random.default_rng(0))
    truth = TWO_PI * u / P_GRAY
    assert np.allclose(unwrap_gray_code(wrapped, bits), truth, atol=1e-9)
    assert np.allclose(unwrap_gray_code(wrapped, bits, complementary_bits=comp), truth, atol=1e-9)


def test_gray_code_complementary_fixes_period_edges():
    sigma = 0.05
    rng = np.random.default_rng(10)
    truth = None
    for shift in (+1.0, -1.0, 0.0):  # code edges misread by one projector pixel, or not
        u, wrapped, bits, comp = gray_scene(shift, sigma, rng)
        truth = TWO_PI * u / P_GRAY
        plain = unwrap_gray_code(wrapped, bits, period_px=P_GRAY)
        k_err = np.rint((plain - truth) / TWO_PI)
        dist = np.abs(u - P_GRAY * np.rint(u / P_GRAY))  # px to the nearest period edge
        if shift:
            # Without the extra bit every pixel within 1 px of a code edge (on the
            # shifted side) gets the neighbouring order: ~1/16 of the pixels.
            assert (k_err != 0).mean() > 0.5 / P_GRAY
        else:
            # Aligned code: noise alone carries the phase across 0 on either side of
            # an edge: per period 2 * integral Q(d / sigma) dd = 2 sigma / sqrt(2 pi)
            # of 2 pi, i.e. 0.63 % of the pixels (~152 of 24 001; P(none) = e^-152).
            assert (k_err != 0).sum() > 0
        # ... and only there (1 px + 6 sigma of phase noise = 1 + 0.3 * 16/(2 pi) px).
        assert dist[k_err != 0].max() < abs(shift) + 6 * sigma * P_GRAY / TWO_PI
        # The complementary rule decides a quarter period (4 px >> 1 px + noise) away
        # from every code edge it uses: no error anywhere.
        fixed = unwrap_gray_code(wrapped, bits, complementary_bits=comp)
        assert np.abs(fixed - truth).max() < 6 * sigma  # noise only, P(>6 sigma) = 2e-9
        # The same from the decoded period index k1.
        k1 = np.zeros(u.shape, np.int64)
        for b in bits:
            k1 = (k1 << 1) | (b ^ (k1 & 1))
        fixed_k = unwrap_gray_code(wrapped, k1, complementary_bits=comp)
        assert np.array_equal(fixed_k, fixed)
    assert truth is not None


def test_gray_code_matches_pattern_generator():
    patterns = pytest.importorskip("fringescan.processing.patterns")
    stack = patterns.gray_code_patterns(
        N_BITS, size=(int(EXTENT), 1), axis="x", period_px=P_GRAY, complementary=True
    )
    bits = threshold_gray_code(stack, threshold=0.5)
    u = np.arange(EXTENT)[None, :]
    wrapped = wrap(TWO_PI * u / P_GRAY)
    out = unwrap_gray_code(wrapped, bits[:N_BITS], complementary_bits=bits[N_BITS])
    assert np.allclose(out, TWO_PI * u / P_GRAY, atol=1e-9)
    out = unwrap_gray_code(wrapped, bits[:N_BITS])
    assert np.allclose(out, TWO_PI * u / P_GRAY, atol=1e-9)


def test_threshold_gray_code_modes_and_errors():
    rng = np.random.default_rng(11)
    truth = rng.random((3, 4, 5)) > 0.5
    white = np.full((4, 5), 0.9)
    black = np.full((4, 5), 0.1)
    images = np.where(truth, 0.8, 0.2) + rng.normal(0, 0.05, truth.shape)  # 6 sigma margin
    assert np.array_equal(threshold_gray_code(images, white=white, black=black), truth)
    assert np.array_equal(threshold_gray_code(images, inverse_images=1.0 - images), truth)
    assert np.array_equal(threshold_gray_code(images, threshold=np.full((4, 5), 0.5)), truth)
    assert np.array_equal(threshold_gray_code(images, threshold=0.5), truth)
    with pytest.raises(ValueError, match="white and black"):
        threshold_gray_code(images, white=white)
    with pytest.raises(ValueError, match="give"):
        threshold_gray_code(images)
    with pytest.raises(ValueError, match="shape"):
        threshold_gray_code(images, inverse_images=images[:2])
    with pytest.raises(ValueError, match="shape"):
        unwrap_gray_code(np.zeros((4, 5)), truth[:, :3])
    with pytest.raises(ValueError, match="boolean"):
        unwrap_gray_code(np.zeros((4, 5)), truth.astype(np.float64))


# --------------------------------------------------------------------------- carrier


def test_remove_plane_exact_and_reference():
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    plane = 3.0 + 0.7 * u - 0.2 * v  # a carrier spanning ~100 rad
    phase = plane.copy()
    phase[5, 5] = np.nan
    mask = np.ones((h, w), bool)
    mask[50:60, :] = False
    phase[50:60, :] += 100.0  # outliers outside the mask do not bias the fit
    res, coef = remove_plane(phase, mask)
    # Exact data: the residual is float rounding of values ~100 (1e-14 each), far
    # below 1e-9.
    assert np.allclose(coef, [3.0, 0.7, -0.2], atol=1e-9)
    assert np.nanmax(np.abs(res[mask])) < 1e-9
    assert np.isnan(res[5, 5])
    assert np.allclose(res[50:60, :], 100.0, atol=1e-9)
    with pytest.raises(ValueError, match="3 valid"):
        remove_plane(np.full((4, 4), np.nan))
    ref = subtract_reference(phase, plane)
    assert np.isnan(ref[5, 5]) and np.allclose(ref[mask & np.isfinite(ref)], 0.0)
    with pytest.raises(ValueError, match="shape"):
        subtract_reference(phase, plane[:10])
