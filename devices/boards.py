"""Rendered calibration boards: a posed, textured chessboard in the virtual rig.

A board is a flat rectangle (two triangles) in front of the camera; its
chessboard texture is an albedo function of the surface point, box-filtered
over about one camera pixel so that the corners are not aliased. Because the
texture is point-symmetric about every inner corner, a symmetric filter leaves
the corner exactly where it is, which is what a calibration test needs: the
true corner pixels are the true camera's projection of the board corners.

:func:`capture_board_pose` renders what a calibration capture records at one
pose: the board under full white (for corner detection) and horizontal and
vertical phase-shifted fringes at several periods, decoded to the projector
coordinates ``u_p, v_p`` of every camera pixel (temporal unwrapping from a
single-fringe period).

Frames: the rig's object frame is the world (camera) frame shifted to the
turntable axis point; the board pose ``(R, t)`` maps board coordinates (mm,
z = 0 on the board) to the camera frame, ``X_cam = R X_board + t``, as
``cv2.solvePnP`` and ``cv2.calibrateCamera`` report it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.processing.calibration import Board

__all__ = ["board_albedo", "board_mesh", "board_rig", "board_poses", "capture_board_pose",
           "ball_bar_mesh", "measure_points", "acceptance_test", "ACCEPTANCE_LIMITS_MM"]

#: Example maximum permissible errors (mm) of the VDI/VDE 2634-2 acceptance
#: test for a sensor of this class (500 x 400 mm field at 1.1 m, per-point
#: noise ~0.04 mm): form ranges (PF, F) of ~10 sigma over tens of thousands of
#: points, size and spacing errors (PS, SD) of 0.05 % of the 200 mm bar.
ACCEPTANCE_LIMITS_MM = {"PF": 0.4, "PS": 0.1, "SD": 0.1, "F": 0.4}


def _extent(board: Board, margin_squares: float) -> tuple[float, float, float, float]:
    s = board.square_mm
    cols, rows = board.pattern_size
    m = (1.0 + margin_squares) * s
    return -m, (cols - 1) * s + m, -m, (rows - 1) * s + m


def board_albedo(board: Board, R: np.ndarray, t: np.ndarray, *,
                 axis_point: Sequence[float], pixel_mm: float, low: float = 0.1,
                 high: float = 0.9, margin_squares: float = 1.0
                 ) -> Callable[[np.ndarray], np.ndarray]:
    """Albedo texture of a posed chessboard, as the virtual rig's ``albedo=`` callable.

    Parameters
    ----------
    board : Board
        A chessboard (``kind="chessboard"``); ``pattern_size`` inner corners.
    R, t : (3, 3) and (3,) arrays
        Board pose ``X_cam = R X_board + t`` (mm).
    axis_point : (3,) floats
        The rig's turntable axis point (its object-frame origin, at angle 0).
    pixel_mm : float
        Width of the box filter on the board (mm), about one camera pixel.
    low, high : float
        Albedo of the black and white squares (and ``high`` for the margin).
    margin_squares : float
        White border beyond the outer squares, in squares.

    Returns
    -------
    callable
        ``f(object points (n, 3)) -> (n,)`` albedo in [low, high].

    Raises
    ------
    ValueError
        Not a chessboard, or a non-positive ``pixel_mm``.

    Notes
    -----
    The checker is ``(1 + S(x) S(y)) / 2`` with square waves ``S``; a box
    filter of width ``w`` is separable, so its result is the product of the
    filtered 1-D waves ``S_w(x) = sign(sin(pi x / s)) min(1, 2 d(x) / w)``,
    ``d`` the distance to the nearest line ``x = k s``.

    Examples
    --------
    >>> f = board_albedo(Board((3, 2), 10.0), np.eye(3), [0, 0, 100.0], axis_point=(0, 0, 0),
    ...                  pixel_mm=1.0)
    >>> f(np.array([[5.0, 5.0, 100.0], [15.0, 5.0, 100.0], [0.0, 0.0, 100.0]])).round(9).tolist()
    [0.9, 0.1, 0.5]
    """
    if board.kind != "chessboard":
        raise ValueError(f"only chessboards can be rendered, got a {board.kind} board")
    if not pixel_mm > 0:
        raise ValueError(f"pixel_mm must be > 0, got {pixel_mm}")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    c = np.asarray(axis_point, np.float64).reshape(3)
    s = board.square_mm
    x0, x1, y0, y1 = _extent(board, 0.0)  # the outer squares' outline
    w = float(pixel_mm)

    def wave(x: np.ndarray) -> np.ndarray:
        d = np.abs(x / s - np.round(x / s)) * s
        return np.sign(np.sin(np.pi * x / s)) * np.minimum(1.0, 2.0 * d / w)

    def inside(x: np.ndarray, a: float, b: float) -> np.ndarray:
        # box-filtered indicator of [a, b]
        return np.clip((x - a) / w + 0.5, 0, 1) * np.clip((b - x) / w + 0.5, 0, 1)

    def texture(points: np.ndarray) -> np.ndarray:
        Xb = (np.asarray(points, np.float64) + c - t) @ R  # R^T (X_cam - t)
        x, y = Xb[:, 0], Xb[:, 1]
        # squares: (1 - S S) / 2 is 1 on the black squares; the corner square
        # at the origin's lower-left (x < 0, y < 0) is black
        black = 0.5 * (1.0 - wave(x) * wave(y)) * inside(x, x0, x1) * inside(y, y0, y1)
        return high - (high - low) * black

    return texture


def board_mesh(board: Board, R: np.ndarray, t: np.ndarray, *, axis_point: Sequence[float],
               margin_squares: float = 1.0) -> Any:
    """A flat rectangle (2 triangles) covering the board and its margin, in the rig's object frame.

    Parameters
    ----------
    board : Board
    R, t : pose ``X_cam = R X_board + t`` (mm)
    axis_point : (3,) floats
        The rig's turntable axis point.
    margin_squares : float
        Border beyond the outer squares, in squares.

    Returns
    -------
    open3d.geometry.TriangleMesh

    Examples
    --------
    >>> m = board_mesh(Board((3, 2), 10.0), np.eye(3), [0, 0, 100.0], axis_point=(0, 0, 100.0))
    >>> np.asarray(m.vertices).min(0).tolist(), len(m.triangles)
    ([-20.0, -20.0, 0.0], 2)
    """
    import open3d as o3d

    x0, x1, y0, y1 = _extent(board, margin_squares)
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)
    V = corners @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3) \
        - np.asarray(axis_point, np.float64)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                     o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))
    return mesh


def board_rig(board: Board, R: np.ndarray, t: np.ndarray, config: RigConfig | None = None, *,
              rng: int | np.random.Generator | None = None, low: float = 0.1,
              high: float = 0.9, filter_px: float = 4.0) -> VirtualRig:
    """A :class:`VirtualRig` whose scene is the posed board.

    Parameters
    ----------
    board : Board
    R, t : board pose ``X_cam = R X_board + t`` (mm)
    config : RigConfig, optional
    rng : seed or Generator, optional
        Sensor noise.
    low, high : float
        Black and white albedo.
    filter_px : float
        Width of the texture's box filter in camera pixels at the board's
        depth: the camera samples the albedo at one point per pixel, so edges
        narrower than a few pixels alias, and aliased edges move the detected
        corners by ~0.1 px; 4 px keeps them at ~0.02 px RMS (the shot-noise level).

    Returns
    -------
    VirtualRig

    Examples
    --------
    >>> cfg = RigConfig(camera_size=(64, 48), camera_f_px=2835.0 / 20)
    >>> rig = board_rig(Board((9, 7), 30.0), np.eye(3), [-120.0, -90.0, 1100.0], cfg, rng=0)
    >>> bool(rig.ground_truth().mask[24, 32])
    True
    """
    cfg = RigConfig() if config is None else config
    pixel_mm = filter_px * float(np.asarray(t, np.float64).reshape(3)[2]) / cfg.camera_f_px
    albedo = board_albedo(board, R, t, axis_point=cfg.turntable_axis_point_mm,
                          pixel_mm=pixel_mm, low=low, high=high)
    mesh = board_mesh(board, R, t, axis_point=cfg.turntable_axis_point_mm)
    return VirtualRig(mesh, cfg, albedo=albedo, rng=rng)


def board_poses(board: Board, n: int, *, distance_mm: tuple[float, float] = (1000.0, 1200.0),
                tilt_deg: float = 30.0, rng: int | np.random.Generator | None = None
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses for a calibration series: tilted up to ``tilt_deg``, centred on the axis.

    Parameters
    ----------
    board : Board
    n : int
        Number of poses (>= 1).
    distance_mm : (float, float)
        Range of the board centre's depth (mm).
    tilt_deg : float
        Largest tilt about the board's x and y axes (degrees); the poses cycle
        through tilts in the four directions so that the focal length and the
        principal point are well separated (Zhang 2000).
    rng : seed or Generator
        Random in-plane rotation (+-10 degrees), lateral offset (+-40 mm) and depth.

    Returns
    -------
    list of (R (3, 3), t (3,))
        ``X_cam = R X_board + t``.

    Examples
    --------
    >>> p = board_poses(Board((9, 7), 30.0), 3, rng=0)
    >>> len(p), bool(np.allclose(p[0][0] @ p[0][0].T, np.eye(3)))
    (3, True)
    """
    import cv2

    g = np.random.default_rng(rng)
    cols, rows = board.pattern_size
    centre = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * board.square_mm
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1), (0.7, 0.7), (-0.7, 0.7), (-0.7, -0.7), (0.7, -0.7)]
    out = []
    for i in range(int(n)):
        dx, dy = dirs[i % len(dirs)]
        amp = np.deg2rad(tilt_deg) * (1.0 if i < len(dirs) else 0.6)
        if i == int(n) - 1 and n > 4:
            amp = 0.0  # one fronto-parallel view
        rv = np.array([amp * dx, amp * dy, np.deg2rad(g.uniform(-10, 10))])
        R = cv2.Rodrigues(rv)[0]
        z = g.uniform(*distance_mm)
        c = np.array([g.uniform(-40, 40), g.uniform(-40, 40), z])
        out.append((R, c - R @ centre))
    return out


def capture_board_pose(rig: VirtualRig, *, periods_px: Sequence[float] = (2048.0, 256.0, 32.0),
                       n_steps: int = 8) -> dict:
    """Render a calibration capture at one pose and decode the projector coordinates.

    Parameters
    ----------
    rig : VirtualRig
        A rig showing the board (:func:`board_rig`).
    periods_px : sequence of float
        Fringe periods, coarse to fine; the first must cover the projector
        (>= its width and height).
    n_steps : int
        Phase steps per period.

    Returns
    -------
    dict
        ``white`` (H, W) float64 (board under full white), ``u``, ``v`` (H, W)
        projector column and row (px, NaN where not decoded),
        ``modulation`` (H, W) of the finest vertical fringes (counts).

    Raises
    ------
    ValueError
        If the coarsest period is shorter than the projector.

    Notes
    -----
    N-step phase (thesis Eq. 3.20) per period and axis, temporal unwrapping
    (Eq. 3.24), ``u_p = Phi P / (2 pi)``.
    """
    from fringescan.processing.geometry import projector_from_phase
    from fringescan.processing.patterns import fringe_patterns
    from fringescan.processing.phase import phase_from_equal_steps
    from fringescan.processing.unwrap import unwrap_temporal

    cfg = rig.config
    wp, hp = cfg.projector_size
    if periods_px[0] < max(wp, hp):
        raise ValueError(f"the coarsest period {periods_px[0]} px must cover the projector "
                         f"({wp} x {hp} px)")
    white = rig.render(np.ones((hp, wp))).astype(np.float64)
    out: dict = {"white": white}
    for axis, extent, key in (("x", wp, "u"), ("y", hp, "v")):
        phases, mod = [], None
        for P in periods_px:
            pats = fringe_patterns(P, n_steps, size=cfg.projector_size, axis=axis)
            res = phase_from_equal_steps(rig.render_sequence(pats).astype(np.float64))
            phases.append(res.wrapped_phase)
            mod = res.modulation
        valid = mod > 0.05 * white.max()
        un = unwrap_temporal(phases, periods_px, extent_px=extent, mask=valid)
        coord = projector_from_phase(un.unwrapped_phase, periods_px[-1])
        coord[un.ambiguous] = np.nan
        out[key] = coord
        if key == "u":
            out["modulation"] = mod
    return out


# --------------------------------------------------------------------------- acceptance test
def ball_bar_mesh(sphere_radius_mm: float = 25.0, distance_mm: float = 200.0,
                  direction: Sequence[float] = (1.0, 0.0, 0.0)) -> Any:
    """Two spheres (a ball bar) centred on the object-frame origin along ``direction``.

    Parameters
    ----------
    sphere_radius_mm : float
        Radius of both spheres (mm); the built-in 50 mm sphere scaled.
    distance_mm : float
        Centre distance (mm), > 2 radii.
    direction : (3,) floats
        Bar direction (object frame, normalised here).

    Returns
    -------
    open3d.geometry.TriangleMesh

    Raises
    ------
    ValueError
        Overlapping spheres or a zero direction.

    Examples
    --------
    >>> m = ball_bar_mesh(25.0, 200.0)
    >>> np.asarray(m.get_max_bound()).round(6).tolist()
    [125.0, 25.0, 25.0]
    """
    from fringescan.devices.virtual import load_mesh

    d = np.asarray(direction, np.float64)
    if np.linalg.norm(d) == 0:
        raise ValueError("direction must be non-zero")
    d = d / np.linalg.norm(d)
    if not distance_mm > 2 * sphere_radius_mm:
        raise ValueError(f"the spheres overlap: distance {distance_mm} <= 2 x {sphere_radius_mm}")
    a = load_mesh("sphere", scale=sphere_radius_mm / 50.0)
    b = load_mesh("sphere", scale=sphere_radius_mm / 50.0)
    a.translate(-0.5 * distance_mm * d)
    b.translate(0.5 * distance_mm * d)
    return a + b


def measure_points(rig: VirtualRig, camera: Any, projector: Any, *,
                   periods_px: Sequence[float] = (2048.0, 256.0, 32.0), n_steps: int = 8
                   ) -> np.ndarray:
    """Measure the rig's object with a given calibration: organised points (H, W, 3) mm.

    Parameters
    ----------
    rig : VirtualRig
    camera, projector : PinholeModel
        The calibration to triangulate with (e.g. from rendered boards).
    periods_px, n_steps
        As :func:`capture_board_pose`.

    Returns
    -------
    (H, W, 3) float64
        NaN where not decoded or not lit.

    Notes
    -----
    Vertical fringes, temporal unwrapping, camera-ray / projector-column-plane
    triangulation (:func:`fringescan.processing.geometry.triangulate`).
    """
    from fringescan.processing.geometry import triangulate

    cap = capture_board_pose(rig, periods_px=periods_px, n_steps=n_steps)
    return triangulate(camera, projector, cap["u"], mask=rig.ground_truth().mask).points


def acceptance_test(camera: Any, projector: Any, config: RigConfig | None = None, *,
                    limits: dict | None = None, rng: int | np.random.Generator | None = None,
                    progress: Any = None) -> list:
    """VDI/VDE 2634-2 style acceptance test of a calibration on the virtual rig.

    Parameters
    ----------
    camera, projector : PinholeModel
        The calibration under test (not the rig's true models).
    config : RigConfig, optional
        The rig (its size must match ``camera.size``).
    limits : dict, optional
        ``{"PF", "PS", "SD", "F"}`` limits in mm (default :data:`ACCEPTANCE_LIMITS_MM`).
    rng : seed or Generator
    progress : Progress, optional

    Returns
    -------
    list of :class:`fringescan.processing.uncertainty.AcceptanceRow`
        PF and PS on the 100 mm sphere, SD on a 200 mm ball bar (25 mm balls)
        in 3 orientations (horizontal, diagonal, in depth), F on the
        400 x 400 mm plane.

    Raises
    ------
    ValueError
        A camera size that does not match the rig, or unknown limit names.

    Notes
    -----
    Guideline VDI/VDE 2634 Part 2 (2012). The spheres are the built-in
    20,480-triangle icosphere, whose facets sag by ~0.009 mm (50 mm radius):
    the rendered sphere is that much smaller than nominal, which PS includes.
    """
    from fringescan.processing.progress import check_cancelled, ensure_progress
    from fringescan.processing.uncertainty import (
        AcceptanceRow,
        flatness_error,
        probing_errors,
        sphere_spacing_error,
    )

    cfg = RigConfig() if config is None else config
    if tuple(camera.size) != cfg.camera_size:
        raise ValueError(f"the calibration is for a {camera.size[0]}x{camera.size[1]} camera, "
                         f"the rig's is {cfg.camera_size[0]}x{cfg.camera_size[1]}")
    lim = dict(ACCEPTANCE_LIMITS_MM)
    if limits:
        unknown = set(limits) - set(lim)
        if unknown:
            raise ValueError(f"unknown limits {sorted(unknown)}; known: {sorted(lim)}")
        lim.update({k: float(v) for k, v in limits.items()})
    prog = ensure_progress(progress)
    g = np.random.default_rng(rng)
    rows = []
    steps = 5
    prog.update(0.0, "sphere")
    pts = measure_points(VirtualRig("sphere", cfg, rng=g), camera, projector)
    pf, ps = probing_errors(pts, 100.0)
    rows += [AcceptanceRow("PF probing error, form (100 mm sphere)", pf, lim["PF"]),
             AcceptanceRow("PS probing error, size (100 mm sphere)", ps, lim["PS"])]
    for i, (name, d) in enumerate((("horizontal", (1, 0, 0)), ("diagonal", (1, -1, 0)),
                                   ("in depth", (1, 0, -1)))):
        check_cancelled(prog)
        prog.update((i + 1) / steps, f"ball bar {name}")
        dn = np.asarray(d, np.float64) / np.linalg.norm(d)
        rig = VirtualRig(ball_bar_mesh(25.0, 200.0, dn), cfg, rng=g)
        pts = measure_points(rig, camera, projector)
        gt = rig.ground_truth().points
        side = np.einsum("hwk,k->hw", gt - np.asarray(cfg.turntable_axis_point_mm), dn) > 0
        sd = sphere_spacing_error(pts[~side], pts[side], 200.0)
        rows.append(AcceptanceRow(f"SD sphere spacing, 200 mm bar {name}", sd, lim["SD"]))
    check_cancelled(prog)
    prog.update(4 / steps, "plane")
    pts = measure_points(VirtualRig("plane", cfg, rng=g), camera, projector)
    rows.append(AcceptanceRow("F flatness (400 x 400 mm plane)", flatness_error(pts), lim["F"]))
    prog.update(1.0, "done")
    return rows
