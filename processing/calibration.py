"""Camera, stereo and projector-camera calibration from board images (OpenCV).

The camera is calibrated from views of a planar target (chessboard or circle
grid; Zhang 2000 through ``cv2.calibrateCamera``); two cameras, or a camera and
a projector, by ``cv2.stereoCalibrate`` with the intrinsics held fixed. The
projector is an inverse camera (Zhang & Huang 2006): every board corner seen
by the camera is mapped into projector pixels through the decoded structured
light around it, by a local homography (Moreno & Taubin 2012) or by direct
interpolation of continuous phase maps, and the projector is then calibrated
like a camera from those "projector images" of the board.

Every view that cannot be used is *rejected with a reason* (which image, why),
and the results keep per-view and per-corner residuals so that a bad view can
be found. :func:`check_calibration` checks a calibration against images of a
board: it compares the depth at which the calibrated rig triangulates each
board with the camera's own ``solvePnP`` depth and reports the reprojection
errors, in text a user can read.

Conventions (``docs/CONVENTIONS.md``): mm, pixel centres at integers, the
projector's ``(R, T)`` maps camera-frame points into the projector frame
(``X_p = R X_c + T``, as ``cv2.stereoCalibrate`` returns it).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fringescan.processing.camera import PinholeModel

__all__ = [
    "Board",
    "BoardDetection",
    "CameraCalibration",
    "StereoCalibration",
    "GrayCodeDecode",
    "ProcamView",
    "ProcamCalibration",
    "CalibrationCheck",
    "detect_board",
    "calibrate_camera",
    "calibrate_camera_from_images",
    "calibrate_stereo",
    "calibrate_two_cameras_from_images",
    "decode_gray_code_pairs",
    "projector_corners_homography",
    "projector_corners_interpolate",
    "make_procam_view",
    "calibrate_procam",
    "check_calibration",
    "read_opencv_procam_xml",
    "write_camera_calibration",
    "TurntableAxis",
    "board_poses_from_corners",
    "estimate_turntable_axis",
]

#: Fewest board views for a camera calibration: Zhang's method needs >= 3
#: views of a plane for the 5 intrinsics without constraints.
MIN_VIEWS = 3

_BOARD_KINDS = ("chessboard", "circles", "acircles", "charuco")


# --------------------------------------------------------------------------- board
@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    Parameters
    ----------
    pattern_size : (int, int)
        ``(columns, rows)`` of *inner* corners (chessboard) or of circles.
    square_mm : float
        Edge of one square (chessboard) or the circle spacing, mm (> 0).
    kind : {"chessboard", "circles", "acircles", "charuco"}
        Chessboard, symmetric or asymmetric circle grid, or ChArUco board
        (``pattern_size + 1`` squares, ArUco markers in the white squares;
        partial views are usable).
    marker_mm : float, optional
        ChArUco marker edge (mm); default 0.75 of the square.
    dictionary : str
        ChArUco marker dictionary, a ``cv2.aruco`` name (default ``"DICT_4X4_50"``).

    Raises
    ------
    ValueError
        On a pattern smaller than 2 x 2, a non-positive size, an unknown kind
        or dictionary, or a marker that does not fit its square.

    Examples
    --------
    >>> b = Board((9, 6), 25.0)
    >>> b.object_points().shape, b.object_points()[10].tolist()
    ((54, 3), [25.0, 25.0, 0.0])
    """

    pattern_size: tuple[int, int]
    square_mm: float
    kind: str = "chessboard"
    marker_mm: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        ps = tuple(int(v) for v in self.pattern_size)
        if len(ps) != 2 or min(ps) < 2:
            raise ValueError(f"pattern_size must be (columns, rows) of inner corners, each >= 2, "
                             f"got {self.pattern_size}")
        object.__setattr__(self, "pattern_size", ps)
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"square_mm must be finite and > 0, got {self.square_mm}")
        object.__setattr__(self, "square_mm", float(self.square_mm))
        if self.kind not in _BOARD_KINDS:
            raise ValueError(f"kind must be one of {_BOARD_KINDS}, got {self.kind!r}")
        if self.kind == "charuco":
            m = 0.75 * self.square_mm if self.marker_mm is None else float(self.marker_mm)
            if not 0 < m < self.square_mm:
                raise ValueError(f"marker_mm must lie in (0, square_mm = {self.square_mm}), "
                                 f"got {m}")
            object.__setattr__(self, "marker_mm", m)
            import cv2

            if not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. "
                                 f"DICT_4X4_50, DICT_5X5_100)")

    def charuco(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco board."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        cols, rows = self.pattern_size
        return cv2.aruco.CharucoBoard((cols + 1, rows + 1), self.square_mm, self.marker_mm, d)

    @property
    def n_points(self) -> int:
        """Number of corners (circles) on the board."""
        return self.pattern_size[0] * self.pattern_size[1]

    def object_points(self) -> np.ndarray:
        """Board points ``(N, 3)`` float64 in the board frame (mm, z = 0), OpenCV order.

        Row-major over the rows: point ``i = r * columns + c`` at
        ``(c * s, r * s, 0)`` (asymmetric grids: ``((2 c + r % 2) * s, r * s, 0)``).
        """
        cols, rows = self.pattern_size
        r, c = np.divmod(np.arange(cols * rows), cols)
        x = (2 * c + r % 2) if self.kind == "acircles" else c
        return np.stack([x * self.square_mm, r * self.square_mm,
                         np.zeros(cols * rows)], axis=1).astype(np.float64)


class BoardDetection(NamedTuple):
    """Result of :func:`detect_board` for one image.

    Attributes
    ----------
    name : str
        The image's name (file name or index), for messages.
    found : bool
        True if all corners were found.
    corners : (N, 2) float64 or None
        Corner positions in pixels (OpenCV order), None if not found.
    reason : str
        Why the board was not found ("" if found).
    ids : (N,) int64 or None
        Indices into ``Board.object_points()`` of the corners (partial ChArUco
        views); None when all corners are found in order.
    """

    name: str
    found: bool
    corners: np.ndarray | None
    reason: str
    ids: np.ndarray | None = None


def _to_uint8(image: np.ndarray, name: str) -> np.ndarray:
    im = np.asarray(image)
    if im.ndim == 3 and im.shape[2] in (3, 4):
        import cv2

        im = cv2.cvtColor(im.astype(np.float32) if im.dtype != np.uint8 else im,
                          cv2.COLOR_BGR2GRAY if im.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if im.ndim != 2 or min(im.shape) < 8:
        raise ValueError(f"{name}: a board image must be a 2-D gray image of at least 8 x 8 px, "
                         f"got shape {np.shape(image)}")
    if im.dtype == np.uint8:
        return im
    f = im.astype(np.float64)
    if not np.all(np.isfinite(f)):
        raise ValueError(f"{name}: the image contains NaN or inf")
    lo, hi = float(f.min()), float(f.max())
    if hi <= lo:
        return np.zeros(f.shape, np.uint8)
    return np.round((f - lo) * (255.0 / (hi - lo))).astype(np.uint8)


def _why_not_found(im8: np.ndarray, board: Board) -> str:
    lo, hi = np.percentile(im8, [1, 99])
    saturated = float(np.mean(im8 >= 254))
    cols, rows = board.pattern_size
    what = (f"no {cols} x {rows} inner-corner chessboard" if board.kind == "chessboard"
            else f"no {cols} x {rows} {board.kind} grid")
    if hi - lo < 20:
        return (f"{what} found: the image has almost no contrast (1st-99th percentile "
                f"{lo:.0f}..{hi:.0f} of 255); check the exposure and the lighting")
    if saturated > 0.2:
        return (f"{what} found: {100 * saturated:.0f} % of the pixels are saturated; "
                f"lower the exposure")
    return (f"{what} found: the board may be partly outside the image, blurred or seen too "
            f"obliquely, or the pattern size is wrong (count inner corners, not squares)")


def _min_spacing(c: np.ndarray) -> float:
    p = np.asarray(c, np.float64).reshape(-1, 2)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


def detect_board(image: np.ndarray, board: Board, *, name: str = "image", refine: bool = True,
                 subpix_window: int = 11, subpix_eps: float = 0.1,
                 subpix_iterations: int = 30, flags: int = 0) -> BoardDetection:
    """Find the corners (or circle centres) of a board in one image.

    Parameters
    ----------
    image : (H, W) array
        Gray image, 8-bit (used as is) or any other dtype (stretched to 8 bits
        for detection; the sub-pixel refinement runs on the same 8-bit image).
    board : Board
        The target.
    name : str
        The image's name, used in the rejection reason and errors.
    refine : bool
        Refine chessboard corners with ``cv2.cornerSubPix``.
    subpix_window : int
        Half size of the ``cornerSubPix`` search window (px); 11 as in OpenCV's
        calibration sample.
    subpix_eps : float
        Stop the refinement when a corner moves less than this (px). 0.1 px
        and 30 iterations are the settings of OpenCV's calibration sample that
        produced ``left_intrinsics.yml``.
    subpix_iterations : int
        Maximum refinement iterations.
    flags : int
        ``cv2.findChessboardCorners`` / ``cv2.findCirclesGrid`` flags (0: the
        sample's effective setting).

    Returns
    -------
    BoardDetection
        ``found`` False with a ``reason`` if the board is not found.

    Raises
    ------
    ValueError
        If ``image`` is not a 2-D (or BGR) image of at least 8 x 8 px or holds NaN.

    Notes
    -----
    Chessboards: ``cv2.findChessboardCorners`` then ``cv2.cornerSubPix``
    (Zhang 2000; Bouguet's toolbox). Circle grids: ``cv2.findCirclesGrid``.
    ChArUco: ``cv2.aruco.CharucoDetector`` (at least 6 corners; ``ids`` says
    which), refined by ``cornerSubPix`` with the window capped at a quarter of
    the corner spacing (the markers must stay outside it).

    References
    ----------
    Z. Zhang, "A flexible new technique for camera calibration", IEEE PAMI
    22 (2000) 1330-1334.

    Examples
    --------
    >>> import cv2
    >>> img = np.kron((np.indices((7, 10)).sum(0) % 2) * 200 + 30, np.ones((20, 20)))
    >>> img = cv2.copyMakeBorder(img.astype(np.uint8), 20, 20, 20, 20, cv2.BORDER_CONSTANT,
    ...                          value=230)
    >>> det = detect_board(img, Board((9, 6), 20.0))
    >>> det.found, det.corners.shape
    (True, (54, 2))
    >>> detect_board(np.zeros((100, 100)), Board((9, 6), 20.0), name="dark.png").reason[:30]
    'no 9 x 6 inner-corner chessboa'
    """
    import cv2

    im8 = _to_uint8(image, name)
    if board.kind == "charuco":
        det = cv2.aruco.CharucoDetector(board.charuco())
        cc, ci, mc, _ = det.detectBoard(im8)
        n = 0 if ci is None else len(ci)
        if n < 6:
            nm = 0 if mc is None else len(mc)
            return BoardDetection(name, False, None,
                                  f"only {n} ChArUco corners found ({nm} markers; need >= 6): "
                                  f"check the dictionary ({board.dictionary}), the board size "
                                  f"and the focus")
        cc = np.asarray(cc, np.float32).reshape(-1, 1, 2)
        if refine:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, int(subpix_iterations),
                    float(subpix_eps))
            win = max(2, min(int(subpix_window), int(0.25 * _min_spacing(cc))))
            cc = cv2.cornerSubPix(im8, cc, (win, win), (-1, -1), crit)
        return BoardDetection(name, True, np.asarray(cc, np.float64).reshape(-1, 2), "",
                              np.asarray(ci, np.int64).ravel())
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCorners(im8, board.pattern_size, flags=int(flags))
        if ok and refine:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, int(subpix_iterations),
                    float(subpix_eps))
            corners = cv2.cornerSubPix(im8, corners, (int(subpix_window), int(subpix_window)),
                                       (-1, -1), crit)
    else:
        grid = cv2.CALIB_CB_SYMMETRIC_GRID if board.kind == "circles" \
            else cv2.CALIB_CB_ASYMMETRIC_GRID
        ok, corners = cv2.findCirclesGrid(im8, board.pattern_size, flags=grid | int(flags))
    if not ok or corners is None:
        return BoardDetection(name, False, None, _why_not_found(im8, board))
    return BoardDetection(name, True, np.asarray(corners, np.float64).reshape(-1, 2), "")


# --------------------------------------------------------------------------- camera
@dataclass
class CameraCalibration:
    """Intrinsics of one camera (or projector) and the residuals behind them.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsic matrix (px).
    dist : (5,) float64
        OpenCV distortion ``k1 k2 p1 p2 k3``.
    size : (int, int)
        Image ``(width, height)`` px.
    rms : float
        RMS reprojection error over all corners (px), as ``cv2.calibrateCamera``.
    per_view_rms : (n_views,) float64
        RMS reprojection error of each used view (px).
    residuals : list of (N_i, 2) float64
        Per-corner residual ``projected - observed`` (px) of each used view.
    rvecs, tvecs : (n_views, 3) float64
        Board poses (Rodrigues vector; translation in mm): ``X_cam = R X_board + t``.
    names : list of str
        Names of the used views.
    rejected : dict
        ``{name: reason}`` of the views left out.
    """

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    rms: float
    per_view_rms: np.ndarray
    residuals: list
    rvecs: np.ndarray
    tvecs: np.ndarray
    names: list
    rejected: dict = field(default_factory=dict)

    def model(self) -> PinholeModel:
        """The calibrated device as a :class:`PinholeModel` at the world origin."""
        return PinholeModel(K=self.K.copy(), size=self.size, dist=self.dist.copy())

    def summary(self) -> str:
        """A few lines a user can read: focal lengths, principal point, RMS, worst views."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        lines = [f"{len(self.names)} views, RMS {self.rms:.3f} px; fx {fx:.2f} fy {fy:.2f} px, "
                 f"principal point ({cx:.1f}, {cy:.1f}) px, dist "
                 + " ".join(f"{v:.4g}" for v in self.dist)]
        order = np.argsort(self.per_view_rms)[::-1][:3]
        lines.append("worst views: " + ", ".join(
            f"{self.names[i]} {self.per_view_rms[i]:.3f} px" for i in order))
        for n, r in self.rejected.items():
            lines.append(f"rejected {n}: {r}")
        return "\n".join(lines)


def _check_points(object_points: Sequence, image_points: Sequence, names: Sequence[str]
                  ) -> tuple[list, list]:
    if len(object_points) != len(image_points) or len(names) != len(image_points):
        raise ValueError(f"object_points ({len(object_points)}), image_points "
                         f"({len(image_points)}) and names ({len(names)}) must have one entry "
                         f"per view")
    objs, imgs = [], []
    for n, o, p in zip(names, object_points, image_points, strict=True):
        o = np.asarray(o, np.float64).reshape(-1, 3)
        p = np.asarray(p, np.float64).reshape(-1, 2)
        if len(o) != len(p):
            raise ValueError(f"view {n}: {len(o)} object points but {len(p)} image points")
        if len(o) < 4:
            raise ValueError(f"view {n}: {len(o)} points, a board pose needs at least 4")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(p))):
            raise ValueError(f"view {n}: points contain NaN or inf")
        objs.append(o.astype(np.float32))
        imgs.append(p.astype(np.float32))
    return objs, imgs


def _residuals(objs: list, imgs: list, rvecs, tvecs, K, dist) -> list:
    import cv2

    out = []
    for o, p, r, t in zip(objs, imgs, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o.astype(np.float64), np.asarray(r, np.float64),
                                    np.asarray(t, np.float64), K, dist)
        out.append(proj.reshape(-1, 2) - p.astype(np.float64))
    return out


def calibrate_camera(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray],
                     image_size: tuple[int, int], *, names: Sequence[str] | None = None,
                     flags: int = 0, K_init: np.ndarray | None = None,
                     rejected: dict | None = None, min_views: int = MIN_VIEWS
                     ) -> CameraCalibration:
    """Intrinsics from point correspondences of several board views (``cv2.calibrateCamera``).

    Parameters
    ----------
    object_points : sequence of (N_i, 3) arrays
        Board points of each view (mm, board frame).
    image_points : sequence of (N_i, 2) arrays
        Their observed pixels.
    image_size : (int, int)
        ``(width, height)`` of the images (px).
    names : sequence of str, optional
        View names for messages (default ``view 0``, ``view 1``...).
    flags : int
        ``cv2.calibrateCamera`` flags (e.g. ``cv2.CALIB_FIX_ASPECT_RATIO``).
    K_init : (3, 3) array, optional
        Initial intrinsics; with ``CALIB_FIX_ASPECT_RATIO`` its ``fx/fy`` is kept
        (default the identity, i.e. fx = fy).
    rejected : dict, optional
        Views already left out ``{name: reason}``, carried into the result.
    min_views : int
        Fewest views accepted (default 3).

    Returns
    -------
    CameraCalibration

    Raises
    ------
    ValueError
        Too few views (the message lists the rejected ones and why), mismatched
        point counts (naming the view), or a non-positive image size.

    Notes
    -----
    Zhang's method: a homography per view gives closed-form intrinsics,
    refined with the distortion by Levenberg-Marquardt on the reprojection
    error. The RMS is ``sqrt(sum |r|^2 / N)`` over all corners.

    References
    ----------
    Z. Zhang, IEEE PAMI 22 (2000) 1330-1334.

    Examples
    --------
    >>> b = Board((8, 6), 30.0)
    >>> cam = PinholeModel.from_fov((640, 480), 800.0)
    >>> import cv2
    >>> views = []
    >>> for rx, ry in [(0.3, 0.0), (-0.3, 0.2), (0.1, -0.4), (0.0, 0.3)]:
    ...     R = cv2.Rodrigues(np.array([rx, ry, 0.0]))[0]
    ...     X = b.object_points() @ R.T + [-100.0, -80.0, 700.0]
    ...     views.append(cam.project(X))
    >>> cal = calibrate_camera([b.object_points()] * 4, views, (640, 480))
    >>> round(float(cal.K[0, 0]), 2), cal.rms < 1e-3  # float32 points in OpenCV
    (800.0, True)
    """
    import cv2

    n_views = len(image_points)
    names = [f"view {i}" for i in range(n_views)] if names is None else [str(n) for n in names]
    rejected = dict(rejected or {})
    w, h = (int(v) for v in image_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be a positive (width, height), got {image_size}")
    if n_views < min_views:
        why = "; ".join(f"{k}: {v}" for k, v in rejected.items())
        raise ValueError(f"too few usable board views: {n_views} (need at least {min_views}; "
                         f"take more poses, tilted by 20-45 degrees)"
                         + (f"; rejected: {why}" if why else ""))
    objs, imgs = _check_points(object_points, image_points, names)
    K0 = np.eye(3) if K_init is None else np.asarray(K_init, np.float64).copy()
    if K_init is None and flags & cv2.CALIB_USE_INTRINSIC_GUESS:
        raise ValueError("CALIB_USE_INTRINSIC_GUESS needs K_init")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, (w, h), K0, np.zeros(5),
                                                     flags=int(flags))
    dist = np.asarray(dist, np.float64).ravel()[:5]
    rv = np.asarray(rvecs, np.float64).reshape(-1, 3)
    tv = np.asarray(tvecs, np.float64).reshape(-1, 3)
    res = _residuals(objs, imgs, rv, tv, K, dist)
    per_view = np.array([np.sqrt(np.mean(np.sum(r ** 2, axis=1))) for r in res])
    return CameraCalibration(np.asarray(K, np.float64), dist, (w, h), float(rms), per_view, res,
                             rv, tv, names, rejected)


def calibrate_camera_from_images(images: Sequence[np.ndarray], board: Board, *,
                                 names: Sequence[str] | None = None, flags: int = 0,
                                 min_views: int = MIN_VIEWS, **detect_kwargs
                                 ) -> tuple[CameraCalibration, list[BoardDetection]]:
    """Detect the board in every image and calibrate the camera from the views where it is found.

    Parameters
    ----------
    images : sequence of (H, W) arrays
        Board images, all of one size.
    board : Board
    names : sequence of str, optional
        Image names (file names) for messages.
    flags : int
        ``cv2.calibrateCamera`` flags.
    min_views : int
        Fewest usable views (default 3).
    **detect_kwargs
        Passed to :func:`detect_board` (``refine``, ``subpix_window``, ``subpix_eps``...).

    Returns
    -------
    (CameraCalibration, list of BoardDetection)
        The calibration (rejected views in ``.rejected`` with the reason) and
        every image's detection.

    Raises
    ------
    ValueError
        Images of different sizes (naming the first odd one), or fewer than
        ``min_views`` images with the board (naming each and why).

    Notes
    -----
    :func:`detect_board` then :func:`calibrate_camera`.

    Examples
    --------
    >>> calibrate_camera_from_images([np.zeros((64, 64))] * 2, Board((9, 6), 25.0),
    ...                              names=["a.png", "b.png"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: too few usable board views: 0 (need at least 3; ...); rejected: a.png: no 9 x 6 ...
    """
    names = [f"image {i}" for i in range(len(images))] if names is None else list(names)
    if len(names) != len(images):
        raise ValueError(f"{len(names)} names for {len(images)} images")
    size = None
    dets, objs, pts, used, rejected = [], [], [], [], {}
    for n, im in zip(names, images, strict=True):
        shape = np.shape(im)[:2]
        if size is None:
            size = shape
        elif shape != size:
            raise ValueError(f"{n} is {shape[1]}x{shape[0]} px but the first image is "
                             f"{size[1]}x{size[0]} px; calibrate each camera size separately")
        d = detect_board(im, board, name=n, **detect_kwargs)
        dets.append(d)
        if d.found:
            objs.append(board.object_points() if d.ids is None
                        else board.object_points()[d.ids])
            pts.append(d.corners)
            used.append(n)
        else:
            rejected[n] = d.reason
    if size is None:
        raise ValueError("no images given")
    cal = calibrate_camera(objs, pts, (size[1], size[0]), names=used, flags=flags,
                           rejected=rejected, min_views=min_views)
    return cal, dets


# --------------------------------------------------------------------------- stereo
@dataclass
class StereoCalibration:
    """Extrinsics between two calibrated devices (``X_2 = R X_1 + T``).

    Attributes
    ----------
    R : (3, 3) float64
    T : (3,) float64
        mm.
    rms : float
        RMS reprojection error over both devices (px), as ``cv2.stereoCalibrate``.
    per_view_rms : (n_views, 2) float64
        RMS of each view in device 1 and device 2 (px).
    first, second : CameraCalibration
        The intrinsics used (held fixed unless asked otherwise).
    names : list of str
    """

    R: np.ndarray
    T: np.ndarray
    rms: float
    per_view_rms: np.ndarray
    first: CameraCalibration
    second: CameraCalibration
    names: list

    @property
    def baseline_mm(self) -> float:
        """Distance between the two optical centres, ``|T|`` (mm)."""
        return float(np.linalg.norm(self.T))

    def second_model(self) -> PinholeModel:
        """Device 2 as a :class:`PinholeModel` in device 1's frame."""
        return PinholeModel(K=self.second.K.copy(), size=self.second.size,
                            dist=self.second.dist.copy(), R=self.R.copy(), t=self.T.copy())


def calibrate_stereo(object_points: Sequence[np.ndarray], points1: Sequence[np.ndarray],
                     points2: Sequence[np.ndarray], first: CameraCalibration,
                     second: CameraCalibration, *, names: Sequence[str] | None = None,
                     fix_intrinsics: bool = True) -> StereoCalibration:
    """Relative pose of two calibrated devices from common board views (``cv2.stereoCalibrate``).

    Parameters
    ----------
    object_points : sequence of (N_i, 3) arrays
        Board points seen by both devices in each view (mm).
    points1, points2 : sequences of (N_i, 2) arrays
        Their pixels in device 1 (camera) and device 2 (camera or projector).
    first, second : CameraCalibration
        Intrinsics of both devices.
    names : sequence of str, optional
    fix_intrinsics : bool
        Hold the intrinsics (``CALIB_FIX_INTRINSIC``); else refine them too.

    Returns
    -------
    StereoCalibration

    Raises
    ------
    ValueError
        Fewer than 1 view, mismatched counts (naming the view).

    Notes
    -----
    Minimises the reprojection error in both devices over the board poses and
    the common ``(R, T)``.

    Examples
    --------
    >>> import cv2
    >>> b = Board((8, 6), 30.0)
    >>> c1 = PinholeModel.from_fov((640, 480), 800.0)
    >>> c2 = PinholeModel.from_fov((640, 480), 800.0, t=[-100.0, 0, 0])
    >>> O, P1, P2 = [], [], []
    >>> for rx, ry in [(0.3, 0.0), (-0.3, 0.2), (0.1, -0.4), (0.0, 0.3)]:
    ...     X = b.object_points() @ cv2.Rodrigues(np.array([rx, ry, 0.0]))[0].T + [-100, -80, 700]
    ...     O.append(b.object_points()); P1.append(c1.project(X)); P2.append(c2.project(X))
    >>> k1, k2 = calibrate_camera(O, P1, (640, 480)), calibrate_camera(O, P2, (640, 480))
    >>> round(calibrate_stereo(O, P1, P2, k1, k2).baseline_mm, 3)
    100.0
    """
    import cv2

    n = len(object_points)
    names = [f"view {i}" for i in range(n)] if names is None else [str(v) for v in names]
    if n < 1:
        raise ValueError("stereo calibration needs at least one common board view")
    objs, p1 = _check_points(object_points, points1, names)
    _, p2 = _check_points(object_points, points2, names)
    flags = cv2.CALIB_FIX_INTRINSIC if fix_intrinsics else cv2.CALIB_USE_INTRINSIC_GUESS
    out = cv2.stereoCalibrate(objs, p1, p2, first.K.copy(), first.dist.copy(), second.K.copy(),
                              second.dist.copy(), first.size, flags=flags)
    rms, K1, d1, K2, d2, R, T = out[:7]
    R = np.asarray(R, np.float64)
    T = np.asarray(T, np.float64).ravel()
    K1, K2 = np.asarray(K1, np.float64), np.asarray(K2, np.float64)
    d1, d2 = np.asarray(d1, np.float64).ravel()[:5], np.asarray(d2, np.float64).ravel()[:5]
    per_view = np.zeros((n, 2))
    for i, (o, a, b) in enumerate(zip(objs, p1, p2, strict=True)):
        ok, rv, tv = cv2.solvePnP(o, a, K1, d1)
        # refine the board pose over both devices with the fixed (R, T)
        pose = _refine_pose_two(o.astype(np.float64), a, b, K1, d1, K2, d2, R, T, rv, tv)
        for j, (pts, K, d, RR, TT) in enumerate(((a, K1, d1, np.eye(3), np.zeros(3)),
                                                (b, K2, d2, R, T))):
            Rb = cv2.Rodrigues(pose[0])[0]
            Rc = RR @ Rb
            tc = RR @ pose[1] + TT
            proj, _ = cv2.projectPoints(o.astype(np.float64), cv2.Rodrigues(Rc)[0], tc, K, d)
            per_view[i, j] = np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pts) ** 2, axis=1)))
    c1 = CameraCalibration(K1, d1, first.size, first.rms, first.per_view_rms, first.residuals,
                           first.rvecs, first.tvecs, first.names, first.rejected)
    c2 = CameraCalibration(K2, d2, second.size, second.rms, second.per_view_rms,
                           second.residuals, second.rvecs, second.tvecs, second.names,
                           second.rejected)
    return StereoCalibration(R, T, float(rms), per_view, c1, c2, names)


def calibrate_two_cameras_from_images(images1: Sequence[np.ndarray],
                                      images2: Sequence[np.ndarray], board: Board, *,
                                      names: Sequence[str] | None = None, flags: int = 0,
                                      min_views: int = MIN_VIEWS, **detect_kwargs):
    """Calibrate a camera pair from board images taken by both at once (binocular rig).

    Each camera is calibrated from every image where it finds the board
    (:func:`calibrate_camera_from_images`), then the pair's ``(R, T)`` from the
    views where both found it and neither was rejected (:func:`calibrate_stereo`,
    intrinsics held).

    Parameters
    ----------
    images1, images2 : sequences of (H, W) arrays
        Image ``i`` of both cameras shows the board in one pose.
    board : Board
    names : sequence of str, optional
        One name per pose, for messages.
    flags : int
        ``cv2.calibrateCamera`` flags for both cameras.
    min_views : int
        Fewest common views (default 3).
    **detect_kwargs
        Passed to :func:`detect_board`.

    Returns
    -------
    (TwoCameraCalibration, StereoCalibration)
        The models for :mod:`fringescan.processing.stereo` (``rms`` holds
        ``camera``, ``camera2``, ``stereo``) and the full stereo result.

    Raises
    ------
    ValueError
        Different counts of images, or fewer than ``min_views`` poses seen by
        both cameras (naming how many each found).
    """
    from fringescan.processing.calibration_io import TwoCameraCalibration

    if len(images1) != len(images2):
        raise ValueError(f"camera 1 has {len(images1)} board images, camera 2 {len(images2)}: "
                         "give one image per pose and camera, in the same order")
    names = [f"pose {i}" for i in range(len(images1))] if names is None else list(names)
    c1, d1 = calibrate_camera_from_images(images1, board, names=[f"{n} (camera 1)" for n in names],
                                          flags=flags, min_views=min_views, **detect_kwargs)
    c2, d2 = calibrate_camera_from_images(images2, board, names=[f"{n} (camera 2)" for n in names],
                                          flags=flags, min_views=min_views, **detect_kwargs)
    used1 = {n.removesuffix(" (camera 1)") for n in c1.names}
    used2 = {n.removesuffix(" (camera 2)") for n in c2.names}
    common = [i for i, n in enumerate(names) if n in used1 and n in used2]
    if len(common) < min_views:
        raise ValueError(f"only {len(common)} poses have the board found by both cameras "
                         f"(camera 1: {len(used1)}, camera 2: {len(used2)}); at least "
                         f"{min_views} are needed: take more poses that both cameras see")
    obj = board.object_points()
    st = calibrate_stereo([obj] * len(common), [d1[i].corners for i in common],
                          [d2[i].corners for i in common], c1, c2,
                          names=[names[i] for i in common])
    cam1 = PinholeModel(K=st.first.K.copy(), dist=st.first.dist.copy(), size=st.first.size)
    cal = TwoCameraCalibration(cam1, st.second_model(), None,
                               {"camera": float(c1.rms), "camera2": float(c2.rms),
                                "stereo": float(st.rms)},
                               f"board images of both cameras ({len(common)} poses)")
    return cal, st


def _refine_pose_two(o, a, b, K1, d1, K2, d2, R, T, rv, tv):
    import cv2
    from scipy.optimize import least_squares

    def f(x):
        Rb = cv2.Rodrigues(x[:3])[0]
        p1, _ = cv2.projectPoints(o, x[:3], x[3:], K1, d1)
        r2 = cv2.Rodrigues(R @ Rb)[0]
        p2, _ = cv2.projectPoints(o, r2, R @ x[3:] + T, K2, d2)
        return np.concatenate([(p1.reshape(-1, 2) - a).ravel(), (p2.reshape(-1, 2) - b).ravel()])

    x = least_squares(f, np.concatenate([np.ravel(rv), np.ravel(tv)]), method="lm").x
    return x[:3], x[3:]


# --------------------------------------------------------------------------- structured light
class GrayCodeDecode(NamedTuple):
    """Per-pixel projector coordinates decoded from Gray code.

    Attributes
    ----------
    u, v : (H, W) float64
        Projector column and row (px, integers), NaN where not decoded.
    valid : (H, W) bool
        Decoded, lit (white - black > black threshold), every bit pair
        distinct (|pattern - inverse| >= white threshold) and inside the projector.
    """

    u: np.ndarray
    v: np.ndarray
    valid: np.ndarray


def decode_gray_code_pairs(images: np.ndarray, *, n_col_bits: int, n_row_bits: int,
                           projector_size: tuple[int, int], white: np.ndarray | None = None,
                           black: np.ndarray | None = None, white_threshold: float = 5.0,
                           black_threshold: float = 40.0) -> GrayCodeDecode:
    """Decode pattern/inverse Gray-code pairs (OpenCV ``GrayCodePattern`` order) per pixel.

    Parameters
    ----------
    images : (2 * (n_col_bits + n_row_bits), H, W) array
        Captures in the order of ``cv2.structured_light.GrayCodePattern``:
        column bits then row bits, MSB first, each as pattern then inverse.
    n_col_bits, n_row_bits : int
        ``ceil(log2(width))`` and ``ceil(log2(height))`` of the projector.
    projector_size : (int, int)
        ``(width, height)`` of the projector (px); codes outside are invalid.
    white, black : (H, W) arrays, optional
        Full-white and black captures; pixels with ``white - black <=
        black_threshold`` are invalid (shadow). Both or neither.
    white_threshold : float
        A bit is reliable only if ``|pattern - inverse| >= white_threshold``
        (camera counts); one unreliable bit invalidates the pixel.
    black_threshold : float
        Shadow threshold (camera counts).

    Returns
    -------
    GrayCodeDecode

    Raises
    ------
    ValueError
        Wrong number of images, shapes, or only one of white/black.

    Notes
    -----
    Bit ``= pattern > inverse`` (:func:`~fringescan.processing.unwrap.threshold_gray_code`
    with ``inverse_images``), Gray to binary by ``b_i = b_(i-1) xor g_i``. The
    thresholds are those of OpenCV's ``GrayCodePattern::getProjPixel``.

    References
    ----------
    OpenCV ``structured_light`` module, ``GrayCodePattern``.

    Examples
    --------
    >>> from fringescan.processing.patterns import gray_code_patterns
    >>> cols = gray_code_patterns(3, size=(8, 4), axis="x")
    >>> rows = gray_code_patterns(2, size=(8, 4), axis="y")
    >>> seq = [p for b in np.concatenate([cols, rows]) for p in (b, 1 - b)]
    >>> d = decode_gray_code_pairs(100 * np.stack(seq), n_col_bits=3, n_row_bits=2,
    ...                            projector_size=(8, 4))
    >>> d.u[0].tolist(), d.v[:, 0].tolist()
    ([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], [0.0, 1.0, 2.0, 3.0])
    """
    from fringescan.processing.patterns import gray_code_decode_bits
    from fringescan.processing.unwrap import threshold_gray_code

    im = np.asarray(images, dtype=np.float64)
    nb = int(n_col_bits) + int(n_row_bits)
    if im.ndim != 3 or im.shape[0] != 2 * nb:
        raise ValueError(f"images must be a (2 * {nb}, H, W) stack of pattern/inverse pairs "
                         f"({n_col_bits} column + {n_row_bits} row bits), got shape {im.shape}")
    pat, inv = im[0::2], im[1::2]
    bits = threshold_gray_code(pat, inverse_images=inv)
    reliable = np.all(np.abs(pat - inv) >= float(white_threshold), axis=0)
    u = gray_code_decode_bits(bits[:n_col_bits]) if n_col_bits else np.zeros(im.shape[1:], int)
    v = gray_code_decode_bits(bits[n_col_bits:]) if n_row_bits else np.zeros(im.shape[1:], int)
    wp, hp = (int(s) for s in projector_size)
    valid = reliable & (u < wp) & (v < hp)
    if (white is None) != (black is None):
        raise ValueError("give both the white and the black capture, or neither")
    if white is not None:
        wh, bl = np.asarray(white, np.float64), np.asarray(black, np.float64)
        if wh.shape != im.shape[1:] or bl.shape != im.shape[1:]:
            raise ValueError(f"white and black must have shape {im.shape[1:]}, got "
                             f"{wh.shape} and {bl.shape}")
        valid &= (wh - bl) > float(black_threshold)
    return GrayCodeDecode(np.where(valid, u, np.nan), np.where(valid, v, np.nan), valid)


def _check_maps(proj_u: np.ndarray, proj_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(proj_u, np.float64)
    v = np.asarray(proj_v, np.float64)
    if u.ndim != 2 or u.shape != v.shape:
        raise ValueError(f"proj_u and proj_v must be (H, W) maps of one shape, got {u.shape} "
                         f"and {v.shape}")
    return u, v


def projector_corners_homography(corners: np.ndarray, proj_u: np.ndarray, proj_v: np.ndarray,
                                 *, half_window: int = 8, min_points: int | None = None
                                 ) -> np.ndarray:
    """Board corners in projector pixels by local homographies (Moreno & Taubin 2012).

    Parameters
    ----------
    corners : (N, 2) array
        Camera pixels of the board corners.
    proj_u, proj_v : (H, W) arrays
        Decoded projector column and row of each camera pixel, NaN where unknown.
    half_window : int
        The window is ``(2 h + 1)^2`` camera pixels around the rounded corner
        (8: ``ceil(1280 / 180)``, the default of the reference implementation).
    min_points : int, optional
        Fewest decoded pixels in the window (default ``half_window ** 2``);
        corners with fewer are NaN.

    Returns
    -------
    (N, 2) float64
        Projector ``(u, v)`` of each corner, NaN rows where the window has too
        few decoded pixels (outside the projector light, shadowed, or off the image).

    Raises
    ------
    ValueError
        On bad shapes or a non-positive window.

    Notes
    -----
    The board is planar, so near a corner the camera-to-projector map is a
    homography ``H`` (``cv2.findHomography``, least squares over the decoded
    pixels of the window); the corner's projector position is ``H [x, y, 1]^T``,
    which keeps the sub-pixel camera corner despite the integer Gray code.

    References
    ----------
    D. Moreno, G. Taubin, "Simple, accurate, and robust projector-camera
    calibration", 3DIMPVT 2012.

    Examples
    --------
    >>> v, u = np.mgrid[0:40, 0:40].astype(float)
    >>> projector_corners_homography(np.array([[20.3, 19.6]]), 2 * u + 5, 3 * v, half_window=4)
    array([[45.6, 58.8]])
    """
    import cv2

    u, v = _check_maps(proj_u, proj_v)
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    h = int(half_window)
    if h < 1:
        raise ValueError(f"half_window must be >= 1, got {half_window}")
    need = h * h if min_points is None else max(4, int(min_points))
    H, W = u.shape
    out = np.full((len(c), 2), np.nan)
    good = np.isfinite(u) & np.isfinite(v)
    for i, (x, y) in enumerate(c):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        x0, y0 = int(round(x)), int(round(y))
        ya, yb, xa, xb = max(y0 - h, 0), min(y0 + h + 1, H), max(x0 - h, 0), min(x0 + h + 1, W)
        if ya >= yb or xa >= xb:
            continue
        m = good[ya:yb, xa:xb]
        if m.sum() < need:
            continue
        ys, xs = np.nonzero(m)
        src = np.stack([xs + xa, ys + ya], axis=1).astype(np.float64)
        dst = np.stack([u[ya:yb, xa:xb][m], v[ya:yb, xa:xb][m]], axis=1)
        Hm, _ = cv2.findHomography(src, dst)
        if Hm is None:
            continue
        p = Hm @ np.array([x, y, 1.0])
        out[i] = p[:2] / p[2]
    return out


def projector_corners_interpolate(corners: np.ndarray, proj_u: np.ndarray,
                                  proj_v: np.ndarray) -> np.ndarray:
    """Board corners in projector pixels by bilinear interpolation of continuous phase maps.

    Parameters
    ----------
    corners : (N, 2) array
        Camera pixels of the corners.
    proj_u, proj_v : (H, W) arrays
        Continuous projector coordinates (from absolute phase,
        :func:`~fringescan.processing.geometry.projector_from_phase`), NaN where unknown.

    Returns
    -------
    (N, 2) float64
        NaN rows where any of the 4 neighbours is unknown or the corner is off the map.

    Raises
    ------
    ValueError
        On bad shapes.

    Notes
    -----
    Zhang & Huang 2006 map each corner through the phase maps directly; on a
    smooth map bilinear interpolation is exact to second order in the pixel size.

    Examples
    --------
    >>> v, u = np.mgrid[0:10, 0:10].astype(float)
    >>> projector_corners_interpolate(np.array([[2.5, 3.25]]), 2 * u, v + 1)
    array([[5.  , 4.25]])
    """
    u, v = _check_maps(proj_u, proj_v)
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    H, W = u.shape
    out = np.full((len(c), 2), np.nan)
    x0 = np.floor(c[:, 0]).astype(np.int64)
    y0 = np.floor(c[:, 1]).astype(np.int64)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < W - 1) & (y0 < H - 1)
    i = np.flatnonzero(ok)
    fx, fy = c[i, 0] - x0[i], c[i, 1] - y0[i]
    for k, m in enumerate((u, v)):
        a, b = m[y0[i], x0[i]], m[y0[i], x0[i] + 1]
        cc, d = m[y0[i] + 1, x0[i]], m[y0[i] + 1, x0[i] + 1]
        out[i, k] = (a * (1 - fx) * (1 - fy) + b * fx * (1 - fy) + cc * (1 - fx) * fy
                     + d * fx * fy)
    out[~np.all(np.isfinite(out), axis=1)] = np.nan
    return out


@dataclass
class ProcamView:
    """One board pose seen by the camera and mapped into the projector.

    Attributes
    ----------
    name : str
    camera_corners : (N, 2) float64
        Camera pixels of all board corners.
    projector_corners : (N, 2) float64
        Projector pixels, NaN rows for corners the structured light does not cover.
    """

    name: str
    camera_corners: np.ndarray
    projector_corners: np.ndarray

    @property
    def mapped(self) -> np.ndarray:
        """(N,) bool: corners with a projector position."""
        return np.all(np.isfinite(self.projector_corners), axis=1)


def make_procam_view(name: str, white: np.ndarray, proj_u: np.ndarray, proj_v: np.ndarray,
                     board: Board, *, method: str = "homography", half_window: int = 8,
                     min_fraction: float = 0.5, **detect_kwargs) -> ProcamView:
    """Detect the board in the white capture and map its corners into the projector.

    Parameters
    ----------
    name : str
        The pose's name (folder), for messages.
    white : (H, W) array
        Capture under full-white projection (the board image).
    proj_u, proj_v : (H, W) arrays
        Decoded projector coordinates (:func:`decode_gray_code_pairs` or phase maps).
    board : Board
    method : {"homography", "interpolate"}
        :func:`projector_corners_homography` (Gray code or phase) or
        :func:`projector_corners_interpolate` (continuous phase maps only).
    half_window : int
        Window half size for ``"homography"`` (camera px).
    min_fraction : float
        Fewest fraction of corners that must map into the projector.
    **detect_kwargs
        Passed to :func:`detect_board`.

    Returns
    -------
    ProcamView

    Raises
    ------
    ValueError
        The board is not found in ``name`` (and why), the maps' shape differs
        from the image, or the decoded structured light covers fewer than
        ``min_fraction`` of the corners (the message says how many and what to check).

    Notes
    -----
    Zhang & Huang 2006 (projector as an inverse camera); Moreno & Taubin 2012
    (local homographies).

    Examples
    --------
    >>> make_procam_view("pose 0", np.zeros((50, 50)), np.zeros((50, 50)), np.zeros((50, 50)),
    ...                  Board((9, 6), 25.0))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: pose 0: no 9 x 6 inner-corner chessboard found: the image has almost no contrast...
    """
    u, v = _check_maps(proj_u, proj_v)
    if u.shape != np.shape(white)[:2]:
        raise ValueError(f"{name}: the projector maps are {u.shape[1]}x{u.shape[0]} px but the "
                         f"white image is {np.shape(white)[1]}x{np.shape(white)[0]} px")
    det = detect_board(white, board, name=name, **detect_kwargs)
    if not det.found:
        raise ValueError(f"{name}: {det.reason}")
    if method == "homography":
        pc = projector_corners_homography(det.corners, u, v, half_window=half_window)
    elif method == "interpolate":
        pc = projector_corners_interpolate(det.corners, u, v)
    else:
        raise ValueError(f"method must be 'homography' or 'interpolate', got {method!r}")
    view = ProcamView(name, det.corners, pc)
    n_ok = int(view.mapped.sum())
    if n_ok < max(4, min_fraction * board.n_points):
        raise ValueError(
            f"{name}: the decoded phase / Gray-code map covers only {n_ok} of the "
            f"{board.n_points} board corners; the board must lie inside the projected "
            f"area and be lit (check the projector aim, the thresholds and the exposure)")
    return view


@dataclass
class ProcamCalibration:
    """Camera, projector and camera-projector stereo calibration.

    Attributes
    ----------
    camera, projector : CameraCalibration
    stereo : StereoCalibration
        ``X_p = R X_c + T``.
    """

    camera: CameraCalibration
    projector: CameraCalibration
    stereo: StereoCalibration

    @property
    def rms(self) -> dict:
        """``{"camera", "projector", "stereo"}`` RMS reprojection errors (px)."""
        return {"camera": self.camera.rms, "projector": self.projector.rms,
                "stereo": self.stereo.rms}

    def models(self) -> tuple[PinholeModel, PinholeModel]:
        """Camera and projector models (the projector with the stereo ``R, T``)."""
        return self.stereo.first.model(), self.stereo.second_model()

    def to_calibration(self, source: str = "fringescan procam calibration"):
        """A :class:`fringescan.processing.session.Calibration` (for ``save_calibration``)."""
        from fringescan.processing.session import Calibration

        cam, prj = self.models()
        return Calibration(cam, prj, rms=self.rms, source=source)


def calibrate_procam(views: Sequence[ProcamView], board: Board, camera_size: tuple[int, int],
                     projector_size: tuple[int, int], *, camera_flags: int = 0,
                     projector_flags: int = 0, min_views: int = MIN_VIEWS) -> ProcamCalibration:
    """Calibrate the camera, the projector (inverse camera) and their extrinsics.

    Parameters
    ----------
    views : sequence of ProcamView
        One per board pose (:func:`make_procam_view`).
    board : Board
    camera_size, projector_size : (int, int)
        ``(width, height)`` px.
    camera_flags, projector_flags : int
        ``cv2.calibrateCamera`` flags of each device.
    min_views : int
        Fewest poses (default 3).

    Returns
    -------
    ProcamCalibration

    Raises
    ------
    ValueError
        Fewer than ``min_views`` poses, or a view whose corner count differs
        from the board (named).

    Notes
    -----
    As Moreno & Taubin 2012: the camera is calibrated from all corners, the
    projector from the mapped corners, then ``cv2.stereoCalibrate`` with both
    intrinsics fixed on the mapped corners.

    Examples
    --------
    >>> calibrate_procam([], Board((9, 7), 75.0), (1280, 1024), (1024, 768))
    ... # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: too few board poses for a projector calibration: 0 (need at least 3; ...)
    """
    if len(views) < min_views:
        raise ValueError(f"too few board poses for a projector calibration: {len(views)} (need "
                         f"at least {min_views}; each pose must show the board inside the "
                         f"projected area)")
    obj = board.object_points()
    for vw in views:
        if len(vw.camera_corners) != board.n_points:
            raise ValueError(f"{vw.name}: {len(vw.camera_corners)} corners, the board has "
                             f"{board.n_points}")
    names = [vw.name for vw in views]
    cam = calibrate_camera([obj] * len(views), [vw.camera_corners for vw in views], camera_size,
                           names=names, flags=camera_flags, min_views=min_views)
    objs = [obj[vw.mapped] for vw in views]
    prj = calibrate_camera(objs, [vw.projector_corners[vw.mapped] for vw in views],
                           projector_size, names=names, flags=projector_flags,
                           min_views=min_views)
    st = calibrate_stereo(objs, [vw.camera_corners[vw.mapped] for vw in views],
                          [vw.projector_corners[vw.mapped] for vw in views], cam, prj, names=names)
    return ProcamCalibration(cam, prj, st)


# --------------------------------------------------------------------------- checks
@dataclass
class CalibrationCheck:
    """How well a calibration explains images of a board (see :func:`check_calibration`).

    Attributes
    ----------
    names : list of str
    pnp_depth_mm : (n,) float64
        Mean board-corner depth from the camera alone (``solvePnP``).
    triangulated_depth_mm : (n,) float64
        Mean depth of the corners triangulated with camera + projector.
    depth_ratio : (n,) float64
        ``triangulated / pnp``; 1 for a consistent calibration.
    camera_rms_px, projector_rms_px : (n,) float64
        RMS reprojection error of the PnP board pose in the camera and, through
        the calibration's ``(R, T)``, in the projector.
    problems : list of str
        Findings on the calibration itself (a camera principal point outside
        the image; projector intrinsics that the views themselves contradict).
    ok : bool
        All ratios within ``tolerance`` and no problems.
    tolerance : float
    """

    names: list
    pnp_depth_mm: np.ndarray
    triangulated_depth_mm: np.ndarray
    depth_ratio: np.ndarray
    camera_rms_px: np.ndarray
    projector_rms_px: np.ndarray
    problems: list
    ok: bool
    tolerance: float

    def report(self) -> str:
        """A table and a verdict a user can read."""
        lines = [f"{'view':<14}{'PnP depth':>11}{'triangulated':>14}{'ratio':>8}"
                 f"{'cam RMS px':>12}{'proj RMS px':>13}"]
        for i, n in enumerate(self.names):
            lines.append(f"{n:<14}{self.pnp_depth_mm[i]:>11.1f}"
                         f"{self.triangulated_depth_mm[i]:>14.1f}{self.depth_ratio[i]:>8.4f}"
                         f"{self.camera_rms_px[i]:>12.3f}{self.projector_rms_px[i]:>13.2f}")
        lines += [f"problem: {p}" for p in self.problems]
        if self.ok:
            lines.append(f"OK: every board triangulates within {100 * self.tolerance:.2g} % of "
                         f"its camera-only (solvePnP) depth")
        else:
            worst = float(np.nanmax(np.abs(self.depth_ratio - 1))) * 100
            lines.append(
                f"FAIL: the calibrated rig puts the boards up to {worst:.1f} % away from where "
                f"the camera alone sees them; the projector intrinsics or extrinsics do not "
                f"belong to these images: recalibrate the projector from them")
        return "\n".join(lines)


def _sanity(model: PinholeModel, what: str) -> list[str]:
    out = []
    w, h = model.size
    cx, cy = model.K[0, 2], model.K[1, 2]
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        out.append(f"the {what}'s principal point ({cx:.1f}, {cy:.1f}) px lies outside its "
                   f"{w}x{h} image: the intrinsics were made for another resolution or are wrong")
    r = model.K[0, 0] / model.K[1, 1]
    if abs(r - 1) > 0.05:
        out.append(f"the {what}'s fx/fy = {r:.3f} (square pixels give ~1)")
    return out


def check_calibration(camera: PinholeModel, projector: PinholeModel,
                      views: Sequence[ProcamView], board: Board, *,
                      tolerance: float = 0.005, reestimate: bool = True) -> CalibrationCheck:
    """Check a camera-projector calibration against board images.

    Parameters
    ----------
    camera, projector : PinholeModel
        The calibration under test (projector ``R, t``: ``X_p = R X_c + t``).
    views : sequence of ProcamView
        Board poses with camera and projector corners (:func:`make_procam_view`).
    board : Board
    tolerance : float
        Largest accepted ``|triangulated / PnP depth - 1|`` (0.005 = 0.5 %).
    reestimate : bool
        With at least 3 views, also calibrate the projector's intrinsics from
        the views themselves and report where the given ones differ (focal
        length by more than 5 x ``tolerance``).

    Returns
    -------
    CalibrationCheck
        Per board the camera-only and the triangulated depth, their ratio and
        the reprojection errors; ``report()`` gives readable text.

    Raises
    ------
    ValueError
        No views, or a view whose corners do not match the board.

    Notes
    -----
    The camera alone fixes each board's pose by ``solvePnP`` (its intrinsics
    and the known square size); triangulating the mapped corners with the
    projector (both pixels undistorted by ``cv2.undistortPoints``, then the
    linear ``cv2.triangulatePoints`` with ``[I | 0]`` and ``[R | T]``) must
    give the same depth. A wrong
    projector focal length or baseline scales the triangulated depth, which
    the camera alone cannot do. The PnP pose is also projected into the
    projector through ``(R, t)``.

    Examples
    --------
    >>> check_calibration(PinholeModel.from_fov((64, 48), 100.0),
    ...                   PinholeModel.from_fov((64, 48), 100.0), [], Board((9, 6), 25.0))
    Traceback (most recent call last):
    ...
    ValueError: check_calibration needs at least one board view
    """
    import cv2

    if len(views) == 0:
        raise ValueError("check_calibration needs at least one board view")
    obj = board.object_points()
    names, pnp, tri, crms, prms = [], [], [], [], []
    for vw in views:
        if len(vw.camera_corners) != board.n_points:
            raise ValueError(f"{vw.name}: {len(vw.camera_corners)} corners, the board has "
                             f"{board.n_points}")
        ok, rv, tv = cv2.solvePnP(obj, vw.camera_corners, camera.K, camera.dist)
        Rb = cv2.Rodrigues(rv)[0]
        Xc = obj @ Rb.T + tv.ravel()
        m = vw.mapped
        Xt = _triangulate_corners(camera, projector, vw.camera_corners[m],
                                  vw.projector_corners[m])
        names.append(vw.name)
        pnp.append(float(np.mean(Xc[m, 2])))
        tri.append(float(np.nanmean(Xt[:, 2])))
        crms.append(float(np.sqrt(np.mean(np.sum((camera.project(Xc) - vw.camera_corners) ** 2,
                                                 axis=1)))))
        pp = projector.project(Xc[m])
        prms.append(float(np.sqrt(np.mean(np.sum((pp - vw.projector_corners[m]) ** 2, axis=1)))))
    pnp, tri = np.array(pnp), np.array(tri)
    ratio = tri / pnp
    problems = _sanity(camera, "camera")
    if reestimate and len(views) >= MIN_VIEWS:
        est = calibrate_camera([obj[vw.mapped] for vw in views],
                               [vw.projector_corners[vw.mapped] for vw in views],
                               projector.size, names=names)
        f_file, f_img = projector.K[0, 0], est.K[0, 0]
        if abs(f_file / f_img - 1) > 5 * tolerance:
            problems.append(
                f"the projector focal length is {f_file:.1f} px in the calibration but "
                f"{f_img:.1f} px from these images (ratio {f_file / f_img:.3f}; principal point "
                f"({projector.K[0, 2]:.1f}, {projector.K[1, 2]:.1f}) vs ({est.K[0, 2]:.1f}, "
                f"{est.K[1, 2]:.1f}) px): the projector part was made for another projector "
                f"resolution or other images")
    ok = bool(np.all(np.abs(ratio - 1) <= tolerance)) and not problems
    return CalibrationCheck(names, pnp, tri, ratio, np.array(crms), np.array(prms), problems,
                            ok, float(tolerance))


def _triangulate_corners(camera: PinholeModel, projector: PinholeModel, uv_c: np.ndarray,
                         uv_p: np.ndarray) -> np.ndarray:
    import cv2

    xc = cv2.undistortPoints(uv_c.reshape(-1, 1, 2), camera.K, camera.dist).reshape(-1, 2)
    xp = cv2.undistortPoints(uv_p.reshape(-1, 1, 2), projector.K, projector.dist).reshape(-1, 2)
    P1 = np.hstack([camera.R, camera.t[:, None]])
    P2 = np.hstack([projector.R, projector.t[:, None]])
    X = cv2.triangulatePoints(P1, P2, xc.T, xp.T)
    return (X[:3] / X[3]).T


def read_opencv_procam_xml(path: str | os.PathLike, projector_size: tuple[int, int]
                           ) -> tuple[PinholeModel, PinholeModel, float]:
    """Read a procam-calibration (kamino410) result file: camera, projector and RMS.

    Parameters
    ----------
    path : path-like
        OpenCV FileStorage XML/YAML with ``img_shape`` (h, w), ``cam_int``,
        ``cam_dist``, ``proj_int``, ``proj_dist``, ``rotation`` (or the
        misspelt ``roration``), ``translation``, ``rms``.
    projector_size : (int, int)
        ``(width, height)`` of the projector (not stored in the file).

    Returns
    -------
    (PinholeModel, PinholeModel, float)
        Camera, projector (``X_p = R X_c + T``) and the stereo RMS (NaN if absent).

    Raises
    ------
    ValueError
        Missing file, not a FileStorage file, or a missing key (named).

    Examples
    --------
    >>> read_opencv_procam_xml("/nonexistent.xml", (1024, 768))
    Traceback (most recent call last):
    ...
    fringescan.processing.session.SessionError: calibration file is missing: /nonexistent.xml
    """
    from fringescan.processing.session import open_filestorage

    p = Path(path)
    fs = open_filestorage(p)  # SessionError (a ValueError) when missing or not FileStorage
    try:
        def get(*keys: str) -> np.ndarray:
            for k in keys:
                n = fs.getNode(k)
                if not n.empty():
                    return np.asarray(n.mat(), np.float64)
            raise ValueError(f"{p.name}: key '{keys[0]}' is missing (not a procam calibration "
                             f"file?)")

        shape = get("img_shape").ravel()
        cam = PinholeModel(K=get("cam_int"), size=(int(shape[1]), int(shape[0])),
                           dist=get("cam_dist").ravel()[:5])
        prj = PinholeModel(K=get("proj_int"), size=tuple(projector_size),
                           dist=get("proj_dist").ravel()[:5], R=get("rotation", "roration"),
                           t=get("translation").ravel())
        n = fs.getNode("rms")
        rms = float(n.real()) if not n.empty() else float("nan")
    finally:
        fs.release()
    return cam, prj, rms


def write_camera_calibration(path: str | os.PathLike, cal: CameraCalibration, *,
                             board: Board | None = None) -> None:
    """Write one camera's intrinsics as OpenCV FileStorage YAML (OpenCV sample's keys).

    Parameters
    ----------
    path : path-like
        Output ``.yml`` file (written atomically).
    cal : CameraCalibration
    board : Board, optional
        Recorded as ``board_width``, ``board_height``, ``square_size`` (mm).

    Notes
    -----
    Keys as OpenCV's calibration sample writes them: ``image_width``,
    ``image_height``, ``camera_matrix``, ``distortion_coefficients``,
    ``avg_reprojection_error``, ``per_view_reprojection_errors``, ``nframes``,
    plus ``views``, ``rejected`` (text), ``date`` and ``software_version``.

    Examples
    --------
    >>> import tempfile, cv2
    >>> cal = CameraCalibration(np.diag([800.0, 800.0, 1.0]), np.zeros(5), (640, 480), 0.2,
    ...                         np.array([0.2]), [], np.zeros((1, 3)), np.zeros((1, 3)), ["a"])
    >>> with tempfile.TemporaryDirectory() as d:
    ...     write_camera_calibration(d + "/cam.yml", cal)
    ...     fs = cv2.FileStorage(d + "/cam.yml", cv2.FILE_STORAGE_READ)
    ...     print(fs.getNode("camera_matrix").mat()[0, 0], fs.getNode("image_width").real())
    800.0 640.0
    """
    import datetime as _dt
    import tempfile

    import cv2

    from fringescan import __version__

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + p.stem + ".", suffix=".yml", dir=p.parent)
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        fs.write("nframes", len(cal.names))
        fs.write("image_width", int(cal.size[0]))
        fs.write("image_height", int(cal.size[1]))
        if board is not None:
            fs.write("board_width", board.pattern_size[0])
            fs.write("board_height", board.pattern_size[1])
            fs.write("square_size", board.square_mm)
        fs.write("camera_matrix", cal.K)
        fs.write("distortion_coefficients", cal.dist.reshape(5, 1))
        fs.write("avg_reprojection_error", float(cal.rms))
        if len(cal.per_view_rms):
            fs.write("per_view_reprojection_errors", np.asarray(cal.per_view_rms).reshape(-1, 1))
        fs.write("views", ", ".join(cal.names))
        fs.write("rejected", "; ".join(f"{k}: {v}" for k, v in cal.rejected.items()) or "none")
        fs.write("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        fs.write("software_version", str(__version__))
        fs.release()
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# --------------------------------------------------------------------------- turntable
def board_poses_from_corners(corners: Sequence[np.ndarray], board: Board,
                             camera: PinholeModel) -> tuple[np.ndarray, np.ndarray]:
    """Board poses by ``solvePnP`` in every view, with a consistent corner numbering.

    Parameters
    ----------
    corners : sequence of (N, 2) arrays
        Detected corners of each view (OpenCV order).
    board : Board
    camera : PinholeModel
        Calibrated camera (intrinsics and distortion).

    Returns
    -------
    (rvecs (n, 3), tvecs (n, 3))
        ``X_cam = R(rvec) X_board + tvec`` (mm).

    Raises
    ------
    ValueError
        No views, or a view with the wrong number of corners (named by index).

    Notes
    -----
    A board with an even number of squares both ways looks the same after a
    half turn, so the detector may number its corners from either end. A
    turntable step is well below 90 degrees: a view whose pose differs from
    the previous one by more than 90 degrees about the board normal is
    re-solved with its corners reversed.

    Examples
    --------
    >>> b = Board((4, 3), 20.0)
    >>> cam = PinholeModel.from_fov((640, 480), 800.0)
    >>> uv = cam.project(b.object_points() + [-30.0, -20.0, 500.0])
    >>> rv, tv = board_poses_from_corners([uv, uv[::-1]], b, cam)
    >>> np.allclose(rv[0], rv[1], atol=1e-6), tv[1].round(3).tolist()
    (True, [-30.0, -20.0, 500.0])
    """
    import cv2

    if len(corners) == 0:
        raise ValueError("no views given")
    obj = board.object_points()
    rv_out, tv_out = [], []
    prev = None
    for i, c in enumerate(corners):
        c = np.asarray(c, np.float64).reshape(-1, 2)
        if len(c) != board.n_points:
            raise ValueError(f"view {i}: {len(c)} corners, the board has {board.n_points}")
        cands = [c, c[::-1]]
        poses = [cv2.solvePnP(obj, cc, camera.K, camera.dist)[1:] for cc in cands]
        if prev is None:
            k = 0
        else:
            turns = [np.arccos(np.clip((np.trace(cv2.Rodrigues(p[0])[0] @ prev.T) - 1) / 2,
                                       -1, 1)) for p in poses]
            k = int(np.argmin(turns))
        rv, tv = poses[k]
        prev = cv2.Rodrigues(rv)[0]
        rv_out.append(np.ravel(rv))
        tv_out.append(np.ravel(tv))
    return np.array(rv_out), np.array(tv_out)


class TurntableAxis(NamedTuple):
    """A turntable rotation axis in the camera (world) frame.

    Attributes
    ----------
    point : (3,) float64
        The point of the axis closest to the camera centre (mm).
    direction : (3,) float64
        Unit direction; positive angles turn counter-clockwise seen from its tip.
    angles_deg : (n,) float64
        Rotation of each view relative to the first, about ``direction`` (degrees).
    point_std_mm, direction_std_deg : float
        Standard errors of the point (across the axis) and of the direction,
        from the scatter of the per-view estimates.
    residual_mm : float
        RMS distance between the board corners moved by the fitted rotation and
        their PnP positions.
    """

    point: np.ndarray
    direction: np.ndarray
    angles_deg: np.ndarray
    point_std_mm: float
    direction_std_deg: float
    residual_mm: float


def estimate_turntable_axis(rvecs: np.ndarray, tvecs: np.ndarray, *,
                            angles_deg: np.ndarray | None = None,
                            board: Board | None = None) -> TurntableAxis:
    """Estimate the turntable axis from board poses seen at several table angles.

    Parameters
    ----------
    rvecs, tvecs : (n, 3) arrays
        Board poses (``X_cam = R X_board + t``, mm), n >= 3, e.g. from
        :func:`board_poses_from_corners`.
    angles_deg : (n,) array, optional
        Commanded table angles; only used to orient the direction so that the
        estimated angles increase with them.
    board : Board, optional
        For the residual in mm (the board's corners); default a 100 mm square.

    Returns
    -------
    TurntableAxis

    Raises
    ------
    ValueError
        Fewer than 3 poses, mismatched shapes, or turns too small (< 1 degree
        from the first view) to define an axis.

    Notes
    -----
    The motion from view 0 to view i is ``X_i = Q_i X_0 + s_i`` with
    ``Q_i = R_i R_0^T``, ``s_i = t_i - Q_i t_0``: a rotation about the axis
    ``(p, a)``, so ``s_i = (I - Q_i) p``. The direction is the mean of the
    rotation axes of the ``Q_i`` (sign-aligned), the point the least-squares
    solution of the stacked ``(I - Q_i) p = s_i`` with ``a . p`` fixed to the
    point nearest the camera. The standard errors come from the per-view axes
    and points (std / sqrt(n - 1)).

    Examples
    --------
    >>> import cv2
    >>> from fringescan.processing.camera import PinholeModel
    >>> a, c = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1000.0])
    >>> R0, t0 = np.eye(3), np.array([-50.0, -40.0, 900.0])
    >>> rv, tv = [], []
    >>> for ang in (0.0, 15.0, 30.0, 45.0):
    ...     Q = cv2.Rodrigues(a * np.deg2rad(ang))[0]
    ...     rv.append(cv2.Rodrigues(Q @ R0)[0].ravel()); tv.append(Q @ (t0 - c) + c)
    >>> ax = estimate_turntable_axis(np.array(rv), np.array(tv), angles_deg=[0, 15, 30, 45])
    >>> (ax.point.round(6) + 0.0).tolist(), ax.direction.round(6).tolist()
    ([0.0, 0.0, 1000.0], [0.0, -1.0, 0.0])
    >>> ax.angles_deg.round(6).tolist()
    [0.0, 15.0, 30.0, 45.0]
    """
    import cv2

    rv = np.asarray(rvecs, np.float64).reshape(-1, 3)
    tv = np.asarray(tvecs, np.float64).reshape(-1, 3)
    n = len(rv)
    if n < 3 or tv.shape != rv.shape:
        raise ValueError(f"need at least 3 board poses of one shape (n, 3), got {rv.shape} "
                         f"and {tv.shape}")
    Rs = [cv2.Rodrigues(r)[0] for r in rv]
    Q = [R @ Rs[0].T for R in Rs]
    s = [tv[i] - Q[i] @ tv[0] for i in range(n)]
    w = np.array([cv2.Rodrigues(q)[0].ravel() for q in Q])  # axis * angle
    ang = np.linalg.norm(w, axis=1)
    use = ang > np.deg2rad(1.0)
    if use.sum() < 2:
        raise ValueError("the board turned by less than 1 degree in all but one view: turn the "
                         "table further (e.g. 10-30 degrees between views)")
    axes = w[use] / ang[use, None]
    ref = axes[np.argmax(ang[use])]
    axes *= np.sign(axes @ ref)[:, None]
    a = axes.mean(axis=0)
    a /= np.linalg.norm(a)
    signed = np.array([np.dot(wi, a) for wi in w])  # rotation angle about a
    if angles_deg is not None:
        g = np.asarray(angles_deg, np.float64).ravel()
        if g.shape != (n,):
            raise ValueError(f"angles_deg must have {n} values, got {g.shape}")
        if np.dot(signed - signed.mean(), g - g.mean()) < 0:
            a, signed = -a, -signed
    # (I - Q_i) p = s_i for all i, plus a . p = 0 (the point nearest the camera centre)
    A = np.vstack([np.eye(3) - Q[i] for i in np.flatnonzero(use)] + [a[None, :]])
    b = np.concatenate([s[i] for i in np.flatnonzero(use)] + [np.zeros(1)])
    p = np.linalg.lstsq(A, b, rcond=None)[0]
    # per-view points for the scatter
    pts = []
    for i in np.flatnonzero(use):
        Ai = np.vstack([np.eye(3) - Q[i], a[None, :]])
        pts.append(np.linalg.lstsq(Ai, np.concatenate([s[i], [0.0]]), rcond=None)[0])
    pts = np.array(pts)
    k = max(1, len(pts) - 1)
    across = (pts - p) - np.outer((pts - p) @ a, a)
    p_std = float(np.sqrt(np.mean(np.sum(across ** 2, axis=1)) / k))
    d_std = float(np.rad2deg(np.sqrt(np.mean(np.sum((axes - a) ** 2, axis=1)) / k)))
    obj = (board.object_points() if board is not None
           else np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0]], np.float64))
    X0 = obj @ Rs[0].T + tv[0]
    res = []
    for i in range(n):
        Qa = cv2.Rodrigues(a * signed[i])[0]
        pred = (X0 - p) @ Qa.T + p
        res.append(np.sum((pred - (obj @ Rs[i].T + tv[i])) ** 2, axis=1))
    resid = float(np.sqrt(np.mean(np.concatenate(res))))
    return TurntableAxis(p, a, np.rad2deg(signed), p_std, d_std, resid)
