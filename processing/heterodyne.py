"""Multi-frequency heterodyne unwrapping: beat phases of close periods, then temporal unwrapping.

Close periods (e.g. 64, 58 and 53 fringes across a 1920 px projector: 30, 33.1
and 36.2 px) have no single-fringe period among them, so the temporal unwrapper
(:func:`~fringescan.processing.unwrap.unwrap_temporal`) cannot start. Their
*beats* can: ``wrap(phi_1 - phi_2)`` is the wrapped phase of the equivalent
period ``P1 P2 / |P2 - P1|`` (6 fringes for 64 and 58), and the beat of two
beats is coarser still (6 - 5 = 1 fringe: absolute). This module chooses the
beat chain from the periods (:func:`heterodyne_plan`), refuses periods that
cannot unwrap the projector extent (with the reason), forms the beat maps
(:func:`beat_phase`), runs the temporal unwrapper down the chain and flags
ambiguous fringe orders with margins derived for the beats' correlated noise
(:func:`unwrap_heterodyne`).

Every map of the chain is an integer combination ``sum_j c_j phi_j`` of the
measured wrapped phases (a beat of beats of 64/58/53 is ``phi_1 - 2 phi_2 + phi_3``),
so with independent noise ``sigma`` on each measured map its noise is
``sigma ||c||`` and the residual of each unwrapping step is exact to write down.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["BeatMap", "HeterodynePlan", "HeterodyneResult", "beat_phase", "heterodyne_plan",
           "heterodyne_periods", "unwrap_heterodyne"]

#: A period counts as covering the extent within this relative tolerance (1920 / 1 fringe
#: computed through three divisions comes out a few ulps either side of 1920).
_COVER_RTOL = 1e-9


@dataclass(frozen=True)
class BeatMap:
    """One map of a beat chain: ``wrap(sum_j coefficients[j] * phi_j)`` of the measured maps.

    ``coefficients`` follow the order of the periods given to :func:`heterodyne_plan`.
    """

    coefficients: tuple[int, ...]
    period_px: float

    @property
    def noise_gain(self) -> float:
        """Its phase noise over that of one measured map, ``||c||`` (independent noise)."""
        return float(np.linalg.norm(self.coefficients))

    @property
    def measured(self) -> bool:
        """True for a measured map (one coefficient 1, the others 0)."""
        return sorted(self.coefficients)[-1] == 1 and sum(map(abs, self.coefficients)) == 1


@dataclass(frozen=True)
class HeterodynePlan:
    """A beat chain, coarse to fine, and the noise each unwrapping step amplifies.

    Attributes
    ----------
    periods_px : tuple of float
        The measured periods as given.
    extent_px : float
        Projector extent along the fringe axis (px).
    chain : tuple of BeatMap
        Coarse to fine; ``chain[0]`` spans the extent, ``chain[-1]`` is the finest
        measured map.
    residual_gains : tuple of float
        Per step ``i`` (``chain[i] -> chain[i + 1]``), the standard deviation of the
        rounding residual over that of one measured map: ``||R c_i - c_{i+1}||``
        with ``R = P_i / P_{i+1}`` (Notes of :func:`unwrap_heterodyne`).
    """

    periods_px: tuple[float, ...]
    extent_px: float
    chain: tuple[BeatMap, ...]
    residual_gains: tuple[float, ...]

    @property
    def max_eps(self) -> float:
        """The largest ``eps = 3 sigma`` of one measured map the chain accepts (rad)."""
        return (math.pi / 2) / max(self.residual_gains)

    def describe(self) -> str:
        """One line: the chain's periods and its worst noise amplification."""
        chain = " -> ".join(f"{b.period_px:.4g}" for b in self.chain)
        return (f"beat chain {chain} px; residual noise up to {max(self.residual_gains):.3g} x "
                f"that of one map (eps = 3 sigma up to {self.max_eps:.3g} rad)")


class HeterodyneResult(NamedTuple):
    """Result of :func:`unwrap_heterodyne`.

    ``unwrapped_phase`` (H, W) absolute phase of the finest period (rad, NaN where
    invalid), ``fringe_order`` (H, W) int32 of the finest map, ``ambiguous`` (H, W)
    bool (any step's residual near the rounding boundary, the coarsest beat near its
    cut, or invalid), ``step_ambiguous`` the number of valid pixels flagged at each step
    (the cut check counted with step 0), and ``plan``.
    """

    unwrapped_phase: np.ndarray
    fringe_order: np.ndarray
    ambiguous: np.ndarray
    step_ambiguous: tuple[int, ...]
    plan: HeterodynePlan


def heterodyne_periods(fringes: Sequence[float], extent_px: float) -> tuple[float, ...]:
    """Periods (px) of the given fringe counts across ``extent_px``, coarse to fine.

    Examples
    --------
    >>> [round(p, 3) for p in heterodyne_periods([64, 58, 53], 1920)]
    [36.226, 33.103, 30.0]
    """
    if any(float(n) <= 0 for n in fringes):
        raise ValueError(f"fringe counts must be positive, got {list(fringes)}")
    return tuple(sorted((float(extent_px) / float(n) for n in fringes), reverse=True))


def _freq(c: Sequence[int], periods: Sequence[float]) -> float:
    return float(sum(ci / p for ci, p in zip(c, periods, strict=True)))


def _beat(a: tuple[int, ...], b: tuple[int, ...], periods: Sequence[float]) -> tuple | None:
    """Coefficients of the beat of two maps, sign chosen so its frequency is positive."""
    fa, fb = _freq(a, periods), _freq(b, periods)
    if abs(fa - fb) <= 1e-12 * max(fa, fb):
        return None  # equal frequencies: the beat is constant, no information
    hi, lo = (a, b) if fa > fb else (b, a)
    return tuple(x - y for x, y in zip(hi, lo, strict=True))


def _gain(coarse: BeatMap, fine: BeatMap) -> float:
    r = coarse.period_px / fine.period_px
    return float(np.linalg.norm(r * np.asarray(coarse.coefficients, float)
                                - np.asarray(fine.coefficients, float)))


def heterodyne_plan(periods_px: Sequence[float], extent_px: float,
                    eps: float | None = None) -> HeterodynePlan:
    """Choose the beat chain that unwraps ``extent_px`` from close periods, or refuse.

    Parameters
    ----------
    periods_px : sequence of float
        Measured fringe periods (px), any order, at least two, all different.
    extent_px : float
        Projector extent along the fringe axis (px), e.g. 1920.
    eps : float, optional
        ``3 sigma`` of one measured wrapped map (rad,
        :func:`~fringescan.processing.unwrap.temporal_error_term`); checked
        against every step's noise amplification. None: not checked.

    Returns
    -------
    HeterodynePlan

    Raises
    ------
    ValueError
        Fewer than two periods, equal periods, no beat that spans the extent
        (naming the coarsest one reached and how many fringes it holds), or an
        ``eps`` that the chain amplifies beyond ``pi / 2`` at some step
        (naming the step, its gain and the largest ``eps`` allowed).

    Notes
    -----
    Beats are formed level by level between neighbouring maps (sorted by
    period): level 1 from the measured maps, level 2 from level 1, ... until a
    level holds a map whose period covers the extent (the chain's top). Going
    down, each level may contribute one map of shorter period than the one
    above, and the chain ends at the finest measured map (the precision of the
    result); of all such chains the one whose worst step amplifies the noise
    least is chosen.

    The rounding of a step from map ``A`` (period ``P_A``) to the finer map ``B``
    fails when its residual ``R e_A - e_B`` (``R = P_A/P_B``) exceeds ``pi``. With
    ``e_A = c_A . e`` and independent errors of standard deviation ``sigma`` on the
    measured maps, the residual's standard deviation is ``s = sigma ||R c_A - c_B||``.
    Refused when ``3 s > pi / 2``, i.e. ``s > pi / 6``: below that bound a
    Gaussian residual passes ``pi`` (six of its sigmas) with probability
    ``erfc(6 / sqrt 2) = 2e-9`` per pixel, under 0.003 order errors in a
    1.3-Mpx image; at ``3 s = pi`` (the bound the temporal unwrapper uses for
    independent maps) it would be 0.27 %, thousands of wrong orders.

    Examples
    --------
    >>> plan = heterodyne_plan([1920 / 64, 1920 / 58, 1920 / 53], 1920)
    >>> [round(b.period_px, 1) for b in plan.chain]
    [1920.0, 320.0, 30.0]
    >>> plan.chain[0].coefficients
    (1, -2, 1)
    >>> [round(g, 2) for g in plan.residual_gains]
    [13.49, 14.4]
    >>> heterodyne_plan([32, 30], 1920)
    Traceback (most recent call last):
    ...
    ValueError: periods [32, 30] px cannot unwrap the 1920 px extent: the coarsest beat \
(480 px) holds 4 fringes across it, so fringe orders repeat; choose periods whose beat of \
beats spans the extent, e.g. fringe counts n, n - d and n - 2d + 1 across it (64, 58, 53)
    """
    periods = tuple(float(p) for p in periods_px)
    shown = "[" + ", ".join(f"{p:g}" for p in periods) + "]"
    if len(periods) < 2:
        raise ValueError(f"heterodyne unwrapping needs at least two periods, got {shown} px")
    if any(not math.isfinite(p) or p <= 0 for p in periods):
        raise ValueError(f"periods must be positive and finite, got {shown} px")
    if len(set(periods)) != len(periods):
        raise ValueError(f"periods {shown} px repeat a period: the beat of two equal periods "
                         "is constant and carries no fringe order")
    extent = float(extent_px)
    if not math.isfinite(extent) or extent <= 0:
        raise ValueError(f"extent_px must be positive, got {extent_px!r}")
    n = len(periods)
    order = sorted(range(n), key=lambda j: periods[j])  # fine -> coarse
    unit = [tuple(int(j == k) for j in range(n)) for k in order]
    levels: list[list[BeatMap]] = [[BeatMap(c, periods[k]) for c, k in zip(unit, order,
                                                                            strict=True)]]

    def covers(b: BeatMap) -> bool:
        return b.period_px >= extent * (1 - _COVER_RTOL)

    while not any(covers(b) for b in levels[-1]):
        below = levels[-1]
        nxt = []
        for a, b in zip(below, below[1:], strict=False):
            c = _beat(a.coefficients, b.coefficients, periods)
            if c is not None:
                nxt.append(BeatMap(c, 1.0 / _freq(c, periods)))
        if not nxt:
            coarsest = max((b for lv in levels for b in lv), key=lambda b: b.period_px)
            raise ValueError(
                f"periods {shown} px cannot unwrap the {extent:g} px extent: the coarsest "
                f"beat ({coarsest.period_px:.4g} px) holds {extent / coarsest.period_px:.3g} "
                "fringes across it, so fringe orders repeat; choose periods whose beat of "
                "beats spans the extent, e.g. fringe counts n, n - d and n - 2d + 1 across it "
                "(64, 58, 53)")
        levels.append(sorted(nxt, key=lambda b: b.period_px))
    # Every chain from a covering top through at most one map per level (or none) down to
    # the finest measured map; the one whose worst step amplifies the noise least wins.
    best: tuple[float, list[BeatMap]] | None = None
    middle = [[None, *lv] for lv in reversed(levels[1:-1])]
    for top in (b for b in levels[-1] if covers(b)):
        for picks in itertools.product(*middle):
            chain = [top, *(b for b in picks if b is not None), levels[0][0]]
            if any(b.period_px >= a.period_px * (1 - _COVER_RTOL)
                   for a, b in zip(chain, chain[1:], strict=False)):
                continue  # each step must go to a shorter period
            worst = max(_gain(a, b) for a, b in zip(chain, chain[1:], strict=False))
            if best is None or worst < best[0] - 1e-12:
                best = (worst, chain)
    assert best is not None  # top -> finest alone is always a valid chain
    chain = best[1]
    gains = tuple(_gain(a, b) for a, b in zip(chain, chain[1:], strict=False))
    plan = HeterodynePlan(periods, extent, tuple(chain), gains)
    if eps is not None:
        eps = float(eps)
        if not math.isfinite(eps) or eps < 0:
            raise ValueError(f"eps must be a non-negative phase error (rad), got {eps!r}")
        for i, g in enumerate(gains):
            if eps * g > math.pi / 2:
                a, b = chain[i], chain[i + 1]
                raise ValueError(
                    f"periods {shown} px with eps = {eps:.3g} rad (3 sigma of one wrapped map): "
                    f"the step from the {a.period_px:.4g} px to the {b.period_px:.4g} px map "
                    f"amplifies the noise {g:.3g} x to 3 sigma = {eps * g:.3g} rad > pi/2, so "
                    f"fringe-order errors are expected; lower the phase noise to eps <= "
                    f"{plan.max_eps:.3g} rad (more phase steps, more light) or use periods "
                    "with a smaller ratio between the beats")
    return plan


def beat_phase(wrapped_phases: Sequence[np.ndarray] | np.ndarray,
               coefficients: Sequence[int]) -> np.ndarray:
    """``wrap(sum_j c_j phi_j)`` to ``(-pi, pi]``: the wrapped phase of a beat.

    Integer coefficients make the sum of wrapped phases equal the beat's phase
    modulo ``2 pi``, whatever multiple of ``2 pi`` each map carries.

    Examples
    --------
    >>> u = np.array([0.0, 100.0, 500.0])
    >>> p1, p2 = 30.0, 1920 / 58
    >>> phi = [np.angle(np.exp(2j * np.pi * u / p)) for p in (p1, p2)]
    >>> beat = beat_phase(phi, (1, -1))
    >>> want = np.angle(np.exp(2j * np.pi * u / (p1 * p2 / (p2 - p1))))
    >>> bool(np.allclose(beat, want))
    True
    """
    maps = [np.asarray(m, dtype=np.float64) for m in wrapped_phases]
    if len(maps) != len(coefficients):
        raise ValueError(f"{len(maps)} maps for {len(coefficients)} coefficients")
    total = np.zeros(np.broadcast_shapes(*(m.shape for m in maps)))
    for m, c in zip(maps, coefficients, strict=True):
        if c:
            total = total + float(c) * m
    return np.pi - np.mod(np.pi - total, 2 * np.pi)  # wrap to (-pi, pi]


def unwrap_heterodyne(wrapped_phases: Sequence[np.ndarray] | np.ndarray,
                      periods_px: Sequence[float], *, extent_px: float,
                      eps: float | None = None,
                      mask: np.ndarray | None = None) -> HeterodyneResult:
    """Absolute phase of the finest of several close periods, through their beats.

    Parameters
    ----------
    wrapped_phases : (n, H, W) array or sequence of n (H, W) arrays
        Wrapped phases (rad), in the order of ``periods_px``.
    periods_px : sequence of n floats
        The measured periods (px), any order.
    extent_px : float
        Projector extent along the fringe axis (px).
    eps : float, optional
        ``3 sigma`` of one measured map (rad); checked (:func:`heterodyne_plan`)
        and used for the ambiguity margins. None: margin ``pi / 4``, no check.
    mask : (H, W) bool, optional
        Pixels to unwrap; the others come back NaN and ambiguous.

    Returns
    -------
    HeterodyneResult

    Raises
    ------
    ValueError
        See :func:`heterodyne_plan`; a count of maps that differs from the periods.

    Notes
    -----
    The chain's maps are formed by :func:`beat_phase` and unwrapped coarse to
    fine by :func:`~fringescan.processing.unwrap.unwrap_temporal` (thesis Eq.
    3.24, the coarsest beat made absolute on the extent). Its own ambiguity
    margin assumes independent maps of equal noise; a beat chain's are
    correlated and amplified (a beat of beats carries ``sqrt 6`` times one map's
    noise), so the flags are recomputed per step from the residual
    ``r_i = Phi_i P_i / P_{i+1} - Phi_{i+1}``, whose standard deviation is
    ``s_i = (eps/3) g_i`` with ``g_i`` the plan's residual gain: a pixel is
    ambiguous where ``|r_i| > pi - Delta_i``, ``Delta_i = 5 s_i^2 / pi``, the
    margin :func:`~fringescan.processing.unwrap.unwrap_temporal` derives (given an
    order error, the residual lies within it of the boundary with probability
    99.3 %). Pixels whose coarsest beat lies within its own ``3 sigma`` of the
    moved cut are flagged too.

    Examples
    --------
    >>> u = np.arange(0.0, 1920.0, 0.5)[None, :]
    >>> periods = [1920 / 64, 1920 / 58, 1920 / 53]
    >>> maps = [np.angle(np.exp(2j * np.pi * u / p)) for p in periods]
    >>> r = unwrap_heterodyne(maps, periods, extent_px=1920, eps=0.05)
    >>> bool(np.allclose(r.unwrapped_phase, 2 * np.pi * u / 30.0)), int(r.fringe_order.max())
    (True, 64)
    """
    from fringescan.processing.unwrap import unwrap_temporal

    maps = [np.asarray(m) for m in wrapped_phases]
    periods = [float(p) for p in periods_px]
    if len(maps) != len(periods):
        raise ValueError(f"{len(maps)} wrapped maps for {len(periods)} periods")
    shapes = {m.shape for m in maps}
    if len(shapes) != 1 or maps[0].ndim != 2:
        raise ValueError(f"wrapped maps must be (H, W) of one shape, got {sorted(shapes)}")
    plan = heterodyne_plan(periods, extent_px, eps)
    chain_maps = [beat_phase(maps, b.coefficients) for b in plan.chain]
    chain_periods = [b.period_px for b in plan.chain]
    # The top beat covers the extent up to rounding: let the unwrapper see it as covering.
    extent = min(float(extent_px), chain_periods[0])
    # Every level's absolute phase (prefix chains), for the per-step residuals.
    absolute = [None] * len(chain_maps)
    result = None
    for i in range(2, len(chain_maps) + 1):
        result = unwrap_temporal(chain_maps[:i], chain_periods[:i], extent_px=extent,
                                 mask=mask)
        absolute[i - 1] = result.unwrapped_phase
    delta = np.pi * (1 - extent / chain_periods[0])
    absolute[0] = np.mod(chain_maps[0] + delta, 2 * np.pi) - delta
    h, w = maps[0].shape
    valid = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    valid = valid & np.isfinite(result.unwrapped_phase)
    ambiguous = ~valid
    counts = []
    for i, g in enumerate(plan.residual_gains):
        ratio = chain_periods[i] / chain_periods[i + 1]
        r = absolute[i] * ratio - absolute[i + 1]
        margin = np.pi / 4 if eps is None else 5 * (float(eps) * g / 3) ** 2 / np.pi
        with np.errstate(invalid="ignore"):
            flag = valid & (np.abs(r) > np.pi - margin)
            if i == 0 and eps is not None:
                # the coarsest beat near the moved cut: noise may put it on the wrong side
                cut = np.abs(np.pi - np.mod(np.pi - (chain_maps[0] + delta), 2 * np.pi))
                flag |= valid & (cut < float(eps) * plan.chain[0].noise_gain)
        counts.append(int(flag.sum()))
        ambiguous |= flag
    return HeterodyneResult(result.unwrapped_phase, result.fringe_order, ambiguous,
                            tuple(counts), plan)
