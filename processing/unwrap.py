"""Phase unwrapping: temporal (hierarchical), spatial (flood fill, quality-guided), Gray code.

Thesis section 3.4. All phases are in radians. Wrapped phase follows the
convention of ``docs/CONVENTIONS.md``: ``Omega = wrap(2*pi*u_p/P)`` in
``(-pi, pi]``, absolute phase ``Phi = 2*pi*u_p/P``. Invalid pixels are NaN in
float maps and ``False`` in masks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

TWO_PI = 2.0 * np.pi
_INV_2PI = 1.0 / TWO_PI


# --------------------------------------------------------------------------- helpers


def _as_image(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _as_mask(mask: np.ndarray | None, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    if m.dtype != bool:
        raise ValueError(f"{name} must be a boolean array, got dtype {m.dtype}")
    return m


def wrap(phase: np.ndarray) -> np.ndarray:
    """Wrap a phase to the interval ``(-pi, pi]``.

    Parameters
    ----------
    phase : array_like
        Phase in radians, any shape. NaN stays NaN.

    Returns
    -------
    ndarray
        ``phase - 2*pi*k`` with the integer k that puts it in ``(-pi, pi]``
        (float64, same shape).

    Notes
    -----
    Computed as ``phase - 2*pi*rint(phase / (2*pi))`` (faster than ``mod``),
    then ``-pi`` is mapped to ``+pi`` (the closed end of the interval, like
    ``atan2``).

    Examples
    --------
    >>> import numpy as np
    >>> wrap(np.array([0.0, 1.5 * np.pi, -np.pi, np.pi, 7.0])).round(4).tolist()
    [0.0, -1.5708, 3.1416, 3.1416, 0.7168]
    """
    p = np.asarray(phase, dtype=np.float64)
    out = np.array(p * _INV_2PI, dtype=np.float64)
    np.rint(out, out=out)
    out *= -TWO_PI
    out += p
    out[out <= -np.pi] += TWO_PI
    return out if out.ndim else out[()]


# --------------------------------------------------------------------------- temporal


class TemporalResult(NamedTuple):
    """Result of :func:`unwrap_temporal`.

    Attributes
    ----------
    unwrapped_phase : (H, W) float64
        Absolute phase of the finest period (radians), NaN where invalid.
    fringe_order : (H, W) int32
        ``k`` with ``unwrapped_phase = wrapped_finest + 2*pi*k``; 0 where invalid.
    ambiguous : (H, W) bool
        True where a rounding residual of some step came within ``eps`` of the
        decision boundary ``+-pi``, or where an input was NaN or masked.
    """

    unwrapped_phase: np.ndarray
    fringe_order: np.ndarray
    ambiguous: np.ndarray


def _as_map_list(wrapped_phases: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(wrapped_phases, np.ndarray):
        if wrapped_phases.ndim != 3:
            raise ValueError(
                f"wrapped_phases must be an (n, H, W) array or a sequence of (H, W) maps, "
                f"got shape {wrapped_phases.shape}"
            )
        maps = list(wrapped_phases)
    else:
        maps = [np.asarray(m) for m in wrapped_phases]
    if len(maps) == 0:
        raise ValueError("wrapped_phases is empty: give at least one wrapped phase map")
    shape = maps[0].shape
    if len(shape) == 2 and 0 in shape:
        raise ValueError(f"wrapped_phases holds empty maps of shape {shape}")
    for i, m in enumerate(maps):
        if m.ndim != 2:
            raise ValueError(f"wrapped_phases[{i}] must be 2-D (H, W), got shape {m.shape}")
        if m.shape != shape:
            raise ValueError(
                f"wrapped_phases[{i}] has shape {m.shape}, expected {shape} like map 0"
            )
        if not np.issubdtype(m.dtype, np.floating):
            raise ValueError(f"wrapped_phases[{i}] must be a float array, got dtype {m.dtype}")
    return maps


#: The temporal kernel takes its maps as a tuple padded to a multiple of this length.
_MAPS_PER_VARIANT = 16


def unwrap_temporal(
    wrapped_phases: np.ndarray | Sequence[np.ndarray],
    periods_px: Sequence[float] | np.ndarray,
    *,
    extent_px: float | None = None,
    eps: float | None = None,
    mask: np.ndarray | None = None,
) -> TemporalResult:
    """Hierarchical temporal phase unwrapping from the coarsest to the finest period.

    Parameters
    ----------
    wrapped_phases : (n, H, W) array or sequence of n (H, W) arrays
        Wrapped phase maps in radians, one per period, coarsest first. The
        coarsest map must be wrapped to ``(-pi, pi]`` up to a multiple of
        ``2*pi``; the finer ones may carry any ``2*pi`` offset. float32 or
        float64 (computed in float64). A sequence is not copied into a stack.
    periods_px : sequence of n floats
        Fringe periods in projector pixels, strictly decreasing (coarse -> fine).
    extent_px : float, optional
        Projector extent along the fringe axis (px), e.g. 1920. The coarsest
        period must be ``>= extent_px`` (at most one fringe). None assumes
        ``extent_px = periods_px[0]``.
    eps : float, optional
        Temporal error term ``eps = 3 sigma_phi`` of one wrapped map in radians
        (:func:`temporal_error_term`). Sets the ambiguity margin (Notes) and is
        checked against the period ratios. None uses a margin of ``pi/4`` and
        no check.
    mask : (H, W) bool, optional
        Pixels to unwrap; others come back NaN and ambiguous.

    Returns
    -------
    TemporalResult
        ``unwrapped_phase`` (H, W) absolute phase of the finest period (rad),
        ``fringe_order`` (H, W) int32 of the finest map (0 where invalid) and
        ``ambiguous`` (H, W) bool.

    Raises
    ------
    ValueError
        On shape mismatch, periods that are not positive and strictly
        decreasing, a coarsest period shorter than ``extent_px`` (it then holds
        ``extent_px / P0 > 1`` fringes and cannot be made absolute), or an
        ``eps`` with ``(P_prev/P_next + 1) * eps >= pi`` for some step.

    Notes
    -----
    Huntley and Saldner (1997), Burke et al. (2002), thesis Eq. 3.24. The
    coarsest wrapped phase is made absolute on ``[0, 2 pi E/P0)`` by moving the
    cut into the unused part of the circle,
    ``Phi_0 = mod(phi_0 + delta, 2 pi) - delta``, ``delta = pi (1 - E/P0)``;
    with ``E = P0`` (``extent_px=None``) ``delta = 0`` and pixels at phase
    ~0 (the first projector columns) may come out at ~2 pi: prefer ``P0 > E``
    (e.g. 2048 px for a 1920 px DMD). Each finer map i is then unwrapped with
    the scaled previous absolute phase as reference::

        k_i   = round((Phi_{i-1} * P_{i-1} / P_i - phi_i) / (2 pi))
        Phi_i = phi_i + 2 pi k_i

    With an error ``e`` of each wrapped map the residual of the rounding is
    ``(P_{i-1}/P_i) e_{i-1} - e_i``; the rounding fails when it exceeds
    ``pi``. With ``|e| <= eps = 3 sigma_phi`` (Eq. 3.23) this cannot happen
    while ``(P_{i-1}/P_i + 1) eps < pi``, the thesis's requirement that the
    error term stay below 180 degrees for the ratio used. A pixel is flagged
    ambiguous where ``|residual| > pi - Delta_i`` at some step i, with
    ``Delta_i = 5 s_i^2 / pi`` and ``s_i = sqrt((P_{i-1}/P_i)^2 + 1) eps / 3``
    the residual's standard deviation: given an order error, the residual lies
    within ``Delta_i`` of the boundary with probability ``1 - exp(-5)``
    (99.3 %), and at low noise the margin vanishes so no correct pixel is
    flagged. Pixels whose coarsest phase lies within ``eps`` of the moved cut
    are flagged too (noise may have put them on its wrong side). Without
    ``eps`` the margin is ``pi / 4`` and the cut is not checked. Computed in
    cycles by one compiled pass over the maps, parallel over rows
    (``processing/_kernels.py``); no input is copied into a stack.

    References
    ----------
    J. M. Huntley and H. O. Saldner, Meas. Sci. Technol. 8 (1997) 986-992.
    J. Burke et al., Opt. Lasers Eng. 38 (2002) 13-33. Thesis section 3.4.2.

    Examples
    --------
    >>> import numpy as np
    >>> u = np.arange(1920.0)[None, :]
    >>> periods = [2048.0, 256.0, 16.0]
    >>> maps = [wrap(2 * np.pi * u / p) for p in periods]
    >>> res = unwrap_temporal(maps, periods, extent_px=1920)
    >>> bool(np.allclose(res.unwrapped_phase, 2 * np.pi * u / 16.0))
    True
    >>> int(res.fringe_order.max()), bool(res.ambiguous.any())
    (120, False)
    """
    maps = _as_map_list(wrapped_phases)
    periods = np.asarray(periods_px, dtype=np.float64).ravel()
    n = len(maps)
    if periods.size != n:
        raise ValueError(f"got {n} wrapped phase maps but {periods.size} periods")
    if not np.all(np.isfinite(periods)) or np.any(periods <= 0):
        raise ValueError(f"periods_px must be positive and finite, got {periods.tolist()}")
    if n > 1 and np.any(np.diff(periods) >= 0):
        raise ValueError(
            f"periods_px must be strictly decreasing (coarsest first), got {periods.tolist()}"
        )
    p0 = periods[0]
    extent = p0 if extent_px is None else float(extent_px)
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError(f"extent_px must be positive, got {extent_px}")
    if p0 < extent:
        raise ValueError(
            f"the period list cannot unwrap: the coarsest period {p0:g} px holds "
            f"{extent / p0:.3g} fringes over the projector extent of {extent:g} px, so its "
            f"phase is not absolute; add a period >= {extent:g} px (e.g. "
            f"{2 ** int(np.ceil(np.log2(extent)))}) or use a Gray code"
        )
    ratios = periods[:-1] / periods[1:]
    if eps is not None:
        eps = float(eps)
        if not np.isfinite(eps) or eps < 0:
            raise ValueError(f"eps must be a finite non-negative angle in radians, got {eps}")
        worst = (ratios + 1.0) * eps
        if np.any(worst >= np.pi):
            i = int(np.argmax(worst))
            raise ValueError(
                f"eps = {eps:.4g} rad is too large for the step {periods[i]:g} -> "
                f"{periods[i + 1]:g} px (ratio {ratios[i]:.4g}): the rounding error "
                f"(ratio + 1) * eps = {worst[i]:.4g} rad reaches pi (180 deg); use a smaller "
                f"period ratio or less noisy phase"
            )
        # Residual std of step i: s_i = sqrt(r_i^2 + 1) sigma with sigma = eps / 3. Given
        # an error (|e| > pi), the excess |e| - pi is ~exponential with mean s^2 / pi, so
        # a margin of 5 s^2 / pi below pi catches 1 - exp(-5) = 99.3 % of the errors,
        # while at low noise (s << pi) it shrinks to ~0 and flags no correct pixel.
        s_res = np.sqrt(ratios**2 + 1.0) * eps / 3.0
        margin = np.minimum(5.0 * s_res**2 / np.pi, np.pi)
    else:
        margin = np.full(ratios.shape, np.pi / 4)
    shape = maps[0].shape
    m = np.ones(shape, dtype=bool) if mask is None else _as_mask(mask, shape)
    d_cycles = 0.5 * (1.0 - extent / p0)
    inv_thr = 1.0 / np.maximum((np.pi - margin) * _INV_2PI, 1e-300)
    cut = 0.0 if eps is None else eps * _INV_2PI

    out_phase = np.empty(shape)
    out_order = np.empty(shape, dtype=np.int32)
    ambiguous = np.empty(shape, dtype=bool)
    from fringescan.processing._kernels import temporal_unwrap_kernel

    # numba compiles the kernel once per tuple length, so the tuple is padded to a multiple
    # of 16 maps (the kernel reads the first len(ratios) + 1): one compiled variant serves
    # every protocol, and `python -m fringescan.processing.warm` compiles it before a scan
    arrays = [np.ascontiguousarray(x, dtype=np.float64) for x in maps]
    arrays += [arrays[0]] * (-len(arrays) % _MAPS_PER_VARIANT)
    temporal_unwrap_kernel(tuple(arrays), m, ratios, float(d_cycles), inv_thr, float(cut),
                           out_phase, out_order, ambiguous)
    return TemporalResult(out_phase, out_order, ambiguous)


def temporal_error_term(
    phase_a: np.ndarray, phase_b: np.ndarray, mask: np.ndarray | None = None
) -> float:
    """Temporal error term ``eps = 3 sigma_phi`` from two captures of the same period.

    Parameters
    ----------
    phase_a, phase_b : (H, W) array
        Wrapped phase (rad) of the same fringe period, captured at different
        times with the scene unchanged.
    mask : (H, W) bool, optional
        Pixels to use; NaN pixels are always skipped.

    Returns
    -------
    float
        ``eps = 3 sigma_phi`` in radians.

    Raises
    ------
    ValueError
        On shape mismatch or fewer than 2 valid pixels.

    Notes
    -----
    Thesis Eq. 3.23. The difference of two independent captures, each with
    phase noise of standard deviation ``sigma_phi``, has variance
    ``2 sigma_phi**2``; hence ``sigma_phi = std(wrap(a - b)) / sqrt(2)``. The
    difference is wrapped (the two maps may wrap at different pixels) and taken
    about its circular mean, so a constant drift between the captures is not
    counted as noise.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> phi = np.linspace(-3, 3, 200_000).reshape(400, 500)
    >>> a = wrap(phi + rng.normal(0, 0.05, phi.shape))
    >>> b = wrap(phi + rng.normal(0, 0.05, phi.shape))
    >>> print(round(temporal_error_term(a, b), 2))
    0.15
    """
    a = np.asarray(phase_a, dtype=np.float64)
    b = np.asarray(phase_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"phase_a {a.shape} and phase_b {b.shape} must have the same shape")
    d = wrap(a - b)
    valid = np.isfinite(d)
    if mask is not None:
        valid &= _as_mask(mask, a.shape)
    d = d[valid]
    if d.size < 2:
        raise ValueError(f"need at least 2 valid pixels to estimate sigma_phi, got {d.size}")
    centre = np.angle(np.mean(np.exp(1j * d)))
    d = wrap(d - centre)
    sigma_phi = float(np.std(d, ddof=1)) / np.sqrt(2.0)
    return 3.0 * sigma_phi


# --------------------------------------------------------------------------- spatial


class SpatialResult(NamedTuple):
    """Result of :func:`unwrap_floodfill`.

    Attributes
    ----------
    unwrapped_phase : (H, W) float64
        Unwrapped phase (rad), NaN at null pixels.
    labels : (H, W) int32
        Group index of each pixel (0 .. G-1), -1 for null pixels.
    mask : (H, W) bool
        Pixels kept (in a group of at least ``min_group_size`` pixels).
    """

    unwrapped_phase: np.ndarray
    labels: np.ndarray
    mask: np.ndarray


def _pixel_edges(shape: tuple[int, int], connectivity: int) -> list[tuple[tuple, tuple]]:
    """Slices (a, b) into an (H, W) array for each neighbour direction."""
    s = slice(None)
    edges = [
        ((s, slice(None, -1)), (s, slice(1, None))),  # horizontal
        ((slice(None, -1), s), (slice(1, None), s)),  # vertical
    ]
    if connectivity == 8:
        edges += [
            ((slice(None, -1), slice(None, -1)), (slice(1, None), slice(1, None))),
            ((slice(None, -1), slice(1, None)), (slice(1, None), slice(None, -1))),
        ]
    return edges


def _tree_offsets(
    n_nodes: int, rows: np.ndarray, cols: np.ndarray, steps: np.ndarray, roots: np.ndarray
) -> np.ndarray:
    """Integer offsets N on a spanning forest, N = 0 at the roots.

    ``steps[e] = N[cols[e]] - N[rows[e]]`` for each tree edge. A virtual node
    joins the roots so one breadth-first pass orients every tree; the offsets
    are then accumulated by pointer jumping (log2(depth) vectorised passes).
    """
    from scipy import sparse
    from scipy.sparse import csgraph

    v = n_nodes
    r = np.concatenate([rows, np.full(roots.size, v)])
    c = np.concatenate([cols, roots])
    g = sparse.csr_matrix((np.ones(r.size), (r, c)), shape=(n_nodes + 1, n_nodes + 1))
    _, pred = csgraph.breadth_first_order(g, v, directed=False, return_predecessors=True)
    par = pred.astype(np.int64)
    par[par < 0] = v  # the virtual root and nodes outside every tree
    par[v] = v
    acc = np.zeros(n_nodes + 1, dtype=np.int64)
    child_is_col = par[cols] == rows
    acc[cols[child_is_col]] = steps[child_is_col]
    acc[rows[~child_is_col]] = -steps[~child_is_col]
    acc[roots] = 0
    # Invariant acc[i] = N[i] - N[par[i]]; jump until every node points at the root.
    while True:
        pp = par[par]
        if np.array_equal(pp, par):
            break
        acc += acc[par]
        par = pp
    return acc[:n_nodes]


def _label_groups(w: np.ndarray, t: float, connectivity: int) -> tuple[np.ndarray, list]:
    """Label groups of pixels joined by edges with ``|p - p'| < t`` (NaN = invalid).

    Returns the labels (0 for invalid pixels, groups 1..) and per direction the
    plain differences ``p_b - p_a`` across the edges.
    """
    H, W = w.shape
    diffs = []
    similar = []
    for a, b in _pixel_edges((H, W), connectivity):
        d = w[b] - w[a]
        diffs.append(d)
        similar.append(np.abs(d) < t)  # NaN compares False: invalid pixels link nothing
    valid = ~np.isnan(w)
    if connectivity == 4:
        import cv2

        # Edge-based labelling as a pixel labelling of a grid twice as fine: pixel
        # nodes at even (row, col), edge nodes between them, 4-connected.
        big = np.zeros((2 * H - 1, 2 * W - 1), dtype=np.uint8)
        big[::2, ::2] = valid
        big[::2, 1::2] = similar[0]
        big[1::2, ::2] = similar[1]
        _, lab = cv2.connectedComponents(big, connectivity=4, ltype=cv2.CV_32S)
        labels = np.ascontiguousarray(lab[::2, ::2])
    else:
        from scipy import sparse
        from scipy.sparse import csgraph

        idx = np.arange(H * W).reshape(H, W)
        pe = _pixel_edges((H, W), 8)
        ii = np.concatenate([idx[a][s] for (a, _), s in zip(pe, similar, strict=True)])
        jj = np.concatenate([idx[b][s] for (_, b), s in zip(pe, similar, strict=True)])
        g = sparse.coo_matrix((np.ones(ii.size, np.int8), (ii, jj)), shape=(H * W, H * W))
        _, lab = csgraph.connected_components(g.tocsr(), directed=True, connection="weak")
        # Make invalid pixels label 0 and groups 1.. (consecutive).
        lab = lab.reshape(H, W).astype(np.int64)
        lab[~valid] = -1
        _, inv = np.unique(lab, return_inverse=True)
        labels = inv.reshape(H, W).astype(np.int32)
        if valid.all():
            labels += 1
    return labels, diffs


def unwrap_floodfill(
    wrapped: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    seed: tuple[int, int] | None = None,
    threshold: float = 1.0,
    min_group_size: int = 50,
    connectivity: int = 4,
    refill_small_groups: bool = True,
) -> SpatialResult:
    """Spatial unwrapping by grouping and longest-border-first joining (HoloStudio).

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase (rad), NaN where invalid.
    mask : (H, W) bool, optional
        Pixels to use (True); others are null.
    seed : (row, col), optional
        Seed pixel; its group gets ``N = 0``. Default: the largest group.
    threshold : float
        ``t`` (rad): neighbours with ``|p - p'| < t`` belong to the same group.
        Must lie in ``(0, 2 pi)``; keep it well below ``2 pi`` minus the
        largest true phase step between neighbours (1 rad is typical).
    min_group_size : int
        ``g``: groups with fewer pixels become null (NaN).
    connectivity : {4, 8}
        Pixel neighbourhood (8 is slower: labelled by a sparse graph).
    refill_small_groups : bool
        After joining, give the pixels of discarded groups that touch unwrapped
        pixels the ``2 pi`` multiple that brings them within ``t`` of their
        unwrapped neighbours' mean (repeated until nothing changes). These are
        mostly pixels that noise carried across a ``2 pi`` jump, which the
        thesis's rule would null; groups isolated from the kept ones (islands
        of the mask) stay null. The refilled pixels share one extra label,
        ``labels.max()``. ``False`` is the thesis's algorithm exactly.

    Returns
    -------
    SpatialResult
        ``unwrapped_phase`` (H, W) float64 (rad, NaN at null pixels),
        ``labels`` (H, W) int32 (group index, -1 null), ``mask`` (H, W) bool
        of the pixels kept.

    Raises
    ------
    ValueError
        On bad shapes or parameters, or a seed pixel that is null.

    Notes
    -----
    Thesis 3.4.1, Eq. 3.20-3.22. (1) Groups: connected pixels whose *wrapped*
    values differ by ``|p - p'| < t`` (Eq. 3.20; the plain difference, not
    re-wrapped, so the ``2 pi`` jumps separate groups). (2) Groups smaller than
    ``g`` become null. (3) For each pair of neighbouring groups the border
    length (number of pixel edges) and the mean difference
    ``d = mean(p_known - p_new)`` across it are recorded. (4) From the seed's
    group (``N = 0``) the neighbour with the longest border to the known set
    is attached repeatedly (Prim's order, i.e. the maximum spanning tree of the
    group graph weighted by border length) with ``N_new = N_known +
    round(d / 2 pi)``; this is Eq. 3.21 (``d > pi`` -> one more, ``d < -pi``
    -> one less) generalised to jumps of several ``2 pi``. (5) ``p_new = p +
    2 pi N`` (Eq. 3.22). Groups not connected to the seed's group (separated by
    null pixels) are unwrapped per connected component from the component's
    largest group with ``N = 0``: each is internally consistent, but its
    offset to the seed's component is undetermined.

    Vectorised: groups by a connected-component labelling of the edges
    (OpenCV on a grid twice as fine), border statistics by ``np.unique`` and
    ``np.bincount`` over the edges between groups, the tree by
    ``scipy.sparse.csgraph.minimum_spanning_tree``.

    References
    ----------
    Thesis section 3.4.1 (HoloStudio, Harrington et al. 2011; Furlong 1999).

    Examples
    --------
    >>> import numpy as np
    >>> v, u = np.mgrid[0:64, 0:80]
    >>> phi = 2 * np.pi * (u / 16 + v / 32)
    >>> res = unwrap_floodfill(wrap(phi), min_group_size=10)
    >>> k = np.round((res.unwrapped_phase - phi) / (2 * np.pi))
    >>> bool(np.allclose(res.unwrapped_phase, phi + 2 * np.pi * k[0, 0]))
    True
    """
    from scipy import sparse
    from scipy.sparse import csgraph

    w = _as_image(wrapped, "wrapped")
    shape = w.shape
    H, W = shape
    if not (np.isfinite(threshold) and 0 < threshold < TWO_PI):
        raise ValueError(f"threshold must lie in (0, 2 pi) rad, got {threshold}")
    if int(min_group_size) != min_group_size or min_group_size < 1:
        raise ValueError(f"min_group_size must be a positive integer, got {min_group_size}")
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
    valid = np.isfinite(w)
    if mask is not None:
        valid &= _as_mask(mask, shape)
    if not valid.all():
        w = np.where(valid, w, np.nan)  # masked and +-inf pixels -> NaN

    lab, diffs = _label_groups(w, float(threshold), connectivity)
    sizes = np.bincount(lab.ravel())
    keep = sizes >= min_group_size
    keep[0] = False
    new_id = np.full(sizes.size, -1, dtype=np.int32)
    new_id[keep] = np.arange(int(keep.sum()), dtype=np.int32)
    labels = new_id[lab]
    sizes = sizes[keep]
    G = sizes.size
    kept = labels >= 0
    if G == 0:
        return SpatialResult(np.full(shape, np.nan), labels, kept)

    # Border statistics over the edges between two different kept groups.
    los, his, dls = [], [], []
    for (a, b), d in zip(_pixel_edges(shape, connectivity), diffs, strict=True):
        la, lb = labels[a], labels[b]
        cross = (la != lb) & (la >= 0) & (lb >= 0)
        la, lb, d = la[cross], lb[cross], d[cross]
        swap = la > lb
        lo = np.where(swap, lb, la)
        hi = np.where(swap, la, lb)
        # d = p_b - p_a; store p_lo - p_hi
        los.append(lo)
        his.append(hi)
        dls.append(np.where(swap, d, -d))
    lo = np.concatenate(los).astype(np.int64)
    hi = np.concatenate(his).astype(np.int64)
    dl = np.concatenate(dls)

    if seed is None:
        seed_group = int(np.argmax(sizes))
    else:
        sr, sc = (int(x) for x in seed)
        if not (0 <= sr < H and 0 <= sc < W):
            raise ValueError(f"seed {seed} lies outside the image of shape {shape}")
        seed_group = int(labels[sr, sc])
        if seed_group < 0:
            raise ValueError(
                f"seed pixel {seed} is null (masked, NaN or in a group smaller than "
                f"min_group_size={min_group_size})"
            )

    if lo.size:
        key = lo * G + hi
        uniq, inv = np.unique(key, return_inverse=True)
        count = np.bincount(inv)
        mean_d = np.bincount(inv, weights=dl) / count
        p_lo, p_hi = uniq // G, uniq % G
        # N_hi - N_lo = round(mean(p_lo - p_hi) / 2 pi), Eq. 3.21 generalised
        step_pair = np.rint(mean_d * _INV_2PI).astype(np.int64)
        weight = (count.max() + 1.0) - count  # minimum spanning tree = longest borders
        gg = sparse.csr_matrix((weight, (p_lo, p_hi)), shape=(G, G))
        tree = csgraph.minimum_spanning_tree(gg).tocoo()
        tr, tc = tree.row.astype(np.int64), tree.col.astype(np.int64)
        tlo, thi = np.minimum(tr, tc), np.maximum(tr, tc)
        pos = np.searchsorted(uniq, tlo * G + thi)
        tsteps = np.where(tr == tlo, step_pair[pos], -step_pair[pos])  # N[tc] - N[tr]
        _, comp = csgraph.connected_components(tree, directed=False)
    else:
        tr = tc = tsteps = np.zeros(0, dtype=np.int64)
        comp = np.arange(G)
    # Root of each component: the seed's group, else the component's largest group.
    order = np.lexsort((-sizes, comp))
    first = np.ones(G, dtype=bool)
    first[1:] = comp[order[1:]] != comp[order[:-1]]
    roots = order[first]
    roots[comp[roots] == comp[seed_group]] = seed_group
    N = _tree_offsets(G, tr, tc, tsteps, roots.astype(np.int64))

    out = np.full(shape, np.nan)
    out[kept] = w[kept] + TWO_PI * N[labels[kept]]
    if refill_small_groups:
        kept = _refill(out, w, valid & ~kept, float(threshold))
        labels[kept & (labels < 0)] = G  # one extra label for the refilled pixels
    return SpatialResult(out, labels, kept)


def _refill(out: np.ndarray, w: np.ndarray, todo: np.ndarray, threshold: float) -> np.ndarray:
    """Fill ``todo`` pixels from their unwrapped 4-neighbours, in place; returns the kept mask.

    Works on the flat indices of the pixels still to fill (about 1 % of the image), so
    each pass costs in proportion to them, not to the image.
    """
    H, W = out.shape
    flat_out = out.ravel()
    flat_w = w.ravel()
    idx = np.flatnonzero(todo)
    # Each pass fills one ring of pixels around the unwrapped ones; discarded groups are
    # small (< g pixels), so a few passes suffice. The bound keeps pathological input cheap.
    for _ in range(64):
        if idx.size == 0:
            break
        row, col = np.divmod(idx, W)
        total = np.zeros(idx.size)
        count = np.zeros(idx.size)
        for step, inside in ((-W, row > 0), (W, row < H - 1), (-1, col > 0), (1, col < W - 1)):
            nb = np.where(inside, idx + step, idx)
            vals = flat_out[nb]
            have = inside & np.isfinite(vals)
            total += np.where(have, vals, 0.0)
            count += have
        cand = count > 0
        if not cand.any():
            break
        ref = total[cand] / count[cand]
        wc = flat_w[idx[cand]]
        x = wc + TWO_PI * np.rint((ref - wc) * _INV_2PI)
        ok = np.abs(x - ref) < threshold
        if not ok.any():
            break
        filled = idx[cand][ok]
        flat_out[filled] = x[ok]
        keep = np.ones(idx.size, bool)
        keep[np.flatnonzero(cand)[ok]] = False
        idx = idx[keep]
    return np.isfinite(out)

def _reliability(w: np.ndarray) -> np.ndarray:
    """Herraez et al. (2002) reliability 1/D from wrapped second differences (NaN = invalid)."""
    H, W = w.shape
    p = np.full((H + 2, W + 2), np.nan)
    p[1:-1, 1:-1] = w
    c = w
    pairs = [
        (p[1:-1, :-2], p[1:-1, 2:]),  # horizontal
        (p[:-2, 1:-1], p[2:, 1:-1]),  # vertical
        (p[:-2, :-2], p[2:, 2:]),  # diagonal
        (p[:-2, 2:], p[2:, :-2]),  # anti-diagonal
    ]
    s = np.zeros((H, W))
    n = np.zeros((H, W))
    for a, b in pairs:
        sd = wrap(a - c) - wrap(c - b)
        ok = ~np.isnan(sd)
        s += np.where(ok, sd * sd, 0.0)
        n += ok
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.sqrt(s * 4.0 / n)  # missing neighbours: mean of the available terms
        r = 1.0 / (d + 1e-6)
    r[n == 0] = 0.0
    return r


def unwrap_quality_guided(
    wrapped: np.ndarray, mask: np.ndarray | None = None, *, quality: np.ndarray | None = None
) -> np.ndarray:
    """Quality-guided spatial unwrapping along reliability-sorted edges.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase (rad), NaN where invalid.
    mask : (H, W) bool, optional
        Pixels to use (True).
    quality : (H, W) array, optional
        Pixel quality, higher is better (e.g. the modulation). Default: the
        reliability ``1/D`` of Herraez et al. from wrapped second differences.

    Returns
    -------
    ndarray
        (H, W) float64 unwrapped phase (rad), NaN at invalid pixels.

    Raises
    ------
    ValueError
        On bad shapes or a quality map that is not finite on valid pixels.

    Notes
    -----
    Herraez et al. (2002): each edge between valid 4-neighbours gets the sum
    of its pixels' qualities; edges are taken from the most reliable down and
    join two groups when their pixels are not yet in the same group, the
    second group being shifted by the multiple of ``2 pi`` that makes the pair
    continuous. Processing edges in that order with union-find is Kruskal's
    algorithm, so the joining edges form the maximum spanning tree of the
    quality-weighted pixel graph; the phase is integrated along that tree
    (``N_b = N_a - round((p_b - p_a) / 2 pi)``), vectorised by pointer jumping.
    Each connected region of valid pixels is unwrapped on its own (its offset
    is undetermined; no minimum region size, unlike :func:`unwrap_floodfill`).

    References
    ----------
    M. A. Herraez, D. R. Burton, M. J. Lalor, M. A. Gdeisat, Appl. Opt. 41
    (2002) 7437-7444.

    Examples
    --------
    >>> import numpy as np
    >>> v, u = np.mgrid[0:64, 0:80]
    >>> phi = 2 * np.pi * (u / 16 + v / 32)
    >>> out = unwrap_quality_guided(wrap(phi))
    >>> bool(np.allclose(out - out[0, 0], phi - phi[0, 0]))
    True
    """
    from scipy import sparse
    from scipy.sparse import csgraph

    w = _as_image(wrapped, "wrapped")
    shape = w.shape
    H, W = shape
    valid = np.isfinite(w)
    if mask is not None:
        valid &= _as_mask(mask, shape)
    w = np.where(valid, w, np.nan)
    if quality is None:
        q = _reliability(w)
    else:
        q = _as_image(quality, "quality")
        if q.shape != shape:
            raise ValueError(f"quality must have shape {shape}, got {q.shape}")
        if not np.isfinite(q[valid]).all():
            raise ValueError("quality must be finite on every valid pixel")
    # CSR of the pixel graph built directly: row a holds its right and lower edges.
    n_pix = H * W
    nbr = np.full((H, W, 2), -1, dtype=np.int64)
    qual = np.zeros((H, W, 2))
    idx = np.arange(n_pix, dtype=np.int64).reshape(shape)
    ok_h = valid[:, :-1] & valid[:, 1:]
    ok_v = valid[:-1, :] & valid[1:, :]
    nbr[:, :-1, 0] = np.where(ok_h, idx[:, 1:], -1)
    nbr[:-1, :, 1] = np.where(ok_v, idx[1:, :], -1)
    qual[:, :-1, 0] = q[:, :-1] + q[:, 1:]
    qual[:-1, :, 1] = q[:-1, :] + q[1:, :]
    has = nbr >= 0
    out = np.full(shape, np.nan)
    if not has.any():
        out[valid] = w[valid]
        return out
    indices = nbr[has]
    qe = qual[has]
    indptr = np.zeros(n_pix + 1, dtype=np.int64)
    np.cumsum(has.reshape(n_pix, 2).sum(axis=1), out=indptr[1:])
    span = float(qe.max() - qe.min())
    weight = (qe.max() - qe) + (span * 1e-9 + 1e-12)  # > 0: zeros are not edges in csgraph
    g = sparse.csr_matrix((weight, indices, indptr), shape=(n_pix, n_pix))
    tree = csgraph.minimum_spanning_tree(g, overwrite=True).tocoo()
    tr, tc = tree.row.astype(np.int64), tree.col.astype(np.int64)
    # step N[tc] - N[tr] = -round((p_tc - p_tr) / 2 pi)
    tsteps = -np.rint((w.ravel()[tc] - w.ravel()[tr]) * _INV_2PI).astype(np.int64)
    # The trees span the 4-connected regions of valid pixels; one root per region:
    # any of its pixels (whichever write lands last).
    import cv2

    n_comp, comp = cv2.connectedComponents(valid.astype(np.uint8), connectivity=4)
    comp = comp.ravel()
    vidx = np.flatnonzero(comp)
    roots = np.full(n_comp, -1, dtype=np.int64)
    roots[comp[vidx]] = vidx
    roots = roots[roots >= 0]
    N = _tree_offsets(H * W, tr, tc, tsteps, roots)
    flat = out.ravel()
    vf = valid.ravel()
    flat[vf] = w.ravel()[vf] + TWO_PI * N[vf]
    return out


# --------------------------------------------------------------------------- Gray code


def threshold_gray_code(
    images: np.ndarray,
    *,
    white: np.ndarray | None = None,
    black: np.ndarray | None = None,
    inverse_images: np.ndarray | None = None,
    threshold: np.ndarray | float | None = None,
) -> np.ndarray:
    """Decide the bits of captured Gray-code images.

    Parameters
    ----------
    images : (n, H, W) array
        Captured Gray-code images, MSB first.
    white, black : (H, W) array, optional
        Captures under full and no illumination; bit = image > (white + black)/2.
    inverse_images : (n, H, W) array, optional
        Captures of the inverted patterns; bit = image > inverse (most robust).
    threshold : (H, W) array or float, optional
        Per-pixel threshold, e.g. the mean of the phase-shifted frames (the
        background ``a``; SLMaster convention); bit = image > threshold.

    Returns
    -------
    ndarray
        (n, H, W) bool bits. NaN pixels give False.

    Raises
    ------
    ValueError
        On bad shapes, only one of ``white``/``black``, or no reference at all.

    Notes
    -----
    The first reference given is used, in the order inverse pairs,
    white/black, threshold.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.array([[[0.9, 0.1]], [[0.2, 0.8]]])
    >>> threshold_gray_code(img, threshold=0.5).astype(int).tolist()
    [[[1, 0]], [[0, 1]]]
    """
    im = np.asarray(images, dtype=np.float64)
    if im.ndim != 3:
        raise ValueError(f"images must be an (n, H, W) stack, got shape {im.shape}")
    hw = im.shape[1:]
    if inverse_images is not None:
        inv = np.asarray(inverse_images, dtype=np.float64)
        if inv.shape != im.shape:
            raise ValueError(f"inverse_images must have shape {im.shape}, got {inv.shape}")
        return im > inv
    if (white is None) != (black is None):
        raise ValueError("give both white and black captures, or neither")
    if white is not None:
        wh = np.asarray(white, dtype=np.float64)
        bl = np.asarray(black, dtype=np.float64)
        if wh.shape != hw or bl.shape != hw:
            raise ValueError(f"white and black must have shape {hw}, got {wh.shape} and {bl.shape}")
        return im > 0.5 * (wh + bl)[None]
    if threshold is not None:
        th = np.asarray(threshold, dtype=np.float64)
        if th.ndim == 0:
            return im > th
        if th.shape != hw:
            raise ValueError(f"threshold must be a scalar or have shape {hw}, got {th.shape}")
        return im > th[None]
    raise ValueError("give inverse_images, white and black, or threshold to decide the bits")


def _gray_to_index(bits: np.ndarray) -> np.ndarray:
    """Binary-reflected Gray code (n, H, W) bool, MSB first -> int64 index."""
    b = bits[0].astype(np.int64)
    k = b.copy()
    for g in bits[1:]:
        b ^= g
        k <<= 1
        k |= b
    return k


def unwrap_gray_code(
    wrapped: np.ndarray,
    bits: np.ndarray,
    *,
    period_px: float | None = None,
    complementary_bits: np.ndarray | None = None,
) -> np.ndarray:
    """Absolute phase from a wrapped phase and a Gray-code period index.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase (rad) of the fringes of period P, NaN where invalid.
    bits : (n_bits, H, W) bool or (H, W) int
        Thresholded Gray-code bits, MSB first (:func:`threshold_gray_code`),
        of the binary-reflected Gray code of the period index
        ``k = floor(u / P)``; or the decoded index k itself.
    period_px : float, optional
        The fringe period P in projector pixels. Not needed for the phase; if
        given it must be positive (kept for symmetry with the pattern
        generator, whose code stripes are one period wide).
    complementary_bits : (H, W) bool, optional
        The complementary (n+1)-th bit: the least significant bit of the
        ``(n_bits + 1)``-bit Gray code of the half-period index
        ``j = floor(2 u / P)``, i.e. stripes one period wide whose edges lie in
        the middle of the fringe periods (see Notes). This is the last pattern
        of ``patterns.gray_code_patterns(n_bits, period_px=P,
        complementary=True)``: threshold that stack and pass ``bits[:n_bits]``
        and ``complementary_bits=bits[n_bits]``.

    Returns
    -------
    ndarray
        (H, W) float64 absolute phase ``Phi = 2 pi u / P`` (rad), NaN where
        ``wrapped`` is NaN.

    Raises
    ------
    ValueError
        On bad shapes or dtypes.

    Notes
    -----
    Fringes ``I = a + b cos(2 pi u / P + alpha)`` give ``phi = wrap(2 pi u/P)``;
    within period ``k`` (``kP <= u < (k+1)P``) the phase ``phi' = mod(phi,
    2 pi)`` runs from 0 to 2 pi, so ``Phi = phi' + 2 pi k``. Gray decoding:
    ``b_0 = g_0``, ``b_i = b_{i-1} xor g_i``, ``k = sum b_i 2^(n-1-i)``.

    Without the extra bit, a code edge misaligned with the phase jump (blur,
    sampling, threshold) gives ``2 pi`` errors right at the period edges. The
    complementary Gray code (Zhang et al. 2019; Wu et al. 2019) adds the
    last bit of the (n+1)-bit Gray code of ``j = floor(2u/P)`` (its first n
    bits equal the n-bit code of k). Decoding all n+1 bits gives j and
    ``k2 = floor((j + 1) / 2)``, whose edges sit at mid-period, and::

        Phi = phi' + 2 pi k2         where phi' <= pi/2
        Phi = phi' + 2 pi k1         where pi/2 < phi' < 3 pi/2
        Phi = phi' + 2 pi (k2 - 1)   where phi' >= 3 pi/2

    (equivalently, with ``phi`` in (-pi, pi]: k2 for ``0 <= phi <= pi/2``, k2 - 1
    for ``-pi/2 <= phi < 0``, k1 otherwise). Because ``gray(j) >> 1 = gray(k)``,
    ``j = 2 k1 + ((k1 & 1) xor c)``, so an index k1 can be combined with the
    extra bit c as well.

    References
    ----------
    Q. Zhang, L. Huang, et al., Opt. Lasers Eng. 2019 (complementary Gray code);
    Z. Wu, W. Guo, Q. Zhang, Opt. Express 27 (2019). Thesis section 2.3.

    Examples
    --------
    >>> import numpy as np
    >>> P = 16.0
    >>> u = np.arange(64.0)[None, :]
    >>> k = np.floor(u / P).astype(int)
    >>> g = k ^ (k >> 1)
    >>> bits = np.stack([(g >> 1) & 1, g & 1]).astype(bool)
    >>> phi = unwrap_gray_code(wrap(2 * np.pi * u / P), bits)
    >>> bool(np.allclose(phi, 2 * np.pi * u / P))
    True
    """
    w = _as_image(wrapped, "wrapped")
    shape = w.shape
    if period_px is not None and not (np.isfinite(period_px) and period_px > 0):
        raise ValueError(f"period_px must be positive, got {period_px}")
    b = np.asarray(bits)
    if b.ndim == 2:
        if b.shape != shape:
            raise ValueError(f"period index must have shape {shape}, got {b.shape}")
        if not np.issubdtype(b.dtype, np.integer):
            raise ValueError(f"a 2-D bits argument must be an integer period index, got {b.dtype}")
        k1 = b.astype(np.int64)
    elif b.ndim == 3:
        if b.shape[1:] != shape:
            raise ValueError(
                f"bits must have shape (n_bits, {shape[0]}, {shape[1]}), got {b.shape}"
            )
        if b.dtype != bool:
            raise ValueError(f"bits must be boolean (thresholded), got dtype {b.dtype}")
        if b.shape[0] == 0:
            raise ValueError("bits holds no bit planes")
        k1 = _gray_to_index(b)
    else:
        raise ValueError(f"bits must be (n_bits, H, W) bool or (H, W) int, got shape {b.shape}")
    pp = np.mod(w, TWO_PI)  # phi' in [0, 2 pi)
    if complementary_bits is None:
        return pp + TWO_PI * k1
    c = np.asarray(complementary_bits)
    if c.shape != shape or c.dtype != bool:
        raise ValueError(
            f"complementary_bits must be a boolean (H, W) = {shape} array, got {c.dtype} {c.shape}"
        )
    k2 = k1 + ((k1 & 1) ^ c)  # floor((j + 1) / 2), j = 2 k1 + ((k1 & 1) xor c)
    k = np.where(pp <= np.pi / 2, k2, np.where(pp >= 1.5 * np.pi, k2 - 1, k1))
    return pp + TWO_PI * k


# --------------------------------------------------------------------------- carrier


def remove_plane(
    phase: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Fit and subtract a least-squares plane ``a + b u + c v`` (carrier removal).

    Parameters
    ----------
    phase : (H, W) array
        Unwrapped phase (rad), NaN where invalid.
    mask : (H, W) bool, optional
        Pixels used for the fit (NaN pixels are always skipped).

    Returns
    -------
    residual : (H, W) float64
        ``phase - plane`` on every pixel (NaN stays NaN).
    coefficients : (3,) float64
        ``(a, b, c)`` in rad, rad/px (along u = column), rad/px (along v = row).

    Raises
    ------
    ValueError
        On bad shapes or fewer than 3 non-collinear valid pixels.

    Notes
    -----
    Thesis 3.4 (plane removal): the carrier plane in x and y is removed
    mathematically. Solved in coordinates centred on the image for
    conditioning.

    Examples
    --------
    >>> import numpy as np
    >>> v, u = np.mgrid[0:4, 0:5]
    >>> res, coef = remove_plane(1.0 + 0.5 * u - 0.25 * v)
    >>> coef.round(6).tolist(), float(np.abs(res).max()) < 1e-12
    ([1.0, 0.5, -0.25], True)
    """
    p = _as_image(phase, "phase")
    H, W = p.shape
    valid = np.isfinite(p)
    if mask is not None:
        valid &= _as_mask(mask, p.shape)
    vv, uu = np.nonzero(valid)
    if vv.size < 3:
        raise ValueError(f"need at least 3 valid pixels to fit a plane, got {vv.size}")
    uc, vc = (W - 1) / 2.0, (H - 1) / 2.0
    A = np.column_stack([np.ones(vv.size), uu - uc, vv - vc])
    sol, _, rank, _ = np.linalg.lstsq(A, p[valid], rcond=None)
    if rank < 3:
        raise ValueError("the valid pixels are collinear: a plane is not determined")
    a0, b, c = sol
    coef = np.array([a0 - b * uc - c * vc, b, c])
    v, u = np.mgrid[0:H, 0:W]
    return p - (coef[0] + coef[1] * u + coef[2] * v), coef


def subtract_reference(phase: np.ndarray, reference_phase: np.ndarray, *,
                       rewrap: bool = False) -> np.ndarray:
    """Subtract a reference-plane phase (thesis 3.4 plane removal).

    Parameters
    ----------
    phase, reference_phase : (H, W) array
        Phase of the object and of the flat reference (rad), both unwrapped or
        both wrapped.
    rewrap : bool
        Wrap the difference to (-pi, pi]. For wrapped inputs this is the
        reference-plane method's order: subtract, then unwrap the difference
        once (the carrier is gone, so it has few fringes), rather than unwrap
        each map with its own unknown ``2 pi`` offset.

    Returns
    -------
    ndarray
        (H, W) float64 ``phase - reference_phase`` (wrapped if ``rewrap``); NaN
        where either is NaN.

    Raises
    ------
    ValueError
        On a shape mismatch.

    Examples
    --------
    >>> import numpy as np
    >>> subtract_reference(np.array([[3.0, np.nan]]), np.array([[1.0, 1.0]])).tolist()
    [[2.0, nan]]
    """
    p = _as_image(phase, "phase")
    r = _as_image(reference_phase, "reference_phase")
    if p.shape != r.shape:
        raise ValueError(f"phase {p.shape} and reference_phase {r.shape} must have the same shape")
    return wrap(p - r) if rewrap else p - r
