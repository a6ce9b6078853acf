"""Reference-plane calibration from projected box patterns (thesis chapter 5).

The thesis calibrates its single-frame mode without a board pose series: the
DMD projects box (checker) patterns of 8, 16 or 32 px squares onto a flat,
diffuse plane; the square centres found in the camera image ("control points")
and their known projector positions give the transform that removes
perspective and lens distortion; the regularity of the rectified centres is
the check (thesis Fig. 5.10: 0.75 px standard deviation of the best-fit
line); and the scale of the projected pattern with the projector focal length
(1.5 cm) gives the distance to the plane by similar triangles (Fig. 5.11).
Those numbers are what Eq. 2.5, ``Z = L Omega / (2 pi f0 D + Omega)``, needs.

Pipeline (pure functions):

1. :func:`box_centres_in_image` - bright squares of a camera image, sub-pixel.
2. :func:`anchor_pattern` and :func:`match_box_grid` - which projector square
   each camera centre is (one lit "anchor" square fixes the lattice offset).
3. :func:`fit_rectifying_transform` - camera px -> projector px on the plane
   (homography, optionally with one radial term), with residuals;
   :func:`corner_spacing_regularity` - the thesis's regularity check.
4. :func:`reference_plane_parameters` - ``L_mm``, ``D_mm``, ``f0_per_mm``,
   ``phase_sign`` (the keys of ``VirtualRig.reference_plane_parameters``) plus
   mm per pixel and the projector distance.

References
----------
Thesis chapter 5 (box-pattern calibration, Figs. 5.7-5.11) and Eq. 2.5.
R. Hartley and A. Zisserman, *Multiple View Geometry*, 2nd ed., sections 4.1
(DLT) and 13.1 (plane-induced homography ``H = K' (R + t n^T / d) K^-1``).
Y. Ma, S. Soatto, J. Kosecka and S. Sastry, *An Invitation to 3-D Vision*,
Springer 2004, section 5.3.3 (homography decomposition).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["RectifyingTransform", "anchor_pattern", "anchor_in_image", "box_centres_in_image",
           "match_box_grid", "fit_rectifying_transform", "corner_spacing_regularity",
           "reference_plane_parameters", "calibrate_reference_plane"]

MIN_SQUARES = 8  # a homography has 8 unknowns; fewer points cannot be checked at all


def _check_image(image: np.ndarray, what: str = "image") -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"{what} must be a 2-D grey image of at least 3 x 3 px, got "
                         f"shape {np.shape(image)}")
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{what} contains NaN or inf values")
    return img


def anchor_pattern(square_px: int, *, size: tuple[int, int] = (1920, 1080)
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One lit square of the box pattern, to identify the lattice in the camera.

    Parameters
    ----------
    square_px : int
        Side of the squares of the box pattern (projector px).
    size : (int, int)
        ``(width, height)`` of the projector in px.

    Returns
    -------
    pattern : numpy.ndarray
        ``(H, W)`` float64, 1 on the bright square of ``checker_pattern`` whose
        centre is nearest the projector centre, 0 elsewhere.
    centre : numpy.ndarray
        ``(2,)`` ``(u, v)`` projector centre of that square (``box_centres``
        convention: pixel centres at integer coordinates).

    Raises
    ------
    ValueError
        For a bad square size or ``size`` (from ``checker_pattern``).

    Notes
    -----
    A regular grid seen through an unknown homography is ambiguous up to a
    shift of whole squares; the thesis resolved it by hand (selecting "the
    same sequence of corresponding square centers", Fig. 5.7). One extra
    projected frame with a single lit square resolves it automatically.

    Examples
    --------
    >>> p, c = anchor_pattern(2, size=(8, 4))
    >>> int(p.sum()), c.tolist()
    (4, [4.5, 0.5])
    """
    from fringescan.processing.patterns import box_centres, checker_pattern

    checker = checker_pattern(square_px, size=size)
    centres = box_centres(square_px, size)
    s = int(square_px)
    ij = np.round((centres - (s - 1) / 2.0) / s).astype(int)
    bright = (ij.sum(axis=1) % 2) == 0
    cand = centres[bright]
    mid = (np.asarray(size, dtype=np.float64) - 1.0) / 2.0
    c = cand[np.argmin(np.linalg.norm(cand - mid, axis=1))]
    pattern = np.zeros_like(checker)
    u0, v0 = int(round(c[0] - (s - 1) / 2.0)), int(round(c[1] - (s - 1) / 2.0))
    pattern[v0:v0 + s, u0:u0 + s] = 1.0
    return pattern, c.astype(np.float64)


def box_centres_in_image(image: np.ndarray, square_px_expected: float | None = None, *,
                         valid: np.ndarray | None = None, min_squares: int = MIN_SQUARES,
                         what: str = "image") -> np.ndarray:
    """Sub-pixel centres of the bright squares of a box pattern seen by the camera.

    Parameters
    ----------
    image : array_like
        ``(H, W)`` grey image (any dtype; colour is averaged) of the box pattern
        on the reference plane.
    square_px_expected : float, optional
        Expected side of a square in *image* pixels. When given, the threshold
        is the local mean over a window of 4 squares (robust to the fall-off of
        the illumination) and components outside ``[0.25, 4] x`` the expected
        area are rejected; otherwise Otsu's global threshold is used and the
        area gate is relative to the median component.
    valid : (H, W) bool array, optional
        Pixels that see the reference plane (e.g. a white frame above half its
        median). Squares that touch an invalid pixel - cut by the edge of the
        plane - are dropped like those cut by the image border, since their
        centroid is not the centre of the square.
    min_squares : int
        Fewest squares accepted (default 8: a homography has 8 unknowns).
    what : str
        Name of the image in error messages (e.g. ``"box_16.png"``).

    Returns
    -------
    numpy.ndarray
        ``(M, 2)`` float64 ``(u, v)`` centres (pixel centres at integer
        coordinates), ordered by ``v`` then ``u``.

    Raises
    ------
    ValueError
        For a blank (no contrast) image, or fewer than ``min_squares`` squares
        (the message says how many were found and what to check).

    Notes
    -----
    Threshold, one erosion by a 3 x 3 cross (diagonal neighbours of a
    checker touch at their corners, blurred by defocus), 4-connected
    components, rejection of components that touch the border or have an
    outlying area, then the centroid ``c = sum w_i x_i / sum w_i`` over the
    component grown by 2 px, with ``w_i = (I_i - dark) / (bright - dark)``
    clipped to [0, 1] - the fraction of pixel ``i`` covered by the square, from
    the square's median level and the median of its dark surroundings (each
    pixel goes to its nearest square) - so
    ``c`` is the area centroid of the imaged square, unaffected by the fall-off
    of the illumination across it. Under perspective that area centroid
    differs from the image of the square's centre at second order in (square
    size / distance).

    Examples
    --------
    >>> from fringescan.processing.patterns import checker_pattern
    >>> img = checker_pattern(8, size=(64, 48)) * 200 + 20
    >>> c = box_centres_in_image(img)
    >>> len(c), c[0].round(6).tolist()
    (12, [11.5, 11.5])
    """
    from scipy import ndimage

    img = _check_image(image, what)
    lo, hi = np.percentile(img, [1.0, 99.0])
    noise = float(np.median(np.abs(np.diff(img, axis=1)))) + 1e-12
    if hi - lo <= max(10.0 * noise, 1e-9 * max(abs(hi), 1.0)):
        raise ValueError(f"{what}: no contrast (1st-99th percentile {lo:g} ... {hi:g}); the "
                         "box pattern is not visible - check that the projector is on, the "
                         "exposure and that the plane is in the field of view")
    if square_px_expected is not None:
        if not square_px_expected > 1:
            raise ValueError(f"square_px_expected must be > 1 image px, got {square_px_expected}")
        win = int(max(3, round(4 * square_px_expected)) | 1)
        thr = ndimage.uniform_filter(img, size=win, mode="reflect")
    else:
        import cv2

        u8 = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
        t, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        thr = lo + (t + 0.5) / 255.0 * (hi - lo)
    binary = img > thr
    cross = ndimage.generate_binary_structure(2, 1)
    core = ndimage.binary_erosion(binary, structure=cross, border_value=1)
    labels, n = ndimage.label(core, structure=cross)
    if n:
        idx = np.arange(1, n + 1)
        area = ndimage.sum(np.ones_like(img), labels, idx)
        edge = [labels[0], labels[-1], labels[:, 0], labels[:, -1]]
        if valid is not None:
            vmask = np.asarray(valid, dtype=bool)
            if vmask.shape != img.shape:
                raise ValueError(f"valid must have the image's shape {img.shape}, got "
                                 f"{vmask.shape}")
            near = ndimage.binary_dilation(~vmask, iterations=3)
            edge.append(ndimage.grey_dilation(labels, size=(5, 5))[near])
        border = np.unique(np.concatenate(edge))
        ok = ~np.isin(idx, border)
        ref = (square_px_expected - 2.0) ** 2 if square_px_expected else \
            (np.median(area[ok]) if ok.any() else 0.0)
        ok &= (area > 0.25 * ref) & (area < 4.0 * ref) & (area >= 4)
        keep = idx[ok]
    else:
        keep = np.zeros(0, dtype=int)
    if keep.size < min_squares:
        raise ValueError(
            f"{what}: found {keep.size} bright squares, need at least {min_squares}; check "
            "that the box pattern fills the camera view (squares cut by the image border are "
            "ignored), that it is in focus and not saturated, and choose a smaller square "
            "size (8/16/32 px: the thesis uses the density that gives 15-128 control points)")
    # Give each pixel within 2 px of a core to its nearest core (at the checker's
    # corners the diagonal neighbours compete), weight it by its covered fraction,
    # (I - dark) / (bright - dark), with the square's own bright level and the dark
    # level of the ring 2 ... 4 px around it.
    dist, (iy, ix) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    nearest = labels[iy, ix]
    nearest = np.where(np.isin(nearest, keep), nearest, 0)
    grown = np.where(dist <= 2.0, nearest, 0)
    ring = np.where((dist > 2.0) & (dist <= 4.0) & ~binary, nearest, 0)
    lab = np.where(dist == 0, nearest, 0)
    bright = np.asarray(ndimage.median(img, lab, keep), dtype=np.float64)
    dark = np.asarray(ndimage.median(img, ring, keep), dtype=np.float64)
    dark = np.where(np.isfinite(dark), dark, lo)
    span = np.maximum(bright - dark, 1e-12)
    lut_b = np.zeros(int(keep.max()) + 1)
    lut_d = np.zeros_like(lut_b)
    lut_s = np.ones_like(lut_b)
    lut_b[keep], lut_d[keep], lut_s[keep] = bright, dark, span
    w = np.clip((img - lut_d[grown]) / lut_s[grown], 0.0, 1.0)
    c = np.asarray(ndimage.center_of_mass(w, grown, keep), dtype=np.float64)[:, ::-1]
    order = np.lexsort((c[:, 0], np.round(c[:, 1])))
    return c[order]


def anchor_in_image(image: np.ndarray, *, what: str = "anchor image") -> np.ndarray:
    """Camera position of the single lit square of :func:`anchor_pattern`.

    Parameters
    ----------
    image : array_like
        ``(H, W)`` grey image of the anchor pattern on the plane.
    what : str
        Name of the image in error messages.

    Returns
    -------
    numpy.ndarray
        ``(2,)`` ``(u, v)`` intensity-weighted centroid of the brightest blob.

    Raises
    ------
    ValueError
        If no blob stands out of the background (blank image).

    Notes
    -----
    Threshold half-way between the median (background) and the maximum of
    the image smoothed by a 3 x 3 mean; the largest 8-connected component
    above it; centroid weighted by the excess over the threshold.

    Examples
    --------
    >>> img = np.full((40, 50), 10.0); img[20:26, 30:36] = 200.0
    >>> anchor_in_image(img).tolist()
    [32.5, 22.5]
    """
    from scipy import ndimage

    img = _check_image(image, what)
    sm = ndimage.uniform_filter(img, size=3)
    bg, top = float(np.median(sm)), float(np.max(sm))
    noise = float(np.median(np.abs(np.diff(img, axis=1)))) + 1e-12
    if top - bg <= max(10.0 * noise, 1e-9 * max(abs(top), 1.0)):
        raise ValueError(f"{what}: nothing stands out of the background (median {bg:g}, "
                         f"maximum {top:g}); the lit anchor square is not visible - check "
                         "that it falls inside the camera view")
    thr = 0.5 * (bg + top)
    labels, n = ndimage.label(sm > thr, structure=np.ones((3, 3)))
    sizes = ndimage.sum(np.ones_like(img), labels, np.arange(1, n + 1))
    k = int(np.argmax(sizes)) + 1
    w = np.where(labels == k, np.clip(img - thr, 0.0, None), 0.0)
    v, u = ndimage.center_of_mass(w)
    return np.array([u, v], dtype=np.float64)


def match_box_grid(camera_pts: np.ndarray, square_px: int, anchor_camera: np.ndarray,
                   anchor_projector: np.ndarray, *, max_offset: float = 0.35
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pair camera square centres with their projector centres by growing the lattice.

    Parameters
    ----------
    camera_pts : (M, 2) array
        Bright-square centres in the camera (:func:`box_centres_in_image`).
    square_px : int
        Side of the projected squares (projector px).
    anchor_camera : (2,) array
        Camera position of the anchor square (centroid of the image of
        :func:`anchor_pattern`).
    anchor_projector : (2,) array
        Its projector centre (second return of :func:`anchor_pattern`).
    max_offset : float
        Largest distance between a predicted and a detected centre, as a
        fraction of the local lattice step (default 0.35: neighbours are one
        step away, so this can never pick a neighbour).

    Returns
    -------
    camera : (N, 2) ndarray
        Matched camera centres.
    projector : (N, 2) ndarray
        Their projector centres, ``box_centres`` convention.

    Raises
    ------
    ValueError
        If no detection lies near the anchor, or fewer than ``MIN_SQUARES``
        squares can be matched.

    Notes
    -----
    Bright squares of a checker sit on a lattice whose nearest neighbours are
    the diagonals ``(+-s, +-s)`` in the projector. Assumes the projector image
    appears upright and unmirrored in the camera within +-45 degrees (a
    side-by-side set-up), which tells which camera diagonal is which. From the
    anchor, a breadth-first search predicts each neighbour by the step that
    led to the current square (perspective changes the step slowly) and
    accepts the nearest detection within ``max_offset`` steps.

    Examples
    --------
    >>> from fringescan.processing.patterns import box_centres
    >>> pj = box_centres(8, (64, 48))
    >>> pj = pj[((pj // 8).sum(axis=1) % 2) == 0]  # the bright squares
    >>> cam, prj = match_box_grid(pj * 1.5 + 10, 8, pj[9] * 1.5 + 10, pj[9])
    >>> len(cam), bool(np.allclose(prj * 1.5 + 10, cam))
    (24, True)
    """
    from scipy.spatial import cKDTree

    cam = np.asarray(camera_pts, dtype=np.float64).reshape(-1, 2)
    s = float(square_px)
    tree = cKDTree(cam)
    d0, i0 = tree.query(np.asarray(anchor_camera, dtype=np.float64))
    k = min(5, len(cam))
    dn, nn = tree.query(cam[i0], k=k)
    step = float(np.median(dn[1:])) if k > 1 else np.inf
    if not d0 < max_offset * step:
        raise ValueError(f"no box-pattern square near the anchor at camera "
                         f"{np.round(anchor_camera, 1).tolist()} (nearest {d0:.1f} px, lattice "
                         f"step {step:.1f} px); check the anchor image and the box image come "
                         "from the same set-up")
    dirs = [(1, 1), (-1, 1), (1, -1), (-1, -1)]
    vec: dict[tuple[int, int], np.ndarray] = {}
    for j in nn[1:]:
        dv = cam[j] - cam[i0]
        key = (1 if dv[0] > 0 else -1, 1 if dv[1] > 0 else -1)
        if np.linalg.norm(dv) < 1.5 * step and key not in vec:
            vec[key] = dv
    for a, b in dirs:
        if (a, b) not in vec and (-a, -b) in vec:
            vec[(a, b)] = -vec[(-a, -b)]
    if len(vec) < 4:
        raise ValueError("cannot find the lattice directions around the anchor square; the "
                         "anchor must be inside the field of view with its neighbours visible")
    seen = {(0, 0): i0}
    used = {i0}
    queue = deque([((0, 0), i0, vec)])
    while queue:
        (a, b), i, v = queue.popleft()
        for d in dirs:
            key = (a + d[0], b + d[1])
            if key in seen:
                continue
            pred = cam[i] + v[d]
            dist, j = tree.query(pred)
            if dist < max_offset * np.linalg.norm(v[d]) and j not in used:
                seen[key] = j
                used.add(j)
                nv = dict(v)
                nv[d] = cam[j] - cam[i]
                nv[(-d[0], -d[1])] = -nv[d]
                queue.append((key, j, nv))
    if len(seen) < MIN_SQUARES:
        raise ValueError(f"matched only {len(seen)} squares to the projector lattice, need "
                         f"{MIN_SQUARES}; the pattern is too distorted or too sparse - use "
                         "a smaller square size")
    keys = np.array(list(seen.keys()), dtype=np.float64)
    idx = np.array(list(seen.values()))
    prj = np.asarray(anchor_projector, dtype=np.float64) + keys * s
    return cam[idx], prj


@dataclass(frozen=True)
class RectifyingTransform:
    """Camera px -> projector px on the reference plane.

    ``x_u = c + (x - c) (1 + k1 |x - c|^2 / r^2)`` then ``p ~ H [x_u, 1]``.

    Attributes
    ----------
    H : (3, 3) ndarray
        Homography, ``H[2, 2] = 1``.
    k1 : float
        Radial coefficient (0 for the plain homography model).
    centre : (2,) ndarray
        Centre of the radial term (camera px).
    radius : float
        Normalising radius (camera px).
    residuals : (N, 2) ndarray
        Fitted minus true projector px of the fitting points.
    model : str
        ``"homography"`` or ``"homography+radial"``.
    """

    H: np.ndarray
    k1: float
    centre: np.ndarray
    radius: float
    residuals: np.ndarray
    model: str

    @property
    def rms_px(self) -> float:
        """RMS residual distance (projector px)."""
        return float(np.sqrt(np.mean(np.sum(self.residuals ** 2, axis=1))))

    def apply(self, camera_pts: np.ndarray) -> np.ndarray:
        """Map ``(..., 2)`` camera px to projector px."""
        return _apply(self.H, self.k1, self.centre, self.radius,
                      np.asarray(camera_pts, dtype=np.float64))


def _apply(H, k1, centre, radius, x):
    d = x - centre
    xu = centre + d * (1.0 + k1 * np.sum(d * d, axis=-1, keepdims=True) / radius ** 2)
    q = xu @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def fit_rectifying_transform(camera_pts: np.ndarray, projector_pts: np.ndarray, *,
                             model: str = "homography",
                             centre: np.ndarray | None = None) -> RectifyingTransform:
    """Fit the transform that removes perspective (and distortion) on the plane.

    Parameters
    ----------
    camera_pts, projector_pts : (N, 2) array
        Matched centres, camera px and projector px (:func:`match_box_grid`).
    model : {"homography", "homography+radial"}
        A homography removes the perspective of a plane; ``"homography+radial"``
        adds one radial term about ``centre`` for lens distortion (thesis 5:
        "distortions from the projector optics").
    centre : (2,) array, optional
        Centre of the radial term, camera px (default: mean of the points;
        pass the principal point when it is known).

    Returns
    -------
    RectifyingTransform
        With ``residuals`` and ``rms_px`` in projector px.

    Raises
    ------
    ValueError
        For mismatched shapes, fewer than 8 points (9 with the radial term),
        non-finite points or an unknown model.

    Notes
    -----
    Normalised DLT (Hartley-Zisserman 4.1, via ``cv2.findHomography`` with all
    points) then Levenberg-Marquardt on the transfer error in the projector,
    ``sum |p_i - H(x_i)|^2`` (plus ``k1``).

    Examples
    --------
    >>> H = np.array([[2.0, 0.1, 5.0], [0.0, 1.9, -3.0], [1e-4, 0.0, 1.0]])
    >>> x = np.array([[u, v] for u in range(0, 200, 40) for v in range(0, 200, 40)], float)
    >>> q = np.c_[x, np.ones(len(x))] @ H.T
    >>> t = fit_rectifying_transform(x, q[:, :2] / q[:, 2:])
    >>> bool(np.allclose(t.H, H, atol=1e-8)), t.rms_px < 1e-8
    (True, True)
    """
    import cv2
    from scipy.optimize import least_squares

    if model not in ("homography", "homography+radial"):
        raise ValueError(f"model must be 'homography' or 'homography+radial', got {model!r}")
    x = np.asarray(camera_pts, dtype=np.float64)
    p = np.asarray(projector_pts, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape != p.shape:
        raise ValueError(f"camera_pts and projector_pts must both be (N, 2), got {x.shape} "
                         f"and {p.shape}")
    need = 8 if model == "homography" else 9
    if len(x) < need:
        raise ValueError(f"{len(x)} point pairs are too few for a {model} (need >= {need})")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
        raise ValueError("camera_pts and projector_pts must be finite")
    H0, _ = cv2.findHomography(x, p, 0)
    if H0 is None:
        raise ValueError("the homography fit failed: the points are degenerate (collinear?)")
    H0 = H0 / H0[2, 2]
    c = np.mean(x, axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    r = float(np.max(np.linalg.norm(x - c, axis=1))) or 1.0
    radial = model == "homography+radial"

    def unpack(q):
        H = np.append(q[:8], 1.0).reshape(3, 3)
        return H, (q[8] if radial else 0.0)

    def resid(q):
        H, k1 = unpack(q)
        return (_apply(H, k1, c, r, x) - p).ravel()

    q0 = np.append(H0.ravel()[:8], 0.0) if radial else H0.ravel()[:8]
    sol = least_squares(resid, q0, method="lm", x_scale="jac")
    H, k1 = unpack(sol.x)
    res = _apply(H, k1, c, r, x) - p
    return RectifyingTransform(H=H, k1=float(k1), centre=c, radius=r, residuals=res,
                               model=model)


def corner_spacing_regularity(rectified_pts: np.ndarray, square_px: int) -> dict:
    """Regularity of the rectified centres (the thesis's 0.75 px check, Fig. 5.10).

    Parameters
    ----------
    rectified_pts : (N, 2) array
        Centres mapped into the projector by the rectifying transform (px).
    square_px : int
        Side of the squares (projector px).

    Returns
    -------
    dict
        ``std_px``: standard deviation of the residuals of the best-fit lines
        ``u = a + b i`` per lattice row and ``v = a + b j`` per column (the
        thesis: "the standard deviation of the best fit line is 0.75107
        pixels"); ``period_px``: the mean fitted slope (should equal
        ``square_px``); ``n_lines``: the rows and columns used.

    Raises
    ------
    ValueError
        If no row or column holds 3 or more points.

    Notes
    -----
    Each point gets the lattice index ``i = round((u - (s - 1)/2) / s)``;
    lines with fewer than 3 points are skipped (a line through two points has
    no residual). The pooled standard deviation uses ``n - 2`` degrees of
    freedom per line.

    Examples
    --------
    >>> p = np.array([[u * 8 + 3.5, v * 8 + 3.5] for u in range(6) for v in range(4)])
    >>> r = corner_spacing_regularity(p, 8)
    >>> round(r["std_px"], 9), round(r["period_px"], 9), r["n_lines"]
    (0.0, 8.0, 10)
    """
    p = np.asarray(rectified_pts, dtype=np.float64).reshape(-1, 2)
    s = float(square_px)
    ij = np.round((p - (s - 1) / 2.0) / s).astype(int)
    ss, dof, slopes = 0.0, 0, []
    for axis in (0, 1):
        other = 1 - axis
        for key in np.unique(ij[:, other]):
            sel = ij[:, other] == key
            if sel.sum() < 3:
                continue
            k = ij[sel, axis].astype(np.float64)
            y = p[sel, axis]
            A = np.c_[np.ones_like(k), k]
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            ss += float(np.sum((y - A @ coef) ** 2))
            dof += int(sel.sum()) - 2
            slopes.append(coef[1])
    if not slopes:
        raise ValueError("no row or column of the rectified centres holds 3 or more points")
    return {"std_px": float(np.sqrt(ss / dof)) if dof else 0.0,
            "period_px": float(np.mean(slopes)), "n_lines": len(slopes)}


def _decompose_homography(Hn: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The four ``(R, t/d, n)`` with ``Hn ~ R + (t/d) n^T`` (Ma et al., section 5.3.3).

    SVD-based (robust also for a plane exactly facing the camera, where
    ``cv2.decomposeHomographyMat`` returns NaN).
    """
    sv = np.linalg.svd(Hn, compute_uv=False)
    if not sv[1] > 0:
        raise ValueError("the homography is singular; check the matches")
    Hs = Hn / sv[1]
    w, V = np.linalg.eigh(Hs.T @ Hs)  # ascending: sigma3^2, sigma2^2 = 1, sigma1^2
    s3, s1 = w[0], w[2]
    if s1 - s3 < 1e-12:
        raise ValueError("the homography is a pure rotation (no baseline); the projector and "
                         "camera must be apart for the reference-plane method")
    v1, v2, v3 = V[:, 2], V[:, 1], V[:, 0]
    a, b = np.sqrt(max(1.0 - s3, 0.0)), np.sqrt(max(s1 - 1.0, 0.0))
    out = []
    for sign in (1.0, -1.0):
        u = (a * v1 + sign * b * v3) / np.sqrt(s1 - s3)
        U = np.c_[v2, u, np.cross(v2, u)]
        W = np.c_[Hs @ v2, Hs @ u, np.cross(Hs @ v2, Hs @ u)]
        R = W @ U.T
        n = np.cross(v2, u)
        t = (Hs - R) @ n
        out += [(R, t, n), (R, -t, -n)]
    return out


def reference_plane_parameters(transform: RectifyingTransform | np.ndarray, *,
                               camera_K: np.ndarray, projector_K: np.ndarray,
                               period_px: float, baseline_mm: float | None = None,
                               mm_per_camera_px: float | None = None,
                               camera_points: np.ndarray | None = None,
                               source: str = "box-pattern reference-plane calibration") -> dict:
    """Eq. 2.5 parameters (L, D, f0) of a reference plane from its box-pattern homography.

    Parameters
    ----------
    transform : RectifyingTransform or (3, 3) array
        Camera px -> projector px on the plane (its ``H`` is used; a radial term
        is taken as removed, i.e. the plane is seen through ``H`` alone).
    camera_K, projector_K : (3, 3) array
        Intrinsics in px. Known from the devices: the focal length in px is
        the lens focal length over the pixel pitch (the thesis's projector:
        1.5 cm), the principal point the image centre.
    period_px : float
        Fringe period (projector px, along u) for which ``f0`` is wanted.
    baseline_mm, mm_per_camera_px : float
        The one physical length that fixes the scale (exactly one of them):
        the projector-camera baseline measured with a tape, or the size of a
        camera pixel on the plane at the image centre (a ruler on the plane:
        its length in mm over its length in px). Images alone fix everything
        up to this scale.
    camera_points : (N, 2) array, optional
        Camera points of the fit, used to reject decompositions that put them
        behind a device.
    source : str
        Stored as ``"source"``.

    Returns
    -------
    dict
        ``L_mm`` (perpendicular distance of the camera centre to the plane),
        ``D_mm`` (camera centre to projector centre), ``f0_per_mm`` (fringes
        per mm on the plane along the camera's x at the image centre),
        ``phase_sign`` (``"-1"`` when the projector sits on the camera's +x
        side), ``source``; and ``mm_per_camera_px``, ``mm_per_projector_px``
        (along x at the image centre), ``projector_distance_mm`` (projector
        centre to the plane along its optical axis, thesis Fig. 5.11),
        ``normal`` (unit plane normal, camera frame), ``projector_center_mm``.

    Raises
    ------
    ValueError
        For a bad matrix, period or scale, both or neither scale given, or no
        decomposition with the plane in front of both devices.

    Notes
    -----
    The plane ``n^T X = d`` (camera frame) induces ``K_p^-1 H K_c ~ R + t n^T / d``
    between camera and projector (Hartley-Zisserman 13.1), with
    ``X_p = R X_c + t``. Its SVD gives four ``(R, t/d, n)`` (Ma et al.); kept
    are those that see the points in front of both devices, then the one
    whose normal is closest to the camera axis (the thesis sets the system
    "parallel to a diffusive flat surface"). The scale then gives ``d``: from
    the baseline, ``d = D / |t/d|``; from the pixel size,
    ``d = s / |X^(u0 + 1/2) - X^(u0 - 1/2)|`` with the unit-distance plane
    point ``X^(u) = m(u) / (n . m(u))``, ``m = K_c^-1 [u, 1]``. Then ``L = d``,
    ``D = |R^T t|`` and ``f0 = |du_p / dx| / P`` at the image centre; for a
    plane facing the camera the projector distance equals
    ``f_p * (mm per projector px)`` by similar triangles (thesis Fig. 5.11).

    Examples
    --------
    >>> from fringescan.devices.virtual import VirtualRig
    >>> rig = VirtualRig("plane")
    >>> cam, prj = rig.camera_model(), rig.projector_model()
    >>> X = np.array([[x, y, 1100.0] for x in (-100, 0, 100) for y in (-80, 0, 80)])
    >>> t = fit_rectifying_transform(cam.project(X), prj.project(X))
    >>> p = reference_plane_parameters(t, camera_K=cam.K, projector_K=prj.K, period_px=16,
    ...                                baseline_mm=600.0)
    >>> round(p["L_mm"], 3), p["phase_sign"], round(p["projector_distance_mm"], 1)
    (1100.0, '-1', 1253.0)
    """
    H = transform.H if isinstance(transform, RectifyingTransform) else np.asarray(transform, float)
    Kc = np.asarray(camera_K, dtype=np.float64)
    Kp = np.asarray(projector_K, dtype=np.float64)
    for name, M in (("H", H), ("camera_K", Kc), ("projector_K", Kp)):
        if M.shape != (3, 3) or not np.all(np.isfinite(M)):
            raise ValueError(f"{name} must be a finite 3 x 3 matrix, got shape {M.shape}")
    if not (np.isfinite(period_px) and period_px > 0):
        raise ValueError(f"period_px must be finite and > 0, got {period_px}")
    if (baseline_mm is None) == (mm_per_camera_px is None):
        raise ValueError("give exactly one scale: baseline_mm (tape-measured projector-camera "
                         "distance) or mm_per_camera_px (a ruler on the plane)")
    scale = baseline_mm if baseline_mm is not None else mm_per_camera_px
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"the scale must be finite and > 0, got {scale}")
    if camera_points is not None:
        m = np.c_[np.asarray(camera_points, float), np.ones(len(camera_points))] @ \
            np.linalg.inv(Kc).T
    else:
        m = np.array([[0.0, 0.0, 1.0]])
    Hn = np.linalg.inv(Kp) @ H @ Kc
    if np.median((m @ Hn.T)[:, 2]) < 0:
        Hn = -Hn  # the scale of a homography is free; fix it to positive depths
    best = None
    for R, t, n in _decompose_homography(Hn):
        Xu = m / (m @ n)[:, None]  # plane points at unit distance d = 1
        if np.any(m @ n <= 0) or np.any((Xu @ R.T + t)[:, 2] <= 0):
            continue
        if best is None or n[2] > best[2][2]:
            best = (R, t, n)
    if best is None:
        raise ValueError("no decomposition of the homography puts the plane in front of both "
                         "camera and projector; check the intrinsics and the matches")
    R, t_d, n = best
    c0 = Kc[:2, 2]
    mpair = np.c_[np.array([c0 - [0.5, 0.0], c0 + [0.5, 0.0]]), np.ones(2)] @ np.linalg.inv(Kc).T
    Xpair = mpair / (mpair @ n)[:, None]
    if baseline_mm is not None:
        d = float(baseline_mm) / float(np.linalg.norm(t_d))
    else:
        d = float(mm_per_camera_px) / float(np.linalg.norm(Xpair[1] - Xpair[0]))
    Xpair = Xpair * d
    t = t_d * d
    Cp = -R.T @ t
    qp = np.c_[c0[None] + np.array([[-0.5, 0.0], [0.5, 0.0]]), np.ones(2)] @ H.T
    up = qp[:, :2] / qp[:, 2:3]
    dx_mm = float(np.linalg.norm(Xpair[1] - Xpair[0]))
    du = float(np.linalg.norm(up[1] - up[0]))
    axis = R.T @ np.array([0.0, 0.0, 1.0])
    lam = (d - n @ Cp) / (n @ axis)
    return {"L_mm": d, "D_mm": float(np.linalg.norm(Cp)),
            "f0_per_mm": du / dx_mm / float(period_px),
            "phase_sign": "-1" if Cp[0] > 0 else "+1", "source": source,
            "mm_per_camera_px": dx_mm, "mm_per_projector_px": dx_mm / du,
            "projector_distance_mm": float(lam), "normal": n.tolist(),
            "projector_center_mm": Cp.tolist()}


def calibrate_reference_plane(box_image: np.ndarray, anchor_image: np.ndarray,
                              square_px: int, *, camera_K: np.ndarray,
                              projector_K: np.ndarray, projector_size: tuple[int, int],
                              period_px: float,
                              baseline_mm: float | None = None,
                              mm_per_camera_px: float | None = None,
                              white_image: np.ndarray | None = None,
                              model: str = "homography") -> tuple[dict, dict]:
    """The whole box-pattern calibration of one reference plane from its images.

    Parameters
    ----------
    box_image, anchor_image : (H, W) array
        Camera images of ``checker_pattern(square_px)`` and of
        ``anchor_pattern(square_px)[0]`` on the plane.
    square_px : int
        Side of the projected squares (projector px; thesis: 8, 16 or 32).
    camera_K, projector_K, period_px, baseline_mm, mm_per_camera_px
        As :func:`reference_plane_parameters`.
    projector_size : (int, int)
        ``(width, height)`` of the projector (the patterns' size).
    white_image : (H, W) array, optional
        A full-white frame; pixels above half its median are the plane (see
        ``valid`` of :func:`box_centres_in_image`).
    model : str
        As :func:`fit_rectifying_transform`.

    Returns
    -------
    params : dict
        :func:`reference_plane_parameters`.
    report : dict
        ``n_squares`` (used), ``n_rejected`` (outliers dropped: residual over
        5 x the robust rms and over 1 px), ``rms_px`` (rectifying residual, projector px),
        ``spacing_std_px`` (thesis check, 0.75 px there), ``period_fit_px``,
        ``k1`` and the :class:`RectifyingTransform` under ``transform``.

    Raises
    ------
    ValueError
        From the steps, naming the image at fault.

    Examples
    --------
    >>> from fringescan.devices.virtual import RigConfig, VirtualRig
    >>> from fringescan.processing.patterns import checker_pattern
    >>> rig = VirtualRig("plane", RigConfig(camera_size=(320, 256), camera_f_px=709.0), rng=0)
    >>> cam, prj = rig.camera_model(), rig.projector_model()
    >>> box = rig.render(checker_pattern(32, size=prj.size))
    >>> anc = rig.render(anchor_pattern(32, size=prj.size)[0])
    >>> p, r = calibrate_reference_plane(box, anc, 32, camera_K=cam.K, projector_K=prj.K,
    ...                                  projector_size=prj.size, period_px=16,
    ...                                  baseline_mm=600.0)
    >>> abs(p["L_mm"] - 1100) < 20, r["n_squares"] > 100
    (True, True)
    """
    valid = None
    if white_image is not None:
        w = _check_image(white_image, "white image")
        valid = w > 0.5 * np.median(w)
    pts = box_centres_in_image(box_image, valid=valid, what=f"box image ({square_px} px)")
    anchor = anchor_in_image(anchor_image, what=f"anchor image ({square_px} px)")
    _, anchor_p = anchor_pattern(square_px, size=projector_size)
    cam, prj = match_box_grid(pts, square_px, anchor, anchor_p)
    centre = np.asarray(camera_K, float)[:2, 2]
    t = fit_rectifying_transform(cam, prj, model=model, centre=centre)
    # One pass of outlier rejection (a square half hidden by dirt, an edge of the plane):
    # 5 x the robust rms (1.4826 x MAD of the distances), at least 1 px.
    dist = np.linalg.norm(t.residuals, axis=1)
    good = dist <= max(1.0, 5.0 * 1.4826 * float(np.median(dist)))
    if not good.all() and good.sum() >= MIN_SQUARES:
        cam, prj = cam[good], prj[good]
        t = fit_rectifying_transform(cam, prj, model=model, centre=centre)
    reg = corner_spacing_regularity(t.apply(cam), square_px)
    params = reference_plane_parameters(t, camera_K=camera_K, projector_K=projector_K,
                                        period_px=period_px, baseline_mm=baseline_mm,
                                        mm_per_camera_px=mm_per_camera_px, camera_points=cam)
    report = {"n_squares": int(len(cam)), "n_rejected": int((~good).sum()),
              "rms_px": t.rms_px, "spacing_std_px": reg["std_px"],
              "period_fit_px": reg["period_px"], "k1": t.k1, "transform": t}
    return params, report
