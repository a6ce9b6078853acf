"""One long height map from consecutive strips along the direction of travel.

Each strip (a height map of one frame) overlaps the previous one; the shift
between them is measured on the overlapping heights by normalised
cross-correlation (``cv2.matchTemplate``, refined to a fraction of a pixel),
searched around the dead-reckoning shift (speed / frame rate / pixel size), so
a wrong speed or a jerk does not accumulate. The strips are then placed at their cumulative
offsets and averaged where they overlap.

Only translation is modelled: the camera looks at the road along its normal
(the reference plane is the road), so travel is a uniform image shift of
``f / L`` px per mm for every point on the plane (heights of a few mm change
it by under 1 %).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Mosaic", "build_mosaic", "register_strips"]


@dataclass
class Mosaic:
    """A mosaic and how it was registered.

    Attributes
    ----------
    height : (rows, W) float32
        The long height map (mm), rows along the travel; NaN where no strip gave a value.
    offsets_px : (n, 2) float64
        Row and column of each strip's top-left corner in the mosaic's frame
        (strip 0 at row ``0``), as registered (sub-pixel; placement rounds them).
    shifts_px : (n - 1, 2) float64
        Registered shift ``(rows, cols)`` of each strip from the previous one.
    peaks : (n - 1,) float64
        Correlation peak of each pair (1 = identical overlaps, ~0 = no match).
    fallbacks : list of int
        Pairs (index of the later strip) whose correlation was too weak, which
        kept the dead-reckoning shift; each is a warning.
    """

    height: np.ndarray
    offsets_px: np.ndarray
    shifts_px: np.ndarray
    peaks: np.ndarray
    fallbacks: list

    def drift_per_metre(self, true_offsets_px: Sequence[float], mm_per_px: float) -> float:
        """Drift of the registered along-track offsets from the truth, mm per metre travelled.

        ``|offset_last - truth_last| * mm_per_px / (travel in m)``.

        Examples
        --------
        >>> m = Mosaic(np.zeros((3, 3)), np.array([[0.0, 0], [10.5, 0]]),
        ...            np.array([[10.5, 0]]), np.array([1.0]), [])
        >>> round(m.drift_per_metre([0.0, 10.0], 2.0), 3)  # 1 mm off after 20 mm
        50.0
        """
        t = np.asarray(true_offsets_px, dtype=np.float64)
        if t.shape != (len(self.offsets_px),):
            raise ValueError(f"need one true offset per strip ({len(self.offsets_px)}), got "
                             f"shape {t.shape}")
        travel_m = abs(t[-1] - t[0]) * mm_per_px / 1000.0
        if travel_m <= 0:
            raise ValueError("the strips did not travel: no drift per metre to give")
        err = abs((self.offsets_px[-1, 0] - self.offsets_px[0, 0]) - (t[-1] - t[0]))
        return float(err * mm_per_px / travel_m)


def _filled(a: np.ndarray) -> np.ndarray:
    """Mean removed, NaN as 0 (no contribution to the correlation), float64."""
    a = np.asarray(a, dtype=np.float64)
    ok = np.isfinite(a)
    out = np.zeros_like(a)
    if ok.any():
        out[ok] = a[ok] - a[ok].mean()
    return out


def _prepare(a: np.ndarray) -> np.ndarray:
    """float32, mean of each column removed, NaN as 0.

    Features constant along the direction of travel (ruts, column-wise model errors)
    carry no along-track information; removing each column's mean keeps them from
    lowering the correlation's contrast. NaN pixels then contribute nothing.
    """
    a = np.asarray(a, dtype=np.float64)
    ok = np.isfinite(a)
    n = np.maximum(ok.sum(axis=0), 1)
    mean = np.where(ok, a, 0.0).sum(axis=0) / n
    return np.where(ok, a - mean, 0.0).astype(np.float32)


def _vertex(m: float, c: float, p: float) -> float:
    den = m - 2.0 * c + p
    return 0.0 if den >= 0 else float(np.clip(0.5 * (m - p) / den, -0.5, 0.5))


def _match(a: np.ndarray, b: np.ndarray, d0: int, max_dy: int, max_dx: int
           ) -> tuple[float, float, float]:
    """Shift with ``b[r, c] ~ a[r + d0 + dy, c + dx]``, by normalised cross-correlation.

    The centre of ``b``'s overlap (``max_dy`` rows and ``max_dx`` columns in from each
    side) is matched against ``a``'s overlap (``cv2.matchTemplate``, TM_CCOEFF_NORMED):
    no window is multiplied in, so nothing pulls the peak towards zero shift (a phase
    correlation of two equally windowed overlaps is biased by up to 0.8 px), and the
    peak is refined by a parabola through its neighbours along each axis.
    """
    import cv2

    h, w = a.shape
    overlap = h - d0
    image = _prepare(a[d0:])
    templ = _prepare(b[:overlap])[max_dy:overlap - max_dy, max_dx:w - max_dx]
    res = cv2.matchTemplate(image, np.ascontiguousarray(templ), cv2.TM_CCOEFF_NORMED)
    iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
    fy = _vertex(res[iy - 1, ix], res[iy, ix], res[iy + 1, ix]) if 0 < iy < res.shape[0] - 1 \
        else 0.0
    fx = _vertex(res[iy, ix - 1], res[iy, ix], res[iy, ix + 1]) if 0 < ix < res.shape[1] - 1 \
        else 0.0
    return float(iy - max_dy + fy), float(ix - max_dx + fx), float(res[iy, ix])


def register_strips(previous: np.ndarray, current: np.ndarray, expected_px: float, *,
                    min_overlap_px: int = 16, max_cross_px: int = 4
                    ) -> tuple[float, float, float]:
    """Shift of ``current`` from ``previous`` along the rows, measured on their overlap.

    Parameters
    ----------
    previous, current : (H, W) arrays
        Consecutive height maps (NaN invalid); the road moves towards row 0, so
        ``current[r] ~ previous[r + shift]``.
    expected_px : float
        Dead-reckoning shift (rows, >= 0); the measured shift is looked for
        within +-1/4 of the overlap around it.
    min_overlap_px : int
        Fewest overlapping rows to register on.
    max_cross_px : int
        Largest sideways shift looked for (px).

    Returns
    -------
    (float, float, float)
        ``(row_shift, col_shift, peak)``: the shift in px and the correlation peak.

    Raises
    ------
    ValueError
        On different shapes, or an expected shift that leaves under
        ``min_overlap_px`` rows of overlap (the frames are too far apart:
        raise the frame rate or lower the speed).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> import cv2
    >>> road = cv2.GaussianBlur(rng.standard_normal((400, 96)), (0, 0), 2.0)
    >>> a, b = road[0:128], road[37:165]
    >>> dy, dx, peak = register_strips(a, b, 35.0)
    >>> round(dy, 1), round(dx, 1)
    (37.0, 0.0)
    """
    a = np.asarray(previous)
    b = np.asarray(current)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"strips must be 2-D and of one shape, got {a.shape} and {b.shape}")
    h = a.shape[0]
    d0 = int(round(float(expected_px)))
    overlap = h - d0
    if d0 < 0 or overlap < int(min_overlap_px):
        raise ValueError(f"a shift of {expected_px:.1f} px leaves {overlap} of {h} rows of "
                         f"overlap (at least {min_overlap_px} needed): the frames are too far "
                         "apart to register; raise the frame rate or lower the speed")
    # The peak is looked for near the expected shift only (+-1/4 of the overlap, a few
    # px sideways): a vehicle does not jump, and a global peak can lock onto repeated
    # structure. A peak on the search window's edge is searched again around it.
    dy = dx = peak = 0.0
    for _ in range(3):
        overlap = h - d0
        if d0 < 0 or overlap < int(min_overlap_px):
            return float(expected_px), 0.0, 0.0
        m = max(2, overlap // 4)
        dy, dx, peak = _match(a, b, d0, m, min(int(max_cross_px), a.shape[1] // 4))
        if abs(dy) < m - 1:
            break
        d0 = int(round(d0 + dy))
    return float(d0 + dy), float(dx), float(peak)


def build_mosaic(strips: Sequence[np.ndarray], expected_px: float | Sequence[float], *,
                 min_peak: float = 0.3) -> Mosaic:
    """Register consecutive height maps along the travel and merge them into one.

    Parameters
    ----------
    strips : sequence of (H, W) arrays
        Height maps in the order they were taken (NaN invalid), at least 2.
    expected_px : float or sequence of float
        Dead-reckoning shift between consecutive strips (rows), one value or
        one per pair.
    min_peak : float
        Correlation peaks below this keep the dead-reckoning shift for
        that pair (a featureless road cannot be registered) and are listed in
        ``fallbacks``.

    Returns
    -------
    Mosaic

    Raises
    ------
    ValueError
        On fewer than 2 strips, strips of different shapes, or as
        :func:`register_strips`.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> import cv2
    >>> road = cv2.GaussianBlur(rng.standard_normal((300, 64)), (0, 0), 2.0)
    >>> m = build_mosaic([road[0:100], road[40:140], road[81:181]], 40.0)
    >>> np.round(m.offsets_px[:, 0], 1).tolist(), m.height.shape
    ([0.0, 40.0, 81.0], (181, 64))
    """
    if len(strips) < 2:
        raise ValueError(f"a mosaic needs at least 2 strips, got {len(strips)}")
    arrs = [np.asarray(s, dtype=np.float32) for s in strips]
    shape = arrs[0].shape
    if any(a.shape != shape for a in arrs) or len(shape) != 2:
        raise ValueError("strips must be 2-D maps of one shape")
    n = len(arrs)
    exp = np.broadcast_to(np.asarray(expected_px, dtype=np.float64), (n - 1,))
    shifts = np.zeros((n - 1, 2))
    peaks = np.zeros(n - 1)
    fallbacks = []
    for i in range(1, n):
        dy, dx, peak = register_strips(arrs[i - 1], arrs[i], exp[i - 1])
        if not (peak >= min_peak and math.isfinite(dy)):
            dy, dx = float(exp[i - 1]), 0.0
            fallbacks.append(i)
        shifts[i - 1] = (dy, dx)
        peaks[i - 1] = peak
    offsets = np.vstack([[0.0, 0.0], np.cumsum(shifts, axis=0)])
    rows = np.rint(offsets[:, 0]).astype(int)
    cols = np.rint(offsets[:, 1] - offsets[:, 1].min()).astype(int)
    h, w = shape
    total = np.zeros((rows.max() + h, cols.max() + w), np.float64)
    count = np.zeros(total.shape, np.int32)
    for a, r, c in zip(arrs, rows, cols, strict=True):
        ok = np.isfinite(a)
        total[r:r + h, c:c + w][ok] += a[ok]
        count[r:r + h, c:c + w] += ok
    with np.errstate(invalid="ignore", divide="ignore"):
        mosaic = np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)
    return Mosaic(mosaic, offsets, shifts, peaks, fallbacks)
