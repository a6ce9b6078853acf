"""Triangulation and organised point-cloud geometry.

The projector is treated as an inverse camera (Zhang & Huang 2006): the
absolute phase seen by a camera pixel names the projector column (or row) that
lit it, and that column is a plane through the projector centre. Intersecting
the camera ray with that plane gives the 3D point (thesis 2.1-2.6, 5.10-5.13).

Conventions (``docs/CONVENTIONS.md``): world frame = camera frame, millimetres,
pixel centres at integer coordinates, NaN marks invalid points.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fringescan.processing.camera import PinholeModel

__all__ = [
    "TriangulationResult",
    "depth_map",
    "discontinuity_mask",
    "finite_median",
    "height_from_phase",
    "organized_normals",
    "points_to_cloud",
    "projector_from_phase",
    "triangulate",
    "triangulate_points",
]

# |cos| between a ray and its plane's normal below which they count as parallel.
_PARALLEL_COS = 1e-9


def projector_from_phase(absolute_phase: np.ndarray, period_px: float) -> np.ndarray:
    """Projector coordinate from the absolute (unwrapped) phase.

    Parameters
    ----------
    absolute_phase : array_like
        Absolute phase ``Phi`` (rad), any shape; NaN marks invalid pixels.
    period_px : float
        Fringe period ``P`` in projector pixels per fringe (> 0).

    Returns
    -------
    numpy.ndarray
        Projector coordinate ``u_p = Phi * P / (2 pi)`` in pixels (pixel
        centres at integers), float64, same shape; NaN propagates.

    Raises
    ------
    ValueError
        If ``period_px`` is not a finite positive number.

    Notes
    -----
    Inverse of the fringe convention ``I = a + b cos(2 pi u / P + alpha)``
    (``docs/CONVENTIONS.md``): the camera sees ``Phi = 2 pi u_p / P``.

    Examples
    --------
    >>> projector_from_phase(np.array([0.0, np.pi, np.nan]), 16).tolist()
    [0.0, 8.0, nan]
    """
    period = float(period_px)
    if not np.isfinite(period) or period <= 0:
        raise ValueError(f"period_px must be a finite positive number, got {period_px!r}")
    phase = np.asarray(absolute_phase, dtype=np.float64)
    return phase * (period / (2.0 * np.pi))


class TriangulationResult(NamedTuple):
    """Organised triangulation output.

    Attributes
    ----------
    points : (H, W, 3) float64
        World (camera-frame) coordinates in mm, NaN where invalid.
    valid : (H, W) bool
        True where a point was triangulated.
    """

    points: np.ndarray
    valid: np.ndarray


def _check_axis(axis: str) -> int:
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' (projector column) or 'y' (projector row), "
                         f"got {axis!r}")
    return 0 if axis == "x" else 1


def _intersect(o_p: np.ndarray, d_p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray ``o_p + s d_p`` against planes ``n . X = 0`` (projector frame), per row."""
    denom = np.einsum("ij,ij->i", n, d_p)
    num = n @ o_p
    n_norm = np.linalg.norm(n, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -num / denom
        ok = np.abs(denom) > _PARALLEL_COS * n_norm  # d_p is a unit vector
    ok &= np.isfinite(s) & (s > 0)  # s > 0: in front of the camera
    return s, ok


def _undistort_from(model: PinholeModel, target: np.ndarray, x0: np.ndarray,
                    max_iter: int = 30, tol: float = 1e-15) -> np.ndarray:
    """Undistort ``target`` (N, 2) by Newton steps from the warm start ``x0``.

    Newton on ``distort(x) = target`` with the analytic 2x2 Jacobian of OpenCV's
    model converges quadratically, also where the plain fixed point
    ``x <- x - (distort(x) - target)`` diverges (``|J - I| > 1``, e.g. a projector
    with k3 ~ 3 at the image corners); steps are capped at 0.05 in normalised
    units so a poor start cannot jump past the lens's valid region.
    """
    k1, k2, p1, p2, k3 = model.dist
    x = x0.copy()
    for _ in range(max_iter):
        step = model.distort_normalized(x) - target
        xx, yy = x[:, 0], x[:, 1]
        r2 = xx * xx + yy * yy
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        g = 2 * k1 + 4 * k2 * r2 + 6 * k3 * r2 * r2  # d(radial)/dx = g x, d/dy = g y
        a = radial + g * xx * xx + 2 * p1 * yy + 6 * p2 * xx  # d xd / dx
        b = g * xx * yy + 2 * p1 * xx + 2 * p2 * yy  # d xd / dy = d yd / dx
        d = radial + g * yy * yy + 6 * p1 * yy + 2 * p2 * xx  # d yd / dy
        det = a * d - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (d * step[:, 0] - b * step[:, 1]) / det
            dy = (a * step[:, 1] - b * step[:, 0]) / det
        delta = np.clip(np.stack([dx, dy], axis=1), -0.05, 0.05)
        x -= delta
        with np.errstate(invalid="ignore"):
            if not np.nanmax(np.abs(step), initial=0.0) > tol:
                break
    return x


_RAY_CACHE: dict[bytes, np.ndarray] = {}
_RAY_CACHE_SIZE = 2  # a camera and its reference view; 31 MB each at 1.3 MP


def _pixel_rays(camera: PinholeModel) -> np.ndarray:
    """Read-only ``(3, H*W)`` world rays of every pixel centre, cached per camera model.

    Planar (x, y and z each contiguous), so the compiled triangulation reads them with
    vector loads instead of de-interleaving every ray.
    """
    key = b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes()
                   for a in (camera.K, camera.dist, camera.R, camera.t,
                             np.asarray(camera.size, dtype=np.float64)))
    rays = _RAY_CACHE.get(key)
    if rays is None:
        rays = np.ascontiguousarray(camera.rays(camera.pixel_grid()).reshape(-1, 3).T)
        rays.setflags(write=False)  # shared between calls: nobody may change it
        while len(_RAY_CACHE) >= _RAY_CACHE_SIZE:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = rays
    return rays


def _triangulate_flat(camera: PinholeModel, projector: PinholeModel, uv: np.ndarray,
                      coord: np.ndarray, k: int, iterations: int) -> np.ndarray:
    """Core of :func:`triangulate`: ``uv`` (N, 2) camera pixels, ``coord`` (N,)."""
    out = np.full((uv.shape[0], 3), np.nan)
    active = np.isfinite(coord) & np.all(np.isfinite(uv), axis=1)
    if not np.any(active):
        return out
    idx = np.flatnonzero(active)
    c = coord[idx]
    d_w = camera.rays(uv[idx])  # unit, world frame; camera distortion removed here
    o_w = camera.center
    R, t = projector.R, projector.t
    o_p = R @ o_w + t
    d_p = d_w @ R.T
    fx, skew, cx = projector.K[0]
    fy, cy = projector.K[1, 1], projector.K[1, 2]
    n = np.zeros((idx.size, 3))
    # Exact plane without distortion: column u = fx x + s y + cx (x, y = X/Z), i.e.
    # fx X + s Y + (cx - u) Z = 0; row v = fy y + cy, i.e. fy Y + (cy - v) Z = 0.
    if k == 0:
        n[:, 0], n[:, 1], n[:, 2] = fx, skew, cx - c
    else:
        n[:, 1], n[:, 2] = fy, cy - c
    s, ok = _intersect(o_p, d_p, n)
    if np.any(projector.dist):
        # Distortion bends the rays of one projector column into a curved surface.
        # Fixed point: take the other coordinate from the current point, undistort
        # (u_p, v_p) jointly and re-intersect the plane through that undistorted ray.
        for _ in range(int(iterations)):
            X_p = o_p + s[:, None] * d_p
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = X_p[:, :2] / X_p[:, 2:3]
            xd = projector.distort_normalized(xn)  # where the current point is imaged
            # Target in distorted normalised coordinates: the given coordinate and the
            # current point's other pixel coordinate (K is affine, so this is exact).
            target = xd.copy()
            if k == 0:
                target[:, 0] = (c - cx - skew * xd[:, 1]) / fx
            else:
                u_cur = fx * xd[:, 0] + skew * xd[:, 1] + cx
                target[:, 1] = (c - cy) / fy
                target[:, 0] = (u_cur - cx - skew * target[:, 1]) / fx
            xn = _undistort_from(projector, target, xn)
            n = np.zeros((idx.size, 3))
            n[:, k] = 1.0
            n[:, 2] = -xn[:, k]
            s, ok_i = _intersect(o_p, d_p, n)
            ok &= ok_i
    X_p = o_p + s[:, None] * d_p
    ok &= X_p[:, 2] > 0  # the plane's half behind the projector is never lit
    X_w = o_w + s[:, None] * d_w
    out[idx[ok]] = X_w[ok]
    return out


def triangulate(camera: PinholeModel, projector: PinholeModel, projector_coord: np.ndarray, *,
                axis: str = "x", mask: np.ndarray | None = None,
                iterations: int = 3) -> TriangulationResult:
    """Organised point cloud from a per-pixel projector coordinate (ray-plane).

    Parameters
    ----------
    camera : PinholeModel
        The camera (its ``size`` defines the map shape ``(H, W)``).
    projector : PinholeModel
        The projector as an inverse camera; ``(R, t)`` maps camera-frame
        (world) points into the projector frame.
    projector_coord : (H, W) array
        Projector column ``u_p`` (``axis="x"``, vertical fringes) or row
        ``v_p`` (``axis="y"``) in projector pixels lighting each camera pixel,
        e.g. :func:`projector_from_phase`; NaN where unknown.
    axis : {"x", "y"}
        Which projector coordinate ``projector_coord`` holds.
    mask : (H, W) bool array, optional
        Pixels to triangulate (others are invalid).
    iterations : int
        Fixed-point iterations used only when the projector has distortion.

    Returns
    -------
    TriangulationResult
        ``points`` (H, W, 3) mm in the world (camera) frame, NaN where invalid,
        and ``valid`` (H, W) bool.

    Raises
    ------
    ValueError
        If ``projector_coord`` or ``mask`` does not have shape
        ``(camera.height, camera.width)``, ``axis`` is unknown or
        ``iterations`` is negative.

    Notes
    -----
    Pinhole model of thesis Eq. 5.10-5.13 for both devices; the projector is an
    inverse camera (Zhang & Huang 2006). Without projector distortion all rays
    of projector column ``u_p`` lie in the plane ``fx X + s Y + (cx - u_p) Z = 0``
    of the projector frame (for zero skew the normal is ``(1, 0, -x_n)`` with
    ``x_n = (u_p - cx) / fx``), so one ray-plane intersection is exact. With
    projector distortion the column is a curved surface: starting from that
    plane, each iteration projects the current point into the projector to read
    its other coordinate (row ``v_p``), undistorts ``(u_p, v_p)`` jointly to the
    normalised ``x_n`` and intersects the plane ``(1, 0, -x_n)`` through that
    ray again. The fixed point projects exactly onto ``u_p``; the contraction
    factor is of the order of the distortion's cross term (``2 k1 x y``), so a
    few iterations reach micrometres. Camera distortion is removed by
    ``camera.rays``. Invalid: NaN input, masked, ray parallel to the plane,
    point behind the camera or behind the projector.

    Examples
    --------
    >>> from fringescan.processing.camera import look_at
    >>> cam = PinholeModel.from_fov((4, 3), fx=1000.0)
    >>> R, t = look_at([100.0, 0, 0], [0, 0, 1000.0])
    >>> prj = PinholeModel.from_fov((8, 6), fx=1000.0, R=R, t=t)
    >>> d = cam.rays(cam.pixel_grid())
    >>> X = d * (1000.0 / d[..., 2:])                  # a wall at z = 1000 mm
    >>> res = triangulate(cam, prj, prj.project(X)[..., 0])
    >>> bool(res.valid.all()), bool(np.allclose(res.points, X, atol=1e-9))
    (True, True)
    """
    k = _check_axis(axis)
    if int(iterations) < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    coord = np.asarray(projector_coord, dtype=np.float64)
    shape = (camera.height, camera.width)
    if coord.shape != shape:
        raise ValueError(f"projector_coord must have shape (camera.height, camera.width) = "
                         f"{shape}, got {coord.shape}")
    coord = coord.ravel()
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != shape:
            raise ValueError(f"mask must have shape {shape}, got {m.shape}")
        coord = np.where(m.astype(bool).ravel(), coord, np.nan)
    if np.any(projector.dist):
        uv = camera.pixel_grid().reshape(-1, 2)
        pts = _triangulate_flat(camera, projector, uv, coord, k, iterations)
    else:
        # An undistorted projector's column is one exact plane: one compiled pass over the
        # pixels with the camera's rays computed once per camera model (they are the
        # undistortion of every pixel, 0.2 s at 1.3 MP, and the same for every view).
        from fringescan.processing._kernels import ray_plane_kernel

        R, t = projector.R, projector.t
        o_w = np.asarray(camera.center, dtype=np.float64)
        fx, skew, cx = projector.K[0]
        plane = np.array([fx, skew, cx, projector.K[1, 1], projector.K[1, 2]], dtype=np.float64)
        pts = np.empty((coord.size, 3))
        valid = np.empty(coord.size, dtype=bool)
        ray_plane_kernel(_pixel_rays(camera), np.ascontiguousarray(coord), o_w,
                         np.asarray(R @ o_w + t, dtype=np.float64),
                         np.ascontiguousarray(R, dtype=np.float64), plane, k, _PARALLEL_COS,
                         pts.reshape(-1), valid)
        return TriangulationResult(points=pts.reshape(shape + (3,)), valid=valid.reshape(shape))
    pts = pts.reshape(shape + (3,))
    return TriangulationResult(points=pts, valid=np.all(np.isfinite(pts), axis=-1))


def triangulate_points(camera: PinholeModel, projector: PinholeModel, camera_uv: np.ndarray,
                       projector_coord: np.ndarray, *, axis: str = "x",
                       iterations: int = 3) -> np.ndarray:
    """Sparse triangulation of camera pixels with known projector coordinates.

    Parameters
    ----------
    camera, projector : PinholeModel
        As in :func:`triangulate`.
    camera_uv : (N, 2) array
        Camera pixel coordinates ``(u, v)`` (any sub-pixel position).
    projector_coord : (N,) array
        Projector column (``axis="x"``) or row (``axis="y"``) per point.
    axis : {"x", "y"}
        Which projector coordinate is given.
    iterations : int
        Fixed-point iterations for projector distortion (see :func:`triangulate`).

    Returns
    -------
    (N, 3) numpy.ndarray
        World points in mm, rows of NaN where invalid.

    Raises
    ------
    ValueError
        On shape mismatch, unknown ``axis`` or negative ``iterations``.

    Notes
    -----
    Same ray-plane intersection as :func:`triangulate` (thesis Eq. 5.10-5.13).

    Examples
    --------
    >>> from fringescan.processing.camera import look_at
    >>> cam = PinholeModel.from_fov((640, 480), fx=1000.0)
    >>> R, t = look_at([100.0, 0, 0], [0, 0, 1000.0])
    >>> prj = PinholeModel.from_fov((800, 600), fx=1000.0, R=R, t=t)
    >>> X = np.array([[10.0, -5.0, 950.0]])
    >>> uv, u_p = cam.project(X), prj.project(X)[:, 0]
    >>> triangulate_points(cam, prj, uv, u_p).round(9).tolist()
    [[10.0, -5.0, 950.0]]
    """
    k = _check_axis(axis)
    if int(iterations) < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    uv = np.asarray(camera_uv, dtype=np.float64)
    coord = np.asarray(projector_coord, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"camera_uv must have shape (N, 2), got {uv.shape}")
    if coord.shape != (uv.shape[0],):
        raise ValueError(f"projector_coord must have shape ({uv.shape[0]},) to match camera_uv, "
                         f"got {coord.shape}")
    return _triangulate_flat(camera, projector, uv, coord, k, iterations)


def height_from_phase(delta_phase: np.ndarray, L: float, D: float, f0: float, *,
                      linear: bool = False) -> np.ndarray:
    """Height above the reference plane from the phase difference (crossed-axes model).

    Parameters
    ----------
    delta_phase : array_like
        Phase difference ``Omega`` object minus reference (rad), any shape.
    L : float
        Distance from the projector pupil to the reference plane (mm, > 0).
    D : float
        Projector-camera baseline (mm, > 0).
    f0 : float
        Fringe frequency on the reference plane (fringes per mm, > 0), i.e.
        ``1 / lambda`` for a fringe pitch ``lambda`` in mm.
    linear : bool
        Use the linear approximation (Eq. 2.6) instead of Eq. 2.5.

    Returns
    -------
    numpy.ndarray
        Height ``Z`` in mm, float64, shape of ``delta_phase``; NaN where the
        denominator of Eq. 2.5 vanishes; NaN propagates.

    Raises
    ------
    ValueError
        If ``L``, ``D`` or ``f0`` is not finite and positive.

    Notes
    -----
    Thesis Eq. 2.5, ``Z = L Omega / (2 pi f0 D + Omega)``, and, for
    ``Omega << 2 pi f0 D`` (``Z << L``), Eq. 2.6 ``Z = L Omega / (2 pi f0 D)``.
    With the thesis's set-up (L = 1143 mm, D = 610 mm, 25.2 mm per fringe) a
    phase of pi gives 23.61 mm in the linear form.

    Examples
    --------
    >>> round(float(height_from_phase(np.pi, 1143.0, 610.0, 1 / 25.2, linear=True)), 4)
    23.6095
    >>> round(float(height_from_phase(np.pi, 1143.0, 610.0, 1 / 25.2)), 4)
    23.1317
    """
    for name, val in (("L", L), ("D", D), ("f0", f0)):
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"{name} must be finite and positive, got {val!r}")
    omega = np.asarray(delta_phase, dtype=np.float64)
    denom = 2.0 * np.pi * f0 * D + (0.0 if linear else omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = L * omega / denom
    return np.where(denom == 0, np.nan, z)


def _check_organised(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must be an organised cloud of shape (H, W, 3), got {p.shape}")
    return p


def depth_map(points: np.ndarray) -> np.ndarray:
    """Depth ``z`` (mm) of an organised cloud.

    Parameters
    ----------
    points : (H, W, 3) array
        Organised point cloud in mm (camera frame), NaN where invalid.

    Returns
    -------
    (H, W) numpy.ndarray
        ``z`` in mm, NaN where any coordinate of the point is NaN.

    Raises
    ------
    ValueError
        If ``points`` is not ``(H, W, 3)``.

    Notes
    -----
    The camera frame's z axis is the optical axis (thesis Eq. 5.10).

    Examples
    --------
    >>> depth_map(np.array([[[0.0, 0.0, 5.0], [np.nan, 0.0, 6.0]]])).tolist()
    [[5.0, nan]]
    """
    p = _check_organised(points)
    z = p[..., 2].copy()
    z[~np.all(np.isfinite(p), axis=-1)] = np.nan
    return z


def organized_normals(points: np.ndarray) -> np.ndarray:
    """Unit surface normals of an organised cloud from central differences.

    Parameters
    ----------
    points : (H, W, 3) array
        Organised point cloud in mm (camera frame), NaN where invalid.

    Returns
    -------
    (H, W, 3) numpy.ndarray
        Unit normals oriented towards the camera centre (the origin), i.e.
        ``n . (0 - X) > 0``; NaN at the image border and wherever one of the
        four neighbours is missing or the differences are degenerate.

    Raises
    ------
    ValueError
        If ``points`` is not ``(H, W, 3)``.

    Notes
    -----
    ``n = (X[v, u+1] - X[v, u-1]) x (X[v+1, u] - X[v-1, u])``, normalised; the
    central differences are chords, so on a surface of curvature radius ``R``
    sampled at spacing ``h`` the angular error is ``O((h / R)^2)``.

    Examples
    --------
    >>> v, u = np.mgrid[0:3, 0:3].astype(float)
    >>> plane = np.stack([u, v, np.full_like(u, 10.0)], axis=-1)
    >>> organized_normals(plane)[1, 1] + 0.0
    array([ 0.,  0., -1.])
    """
    from fringescan.processing._kernels import normals_kernel

    p = np.ascontiguousarray(_check_organised(points))
    if p.shape[0] < 3 or p.shape[1] < 3:
        return np.full(p.shape, np.nan)
    n = np.empty(p.shape)
    # One compiled pass (the numpy version took 15 whole-array passes: 0.2-0.4 s at 1.3 MP).
    normals_kernel(p.reshape(p.shape[0], -1), n.reshape(p.shape[0], -1))
    return n


def discontinuity_mask(points: np.ndarray, *, max_jump_mm: float | None = None,
                       max_angle_deg: float = 80.0) -> np.ndarray:
    """Points to keep: not at a depth discontinuity and not seen at a grazing angle.

    Parameters
    ----------
    points : (H, W, 3) array
        Organised point cloud in mm (camera frame), NaN where invalid.
    max_jump_mm : float, optional
        A point is dropped when one of its 4-neighbours is farther than this
        (mm). Default: 5 x the median distance between valid 4-neighbours.
    max_angle_deg : float
        A point is dropped when the angle between its normal
        (:func:`organized_normals`) and the ray back to the camera exceeds this
        (degrees, in (0, 90]).

    Returns
    -------
    (H, W) bool numpy.ndarray
        True for valid points to keep; False for invalid (NaN) points, both
        sides of a jump and grazing points. Points whose normal cannot be
        computed (missing neighbour) are judged by the jump test only.

    Raises
    ------
    ValueError
        If ``points`` is not ``(H, W, 3)``, ``max_jump_mm`` is not positive or
        ``max_angle_deg`` is outside (0, 90].

    Notes
    -----
    Mixed pixels at occlusion edges and grazing surfaces carry the largest
    phase errors (thesis 5.x, shadowing in 2.1); this is the usual cleaning
    before meshing.

    One compiled pass over the cloud (``_kernels.clean_prepare_kernel``) makes the
    grazing test as ``(n . X)^2 < cos^2 |n|^2 |X|^2`` on the unnormalised
    central-difference normal (no root or division; it differs from comparing the
    angle only within a few ulp of the limit), stores each point's largest squared
    neighbour distance and gathers what the default threshold's exact median needs
    (the square root of the median squared distance; :func:`finite_median`'s
    bracket, taken from the distances of every 64th row, then the values inside it
    partitioned). A second, light pass compares the stored squares with the
    smallest square whose root exceeds the threshold, so it decides exactly as the
    distances would.

    Examples
    --------
    >>> v, u = np.mgrid[0:4, 0:6].astype(float)
    >>> z = np.where(u < 3, 100.0, 150.0)                  # a 50 mm step between columns 2 and 3
    >>> pts = np.stack([u, v, z], axis=-1)
    >>> discontinuity_mask(pts)[0].tolist()
    [True, True, False, False, True, True]
    """
    from fringescan.processing._kernels import clean_prepare_kernel, jump_keep_kernel

    p = np.ascontiguousarray(_check_organised(points))
    if not (0 < max_angle_deg <= 90):
        raise ValueError(f"max_angle_deg must lie in (0, 90], got {max_angle_deg}")
    if max_jump_mm is not None and (not np.isfinite(max_jump_mm) or max_jump_mm <= 0):
        raise ValueError(f"max_jump_mm must be finite and positive, got {max_jump_mm!r}")
    height, width = p.shape[:2]
    flat = p.reshape(height, 3 * width)  # the kernels' layout (constant stride 3)
    cos_max = float(np.cos(np.deg2rad(max_angle_deg)))
    nblocks = min(height, 64)
    max_q = np.empty((height, width))
    pre = np.empty((height, width), dtype=bool)

    def gather(c: float, r: float) -> tuple[int, int, np.ndarray]:
        counts = np.empty((nblocks, 3), dtype=np.int64)
        buf = np.empty(height * 2 * width if r > 0 else 1)
        clean_prepare_kernel(flat, c, r, cos_max, nblocks, counts, buf, max_q, pre)
        return _gathered(counts, buf, [b * height // nblocks * 2 * width
                                       for b in range(nblocks)])

    if max_jump_mm is None:
        # The median of the finite neighbour distances, exactly: the square root of the
        # median of their squares (monotonic), selected in the same pass that prepares
        # the jump and grazing tests, without storing the distances.
        # The bracket's sample: the distances of every step-th row (a 64th of them).
        step = max(1, height // 64)
        dr = np.diff(p[::step], axis=1)
        dc = p[step // 2 + 1::step] - p[step // 2:height - 1:step][:p[step // 2 + 1::step].shape[0]]
        sample = np.concatenate([(dr[..., 0] ** 2 + dr[..., 1] ** 2 + dr[..., 2] ** 2).ravel(),
                                 (dc[..., 0] ** 2 + dc[..., 1] ** 2 + dc[..., 2] ** 2).ravel()])
        order = _select_middle(sample, gather)
        if order is None:  # no two neighbours are both valid: nothing to compare with
            return np.all(np.isfinite(p), axis=-1)
        a, b = order
        med = math.sqrt(a) if a == b else 0.5 * (math.sqrt(a) + math.sqrt(b))
        max_jump_mm = 5.0 * med
    else:
        gather(-1.0, 0.0)  # no median needed: a bracket that holds no square
    keep = np.empty((height, width), dtype=bool)
    jump_keep_kernel(max_q, pre, _square_threshold(float(max_jump_mm)), keep)
    return keep


def _square_threshold(t: float) -> float:
    """The smallest float64 ``q`` with ``sqrt(q) > t``: ``sqrt(q) > t`` iff ``q >= it``.

    Lets a kernel compare squared distances with the threshold of the distances
    and decide exactly as comparing their (correctly rounded) square roots would.
    """
    q = t * t
    while q > 0.0 and math.sqrt(float(np.nextafter(q, 0.0))) > t:
        q = float(np.nextafter(q, 0.0))
    while not math.sqrt(q) > t:
        q = float(np.nextafter(q, np.inf))
    return q


def _gathered(counts: np.ndarray, buf: np.ndarray,
              starts: list[int]) -> tuple[int, int, np.ndarray]:
    """Totals of a bracket pass and its gathered values, joined from the blocks' slices."""
    parts = [buf[s:s + int(c)] for s, c in zip(starts, counts[:, 2], strict=True)]
    vals = np.concatenate(parts) if parts else np.empty(0)
    return int(counts[:, 0].sum()), int(counts[:, 1].sum()), vals


def _select_middle(sample: np.ndarray, gather) -> tuple[float, float] | None:
    """The middle order statistics of the finite values, exactly (Floyd-Rivest).

    ``gather(c, r)`` makes one parallel pass over all values and returns the count of
    finite values, the count of finite values below the bracket ``|q - c| <= r`` and
    the values in it (``_kernels._bracket_count``: an exact interval of float64
    values). The bracket is taken around the middle of ``sample`` (a subset) wide enough
    to hold the true middle in practice; the counts prove whether it does, and when
    not, a second pass gathers every finite value. Returns ``(a, b)``, the ``(n-1)//2``
    -th and ``n//2``-th smallest of the ``n`` finite values (equal for odd ``n``), so
    the median is ``a`` or ``(a + b) / 2``, as :func:`numpy.median` takes it; None
    when there is no finite value.
    """
    from fringescan.processing._kernels import FLOAT64_MAX

    s = sample[np.isfinite(sample)]
    m = s.size
    got = None
    if m >= 64:
        delta = m // 64 + 16  # 1.6 % of the values either side of the sample's middle
        j0, j1 = max(0, m // 2 - delta), min(m - 1, m // 2 + delta)
        part = np.partition(s, [j0, j1])
        lo, hi = float(part[j0]), float(part[j1])
        c, r = lo + 0.5 * (hi - lo), 0.5 * (hi - lo)
        if math.isfinite(c) and math.isfinite(r):
            n_fin, n_lo, vals = gather(c, r)
            i, j = (n_fin - 1) // 2, n_fin // 2
            if n_fin and n_lo <= i and j < n_lo + vals.size:
                got = (n_fin, n_lo, vals)
    if got is None:
        n_fin, n_lo, vals = gather(0.0, FLOAT64_MAX)  # every finite value
        if n_fin == 0:
            return None
        got = (n_fin, n_lo, vals)
    n_fin, n_lo, vals = got
    i, j = (n_fin - 1) // 2 - n_lo, n_fin // 2 - n_lo
    vals.partition([i, j] if j != i else i)
    return float(vals[i]), float(vals[j])


def finite_median(values: np.ndarray) -> float:
    """Median of the finite values of an array, exactly as ``np.median`` of them.

    Parameters
    ----------
    values : array_like
        Any shape, converted to float64; NaN and +-inf are left out.

    Returns
    -------
    float
        ``np.median(values[np.isfinite(values)])``, bit for bit; NaN when no value
        is finite.

    Notes
    -----
    A selection, not a sort: one parallel compiled pass counts the values below a
    bracket taken from a subsample and gathers those inside it (about 3 % of
    them), then ``np.partition`` of the gathered values; when the counts show
    that the middle lies outside the bracket, a second pass gathers every finite
    value (still exact). ``np.partition`` of the whole array is one thread.

    Examples
    --------
    >>> finite_median(np.array([3.0, np.nan, 1.0, 2.0, np.inf, 10.0]))
    2.5
    """
    from fringescan.processing._kernels import bracket_gather_kernel

    x = np.ascontiguousarray(np.asarray(values, dtype=np.float64).ravel())
    nblocks = max(1, min(64, x.size // 4096))
    starts = [b * x.size // nblocks for b in range(nblocks)]

    def gather(c: float, r: float) -> tuple[int, int, np.ndarray]:
        counts = np.empty((nblocks, 3), dtype=np.int64)
        buf = np.empty(x.size)
        bracket_gather_kernel(x, c, r, nblocks, counts, buf)
        return _gathered(counts, buf, starts)

    order = _select_middle(x[::max(1, x.size // 65536)], gather)
    if order is None:
        return float("nan")
    a, b = order
    return a if a == b else 0.5 * (a + b)


def points_to_cloud(points: np.ndarray, valid: np.ndarray | None = None,
                    attributes: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Flatten an organised cloud to arrays of its valid points.

    Parameters
    ----------
    points : (H, W, 3) array
        Organised point cloud in mm, NaN where invalid.
    valid : (H, W) bool array, optional
        Points to keep; combined (AND) with the points' finiteness.
    attributes : dict of str to (H, W) or (H, W, k) arrays, optional
        Per-pixel attributes to carry along, e.g. ``{"normals": n,
        "modulation": b}``; names ``"points"`` and ``"index"`` are reserved.

    Returns
    -------
    dict
        ``"points"`` (M, 3), ``"index"`` (M,) int64 flat pixel index
        ``v * W + u``, and each attribute as (M,) or (M, k).

    Raises
    ------
    ValueError
        On a shape mismatch or a reserved attribute name.

    Notes
    -----
    Keeps the pixel index so results can be mapped back onto the image.

    Examples
    --------
    >>> pts = np.array([[[0.0, 0, 1], [np.nan, 0, 1]], [[1.0, 1, 1], [2.0, 2, 2]]])
    >>> c = points_to_cloud(pts, attributes={"gray": np.arange(4.0).reshape(2, 2)})
    >>> c["index"].tolist(), c["gray"].tolist()
    ([0, 2, 3], [0.0, 2.0, 3.0])
    """
    p = _check_organised(points)
    hw = p.shape[:2]
    keep = np.all(np.isfinite(p), axis=-1)
    if valid is not None:
        v = np.asarray(valid)
        if v.shape != hw:
            raise ValueError(f"valid must have shape {hw}, got {v.shape}")
        keep &= v.astype(bool)
    index = np.flatnonzero(keep.ravel())
    out: dict[str, np.ndarray] = {"points": p.reshape(-1, 3)[index],
                                  "index": index.astype(np.int64)}
    for name, arr in (attributes or {}).items():
        if name in ("points", "index"):
            raise ValueError(f"attribute name {name!r} is reserved")
        a = np.asarray(arr)
        if a.shape[:2] != hw or a.ndim not in (2, 3):
            raise ValueError(f"attribute {name!r} must have shape {hw} or {hw + ('k',)}, "
                             f"got {a.shape}")
        out[name] = a.reshape((hw[0] * hw[1],) + a.shape[2:])[index]
    return out
