"""Measurement analysis: frame quality, profiles, form fits and uncertainty.

Quality checks of raw frames (histogram, saturation; thesis 4.x, Table 4.2),
cross-section profiles and their noise spectrum (Fig. 4.9), the radius of
curvature of a profile (Eq. 6.1), least-squares form fits (plane, sphere,
cylinder) and first-order uncertainty propagation (6.2, Appendix E).
Lengths in millimetres, angles in radians.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np

__all__ = [
    "CylinderFit",
    "PlaneFit",
    "SphereFit",
    "UncertaintyBudget",
    "appendix_e_budget",
    "fit_cylinder",
    "fit_plane",
    "fit_sphere",
    "histogram",
    "line_profile",
    "noise_spectrum",
    "radius_of_curvature",
    "saturated_fraction",
    "uncertainty_budget",
]


# --- frame quality ---------------------------------------------------------------------------

def _code_range(frame: np.ndarray, bit_depth: int | None) -> tuple[float, float, bool]:
    """``(low, high, integer_codes)`` of the frame's value range."""
    if frame.dtype == bool or not (np.issubdtype(frame.dtype, np.integer)
                                   or np.issubdtype(frame.dtype, np.floating)):
        raise ValueError(f"frame must hold integer codes or floats, got dtype {frame.dtype}")
    if bit_depth is None:
        if np.issubdtype(frame.dtype, np.floating):
            return 0.0, 1.0, False
        if np.issubdtype(frame.dtype, np.signedinteger):
            raise ValueError(f"cannot infer the bit depth of signed dtype {frame.dtype}; "
                             "pass bit_depth")
        bit_depth = np.iinfo(frame.dtype).bits
    if int(bit_depth) != bit_depth or not 1 <= bit_depth <= 32:
        raise ValueError(f"bit_depth must be an integer in 1..32, got {bit_depth!r}")
    return 0.0, float(2 ** int(bit_depth) - 1), True


def histogram(frame: np.ndarray, *, bit_depth: int | None = None,
              bins: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of a raw frame over the full range of its bit depth.

    Parameters
    ----------
    frame : array_like
        Image of any shape: unsigned integer codes, or floats (NaN ignored).
    bit_depth : int, optional
        Sensor bit depth (e.g. 14 for a 14-bit camera stored in ``uint16``).
        Default: the dtype's width for unsigned integers; floats without
        ``bit_depth`` are taken as normalised intensities in [0, 1].
    bins : int
        Number of bins. For codes the edges are ``-0.5 .. 2**bit_depth - 0.5``
        so each bin holds whole codes when ``bins`` divides ``2**bit_depth``.

    Returns
    -------
    counts : (bins,) int64 array
    edges : (bins + 1,) float64 array

    Raises
    ------
    ValueError
        On a bad dtype, ``bins < 1``, or values outside the range.

    Notes
    -----
    The capture check of thesis 4.x (Table 4.2): use the full dynamic range
    without saturation.

    Examples
    --------
    >>> counts, edges = histogram(np.array([0, 0, 255], dtype=np.uint8))
    >>> int(counts[0]), int(counts[-1]), edges[[0, -1]].tolist()
    (2, 1, [-0.5, 255.5])
    """
    f = np.asarray(frame)
    low, high, codes = _code_range(f, bit_depth)
    if int(bins) != bins or bins < 1:
        raise ValueError(f"bins must be a positive integer, got {bins!r}")
    v = f[np.isfinite(f)] if np.issubdtype(f.dtype, np.floating) else f.ravel()
    if v.size and (v.min() < low or v.max() > high):
        raise ValueError(f"frame values span [{v.min()}, {v.max()}], outside the range "
                         f"[{low:g}, {high:g}] of the bit depth")
    edges = (np.linspace(low - 0.5, high + 0.5, int(bins) + 1) if codes
             else np.linspace(low, high, int(bins) + 1))
    counts, _ = np.histogram(v.astype(np.float64), bins=edges)
    return counts.astype(np.int64), edges


def saturated_fraction(frame: np.ndarray, *, bit_depth: int | None = None,
                       level: float | None = None) -> float:
    """Fraction of pixels at the maximum code value (or at/above ``level``).

    Parameters
    ----------
    frame : array_like
        Image of unsigned integer codes or floats (NaN ignored).
    bit_depth : int, optional
        As in :func:`histogram`.
    level : float, optional
        Threshold; default the maximum code ``2**bit_depth - 1`` (1.0 for
        normalised floats).

    Returns
    -------
    float
        Fraction in [0, 1] of the finite pixels with value ``>= level``.

    Raises
    ------
    ValueError
        On a bad dtype or a frame without finite pixels.

    Notes
    -----
    Saturated pixels clip the fringe and bias the phase (thesis 4.x).

    Examples
    --------
    >>> saturated_fraction(np.array([10, 4095, 4095, 0], dtype=np.uint16), bit_depth=12)
    0.5
    """
    f = np.asarray(frame)
    _, high, _ = _code_range(f, bit_depth)
    v = f[np.isfinite(f)] if np.issubdtype(f.dtype, np.floating) else f.ravel()
    if v.size == 0:
        raise ValueError("frame has no finite pixels")
    thr = high if level is None else float(level)
    return float(np.count_nonzero(v >= thr)) / v.size


# --- profiles --------------------------------------------------------------------------------

def line_profile(image: np.ndarray, start: tuple[float, float], end: tuple[float, float], *,
                 n_samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples along a segment of an image.

    Parameters
    ----------
    image : (H, W) array
        Image or height map; NaN marks invalid pixels.
    start, end : (u, v)
        Segment end points in pixels (column, row), inside the image
        ``[0, W-1] x [0, H-1]``.
    n_samples : int, optional
        Number of samples (>= 2); default ``ceil(length) + 1`` (about one per
        pixel).

    Returns
    -------
    distance_px : (n,) array
        Distance of each sample from ``start`` in pixels.
    values : (n,) array
        Bilinear interpolation; NaN where a pixel with non-zero weight is NaN.

    Raises
    ------
    ValueError
        If ``image`` is not 2D, an end point is outside or ``n_samples < 2``.

    Notes
    -----
    The cross-sections of thesis Fig. 4.8 and 6.4.

    Examples
    --------
    >>> img = np.tile(np.arange(5.0), (3, 1))           # value = column
    >>> d, val = line_profile(img, (0, 1), (4, 1), n_samples=3)
    >>> d.tolist(), val.tolist()
    ([0.0, 2.0, 4.0], [0.0, 2.0, 4.0])
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be 2D (H, W), got shape {img.shape}")
    H, W = img.shape
    p0 = np.asarray(start, dtype=np.float64).reshape(2)
    p1 = np.asarray(end, dtype=np.float64).reshape(2)
    for name, p in (("start", p0), ("end", p1)):
        if not (np.all(np.isfinite(p)) and 0 <= p[0] <= W - 1 and 0 <= p[1] <= H - 1):
            raise ValueError(f"{name} {tuple(p.tolist())} lies outside the image "
                             f"[0, {W - 1}] x [0, {H - 1}] (u, v)")
    length = float(np.hypot(*(p1 - p0)))
    if n_samples is None:
        n = max(int(np.ceil(length)) + 1, 2)
    else:
        n = int(n_samples)
        if n != n_samples or n < 2:
            raise ValueError(f"n_samples must be an integer >= 2, got {n_samples!r}")
    frac = np.linspace(0.0, 1.0, n)
    u = p0[0] + frac * (p1[0] - p0[0])
    v = p0[1] + frac * (p1[1] - p0[1])
    u0 = np.clip(np.floor(u).astype(int), 0, max(W - 2, 0))
    v0 = np.clip(np.floor(v).astype(int), 0, max(H - 2, 0))
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    fu, fv = u - u0, v - v0
    total = np.zeros(n)
    bad = np.zeros(n, dtype=bool)
    for uu, vv, w in ((u0, v0, (1 - fu) * (1 - fv)), (u1, v0, fu * (1 - fv)),
                      (u0, v1, (1 - fu) * fv), (u1, v1, fu * fv)):
        val = img[vv, uu]
        used = w > 0
        bad |= used & ~np.isfinite(val)
        total += np.where(used, w * np.where(np.isfinite(val), val, 0.0), 0.0)
    total[bad] = np.nan
    return frac * length, total


def noise_spectrum(profile: np.ndarray, *, spacing: float = 1.0,
                   detrend: str | None = "linear") -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum of a detrended 1D profile.

    Parameters
    ----------
    profile : (n,) array
        Samples at equal spacing, e.g. from :func:`line_profile`; NaN allowed.
    spacing : float
        Sample spacing (pixels or mm); frequencies are in cycles per unit.
    detrend : {"linear", "constant", None}
        Remove the least-squares line, the mean, or nothing before the FFT.

    Returns
    -------
    freq : (n // 2 + 1,) array
        Frequencies ``k / (n spacing)``.
    amplitude : (n // 2 + 1,) array
        Amplitude per frequency: a sine ``A sin(2 pi f x)`` with an integer
        number of cycles over the profile gives exactly ``A`` at ``f``;
        the DC (and, for even n, Nyquist) term is ``|X_k| / n``.

    Raises
    ------
    ValueError
        If ``profile`` is not 1D, has fewer than 4 finite samples, or an
        option is unknown.

    Notes
    -----
    The 1D FFT of a cross-section used as a noise measure (thesis Fig. 4.9).
    NaN handling: leading and trailing NaN samples are dropped (n shrinks);
    interior NaN samples are filled by linear interpolation so the spacing
    stays uniform. A linear detrend also removes the linear component of the
    signal itself: a sine of k cycles loses a fraction of order
    ``6 / (pi^2 k^2)`` of its amplitude (use ``"constant"`` for exact sines).

    Examples
    --------
    >>> x = np.arange(64)
    >>> f, a = noise_spectrum(0.3 * np.sin(2 * np.pi * 4 * x / 64), detrend="constant")
    >>> float(f[4]), round(float(a[4]), 12)
    (0.0625, 0.3)
    """
    y = np.asarray(profile, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"profile must be 1D, got shape {y.shape}")
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"spacing must be finite and positive, got {spacing!r}")
    if detrend not in ("linear", "constant", None):
        raise ValueError(f"detrend must be 'linear', 'constant' or None, got {detrend!r}")
    ok = np.isfinite(y)
    if ok.sum() < 4:
        raise ValueError(f"profile needs at least 4 finite samples, got {int(ok.sum())}")
    first, last = np.flatnonzero(ok)[[0, -1]]
    y, ok = y[first:last + 1].copy(), ok[first:last + 1]
    if not ok.all():
        i = np.arange(y.size)
        y[~ok] = np.interp(i[~ok], i[ok], y[ok])
    n = y.size
    if detrend == "linear":
        x = np.arange(n, dtype=np.float64)
        y = y - np.polyval(np.polyfit(x, y, 1), x)
    elif detrend == "constant":
        y = y - y.mean()
    spec = np.abs(np.fft.rfft(y)) / n
    spec[1:] *= 2.0
    if n % 2 == 0:
        spec[-1] /= 2.0  # the Nyquist bin has no mirror image
    return np.fft.rfftfreq(n, d=spacing), spec


def _extremum(d1: np.polynomial.Polynomial, lo: float, hi: float) -> float | None:
    """Root of ``d1`` in ``[lo, hi]`` nearest the middle, by bracketing on a dense grid.

    (Companion-matrix roots are unreliable when the top coefficients are ~0, as for
    odd terms fitted to symmetric data.)
    """
    from scipy.optimize import brentq

    xs = np.linspace(lo, hi, 4097)
    g = d1(xs)
    cand = list(xs[g == 0])
    for i in np.flatnonzero(np.sign(g[:-1]) * np.sign(g[1:]) < 0):
        cand.append(brentq(d1, xs[i], xs[i + 1], xtol=1e-14 * max(1.0, hi - lo)))
    if not cand:
        return None
    cand = np.asarray(cand)
    return float(cand[np.argmin(np.abs(cand - 0.5 * (lo + hi)))])


def radius_of_curvature(x: np.ndarray, z: np.ndarray, *, degree: int = 2,
                        at: float | None = None, average_over: float | None = None) -> float:
    """Radius of curvature of a profile from a polynomial fit.

    Parameters
    ----------
    x, z : (n,) arrays
        Profile abscissa and height (same unit, e.g. mm); NaN pairs are ignored.
    degree : int
        Degree of the polynomial ``z = f(x)`` (>= 2).
    at : float, optional
        Where to evaluate; default the extremum of the fit (a root of ``f'``
        inside the data, the one nearest the middle), else the mean of ``x``.
    average_over : float, optional
        If given, return the mean of ``r(x)`` over ``at +- average_over``
        instead of its value at one point. For a circular section ``r`` is the
        same everywhere, and averaging it over the middle of the chord (where
        the fit is best) cuts the noise that a single-point ``f''`` picks up.

    Returns
    -------
    float
        ``r = |1 + f'^2|^(3/2) / |f''|`` (``inf`` where ``f'' = 0``).

    Raises
    ------
    ValueError
        On shape mismatch, ``degree < 2`` or fewer than ``degree + 1`` samples.

    Notes
    -----
    Thesis Eq. 6.1. The degree matters: a parabola fitted to a circle arc of
    radius R over ``|x| <= a`` returns ``R / (1 + 3/14 e + 5/56 e^2 + ...)``
    with ``e = (a / R)^2`` (projection of the arc's ``x^4``, ``x^6`` terms onto
    ``x^2``); over +-60 mm of a 127 mm radius that is 5.0 % low. Higher even
    degrees shrink the bias geometrically: +0.35 % (degree 4), -0.024 % (6),
    +0.0016 % (8) on the same noiseless arc, at the price of noise
    amplification; a shorter chord helps as ``e`` does.

    Examples
    --------
    >>> x = np.linspace(-10, 10, 21)
    >>> round(radius_of_curvature(x, x**2 / (2 * 50.0)), 9)      # parabola, r = 50 at apex
    50.0
    """
    xa = np.asarray(x, dtype=np.float64)
    za = np.asarray(z, dtype=np.float64)
    if xa.ndim != 1 or xa.shape != za.shape:
        raise ValueError(f"x and z must be 1D of equal length, got {xa.shape} and {za.shape}")
    if int(degree) != degree or degree < 2:
        raise ValueError(f"degree must be an integer >= 2, got {degree!r}")
    ok = np.isfinite(xa) & np.isfinite(za)
    xa, za = xa[ok], za[ok]
    if xa.size < degree + 1:
        raise ValueError(f"a degree-{degree} fit needs at least {degree + 1} finite samples, "
                         f"got {xa.size}")
    poly = np.polynomial.Polynomial.fit(xa, za, int(degree))
    d1, d2 = poly.deriv(1), poly.deriv(2)
    if at is None:
        at = _extremum(d1, float(xa.min()), float(xa.max()))
        if at is None:
            at = float(xa.mean())
    if average_over is not None:
        if not average_over > 0:
            raise ValueError(f"average_over must be > 0, got {average_over!r}")
        xs = np.linspace(at - average_over, at + average_over, 201)
        fpp_s = np.abs(d2(xs))
        if np.any(fpp_s == 0):
            return float("inf")
        return float(np.mean((1.0 + d1(xs) ** 2) ** 1.5 / fpp_s))
    fp, fpp = float(d1(at)), float(d2(at))
    if fpp == 0:
        return float("inf")
    return float(abs(1.0 + fp * fp) ** 1.5 / abs(fpp))


# --- form fits -------------------------------------------------------------------------------

def _valid_points(points: np.ndarray, minimum: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(valid (N,3), mask in the input layout)`` for (N,3) or (H,W,3) input."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim not in (2, 3) or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3) or (H, W, 3), got {p.shape}")
    ok = np.all(np.isfinite(p), axis=-1)
    n = int(ok.sum())
    if n == 0:
        raise ValueError("points contain no finite point (all NaN)")
    if n < minimum:
        raise ValueError(f"{what} needs at least {minimum} finite points, got {n}")
    return p[ok], ok


def _scatter(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
    out = np.full(ok.shape, np.nan)
    out[ok] = values
    return out


class PlaneFit(NamedTuple):
    """Plane ``normal . X = offset`` fitted by total least squares.

    Attributes
    ----------
    normal : (3,) unit normal, oriented towards the camera centre (origin).
    offset : float, ``normal . X`` on the plane (mm).
    residuals : signed distances (mm), input layout ((N,) or (H, W)), NaN where invalid.
    rms : float, root mean square of the residuals (mm).
    flatness : float, ``max - min`` of the residuals (form deviation, mm).
    """

    normal: np.ndarray
    offset: float
    residuals: np.ndarray
    rms: float
    flatness: float


def fit_plane(points: np.ndarray) -> PlaneFit:
    """Total-least-squares plane through a point set.

    Parameters
    ----------
    points : (N, 3) or (H, W, 3) array
        Points in mm; rows with NaN are ignored.

    Returns
    -------
    PlaneFit

    Raises
    ------
    ValueError
        On a bad shape, fewer than 3 finite points, or collinear points.

    Notes
    -----
    The normal is the right singular vector of the centred points with the
    smallest singular value (orthogonal regression). Flatness in the sense of
    form deviation: peak-to-valley of the signed distances.

    Examples
    --------
    >>> pts = np.array([[0, 0, 10.0], [1, 0, 10.0], [0, 1, 10.0], [1, 1, 10.2]])
    >>> fit = fit_plane(pts)
    >>> fit.normal.round(3).tolist(), round(fit.flatness, 4)
    ([0.1, 0.1, -0.99], 0.1)
    """
    p, ok = _valid_points(points, 3, "a plane fit")
    c = p.mean(axis=0)
    _, sv, vt = np.linalg.svd(p - c, full_matrices=False)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        raise ValueError("points are collinear (or coincident): the plane is undefined")
    n = vt[-1]
    if n @ c > 0:  # face the camera at the origin
        n = -n
    offset = float(n @ c)
    res = p @ n - offset
    return PlaneFit(normal=n, offset=offset, residuals=_scatter(res, ok),
                    rms=float(np.sqrt(np.mean(res**2))), flatness=float(res.max() - res.min()))


class SphereFit(NamedTuple):
    """Sphere fit: ``center`` (3,) mm, ``radius`` mm, ``residuals`` (distance to the
    centre minus radius, input layout, NaN where invalid), ``rms`` mm."""

    center: np.ndarray
    radius: float
    residuals: np.ndarray
    rms: float


def fit_sphere(points: np.ndarray, *, max_iterations: int = 100) -> SphereFit:
    """Geometric least-squares sphere.

    Parameters
    ----------
    points : (N, 3) or (H, W, 3) array
        Points in mm; rows with NaN are ignored.
    max_iterations : int
        Cap on the Gauss-Newton iterations.

    Returns
    -------
    SphereFit

    Raises
    ------
    ValueError
        On a bad shape, fewer than 4 finite points, or coplanar points.

    Notes
    -----
    The algebraic fit ``|X|^2 = 2 c . X + (r^2 - |c|^2)`` (linear least
    squares) seeds a Gauss-Newton minimisation of the geometric residuals
    ``|X - c| - r``, which converges quadratically for small residuals.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> d = rng.normal(size=(50, 3)); d /= np.linalg.norm(d, axis=1, keepdims=True)
    >>> fit = fit_sphere([1.0, 2.0, 3.0] + 25.0 * d)
    >>> fit.center.round(9).tolist(), round(fit.radius, 9)
    ([1.0, 2.0, 3.0], 25.0)
    """
    p, ok = _valid_points(points, 4, "a sphere fit")
    m = p.mean(axis=0)
    q = p - m
    A = np.column_stack([2.0 * q, np.ones(len(q))])
    b = np.einsum("ij,ij->i", q, q)
    sol, _, rank, sv = np.linalg.lstsq(A, b, rcond=None)
    if rank < 4 or sv[-1] <= 1e-10 * sv[0]:
        raise ValueError("points are coplanar (or degenerate): the sphere is undefined")
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 0.0)))
    for _ in range(int(max_iterations)):
        w = q - c
        dist = np.linalg.norm(w, axis=1)
        res = dist - r
        J = np.column_stack([-w / dist[:, None], -np.ones(len(q))])
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        c = c + step[:3]
        r += float(step[3])
        if np.max(np.abs(step)) <= 1e-13 * (1.0 + abs(r)):
            break
    res = np.linalg.norm(q - c, axis=1) - r
    return SphereFit(center=c + m, radius=abs(r), residuals=_scatter(res, ok),
                     rms=float(np.sqrt(np.mean(res**2))))


class CylinderFit(NamedTuple):
    """Cylinder fit: axis ``point`` (3,) (the axis point nearest the data centroid),
    unit ``direction`` (3,) (largest component positive), ``radius`` mm,
    ``residuals`` (distance to the axis minus radius, input layout), ``rms`` mm."""

    point: np.ndarray
    direction: np.ndarray
    radius: float
    residuals: np.ndarray
    rms: float


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[np.argmin(np.abs(a))]
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def fit_cylinder(points: np.ndarray, *, axis_guess: np.ndarray | None = None) -> CylinderFit:
    """Geometric least-squares circular cylinder.

    Parameters
    ----------
    points : (N, 3) or (H, W, 3) array
        Points in mm; rows with NaN are ignored.
    axis_guess : (3,) array, optional
        Approximate axis direction. Default: try each principal axis of the
        points (PCA) and keep the best fit.

    Returns
    -------
    CylinderFit

    Raises
    ------
    ValueError
        On a bad shape, fewer than 6 finite points, a zero ``axis_guess`` or
        when no seed converges.

    Notes
    -----
    For a seed axis ``a`` the points are projected onto the plane normal to
    ``a`` and an algebraic circle fit gives the axis point and radius; then
    ``scipy.optimize.least_squares`` (Levenberg-Marquardt) minimises the
    distances to the axis minus the radius over 5 parameters (two tilts of the
    axis, two shifts across it, the radius). Needed for the 254 mm calibrated
    cylinder of thesis 6.1.

    Examples
    --------
    >>> th, h = np.meshgrid(np.linspace(0, 2, 20), np.linspace(-50, 50, 10))
    >>> pts = np.stack([127 * np.cos(th), h, 127 * np.sin(th)], -1).reshape(-1, 3)
    >>> fit = fit_cylinder(pts)
    >>> round(fit.radius, 6), np.abs(fit.direction).round(6).tolist()
    (127.0, [0.0, 1.0, 0.0])
    """
    from scipy.optimize import least_squares

    p, ok = _valid_points(points, 6, "a cylinder fit")
    m = p.mean(axis=0)
    q = p - m
    if axis_guess is not None:
        g = np.asarray(axis_guess, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(g)) or np.linalg.norm(g) == 0:
            raise ValueError(f"axis_guess must be a finite non-zero 3-vector, got {g.tolist()}")
        seeds = [g / np.linalg.norm(g)]
    else:
        seeds = list(np.linalg.svd(q, full_matrices=False)[2])

    best = None
    for a in seeds:
        e1, e2 = _perp_basis(a)
        uv = np.column_stack([q @ e1, q @ e2])
        A = np.column_stack([2.0 * uv, np.ones(len(uv))])
        sol = np.linalg.lstsq(A, np.einsum("ij,ij->i", uv, uv), rcond=None)[0]
        r0 = sol[2] + sol[:2] @ sol[:2]
        if not np.isfinite(r0) or r0 <= 0:
            continue
        p0 = sol[0] * e1 + sol[1] * e2

        def residuals(x, a=a, e1=e1, e2=e2, p0=p0):
            d = a + x[0] * e1 + x[1] * e2
            d = d / np.linalg.norm(d)
            w = q - (p0 + x[2] * e1 + x[3] * e2)
            perp = w - np.outer(w @ d, d)
            return np.linalg.norm(perp, axis=1) - x[4]

        x0 = np.array([0.0, 0.0, 0.0, 0.0, np.sqrt(r0)])
        try:
            out = least_squares(residuals, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                                max_nfev=2000)
        except ValueError:
            continue
        if not np.all(np.isfinite(out.x)):
            continue
        if best is None or out.cost < best[0]:
            best = (out.cost, out.x, a, e1, e2, p0)
    if best is None:
        raise ValueError("cylinder fit did not converge from any seed axis")
    _, x, a, e1, e2, p0 = best
    d = a + x[0] * e1 + x[1] * e2
    d /= np.linalg.norm(d)
    if d[np.argmax(np.abs(d))] < 0:
        d = -d
    pa = p0 + x[2] * e1 + x[3] * e2
    pa = pa - (pa @ d) * d  # axis point nearest the centroid (the origin of q)
    w = q - pa
    res = np.linalg.norm(w - np.outer(w @ d, d), axis=1) - abs(x[4])
    return CylinderFit(point=pa + m, direction=d, radius=float(abs(x[4])),
                       residuals=_scatter(res, ok), rms=float(np.sqrt(np.mean(res**2))))


# --- uncertainty -----------------------------------------------------------------------------

class UncertaintyBudget(NamedTuple):
    """First-order uncertainty budget.

    Attributes
    ----------
    value : float, the function at the nominal values.
    uncertainty : float, combined standard uncertainty (same unit as value).
    contributions : dict, ``|df/dx_i| u_i`` per input (same unit as value).
    shares : dict, variance fractions ``(|df/dx_i| u_i / u_c)^2`` (sum to 1).
    """

    value: float
    uncertainty: float
    contributions: dict[str, float]
    shares: dict[str, float]


def uncertainty_budget(func: Callable[..., float], values: Mapping[str, float],
                       uncertainties: Mapping[str, float], *,
                       step: float = 1e-6) -> UncertaintyBudget:
    """First-order (GUM) propagation of independent input uncertainties.

    Parameters
    ----------
    func : callable
        ``func(**values) -> float``.
    values : dict of str to float
        Nominal input values (keyword names of ``func``).
    uncertainties : dict of str to float
        Standard uncertainties (>= 0, same unit as the input); inputs not
        listed are exact.
    step : float
        Relative step of the central differences (``h = step * |x|``, or
        ``step`` when ``x == 0``).

    Returns
    -------
    UncertaintyBudget

    Raises
    ------
    ValueError
        On an uncertainty for an unknown input, a negative or non-finite
        uncertainty, a non-positive step, or a non-finite function value.

    Notes
    -----
    ``u_c = sqrt(sum_i (df/dx_i u_i)^2)`` with independent inputs (GUM), as in
    thesis Appendix E; the partial derivatives are central differences with
    truncation error ``O(h^2 f''')``.

    Examples
    --------
    >>> b = uncertainty_budget(lambda a, b: 2 * a + b, {"a": 1.0, "b": 5.0},
    ...                        {"a": 0.3, "b": 0.8})
    >>> round(b.uncertainty, 9), {k: round(v, 9) for k, v in b.shares.items()}
    (1.0, {'a': 0.36, 'b': 0.64})
    """
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"step must be finite and positive, got {step!r}")
    vals = {k: float(v) for k, v in values.items()}
    unknown = set(uncertainties) - set(vals)
    if unknown:
        raise ValueError(f"uncertainties given for unknown inputs: {sorted(unknown)}")
    f0 = float(func(**vals))
    if not np.isfinite(f0):
        raise ValueError(f"func is not finite at the nominal values ({f0})")
    contributions: dict[str, float] = {}
    for name, x in vals.items():
        u = float(uncertainties.get(name, 0.0))
        if not np.isfinite(u) or u < 0:
            raise ValueError(f"uncertainty of {name!r} must be finite and >= 0, got {u}")
        h = step * abs(x) if x != 0 else step
        hi, lo = dict(vals), dict(vals)
        hi[name], lo[name] = x + h, x - h
        # divide by the step actually taken (x +- h rounded), not the nominal 2 h
        deriv = (float(func(**hi)) - float(func(**lo))) / (hi[name] - lo[name])
        contributions[name] = abs(deriv) * u
    uc = float(np.sqrt(sum(c * c for c in contributions.values())))
    shares = {k: (c / uc) ** 2 if uc > 0 else 0.0 for k, c in contributions.items()}
    return UncertaintyBudget(value=f0, uncertainty=uc, contributions=contributions, shares=shares)


def appendix_e_budget() -> UncertaintyBudget:
    """The thesis's z-depth uncertainty budget (Appendix E), in millimetres.

    Returns
    -------
    UncertaintyBudget
        ``Z = L Omega lambda / (2 pi D)`` at ``Omega = pi`` rad with
        L = 1143 +- 0.5 mm, D = 610 +- 0.5 mm, lambda = 25.2 +- 0.005 mm (fringe
        pitch on the reference plane) and Omega +- 0.0025 rad: value 23.61 mm,
        uncertainty 0.02926 mm, shares L 0.125, Omega 0.412, lambda 0.026, D 0.437.

    Notes
    -----
    Thesis Eq. 6.2 (= Eq. 2.6 with ``f0 = 1 / lambda``) and Appendix E, which
    works in cm (L = 114.3 cm, lambda = 2.52 cm; its "nm" is a typo for cm) and
    reports delta Z = 29.259 um.

    Examples
    --------
    >>> b = appendix_e_budget()
    >>> round(b.uncertainty * 1000, 3), {k: round(v, 3) for k, v in b.shares.items()}
    (29.259, {'L': 0.125, 'Omega': 0.412, 'lam': 0.026, 'D': 0.437})
    """
    def z(L: float, Omega: float, lam: float, D: float) -> float:
        return L * Omega * lam / (2.0 * np.pi * D)

    return uncertainty_budget(z, {"L": 1143.0, "Omega": np.pi, "lam": 25.2, "D": 610.0},
                              {"L": 0.5, "Omega": 0.0025, "lam": 0.005, "D": 0.5})
