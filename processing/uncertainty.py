"""Per-point measurement uncertainty: phase noise propagated to millimetres.

The chain (first order, as the thesis's Appendix E does for one point):

1. intensity noise ``sigma`` (counts) per frame, from the sensor model or
   estimated from the residuals of the N-step fit (:func:`noise_from_residuals`);
2. phase noise ``sigma_phi = sqrt(2 / N) sigma / b`` (modulation ``b``, N equal
   steps; :func:`fringescan.processing.phase.phase_noise_std`); after correct
   temporal unwrapping the absolute phase carries the finest period's noise;
3. projector coordinate noise ``sigma_u = sigma_phi P / (2 pi)``, plus an
   optional calibration term (e.g. the projector's RMS reprojection error) in
   quadrature;
4. point noise ``sigma_X = |dX / du_p| sigma_u``: the point moves along its
   camera ray when ``u_p`` changes, ``dX/du_p`` by a central difference of
   :func:`fringescan.processing.geometry.triangulate_points`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fringescan.processing.camera import PinholeModel

__all__ = [
    "smoothed_noise",
    "PointUncertainty",
    "noise_from_residuals",
    "sensor_noise_sigma",
    "coordinate_sigma",
    "point_sigma",
    "point_uncertainty",
    "AcceptanceRow",
    "acceptance_table",
    "flatness_error",
    "probing_errors",
    "sphere_spacing_error",
]


_STEP_PX = 0.5  # central-difference step of dX/du_p, projector px (X is smooth in u_p)

def sensor_noise_sigma(background: np.ndarray, *, full_well_e: float, max_code: int,
                       read_noise_e: float = 0.0, shot_noise: bool = True) -> np.ndarray:
    """Intensity noise (counts) of a linear sensor at a mean level, from its noise model.

    Parameters
    ----------
    background : array
        Mean intensity ``a`` (counts) per pixel.
    full_well_e : float
        Full-well capacity (electrons); the gain is ``max_code / full_well_e``
        counts per electron.
    max_code : int
        Largest code, ``2**bits - 1``.
    read_noise_e : float
        Read noise (electrons RMS).
    shot_noise : bool
        Include photon shot noise (variance = mean electrons).

    Returns
    -------
    ndarray
        ``sigma = g sqrt(a / g + read^2)`` (counts), ``g`` the gain
        (``sqrt(g a + (g read)^2)``), NaN where ``a`` is.

    Raises
    ------
    ValueError
        On a non-positive full well or code.

    Notes
    -----
    For equal steps the shot-noise variance ``g I_k`` averages to ``g a`` in the
    phase (the ``sin^2 cos`` terms cancel for N >= 4), so the mean level sets
    the effective ``sigma``.

    Examples
    --------
    >>> round(float(sensor_noise_sigma(8192.0, full_well_e=20000.0, max_code=16383)), 2)
    81.92
    """
    if not full_well_e > 0 or not max_code > 0:
        raise ValueError("full_well_e and max_code must be > 0")
    g = float(max_code) / float(full_well_e)
    a = np.asarray(background, dtype=np.float64)
    var = (g * float(read_noise_e)) ** 2 + (g * np.clip(a, 0, None) if shot_noise else 0.0)
    return np.sqrt(var)


def noise_from_residuals(images: np.ndarray, wrapped_phase: np.ndarray, modulation: np.ndarray,
                         background: np.ndarray) -> np.ndarray:
    """Per-pixel intensity noise (counts) estimated from the residuals of the N-step fit.

    Parameters
    ----------
    images : (N, H, W) array
        The N equally shifted frames (N >= 4), ``alpha_k = 2 pi k / N``.
    wrapped_phase, modulation, background : (H, W) arrays
        Their fit (:func:`fringescan.processing.phase.phase_from_equal_steps`).

    Returns
    -------
    (H, W) float64
        ``sqrt(sum_k r_k^2 / (N - 3))`` with ``r_k = I_k - a - b cos(phi + alpha_k)``.
        Unbiased in variance; each pixel's value carries ``N - 3`` degrees of
        freedom, so average it (e.g. a median filter) before use.

    Raises
    ------
    ValueError
        Fewer than 4 frames (3 leave no residual) or shapes that disagree.

    Notes
    -----
    The least-squares fit of ``a + b cos(phi + alpha)`` uses 3 parameters.

    Examples
    --------
    >>> k = np.arange(8)[:, None, None]
    >>> imgs = 100 + 50 * np.cos(0.3 + 2 * np.pi * k / 8) + np.array([1.0, -1])[k % 2]
    >>> float(noise_from_residuals(imgs, np.full((1, 1), 0.3), np.full((1, 1), 50.0),
    ...                            np.full((1, 1), 100.0))[0, 0]).__round__(4)
    1.2649
    """
    im = np.asarray(images, dtype=np.float64)
    if im.ndim != 3 or im.shape[0] < 4:
        raise ValueError(f"images must be an (N >= 4, H, W) stack, got shape {im.shape}")
    n = im.shape[0]
    phi, b, a = (np.asarray(x, dtype=np.float64) for x in (wrapped_phase, modulation, background))
    if not (phi.shape == b.shape == a.shape == im.shape[1:]):
        raise ValueError(f"phase, modulation and background must have shape {im.shape[1:]}")
    from fringescan.processing.phase import PhaseResult, phase_fit_residual

    alpha = 2 * np.pi * np.arange(n) / n
    # one compiled pass over the stack (4.8 s as whole-array passes for 16 x 1.3 MP frames)
    rss = phase_fit_residual(im, PhaseResult(phi, b, a), alpha)
    return np.sqrt(rss / (n - 3))


def smoothed_noise(noise_sigma: np.ndarray, size: int = 7) -> np.ndarray:
    """Local intensity noise: the root of the mean variance over a ``size`` x ``size`` window.

    Parameters
    ----------
    noise_sigma : (H, W) array
        Per-pixel noise estimates (counts), e.g. :func:`noise_from_residuals`;
        NaN where unknown (left out of the means).
    size : int
        Odd window side in pixels, >= 1.

    Returns
    -------
    (H, W) float64
        ``sqrt(mean(sigma^2))`` over each window (NaN where a window holds no
        finite value), borders mirrored.

    Raises
    ------
    ValueError
        For a map that is not 2-D or an even or non-positive ``size``.

    Notes
    -----
    Each pixel's residual variance has ``N - 3`` degrees of freedom; averaging
    the variances of ``size^2`` pixels is unbiased with ``size^2 (N - 3)``.
    A median of ``sigma`` instead is biased low for few degrees of freedom:
    ``sigma^2 chi^2_nu / nu`` has its median at 0.455 sigma^2 for nu = 1
    (4 steps), i.e. a noise 33 % too small. Two box filters (OpenCV), about
    10 ms at 1.3 MP where a 7 x 7 median filter takes 0.8-2 s.

    Examples
    --------
    >>> s = np.full((5, 5), 2.0); s[2, 2] = np.nan
    >>> float(smoothed_noise(s, 3)[2, 2])
    2.0
    """
    import cv2

    sig = np.asarray(noise_sigma, dtype=np.float64)
    if sig.ndim != 2:
        raise ValueError(f"noise_sigma must be an (H, W) map, got shape {sig.shape}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1 \
            or size % 2 == 0:
        raise ValueError(f"size must be an odd integer >= 1, got {size!r}")
    ok = np.isfinite(sig)
    var = np.where(ok, sig * sig, 0.0)
    k = (int(size), int(size))
    total = cv2.boxFilter(var, -1, k, normalize=False, borderType=cv2.BORDER_REFLECT)
    count = cv2.boxFilter(ok.astype(np.float64), -1, k, normalize=False,
                          borderType=cv2.BORDER_REFLECT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(count > 0.5, total / count, np.nan))


def coordinate_sigma(modulation: np.ndarray, noise_sigma: np.ndarray | float, n_steps: int,
                     period_px: float, *, calibration_sigma_px: float = 0.0) -> np.ndarray:
    """Standard deviation of the projector coordinate (px) from the phase noise.

    Parameters
    ----------
    modulation : array
        Modulation ``b`` (counts) of the finest period, NaN or <= 0 where invalid.
    noise_sigma : array or float
        Intensity noise (counts) per frame.
    n_steps : int
        Equal phase steps N (>= 3).
    period_px : float
        The finest fringe period P (projector px).
    calibration_sigma_px : float
        Extra projector-coordinate uncertainty (px) added in quadrature, e.g.
        the projector's RMS reprojection error from the calibration.

    Returns
    -------
    ndarray
        ``sqrt((sqrt(2/N) sigma / b * P / (2 pi))^2 + s_cal^2)`` (px), NaN where
        ``b <= 0`` or NaN.

    Raises
    ------
    ValueError
        ``n_steps < 3``, a non-positive period or a negative calibration term.

    Notes
    -----
    Thesis Eq. 3.20 propagated to first order (``phase_noise_std``); ``u_p = Phi P / (2 pi)``.

    Examples
    --------
    >>> round(float(coordinate_sigma(1000.0, 20.0, 8, 32.0)), 5)
    0.05093
    """
    from fringescan.processing.phase import phase_noise_std

    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 3:
        raise ValueError(f"n_steps must be an integer >= 3, got {n_steps!r}")
    if not period_px > 0:
        raise ValueError(f"period_px must be > 0, got {period_px}")
    if not calibration_sigma_px >= 0:
        raise ValueError(f"calibration_sigma_px must be >= 0, got {calibration_sigma_px}")
    b = np.asarray(modulation, dtype=np.float64)
    s = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), b.shape)
    good = np.isfinite(b) & (b > 0) & np.isfinite(s)
    out = np.full(b.shape, np.nan)
    sphi = phase_noise_std(b[good], 1.0, int(n_steps)) * s[good]
    out[good] = np.hypot(sphi * float(period_px) / (2 * np.pi), float(calibration_sigma_px))
    return out


def point_sigma(camera: PinholeModel, projector: PinholeModel, camera_uv: np.ndarray,
                projector_coord: np.ndarray, sigma_coord: np.ndarray | float, *,
                axis: str = "x", step_px: float = _STEP_PX) -> tuple[np.ndarray, np.ndarray]:
    """Point standard deviation (mm) from the projector-coordinate standard deviation.

    Parameters
    ----------
    camera, projector : PinholeModel
    camera_uv : (M, 2) array
        Camera pixels.
    projector_coord : (M,) array
        Their projector column (``axis="x"``) or row (px).
    sigma_coord : (M,) array or float
        Standard deviation of ``projector_coord`` (px).
    axis : {"x", "y"}
    step_px : float
        Half step of the central difference (px).

    Returns
    -------
    (sigma_mm (M,), dX_du (M, 3))
        ``|dX/du_p| sigma_u`` (mm; the error lies along the camera ray) and the
        derivative (mm per projector px); NaN where the point is invalid.

    Raises
    ------
    ValueError
        Shapes that disagree, or a non-positive step.

    Notes
    -----
    ``dX/du_p = (X(u_p + h) - X(u_p - h)) / (2 h)`` by
    :func:`~fringescan.processing.geometry.triangulate_points`; the point
    error is first order in ``sigma_u`` (Appendix E of the thesis).

    Examples
    --------
    >>> from fringescan.processing.camera import look_at
    >>> cam = PinholeModel.from_fov((640, 480), 1000.0)
    >>> R, t = look_at([500.0, 0, 0], [0, 0, 1000.0])
    >>> prj = PinholeModel.from_fov((800, 600), 1000.0, R=R, t=t)
    >>> X = np.array([[0.0, 0.0, 1000.0]])
    >>> s, d = point_sigma(cam, prj, cam.project(X), prj.project(X)[:, 0], 0.1)
    >>> round(float(s[0]), 3)
    0.25
    """
    from fringescan.processing.geometry import triangulate_points

    if not step_px > 0:
        raise ValueError(f"step_px must be > 0, got {step_px}")
    uv = np.asarray(camera_uv, dtype=np.float64)
    u = np.asarray(projector_coord, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or u.shape != (uv.shape[0],):
        raise ValueError(f"camera_uv must be (M, 2) and projector_coord (M,), got {uv.shape} "
                         f"and {u.shape}")
    s = np.broadcast_to(np.asarray(sigma_coord, dtype=np.float64), u.shape)
    h = float(step_px)
    d = (triangulate_points(camera, projector, uv, u + h, axis=axis)
         - triangulate_points(camera, projector, uv, u - h, axis=axis)) / (2 * h)
    return np.linalg.norm(d, axis=1) * s, d


class PointUncertainty(NamedTuple):
    """Per-pixel uncertainty of an organised cloud.

    Attributes
    ----------
    sigma_mm : (H, W) float64
        Standard deviation of each point along its camera ray (mm), NaN where invalid.
    sigma_coord_px : (H, W) float64
        Standard deviation of the projector coordinate (px).
    sigma_phase_rad : (H, W) float64
        Standard deviation of the absolute phase of the finest period (rad).
    """

    sigma_mm: np.ndarray
    sigma_coord_px: np.ndarray
    sigma_phase_rad: np.ndarray


def point_uncertainty(camera: PinholeModel, projector: PinholeModel,
                      projector_coord: np.ndarray, modulation: np.ndarray,
                      noise_sigma: np.ndarray | float, n_steps: int, period_px: float, *,
                      axis: str = "x", calibration_sigma_px: float = 0.0) -> PointUncertainty:
    """Per-point uncertainty (mm) of an organised measurement, to write with the cloud.

    Parameters
    ----------
    camera, projector : PinholeModel
    projector_coord : (H, W) array
        Projector coordinate per camera pixel (px), NaN where invalid (the
        input of :func:`~fringescan.processing.geometry.triangulate`).
    modulation : (H, W) array
        Modulation ``b`` of the finest period (counts).
    noise_sigma : (H, W) array or float
        Intensity noise per frame (counts): :func:`sensor_noise_sigma` or a
        smoothed :func:`noise_from_residuals`.
    n_steps : int
        Phase steps of the finest period.
    period_px : float
        The finest period (px).
    axis : {"x", "y"}
    calibration_sigma_px : float
        Calibration term added to the coordinate noise in quadrature (px).

    Returns
    -------
    PointUncertainty

    Raises
    ------
    ValueError
        Maps whose shape is not ``(camera.height, camera.width)``, or as
        :func:`coordinate_sigma`.

    Notes
    -----
    :func:`coordinate_sigma` then :func:`point_sigma` at every valid pixel.

    Examples
    --------
    >>> from fringescan.processing.camera import look_at
    >>> cam = PinholeModel.from_fov((4, 3), 1000.0)
    >>> R, t = look_at([500.0, 0, 0], [0, 0, 1000.0])
    >>> prj = PinholeModel.from_fov((800, 600), 1000.0, R=R, t=t)
    >>> d = cam.rays(cam.pixel_grid()); X = d * (1000.0 / d[..., 2:])
    >>> pu = point_uncertainty(cam, prj, prj.project(X)[..., 0], np.full((3, 4), 1000.0),
    ...                        20.0, 8, 32.0)
    >>> pu.sigma_mm.shape, bool(np.all(pu.sigma_mm > 0))
    ((3, 4), True)
    """
    shape = (camera.height, camera.width)
    u = np.asarray(projector_coord, dtype=np.float64)
    b = np.asarray(modulation, dtype=np.float64)
    if u.shape != shape or b.shape != shape:
        raise ValueError(f"projector_coord and modulation must have shape {shape}, got "
                         f"{u.shape} and {b.shape}")
    s_u = coordinate_sigma(b, noise_sigma, n_steps, period_px,
                           calibration_sigma_px=calibration_sigma_px)
    s_phi = np.sqrt(np.clip(s_u ** 2 - calibration_sigma_px ** 2, 0, None)) * 2 * np.pi \
        / float(period_px)
    ok = np.isfinite(u) & np.isfinite(s_u)
    if not np.any(projector.dist):
        # The same central difference as point_sigma, on the organised grid: triangulate's
        # compiled ray-plane pass with the cached camera rays (5x faster at 1.3 MP).
        from fringescan.processing.geometry import triangulate

        h = _STEP_PX
        u_ok = np.where(ok, u, np.nan)
        d = triangulate(camera, projector, u_ok + h, axis=axis).points
        d -= triangulate(camera, projector, u_ok - h, axis=axis).points
        out = np.sqrt(np.einsum("ijk,ijk->ij", d, d)) * (s_u / (2 * h))
        return PointUncertainty(out, s_u, s_phi)
    out = np.full(shape, np.nan)
    uv = camera.pixel_grid()[ok]
    sig, _ = point_sigma(camera, projector, uv, u[ok], s_u[ok], axis=axis)
    out[ok] = sig
    return PointUncertainty(out, s_u, s_phi)


# --------------------------------------------------------------------------- VDI/VDE 2634-2
def _trim(res: np.ndarray, exclude_fraction: float) -> np.ndarray:
    r = np.asarray(res, np.float64).ravel()
    r = r[np.isfinite(r)]
    if not 0 <= exclude_fraction < 0.5:
        raise ValueError(f"exclude_fraction must lie in [0, 0.5), got {exclude_fraction}")
    k = int(np.floor(exclude_fraction * r.size))
    if k:
        r = r[np.argsort(np.abs(r - np.median(r)))[: r.size - k]]
    return r


def probing_errors(points: np.ndarray, true_diameter_mm: float, *,
                   exclude_fraction: float = 0.003) -> tuple[float, float]:
    """VDI/VDE 2634-2 probing error of form (PF) and of size (PS) on a sphere.

    Parameters
    ----------
    points : (N, 3) or (H, W, 3) array
        Measured points of the sphere (mm), NaN ignored.
    true_diameter_mm : float
        Calibrated diameter of the sphere (mm).
    exclude_fraction : float
        Fraction of points (largest deviations) that may be left out (the
        guideline allows 0.3 %).

    Returns
    -------
    (PF, PS) : floats, mm
        PF: range of the radial deviations from the least-squares sphere;
        PS: fitted minus true diameter.

    Raises
    ------
    ValueError
        Fewer than 4 points, or a bad fraction.

    Notes
    -----
    The sphere is refitted without the excluded points.

    References
    ----------
    VDI/VDE 2634 Part 2 (2012), Optical 3-D measuring systems: optical systems
    based on area scanning, sections 6.2-6.3.

    Examples
    --------
    >>> th, ph = np.meshgrid(np.linspace(0.1, 1.4, 30), np.linspace(0, 6, 30))
    >>> X = 25 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    >>> pf, ps = probing_errors(X.reshape(-1, 3) + [0, 0, 1000.0], 50.0)
    >>> round(pf, 9), round(ps, 9)
    (0.0, 0.0)
    """
    from fringescan.processing.analysis import fit_sphere

    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 4:
        raise ValueError(f"a sphere needs at least 4 measured points, got {len(p)}")
    fit = fit_sphere(p)
    keep = np.isin(np.arange(len(p)), np.argsort(np.abs(fit.residuals - np.median(
        fit.residuals)))[: len(p) - int(np.floor(exclude_fraction * len(p)))])
    fit = fit_sphere(p[keep])
    r = _trim(fit.residuals, 0.0)
    return float(r.max() - r.min()), float(2 * fit.radius - float(true_diameter_mm))


def sphere_spacing_error(points_a: np.ndarray, points_b: np.ndarray,
                         true_distance_mm: float) -> float:
    """VDI/VDE 2634-2 sphere spacing error SD: measured minus true centre distance (mm).

    Parameters
    ----------
    points_a, points_b : (N, 3) or (H, W, 3) arrays
        Measured points of the two spheres of a ball bar (mm).
    true_distance_mm : float
        Calibrated distance of the centres (mm).

    Returns
    -------
    float
        ``|c_a - c_b| - L`` (mm).

    Raises
    ------
    ValueError
        Too few points on either sphere.

    Notes
    -----
    Least-squares sphere centres (:func:`fringescan.processing.analysis.fit_sphere`).

    Examples
    --------
    >>> th, ph = np.meshgrid(np.linspace(0.1, 1.4, 20), np.linspace(0, 6, 20))
    >>> X = 25 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    >>> X = X.reshape(-1, 3)
    >>> round(sphere_spacing_error(X, X + [200.0, 0, 0], 200.0), 9)
    0.0
    """
    from fringescan.processing.analysis import fit_sphere

    cs = []
    for name, pts in (("a", points_a), ("b", points_b)):
        p = np.asarray(pts, np.float64).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) < 4:
            raise ValueError(f"sphere {name} of the ball bar has {len(p)} measured points "
                             f"(need >= 4): is it in the measuring volume and lit?")
        cs.append(fit_sphere(p).center)
    return float(np.linalg.norm(cs[0] - cs[1]) - float(true_distance_mm))


def flatness_error(points: np.ndarray, *, exclude_fraction: float = 0.003) -> float:
    """VDI/VDE 2634-2 flatness measurement error F: range of distances from the best plane (mm).

    Parameters
    ----------
    points : (N, 3) or (H, W, 3) array
        Measured points of a flat normal (mm).
    exclude_fraction : float
        Fraction of points that may be left out (0.3 %).

    Returns
    -------
    float
        ``max - min`` of the signed plane distances (mm).

    Raises
    ------
    ValueError
        Fewer than 3 points.

    Notes
    -----
    Total-least-squares plane (:func:`fringescan.processing.analysis.fit_plane`).

    Examples
    --------
    >>> x, y = np.meshgrid(np.arange(10.0), np.arange(10.0))
    >>> round(flatness_error(np.stack([x, y, np.full((10, 10), 5.0)], -1)), 12)
    0.0
    """
    from fringescan.processing.analysis import fit_plane

    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 3:
        raise ValueError(f"a plane needs at least 3 measured points, got {len(p)}")
    r = _trim(fit_plane(p).residuals, exclude_fraction)
    return float(r.max() - r.min())


class AcceptanceRow(NamedTuple):
    """One line of an acceptance table: a characteristic, its value and its limit (mm)."""

    name: str
    value_mm: float
    limit_mm: float

    @property
    def passed(self) -> bool:
        """``|value| <= limit``."""
        return bool(abs(self.value_mm) <= self.limit_mm)


def acceptance_table(rows: list[AcceptanceRow]) -> str:
    """The rows as a text table with a verdict.

    Examples
    --------
    >>> print(acceptance_table([AcceptanceRow("PF sphere", 0.12, 0.3)]))
    characteristic                              value mm  limit mm  result
    PF sphere                                     0.1200    0.3000  pass
    all characteristics within their limits
    """
    lines = [f"{'characteristic':<42}{'value mm':>10}{'limit mm':>10}  result"]
    for r in rows:
        lines.append(f"{r.name:<42}{r.value_mm:>10.4f}{r.limit_mm:>10.4f}  "
                     f"{'pass' if r.passed else 'FAIL'}")
    bad = [r.name for r in rows if not r.passed]
    lines.append("all characteristics within their limits" if not bad
                 else f"FAILED: {', '.join(bad)}")
    return "\n".join(lines)
