"""Projection patterns: phase-shifted fringes, Gray code, checkerboards, protocols.

Every pattern is a float64 array with values in [0, 1] on the projector's
pixel grid, ``size = (width, height)`` (default the thesis's 1920 x 1080 DMD),
stacks ``(n, H, W)``. Fringes follow the sign convention of
``docs/CONVENTIONS.md``::

    I_k(u, v) = offset + amplitude * cos(2*pi*u/P + alpha_k),  alpha_k = 2*pi*k/N

with ``u`` the projector column for axis ``"x"`` (vertical fringes) and the row
``v`` for axis ``"y"``.

References
----------
Thesis sections 2.2, 2.3 (coding strategies), 4.2, 4.3 and Table 4.1
(projector bit depth and speed), 3.4.2 and Fig. 3.13 (period sequences).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "PROTOCOLS",
    "FrameSpec",
    "ProjectorTiming",
    "Protocol",
    "binary_patterns",
    "binary_to_gray",
    "box_centres",
    "checker_pattern",
    "exponential_periods",
    "fringe_patterns",
    "get_protocol",
    "gray_code_decode_bits",
    "gray_code_orders",
    "gray_code_patterns",
    "gray_to_binary",
    "linear_periods",
    "phase_shifts",
    "projector_timing",
    "quantize",
    "square_wave_patterns",
]

DEFAULT_SIZE = (1920, 1080)


# --------------------------------------------------------------------------- helpers
def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name} must be {rng}, got {value}")
    return value


def _check_size(size: Any) -> tuple[int, int]:
    try:
        width, height = size
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height), got {size!r}") from None
    return _check_int("size width", width, 1), _check_int("size height", height, 1)


def _check_axis(axis: Any) -> str:
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    return axis


def _check_period(period_px: Any, name: str = "period_px") -> float:
    try:
        period = float(period_px)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {period_px!r}") from None
    if not math.isfinite(period) or period < 2.0:
        raise ValueError(
            f"{name} must be finite and >= 2 px (Nyquist limit of the pixel grid), "
            f"got {period_px!r}"
        )
    return period


def _to_stack(profile: np.ndarray, size: tuple[int, int], axis: str) -> np.ndarray:
    """Broadcast ``(n, extent)`` 1-D profiles to an ``(n, H, W)`` stack (a copy)."""
    width, height = size
    n = profile.shape[0]
    if axis == "x":
        out = np.broadcast_to(profile[:, None, :], (n, height, width))
    else:
        out = np.broadcast_to(profile[:, :, None], (n, height, width))
    return np.ascontiguousarray(out)


# --------------------------------------------------------------------------- fringes
def phase_shifts(n_steps: int) -> np.ndarray:
    """Equal phase shifts ``alpha_k = 2*pi*k/N``, k = 0..N-1.

    Parameters
    ----------
    n_steps : int
        Number of phase steps N >= 1.

    Returns
    -------
    numpy.ndarray
        ``(N,)`` float64 shifts in radians.

    Raises
    ------
    ValueError
        If ``n_steps`` is not an integer >= 1.

    Notes
    -----
    The shift of Eq. 3.20 of the thesis, ``alpha * (i - 1)`` with ``alpha = 2*pi/N``.

    Examples
    --------
    >>> phase_shifts(4) / np.pi
    array([0. , 0.5, 1. , 1.5])
    """
    n = _check_int("n_steps", n_steps, 1)
    return 2.0 * np.pi * np.arange(n) / n


def fringe_patterns(
    period_px: float,
    n_steps: int = 4,
    *,
    shifts: Sequence[float] | np.ndarray | None = None,
    size: tuple[int, int] = DEFAULT_SIZE,
    axis: str = "x",
    offset: float = 0.5,
    amplitude: float = 0.5,
) -> np.ndarray:
    """Phase-shifted sinusoidal fringe patterns.

    Parameters
    ----------
    period_px : float
        Fringe period P in projector pixels per fringe, >= 2 (any value, not
        only the thesis's 4..512; e.g. 2048 for a single absolute fringe).
    n_steps : int, optional
        Number of equal steps N (shifts ``2*pi*k/N``); ignored when ``shifts``
        is given.
    shifts : sequence of float, optional
        Explicit phase shifts ``alpha_k`` in radians (overrides ``n_steps``).
    size : (int, int), optional
        Pattern size ``(width, height)`` in pixels.
    axis : {"x", "y"}, optional
        ``"x"``: intensity varies with column u (vertical fringes); ``"y"``: with row v.
    offset, amplitude : float, optional
        ``offset +- |amplitude|`` must lie in [0, 1].

    Returns
    -------
    numpy.ndarray
        ``(n, H, W)`` float64 in [0, 1],
        ``I_k = offset + amplitude * cos(2*pi*u/P + alpha_k)``.

    Raises
    ------
    ValueError
        For a period below 2 px, bad ``n_steps``/``shifts``/``size``/``axis``,
        or an offset/amplitude that leaves [0, 1].

    Notes
    -----
    Eq. 3.12 with ``Omega = 2*pi*u/P``. The thesis's LaserView shifted the
    pattern by whole pixels, so an N-step sequence needed ``P >= N``
    (section 4.3, "1 pixel phase step"); here the shift is applied to the
    phase of a computed gray-level pattern, so any ``P >= 2`` works with any N.

    Examples
    --------
    >>> f = fringe_patterns(4, 4, size=(8, 2))
    >>> f.shape
    (4, 2, 8)
    >>> f[0, 0, :4]
    array([1. , 0.5, 0. , 0.5])
    """
    period = _check_period(period_px)
    size = _check_size(size)
    axis = _check_axis(axis)
    if shifts is None:
        alpha = phase_shifts(n_steps)
    else:
        alpha = np.asarray(shifts, dtype=np.float64).reshape(-1)
        if alpha.size == 0 or not np.all(np.isfinite(alpha)):
            raise ValueError("shifts must be a non-empty sequence of finite radians")
    offset = float(offset)
    amplitude = float(amplitude)
    if not (0.0 <= offset - abs(amplitude) and offset + abs(amplitude) <= 1.0):
        raise ValueError(
            f"offset +- |amplitude| must lie in [0, 1], got offset={offset}, amplitude={amplitude}"
        )
    extent = size[0] if axis == "x" else size[1]
    coord = np.arange(extent, dtype=np.float64)
    profile = offset + amplitude * np.cos(2.0 * np.pi * coord[None, :] / period + alpha[:, None])
    return _to_stack(profile, size, axis)


def square_wave_patterns(
    period_px: float,
    n_steps: int = 4,
    *,
    size: tuple[int, int] = DEFAULT_SIZE,
    axis: str = "x",
) -> np.ndarray:
    """Binary square-wave fringes with the phase convention of `fringe_patterns`.

    Parameters
    ----------
    period_px : float
        Period P in pixels, >= 2.
    n_steps : int, optional
        Number of equal shifts ``2*pi*k/N``.
    size : (int, int), optional
        ``(width, height)`` in pixels.
    axis : {"x", "y"}, optional
        Direction along which the intensity varies.

    Returns
    -------
    numpy.ndarray
        ``(n, H, W)`` float64 of 0 and 1: 1 where ``cos(2*pi*u/P + alpha_k) >= 0``.

    Raises
    ------
    ValueError
        As `fringe_patterns`.

    Notes
    -----
    The square wave's spectrum holds odd harmonics (thesis 2.3), which bias
    a phase-shift estimate; it is kept for comparison. The boundary is
    half-open so the duty cycle is exactly 50 %: the value is 1 for
    ``frac(u/P + alpha_k/(2*pi) + 1/4) < 1/2``, i.e. ``cos >= 0`` except at the
    falling zero crossing.

    Examples
    --------
    >>> square_wave_patterns(4, 1, size=(8, 1))[0, 0]
    array([1., 0., 0., 1., 1., 0., 0., 1.])
    """
    period = _check_period(period_px)
    size = _check_size(size)
    axis = _check_axis(axis)
    alpha = phase_shifts(n_steps)
    extent = size[0] if axis == "x" else size[1]
    coord = np.arange(extent, dtype=np.float64)
    t = coord[None, :] / period + alpha[:, None] / (2.0 * np.pi) + 0.25
    profile = ((t - np.floor(t)) < 0.5).astype(np.float64)
    return _to_stack(profile, size, axis)


def quantize(patterns: np.ndarray, bit_depth: int) -> np.ndarray:
    """Round patterns to the ``2**bit_depth`` gray levels of the projector.

    Parameters
    ----------
    patterns : numpy.ndarray
        Any shape, values in [0, 1].
    bit_depth : int
        Projector bit depth, 1..16 (1 bit gives a binary pattern).

    Returns
    -------
    numpy.ndarray
        float64 of the same shape, values ``k / (2**bit_depth - 1)``.

    Raises
    ------
    ValueError
        For NaN or values outside [0, 1], or a bit depth outside 1..16.

    Notes
    -----
    Rounds half up, ``floor(x*L + 1/2)/L`` with ``L = 2**bit_depth - 1``,
    so the mid level 0.5 becomes 1 at one bit. Too few levels for the period
    adds phase error (thesis Fig. 4.3).

    Examples
    --------
    >>> quantize(np.array([0.0, 0.2, 0.5, 1.0]), 2)
    array([0.        , 0.33333333, 0.66666667, 1.        ])
    """
    bits = _check_int("bit_depth", bit_depth, 1, 16)
    arr = np.asarray(patterns, dtype=np.float64)
    if np.isnan(arr).any():
        raise ValueError("patterns contain NaN")
    if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
        raise ValueError(
            f"patterns must lie in [0, 1], got range [{arr.min():.6g}, {arr.max():.6g}]"
        )
    levels = float(2**bits - 1)
    return np.floor(arr * levels + 0.5) / levels


# --------------------------------------------------------------------------- timing
class ProjectorTiming(NamedTuple):
    """One row of the thesis's Table 4.1."""

    bit_depth: int
    gray_levels: int
    frame_rate_fps: float
    exposure_ms: float


# Thesis Table 4.1 "Gray scale projection and system speeds": bits -> (fps, exposure ms).
# The table's "Gray Scale" column is empty in the text; section 4.2 gives
# 5..14 bits = 32..16384 gray levels, i.e. 2**bits.
_TABLE_4_1: dict[int, tuple[float, float]] = {
    1: (6072.0, 0.016),
    2: (3036.0, 0.033),
    3: (1518.0, 0.066),
    4: (759.0, 0.13),
    5: (379.0, 0.26),
    6: (189.0, 0.52),
    7: (94.0, 1.05),
    8: (47.0, 2.11),
    9: (24.0, 4.22),
    10: (12.0, 8.43),
    11: (6.0, 16.9),
    12: (3.0, 33.7),
    13: (1.5, 67.5),
    14: (0.7, 135.0),
}


def projector_timing(bit_depth: int) -> ProjectorTiming:
    """Projector frame rate and camera exposure for a bit depth (Table 4.1).

    Parameters
    ----------
    bit_depth : int
        1..14 bits.

    Returns
    -------
    ProjectorTiming
        ``(bit_depth, gray_levels = 2**bit_depth, frame_rate_fps, exposure_ms)``.

    Raises
    ------
    ValueError
        Outside 1..14 (the table's range).

    Notes
    -----
    Values are the thesis's Table 4.1 verbatim (each bit halves the rate and
    doubles the exposure, with the thesis's rounding).

    Examples
    --------
    >>> projector_timing(9)
    ProjectorTiming(bit_depth=9, gray_levels=512, frame_rate_fps=24.0, exposure_ms=4.22)
    """
    bits = _check_int("bit_depth", bit_depth, 1, 14)
    fps, exposure = _TABLE_4_1[bits]
    return ProjectorTiming(bits, 2**bits, fps, exposure)


# --------------------------------------------------------------------------- binary / Gray
def _check_uint_array(name: str, arr: Any) -> np.ndarray:
    a = np.asarray(arr)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array, got dtype {a.dtype}")
    if a.size and a.min() < 0:
        raise ValueError(f"{name} must be non-negative")
    return a


def binary_to_gray(n: np.ndarray) -> np.ndarray:
    """Reflected binary Gray code of non-negative integers, ``n ^ (n >> 1)``.

    Parameters
    ----------
    n : numpy.ndarray
        Non-negative integers, any shape.

    Returns
    -------
    numpy.ndarray
        Gray codes, same shape and dtype.

    Raises
    ------
    ValueError
        For a non-integer dtype or negative values.

    Examples
    --------
    >>> binary_to_gray(np.arange(8))
    array([0, 1, 3, 2, 6, 7, 5, 4])
    """
    a = _check_uint_array("n", n)
    return a ^ (a >> 1)


def gray_to_binary(g: np.ndarray) -> np.ndarray:
    """Inverse of `binary_to_gray` (prefix XOR of the bits).

    Parameters
    ----------
    g : numpy.ndarray
        Non-negative integer Gray codes, any shape (up to 64 bits).

    Returns
    -------
    numpy.ndarray
        Binary values, same shape and dtype.

    Raises
    ------
    ValueError
        For a non-integer dtype or negative values.

    Examples
    --------
    >>> gray_to_binary(np.array([0, 1, 3, 2, 6, 7, 5, 4]))
    array([0, 1, 2, 3, 4, 5, 6, 7])
    """
    a = _check_uint_array("g", g).copy()
    shift = 1
    while shift < 8 * a.dtype.itemsize:
        a ^= a >> shift
        shift *= 2
    return a


def _stripe_index(
    extent: int, n_bits: int, period_px: float | None, halves: bool = False
) -> np.ndarray:
    """Stripe index per coordinate: ``floor(u / w)`` (``floor(2u / w)`` if halves)."""
    coord = np.arange(extent, dtype=np.int64)
    scale = 2 if halves else 1
    if period_px is None:
        # Stripe width w = extent / 2**n_bits, in exact integer arithmetic.
        return (coord * (scale * 2**n_bits)) // extent
    return np.floor(scale * coord / period_px).astype(np.int64)


def _check_code_args(n_bits, size, axis, period_px):
    n_bits = _check_int("n_bits", n_bits, 1, 30)
    size = _check_size(size)
    axis = _check_axis(axis)
    extent = size[0] if axis == "x" else size[1]
    if period_px is not None:
        period_px = float(period_px)
        if not math.isfinite(period_px) or period_px <= 0:
            raise ValueError(f"period_px must be finite and > 0, got {period_px!r}")
        n_periods = math.ceil(extent / period_px)
        if n_periods > 2**n_bits:
            raise ValueError(
                f"{n_bits} bits code {2**n_bits} periods but the {extent} px extent holds "
                f"{n_periods} periods of {period_px:g} px; use >= {math.ceil(math.log2(n_periods))}"
                " bits"
            )
    return n_bits, size, axis, extent, period_px


def _bits_msb_first(code: np.ndarray, n_bits: int) -> np.ndarray:
    shifts = np.arange(n_bits - 1, -1, -1, dtype=np.int64)
    return ((code[None, :] >> shifts[:, None]) & 1).astype(np.float64)


def binary_patterns(
    n_bits: int, *, size: tuple[int, int] = DEFAULT_SIZE, axis: str = "x"
) -> np.ndarray:
    """Plain binary stripe patterns, most significant bit first.

    Parameters
    ----------
    n_bits : int
        Number of patterns (1..30).
    size : (int, int), optional
        ``(width, height)`` in pixels.
    axis : {"x", "y"}, optional
        Coded coordinate: column u (``"x"``) or row v (``"y"``).

    Returns
    -------
    numpy.ndarray
        ``(n_bits, H, W)`` float64 of 0/1. Pattern i is bit ``n_bits-1-i`` of
        the stripe index ``floor(u * 2**n_bits / extent)``.

    Raises
    ------
    ValueError
        For bad ``n_bits``, ``size`` or ``axis``.

    Notes
    -----
    Time-multiplexed binary coding, thesis section 2.2.

    Examples
    --------
    >>> binary_patterns(2, size=(4, 1))[:, 0]
    array([[0., 0., 1., 1.],
           [0., 1., 0., 1.]])
    """
    n_bits, size, axis, extent, _ = _check_code_args(n_bits, size, axis, None)
    code = _stripe_index(extent, n_bits, None)
    return _to_stack(_bits_msb_first(code, n_bits), size, axis)


def _gray_profile(extent, n_bits, period_px, complementary):
    code = binary_to_gray(_stripe_index(extent, n_bits, period_px))
    profile = _bits_msb_first(code, n_bits)
    if complementary:
        fine = binary_to_gray(_stripe_index(extent, n_bits, period_px, halves=True))
        profile = np.concatenate([profile, (fine & 1).astype(np.float64)[None, :]])
    return profile


def gray_code_patterns(
    n_bits: int,
    *,
    size: tuple[int, int] = DEFAULT_SIZE,
    axis: str = "x",
    period_px: float | None = None,
    complementary: bool = False,
) -> np.ndarray:
    """Reflected binary Gray-code stripe patterns, most significant bit first.

    Parameters
    ----------
    n_bits : int
        Number of Gray-code bits (1..30).
    size : (int, int), optional
        ``(width, height)`` in pixels.
    axis : {"x", "y"}, optional
        Coded coordinate: column u (``"x"``) or row v (``"y"``).
    period_px : float, optional
        Fringe period P the code counts. Default ``extent / 2**n_bits``
        (the code then spans the extent exactly).
    complementary : bool, optional
        Append the complementary pattern (see Notes).

    Returns
    -------
    numpy.ndarray
        ``(n_bits, H, W)`` (``n_bits + 1`` if complementary) float64 of 0/1.

    Raises
    ------
    ValueError
        For bad arguments, or when ``2**n_bits`` codes cannot count the
        ``ceil(extent / P)`` periods of the extent.

    Notes
    -----
    Pattern i (i = 0..n_bits-1) is bit ``n_bits-1-i`` of ``gray(m)`` with the
    period index ``m = floor(u / P)``; `gray_code_decode_bits` returns m.

    With the fringe convention ``Omega = wrap(2*pi*u/P)`` in (-pi, pi], m
    changes where the wrapped phase crosses 0 (not at its 2*pi jump): the
    fringe order ``k`` with ``Phi = Omega + 2*pi*k`` is ``m`` where
    ``Omega >= 0`` and ``m + 1`` where ``Omega < 0``. A code edge misread by
    a pixel thus flips k where ``Omega ~ 0``.

    The complementary pattern (index ``n_bits``) guards those edges
    (complementary Gray code, Wu, Zuo, Zhang et al. 2019): it is the least
    significant bit of the ``(n_bits+1)``-bit Gray code of the half-period
    index ``j = floor(2u / P)``, i.e. ``gray(j) & 1``. Because
    ``gray(j) >> 1 == gray(j >> 1) == gray(m)``, the ``n_bits + 1`` patterns
    together are the Gray code of j: decode them with `gray_code_decode_bits`
    to get j. The extra pattern changes at ``u = (m + 1/2) P``, where
    ``Omega = +-pi``, and ``K2 = floor((j + 1) / 2) = round(u / P)`` is the
    fringe order where ``|Omega| < pi/2``. `gray_code_orders` implements::

        k = K2     where |Omega| <  pi/2
        k = m      where  Omega >=  pi/2
        k = m + 1  where  Omega <= -pi/2

    so every decision is a quarter period away from the code edge it uses.

    Examples
    --------
    >>> g = gray_code_patterns(2, size=(8, 1), period_px=2, complementary=True)
    >>> g[:, 0].astype(int)
    array([[0, 0, 0, 0, 1, 1, 1, 1],
           [0, 0, 1, 1, 1, 1, 0, 0],
           [0, 1, 1, 0, 0, 1, 1, 0]])
    >>> gray_code_decode_bits(g[:2] > 0.5)[0]
    array([0, 0, 1, 1, 2, 2, 3, 3])
    """
    n_bits, size, axis, extent, period_px = _check_code_args(n_bits, size, axis, period_px)
    return _to_stack(_gray_profile(extent, n_bits, period_px, bool(complementary)), size, axis)


def gray_code_decode_bits(bits: np.ndarray) -> np.ndarray:
    """Decode a stack of Gray-code bits (MSB first) to the binary index.

    Parameters
    ----------
    bits : numpy.ndarray
        ``(n_bits, H, W)`` (or ``(n_bits, ...)``) boolean or 0/1 integer stack,
        most significant bit first, e.g. ``captured > threshold``.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` int64 index: the period index m of `gray_code_patterns`
        (or the half-period index j when the complementary pattern is included).

    Raises
    ------
    ValueError
        For a 0-d input, more than 62 bits, or values other than 0/1.

    Examples
    --------
    >>> gray_code_decode_bits(np.array([[True, True], [False, True]]))
    array([3, 2])
    """
    b = np.asarray(bits)
    if b.ndim < 1 or b.shape[0] < 1:
        raise ValueError(f"bits must have shape (n_bits, ...), got {b.shape}")
    if b.shape[0] > 62:
        raise ValueError(f"at most 62 bits are supported, got {b.shape[0]}")
    if b.dtype != np.bool_:
        if not np.issubdtype(b.dtype, np.integer) or (b.size and (b.min() < 0 or b.max() > 1)):
            raise ValueError("bits must be boolean or integer 0/1")
        b = b.astype(np.bool_)
    # Binary bit i = XOR of Gray bits 0..i (MSB first).
    binary = np.logical_xor.accumulate(b, axis=0)
    out = np.zeros(b.shape[1:], dtype=np.int64)
    for plane in binary:
        out = (out << 1) | plane
    return out


def gray_code_orders(
    bits: np.ndarray, wrapped_phase: np.ndarray, *, complementary: bool = False
) -> np.ndarray:
    """Fringe order k of each pixel from Gray-code bits and the wrapped phase.

    Parameters
    ----------
    bits : numpy.ndarray
        ``(n, H, W)`` boolean stack of the captured patterns of
        `gray_code_patterns` (MSB first; the last one the complementary
        pattern when ``complementary``).
    wrapped_phase : numpy.ndarray
        ``(H, W)`` wrapped phase Omega in (-pi, pi] of the period the code counts.
    complementary : bool, optional
        Whether the last plane is the complementary pattern.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` int64 fringe order, so ``Phi = wrapped_phase + 2*pi*k``
        (meaningless where the phase is NaN: mask those pixels separately).

    Raises
    ------
    ValueError
        For mismatched shapes or a missing complementary plane.

    Notes
    -----
    The rules of `gray_code_patterns` Notes: without the complementary
    pattern ``k = m + (Omega < 0)``.

    Examples
    --------
    >>> P = 8.0
    >>> u = np.arange(32)[None, :]
    >>> omega = np.angle(np.exp(2j * np.pi * u / P))
    >>> g = gray_code_patterns(2, size=(32, 1), period_px=P, complementary=True) > 0.5
    >>> phi = omega + 2 * np.pi * gray_code_orders(g, omega, complementary=True)
    >>> bool(np.allclose(phi, 2 * np.pi * u / P))
    True
    """
    b = np.asarray(bits)
    phase = np.asarray(wrapped_phase, dtype=np.float64)
    if b.ndim < 1 or b.shape[1:] != phase.shape:
        raise ValueError(
            f"bits (n, ...) must match wrapped_phase {phase.shape}, got bits shape {b.shape}"
        )
    n_min = 2 if complementary else 1
    if b.shape[0] < n_min:
        raise ValueError(f"need at least {n_min} bit planes, got {b.shape[0]}")
    with np.errstate(invalid="ignore"):
        if not complementary:
            m = gray_code_decode_bits(b)
            return m + (phase < 0)
        m = gray_code_decode_bits(b[:-1])
        j = gray_code_decode_bits(b)
        k2 = (j + 1) // 2
        half = np.pi / 2
        k = np.where(phase >= half, m, m + 1)
        return np.where(np.abs(phase) < half, k2, k)


# --------------------------------------------------------------------------- boxes
def checker_pattern(square_px: int, *, size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """Checkerboard ("box") pattern for calibration (thesis 5, boxes of 8/16/32 px).

    Parameters
    ----------
    square_px : int
        Side of a square in pixels, >= 1.
    size : (int, int), optional
        ``(width, height)`` in pixels.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` float64 of 0/1; the top-left square (pixels
        ``0..square_px-1``) is white (1).

    Raises
    ------
    ValueError
        For a bad square size or ``size``.

    Examples
    --------
    >>> checker_pattern(2, size=(4, 2)).astype(int)
    array([[1, 1, 0, 0],
           [1, 1, 0, 0]])
    """
    s = _check_int("square_px", square_px, 1)
    width, height = _check_size(size)
    cu = np.arange(width) // s
    cv = np.arange(height) // s
    return ((cv[:, None] + cu[None, :]) % 2 == 0).astype(np.float64)


def box_centres(square_px: int, size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """Centres of the complete squares of `checker_pattern` (calibration truth).

    Parameters
    ----------
    square_px : int
        Side of a square in pixels.
    size : (int, int), optional
        ``(width, height)`` in pixels.

    Returns
    -------
    numpy.ndarray
        ``(M, 2)`` float64 ``(u, v)`` pixel coordinates, row-major order (v
        outer), of the squares that fit entirely in the pattern. Square
        ``(i, j)`` covers pixels ``i*s .. i*s + s - 1``, so its centre is
        ``i*s + (s - 1)/2`` (pixel centres at integer coordinates).

    Raises
    ------
    ValueError
        For a bad square size or ``size``.

    Examples
    --------
    >>> box_centres(2, (4, 2))
    array([[0.5, 0.5],
           [2.5, 0.5]])
    """
    s = _check_int("square_px", square_px, 1)
    width, height = _check_size(size)
    cu = np.arange(width // s) * s + (s - 1) / 2.0
    cv = np.arange(height // s) * s + (s - 1) / 2.0
    uu, vv = np.meshgrid(cu, cv)
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)


# --------------------------------------------------------------------------- sequences
def exponential_periods(
    max_px: float = 512, min_px: float = 4, n_periods: int | None = None
) -> tuple[float, ...]:
    """Exponential (geometric) period sequence, coarse to fine.

    Parameters
    ----------
    max_px, min_px : float
        Coarsest and finest period in pixels, ``max_px > min_px >= 2``.
    n_periods : int, optional
        Number of periods. Default: halve from ``max_px`` while the period
        stays ``>= min_px`` (512, 256, ..., 4). Given: geometric spacing
        ``max * (min/max)**(i/(n-1))`` rounded to whole pixels, endpoints exact.

    Returns
    -------
    tuple of float
        Periods in pixels, strictly decreasing.

    Raises
    ------
    ValueError
        For bad bounds, or when rounding makes two periods equal.

    Notes
    -----
    Thesis 3.4.2 / Fig. 3.13: the exponential sequence converges faster than
    the linear one. The thesis's 4-image sequence 512, 256, 64, 4 is not
    geometric; pass it as an explicit tuple to `Protocol`.

    Examples
    --------
    >>> exponential_periods()
    (512.0, 256.0, 128.0, 64.0, 32.0, 16.0, 8.0, 4.0)
    >>> exponential_periods(512, 4, 4)
    (512.0, 102.0, 20.0, 4.0)
    """
    hi = _check_period(max_px, "max_px")
    lo = _check_period(min_px, "min_px")
    if hi <= lo:
        raise ValueError(f"max_px must exceed min_px, got {max_px} <= {min_px}")
    if n_periods is None:
        n = int(math.floor(math.log2(hi / lo) + 1e-12)) + 1
        return tuple(float(hi / 2**i) for i in range(n))
    n = _check_int("n_periods", n_periods, 1)
    if n == 1:
        return (hi,)
    periods = [hi * (lo / hi) ** (i / (n - 1)) for i in range(n)]
    periods = [hi] + [float(round(p)) for p in periods[1:-1]] + [lo]
    if any(a <= b for a, b in zip(periods, periods[1:], strict=False)):
        raise ValueError(
            f"{n} periods between {hi:g} and {lo:g} px collide after rounding: {periods}"
        )
    return tuple(periods)


def linear_periods(max_px: float, min_px: float, n_periods: int) -> tuple[float, ...]:
    """Linear sequence: fringe counts grow linearly (Huntley and Saldner 1997).

    Parameters
    ----------
    max_px, min_px : float
        Coarsest and finest period in pixels, ``max_px > min_px >= 2``.
    n_periods : int
        Number of periods (>= 2; 1 returns ``(max_px,)``).

    Returns
    -------
    tuple of float
        ``P_i = max_px / t_i`` with the relative fringe count ``t_i`` spaced
        linearly from 1 to ``max_px / min_px`` (the fringe frequency grows
        linearly); not rounded, so ``max_px / P_i`` is exactly linear.

    Raises
    ------
    ValueError
        For bad bounds or ``n_periods``.

    Notes
    -----
    Thesis 3.4.2 and Fig. 3.12/3.13: "a linear sequence ... beginning with 512
    pixels per fringe and varied linearly to 4". In the Huntley-Saldner
    sequence the number of fringes is t = 1, 2, ..., s; with
    ``n_periods = max_px / min_px`` this is exactly that sequence.

    Examples
    --------
    >>> linear_periods(16, 4, 4)
    (16.0, 8.0, 5.333333333333333, 4.0)
    """
    hi = _check_period(max_px, "max_px")
    lo = _check_period(min_px, "min_px")
    if hi <= lo:
        raise ValueError(f"max_px must exceed min_px, got {max_px} <= {min_px}")
    n = _check_int("n_periods", n_periods, 1)
    if n == 1:
        return (hi,)
    counts = np.linspace(1.0, hi / lo, n)
    periods = [hi] + [float(hi / t) for t in counts[1:-1]] + [lo]
    return tuple(periods)


# --------------------------------------------------------------------------- protocols
_FRAME_KINDS = ("fringe", "gray", "white", "black")


@dataclass(frozen=True)
class FrameSpec:
    """One projected frame of a `Protocol`.

    Attributes
    ----------
    kind : {"fringe", "gray", "white", "black"}
    axis : {"x", "y"}
    period_px : float or None
        Fringe period; for Gray frames the period the code counts; None for white/black.
    step : int
        Phase-step index k (0 for other kinds).
    shift_rad : float or None
        Phase shift ``alpha_k`` of a fringe frame.
    bit : int or None
        Gray-code bit index, 0 = MSB; ``gray_bits`` is the complementary pattern.
    """

    kind: str
    axis: str = "x"
    period_px: float | None = None
    step: int = 0
    shift_rad: float | None = None
    bit: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in _FRAME_KINDS:
            raise ValueError(f"kind must be one of {_FRAME_KINDS}, got {self.kind!r}")
        _check_axis(self.axis)


_METHODS = ("phase-shift", "fft")


@dataclass(frozen=True)
class Protocol:
    """A capture protocol: which frames to project, in which order.

    Attributes
    ----------
    name : str
    periods_px : tuple of float
        Fringe periods, coarse to fine (non-increasing), each >= 2 px.
    n_steps : int
        Phase steps per period (>= 3 for "phase-shift", >= 1 for "fft").
    axis : {"x", "y"}
    bit_depth : int
        Projector bit depth 1..16 (patterns are quantized to it; `timing`
        needs 1..14, Table 4.1).
    gray_bits : int
        Number of Gray-code frames (0: none). The code counts periods of the
        coarsest period ``periods_px[0]`` (see `gray_code_patterns`).
    complementary_gray : bool
        Append the complementary Gray pattern (needs ``gray_bits > 0``).
    white_black : bool
        Project a full-white and a full-black frame first (texture/albedo,
        Gray-code thresholds).
    method : {"phase-shift", "fft"}

    Notes
    -----
    Frame order: white, black (if ``white_black``), then for each period
    coarse to fine its ``n_steps`` fringe frames (shift ``2*pi*k/N``), then the
    Gray frames MSB first (complementary last).

    Examples
    --------
    >>> p = Protocol("t", (2048, 32), 4, gray_bits=0)
    >>> p.n_frames, [f.kind for f in p.frames()][:3]
    (10, ['white', 'black', 'fringe'])
    >>> Protocol.from_dict(p.to_dict()) == p
    True
    """

    name: str
    periods_px: tuple[float, ...]
    n_steps: int
    axis: str = "x"
    bit_depth: int = 8
    gray_bits: int = 0
    complementary_gray: bool = False
    white_black: bool = True
    method: str = "phase-shift"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        try:
            periods = tuple(float(p) for p in self.periods_px)
        except TypeError:
            raise ValueError(f"periods_px must be a sequence, got {self.periods_px!r}") from None
        if not periods:
            raise ValueError("periods_px must hold at least one period")
        for p in periods:
            _check_period(p, "periods_px entry")
        if any(a < b for a, b in zip(periods, periods[1:], strict=False)):
            raise ValueError(f"periods_px must run coarse to fine (non-increasing), got {periods}")
        object.__setattr__(self, "periods_px", periods)
        if self.method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {self.method!r}")
        min_steps = 3 if self.method == "phase-shift" else 1
        _check_int("n_steps", self.n_steps, min_steps)
        _check_axis(self.axis)
        _check_int("bit_depth", self.bit_depth, 1, 16)
        _check_int("gray_bits", self.gray_bits, 0, 30)
        if self.complementary_gray and self.gray_bits == 0:
            raise ValueError("complementary_gray needs gray_bits > 0")
        object.__setattr__(self, "complementary_gray", bool(self.complementary_gray))
        object.__setattr__(self, "white_black", bool(self.white_black))

    @property
    def n_frames(self) -> int:
        """Number of projected frames."""
        n_gray = self.gray_bits + (1 if self.complementary_gray else 0)
        return 2 * self.white_black + len(self.periods_px) * self.n_steps + n_gray

    def frames(self) -> list[FrameSpec]:
        """The frames in projection order (see the class Notes)."""
        out: list[FrameSpec] = []
        if self.white_black:
            out.append(FrameSpec("white", self.axis))
            out.append(FrameSpec("black", self.axis))
        shifts = phase_shifts(self.n_steps)
        for period in self.periods_px:
            for k, alpha in enumerate(shifts):
                out.append(FrameSpec("fringe", self.axis, period, k, float(alpha), None))
        n_gray = self.gray_bits + (1 if self.complementary_gray else 0)
        for bit in range(n_gray):
            out.append(FrameSpec("gray", self.axis, self.periods_px[0], 0, None, bit))
        return out

    def pattern(self, spec: FrameSpec, size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
        """Render one frame.

        Parameters
        ----------
        spec : FrameSpec
            A frame of this protocol.
        size : (int, int), optional
            ``(width, height)`` of the projector in pixels.

        Returns
        -------
        numpy.ndarray
            ``(H, W)`` float64 in [0, 1], quantized to ``bit_depth``.

        Raises
        ------
        ValueError
            For an invalid spec, or Gray bits too few for the extent.
        """
        if not isinstance(spec, FrameSpec):
            raise ValueError(f"spec must be a FrameSpec, got {type(spec).__name__}")
        width, height = _check_size(size)
        if spec.kind == "white":
            return np.ones((height, width))
        if spec.kind == "black":
            return np.zeros((height, width))
        if spec.period_px is None:
            raise ValueError(f"a {spec.kind} frame needs period_px")
        if spec.kind == "fringe":
            shift = 0.0 if spec.shift_rad is None else spec.shift_rad
            frame = fringe_patterns(
                spec.period_px, shifts=[shift], size=(width, height), axis=spec.axis
            )[0]
            return quantize(frame, self.bit_depth)
        n_gray = self.gray_bits + (1 if self.complementary_gray else 0)
        if spec.bit is None or not 0 <= spec.bit < n_gray:
            raise ValueError(f"gray frame bit must be in [0, {n_gray}), got {spec.bit!r}")
        stack = gray_code_patterns(
            self.gray_bits,
            size=(width, height),
            axis=spec.axis,
            period_px=spec.period_px,
            complementary=self.complementary_gray,
        )
        return stack[spec.bit].copy()

    def timing(self) -> ProjectorTiming:
        """Projector timing of ``bit_depth`` (Table 4.1)."""
        return projector_timing(self.bit_depth)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (periods as a list)."""
        d = dataclasses.asdict(self)
        d["periods_px"] = list(self.periods_px)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Protocol:
        """Inverse of `to_dict`; unknown keys raise ValueError."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown Protocol keys: {sorted(unknown)}")
        kwargs = dict(d)
        if "periods_px" in kwargs:
            kwargs["periods_px"] = tuple(kwargs["periods_px"])
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise ValueError(f"bad Protocol dictionary: {exc}") from None


PROTOCOLS: dict[str, Protocol] = {
    # Thesis 7.2: 16 steps at every period 4..512 px, 9-bit projection at 24 fps.
    # The thesis's coarsest 512 px period holds 3.75 fringes on the 1920 px DMD
    # and is not absolute, so a single-fringe 2048 px period is prepended.
    "thesis-sculpture": Protocol(
        "thesis-sculpture", (2048, 512, 256, 128, 64, 32, 16, 8, 4), 16, bit_depth=9
    ),
    "fast-4step": Protocol("fast-4step", (2048, 256, 32), 4, bit_depth=8),
    # Thesis 6.1: the calibrated cylinder, 4-step method at 32 px/fringe.
    # 10-bit: 8-bit fringe quantisation biases the Eq. 6.1 radius by ~+0.1 % (tests).
    "thesis-cylinder": Protocol("thesis-cylinder", (2048, 256, 32), 4, bit_depth=10),
    "demo": Protocol("demo", (2048, 128, 16), 4, bit_depth=8),
    # Single-frame Takeda analysis (thesis 3.2, 7.1 road measurement).
    "fft-single": Protocol("fft-single", (16,), 1, method="fft", white_black=False),
    # 1920 / 32 = 60 periods -> 6 Gray bits (64 codes), plus the complementary pattern.
    "graycode-4step": Protocol("graycode-4step", (32,), 4, gray_bits=6, complementary_gray=True),
    # Three-frequency heterodyne (processing/heterodyne.py): 64, 58 and 53 fringes across
    # 2304 px (36, 39.7, 43.5 px); their beat of beats (64 - 2*58 + 53 = 1 fringe) is 2304 px,
    # which covers the 1920 px DMD with a sixth of the circle spare for the noisy beat's cut
    # (a beat of exactly 1920 px has none: order errors at the edges). Unwrap with the
    # unwrap.heterodyne node; unwrap.temporal refuses these periods (no single fringe).
    "heterodyne-3f": Protocol("heterodyne-3f", tuple(2304.0 / n for n in (53, 58, 64)), 4,
                              bit_depth=8),
}


def get_protocol(name: str) -> Protocol:
    """A preset protocol of `PROTOCOLS` by name.

    Parameters
    ----------
    name : str
        One of the keys of `PROTOCOLS`.

    Returns
    -------
    Protocol

    Raises
    ------
    ValueError
        For an unknown name (the message lists the known ones).

    Examples
    --------
    >>> get_protocol("demo").periods_px
    (2048.0, 128.0, 16.0)
    """
    try:
        return PROTOCOLS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown protocol {name!r}; known: {', '.join(sorted(PROTOCOLS))}"
        ) from None
