"""Wrapped phase from fringe images: N-step least squares and Takeda's FFT method.

Intensity model (thesis Eq. 3.1/3.12, ``docs/CONVENTIONS.md``)::

    I_k = a + b * cos(Omega + alpha_k)

Every function returns ``Omega`` wrapped to (-pi, pi], the modulation ``b``
and (phase shifting) the background ``a``, as float64 ``(H, W)`` maps. For a
plain fringe pattern ``I = a + b cos(2*pi*u/P)`` the phase is
``wrap(2*pi*u/P)``, whichever method computed it.

References
----------
Thesis chapter 3: 3.2 (FFT method, Eq. 3.2-3.11, Appendix A) and 3.3 (phase
shifting, Eq. 3.12-3.20, Appendices B and C). M. Takeda, H. Ina and
S. Kobayashi, "Fourier-transform method of fringe-pattern analysis for
computer-based topography and interferometry", JOSA 72 (1982) 156-160.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import scipy.fft

__all__ = [
    "FFTPhaseResult",
    "PhaseResult",
    "butterworth_highpass",
    "butterworth_lowpass",
    "clip_thresholds",
    "clipped_pixels",
    "detect_carrier",
    "phase_fft",
    "phase_from_equal_steps",
    "phase_fit_residual",
    "phase_from_shifts",
    "phase_noise_std",
    "validity_mask",
]


class PhaseResult(NamedTuple):
    """Phase-shifting result: ``(H, W)`` float64 maps."""

    wrapped_phase: np.ndarray
    modulation: np.ndarray
    background: np.ndarray


class FFTPhaseResult(NamedTuple):
    """FFT-method result: phase and modulation maps, carrier ``(f_u, f_v)`` cycles/px."""

    wrapped_phase: np.ndarray
    modulation: np.ndarray
    carrier: tuple[float, float]


# --------------------------------------------------------------------------- validation
def _as_stack(images: Any, min_frames: int = 3) -> np.ndarray:
    arr = np.asarray(images)
    if arr.ndim != 3:
        raise ValueError(f"images must be a stack (n, H, W), got shape {arr.shape}")
    if arr.shape[0] < min_frames:
        raise ValueError(f"need at least {min_frames} phase-shifted images, got {arr.shape[0]}")
    if arr.shape[1] == 0 or arr.shape[2] == 0:
        raise ValueError(f"images must not be empty, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"images must be integer or float, got dtype {arr.dtype}")
    return arr


def _as_image(image: Any, name: str = "image") -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (H, W), got shape {arr.shape}")
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"{name} must be integer or float, got dtype {arr.dtype}")
    if min(arr.shape) < 8:
        raise ValueError(f"{name} must be at least 8 x 8 pixels, got {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf values")
    return arr


# --------------------------------------------------------------------------- phase shifting
def _apply_weights(stack: np.ndarray, weights: np.ndarray) -> PhaseResult:
    """Apply ``(3, N)`` weights giving ``(b sin Omega, b cos Omega, a)`` per pixel.

    One compiled pass (``_kernels.phase_kernel``, rows on every core): the N
    frames are read once in their own dtype (uint8/uint16 frames are not
    converted first), accumulated in float64 and the phase taken by a
    polynomial atan2 accurate to about 1e-15 rad, so the speed does not depend
    on whether the CPU's libm has a vectorised atan2 (numpy's ``arctan2`` is a
    scalar loop without AVX-512: 47 ms for 1.3 MP, against about 10 ms for the
    whole 4-step kernel).
    """
    from fringescan.processing._kernels import phase_kernel

    _, height, width = stack.shape
    block = np.empty((3, height, width), dtype=np.float64)
    phase_kernel(stack, np.ascontiguousarray(weights, dtype=np.float64),
                 block[0], block[1], block[2])
    return PhaseResult(block[0], block[1], block[2])


def phase_from_shifts(images: np.ndarray, shifts: np.ndarray) -> PhaseResult:
    """Least-squares phase for arbitrary known phase shifts.

    Parameters
    ----------
    images : numpy.ndarray
        ``(N, H, W)`` stack, N >= 3, integer or float intensities.
    shifts : numpy.ndarray
        ``(N,)`` phase shifts ``alpha_k`` in radians.

    Returns
    -------
    PhaseResult
        ``wrapped_phase`` Omega in (-pi, pi], ``modulation`` b, ``background`` a,
        each ``(H, W)`` float64.

    Raises
    ------
    ValueError
        For a stack that is not 3-D or has fewer than 3 frames, a shift count
        that differs from N, non-finite shifts, a singular shift set (e.g. all
        equal, or only two distinct values modulo 2*pi), NaN/inf in the images.

    Notes
    -----
    Writes Eq. 3.12 as ``I_k = a + u cos(alpha_k) + v sin(alpha_k)`` (Eq. 3.17)
    with ``u = b cos Omega``, ``v = -b sin Omega`` (Eq. 3.15/3.16) and solves
    the 3 x 3 normal equations of Eq. 3.18. The matrix depends only on the
    shifts, so ``M^-1 A^T`` is formed once and applied to every pixel;
    ``Omega = atan2(-v, u)`` (Eq. 3.19), ``b = sqrt(u^2 + v^2)``.

    Examples
    --------
    >>> alpha = np.array([0.0, 1.0, 2.5, 4.0])
    >>> omega = np.array([[0.3, -2.0]])
    >>> stack = 0.5 + 0.4 * np.cos(omega[None] + alpha[:, None, None])
    >>> res = phase_from_shifts(stack, alpha)
    >>> np.round(res.wrapped_phase, 12), np.round(res.modulation, 12)
    (array([[ 0.3, -2. ]]), array([[0.4, 0.4]]))
    """
    stack = _as_stack(images)
    alpha = np.asarray(shifts, dtype=np.float64)
    if alpha.shape != (stack.shape[0],):
        raise ValueError(
            f"shifts must have shape ({stack.shape[0]},) to match the images, got {alpha.shape}"
        )
    if not np.isfinite(alpha).all():
        raise ValueError("shifts contain NaN or inf values")
    design = np.column_stack([np.ones_like(alpha), np.cos(alpha), np.sin(alpha)])
    normal = design.T @ design  # Eq. 3.18
    # cond > 1e10: the shifts cannot separate a, u and v (e.g. all equal).
    if not np.isfinite(np.linalg.cond(normal)) or np.linalg.cond(normal) > 1e10:
        raise ValueError(
            f"singular shift set {np.round(alpha, 6).tolist()}: needs at least three "
            "distinct shifts modulo 2*pi"
        )
    solve = np.linalg.solve(normal, design.T)  # rows: a, u, v
    weights = np.stack([-solve[2], solve[1], solve[0]])
    result = _apply_weights(stack, np.ascontiguousarray(weights))
    # NaN/inf in any frame reaches every accumulator (0 * NaN is NaN): one map to check,
    # not the whole stack (that pass alone was 0.66x the kernel's copy floor).
    if np.issubdtype(stack.dtype, np.floating) and not np.isfinite(result.background).all():
        raise ValueError("images contain NaN or inf values")
    return result


def phase_from_equal_steps(images: np.ndarray) -> PhaseResult:
    """Closed-form N-step phase for equal shifts ``alpha_k = 2*pi*k/N``.

    Parameters
    ----------
    images : numpy.ndarray
        ``(N, H, W)`` stack, N >= 3, uint8, uint16, other integer or float,
        frame k taken with shift ``2*pi*k/N``.

    Returns
    -------
    PhaseResult
        ``wrapped_phase`` in (-pi, pi], ``modulation`` ``b = 2/N sqrt(S^2 + C^2)``,
        ``background`` ``a = mean_k I_k``, each ``(H, W)`` float64.

    Raises
    ------
    ValueError
        For a stack that is not 3-D, fewer than 3 frames, a non-numeric dtype,
        or NaN/inf in the images.

    Notes
    -----
    Eq. 3.20: ``Omega = atan2(-S, C)`` with ``S = sum I_k sin alpha_k`` and
    ``C = sum I_k cos alpha_k`` (for equal shifts the matrix of Eq. 3.18 is
    diagonal). Computed in float64 in one compiled pass over the stack
    (``benchmarks/bench_core.py`` prints it beside the memory-bandwidth floor).

    Examples
    --------
    >>> from fringescan.processing.patterns import fringe_patterns
    >>> res = phase_from_equal_steps(fringe_patterns(8, 4, size=(8, 1)))
    >>> np.round(res.wrapped_phase[0] / np.pi, 12) + 0.0
    array([ 0.  ,  0.25,  0.5 ,  0.75,  1.  , -0.75, -0.5 , -0.25])
    """
    stack = _as_stack(images)
    n = stack.shape[0]
    alpha = 2.0 * np.pi * np.arange(n) / n
    weights = np.stack([-2.0 / n * np.sin(alpha), 2.0 / n * np.cos(alpha), np.full(n, 1.0 / n)])
    weights[np.abs(weights) < 1e-15] = 0.0  # exact zeros at multiples of pi/2
    result = _apply_weights(stack, weights)
    # Every frame enters the background with weight 1/N: NaN/inf anywhere shows there.
    if np.issubdtype(stack.dtype, np.floating) and not np.isfinite(result.background).all():
        raise ValueError("images contain NaN or inf values")
    return result


def phase_fit_residual(images: np.ndarray, result: PhaseResult,
                       shifts: np.ndarray) -> np.ndarray:
    """Sum of squared residuals of the N-step least-squares fit, per pixel.

    Parameters
    ----------
    images : numpy.ndarray
        The ``(N, H, W)`` stack the fit was made from.
    result : PhaseResult
        Its :func:`phase_from_shifts` / :func:`phase_from_equal_steps` result.
    shifts : numpy.ndarray
        ``(N,)`` phase shifts in radians.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` float64 ``sum_k (I_k - a - b cos(Omega + alpha_k))^2``.

    Raises
    ------
    ValueError
        On a shape mismatch.

    Notes
    -----
    ``b cos(Omega + alpha_k) = (b cos Omega) cos alpha_k - (b sin Omega) sin
    alpha_k``, so the model costs two fused multiply-adds per frame and the
    stack is read once (``_kernels.residual_kernel``) instead of N passes of
    cosines over whole arrays. Exact for any ``result`` (not only the fit's).

    Examples
    --------
    >>> alpha = 2 * np.pi * np.arange(4) / 4
    >>> stack = 100 + 40 * np.cos(0.3 + alpha)[:, None, None] + np.array([1.0, -1, 1, -1])[
    ...     :, None, None]
    >>> res = phase_from_equal_steps(stack)
    >>> round(float(phase_fit_residual(stack, res, alpha)[0, 0]), 9)
    4.0
    """
    from fringescan.processing._kernels import residual_kernel

    stack = _as_stack(images)
    alpha = np.asarray(shifts, dtype=np.float64)
    if alpha.shape != (stack.shape[0],):
        raise ValueError(f"shifts must have shape ({stack.shape[0]},), got {alpha.shape}")
    shape = stack.shape[1:]
    maps = [np.ascontiguousarray(m, dtype=np.float64) for m in result[:3]]
    for name, arr in zip(("wrapped_phase", "modulation", "background"), maps, strict=True):
        if arr.shape != shape:
            raise ValueError(f"result.{name} has shape {arr.shape}, the images {shape}")
    phi, b, a = maps
    out = np.empty(shape)
    residual_kernel(stack, np.cos(alpha), np.sin(alpha), phi, b, a, out)
    return out


def phase_noise_std(
    modulation: float | np.ndarray, sigma: float, n_steps: int
) -> float | np.ndarray:
    """Theoretical standard deviation of the N-step phase under intensity noise.

    Parameters
    ----------
    modulation : float or numpy.ndarray
        Modulation b (intensity units), > 0.
    sigma : float
        Standard deviation of additive Gaussian intensity noise, >= 0.
    n_steps : int
        Number of equal phase steps N >= 3.

    Returns
    -------
    float or numpy.ndarray
        ``sqrt(2/N) * sigma / b`` in radians (array if ``modulation`` is one).

    Raises
    ------
    ValueError
        For b <= 0, sigma < 0 or N < 3.

    Notes
    -----
    First-order propagation through Eq. 3.20: the noise of ``-S`` and ``C``
    is ``sigma sqrt(N/2)`` each and ``|(C, -S)| = N b / 2``. The thesis's
    Fig. 4.12 shows the decrease from 4 to 8 to 16 steps.

    Examples
    --------
    >>> round(phase_noise_std(0.5, 0.01, 8), 6)
    0.01
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 3:
        raise ValueError(f"n_steps must be an integer >= 3, got {n_steps!r}")
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"sigma must be finite and >= 0, got {sigma}")
    b = np.asarray(modulation, dtype=np.float64)
    if not np.all(b > 0):
        raise ValueError("modulation must be > 0")
    out = math.sqrt(2.0 / n_steps) * sigma / b
    return float(out) if out.ndim == 0 else out


# --------------------------------------------------------------------------- FFT method
def _parabolic_offset(left: float, centre: float, right: float) -> float:
    """Vertex offset in (-0.5, 0.5) bins of a parabola through three log-magnitudes."""
    denom = left - 2.0 * centre + right
    if denom >= 0:  # not a maximum (flat or noisy): keep the bin
        return 0.0
    return float(np.clip(0.5 * (left - right) / denom, -0.5, 0.5))


def detect_carrier(image: np.ndarray, axis: str | None = None) -> tuple[float, float]:
    """Carrier frequency of a fringe image from its strongest spectral peak.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W)`` fringe image, at least 8 x 8, finite.
    axis : {None, "x", "y"}, optional
        Half plane searched: ``"x"`` ``f_u > 0``, ``"y"`` ``f_v > 0``, None
        ``f_u > 0`` or (``f_u = 0`` and ``f_v > 0``). The sign is chosen so the
        phase grows along +u (+v), the convention of the fringe patterns.

    Returns
    -------
    (float, float)
        ``(f_u, f_v)`` in cycles per pixel (``1/P`` for a plain pattern of period P).

    Raises
    ------
    ValueError
        For a bad image or axis, or when no peak lies outside the DC lobe.

    Notes
    -----
    The mean is removed and a separable Hann window applied (its main lobe is
    +-2 bins, which are excluded around DC). The peak bin is refined to a
    fraction of a bin by a parabola through the log-magnitudes of its
    neighbours along each axis (exact for a Gaussian peak, a small bias for
    the Hann lobe). The resolution is ``1/W`` (``1/H``) cycles/px.

    Examples
    --------
    >>> u = np.arange(200)
    >>> img = np.tile(0.5 + 0.5 * np.cos(2 * np.pi * u / 16.0), (64, 1))
    >>> f_u, f_v = detect_carrier(img)
    >>> abs(f_u - 1 / 16) < 1 / 200, f_v == 0.0
    (True, True)
    """
    img = _as_image(image)
    if axis not in (None, "x", "y"):
        raise ValueError(f"axis must be None, 'x' or 'y', got {axis!r}")
    height, width = img.shape
    window = np.hanning(height)[:, None] * np.hanning(width)[None, :]
    spectrum = np.abs(scipy.fft.fft2((img - img.mean()) * window, workers=-1))
    ku = np.rint(np.fft.fftfreq(width) * width).astype(int)[None, :]
    kv = np.rint(np.fft.fftfreq(height) * height).astype(int)[:, None]
    if axis == "x":
        allowed = np.broadcast_to(ku > 0, spectrum.shape)
    elif axis == "y":
        allowed = np.broadcast_to(kv > 0, spectrum.shape)
    else:
        allowed = (ku > 0) | ((ku == 0) & (kv > 0))
    allowed = allowed & ~((np.abs(ku) <= 2) & (np.abs(kv) <= 2))
    masked = np.where(allowed, spectrum, -1.0)
    iv, iu = np.unravel_index(int(np.argmax(masked)), masked.shape)
    peak = spectrum[iv, iu]
    if not allowed[iv, iu] or peak <= 0:
        raise ValueError("no carrier peak found outside the DC lobe")
    log = np.log(np.maximum(spectrum, peak * 1e-300))
    du = _parabolic_offset(log[iv, (iu - 1) % width], log[iv, iu], log[iv, (iu + 1) % width])
    dv = _parabolic_offset(log[(iv - 1) % height, iu], log[iv, iu], log[(iv + 1) % height, iu])
    f_u = (ku[0, iu] + du) / width
    f_v = (kv[iv, 0] + dv) / height
    return float(f_u), float(f_v)


def _distance_grid(shape: tuple[int, int], center: Any) -> np.ndarray:
    try:
        height, width = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (H, W), got {shape!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"shape must be positive, got {shape!r}")
    if center is None:
        c_row, c_col = height // 2, width // 2
    else:
        try:
            c_row, c_col = (float(c) for c in center)
        except (TypeError, ValueError):
            raise ValueError(f"center must be (row, col), got {center!r}") from None
    rows = np.arange(height, dtype=np.float64)[:, None] - c_row
    cols = np.arange(width, dtype=np.float64)[None, :] - c_col
    return np.sqrt(rows * rows + cols * cols)


def _butterworth_ratio(shape, cutoff, order, center) -> np.ndarray:
    cutoff = float(cutoff)
    if not math.isfinite(cutoff) or cutoff <= 0:
        raise ValueError(f"cutoff must be finite and > 0 grid pixels, got {cutoff}")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    with np.errstate(over="ignore"):
        return (_distance_grid(shape, center) / cutoff) ** (2 * int(order))


def butterworth_lowpass(
    shape: tuple[int, int],
    cutoff: float,
    order: int,
    center: tuple[float, float] | None = None,
) -> np.ndarray:
    """Butterworth low-pass filter on the fft-shifted frequency grid (Eq. 3.9).

    Parameters
    ----------
    shape : (int, int)
        Grid shape ``(H, W)``, that of the image's spectrum.
    cutoff : float
        Cutoff distance D0 in frequency-grid pixels (bins), > 0.
    order : int
        Filter order n >= 1.
    center : (float, float), optional
        ``(row, col)`` of the filter centre on the shifted grid (fractional
        allowed); default the DC position ``(H // 2, W // 2)`` of ``fftshift``.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` float64 ``1 / (1 + (D/D0)^(2n))``, D the Euclidean distance
        from the centre in bins.

    Raises
    ------
    ValueError
        For a bad shape, cutoff, order or centre.

    Examples
    --------
    >>> h = butterworth_lowpass((5, 5), 2.0, 2)
    >>> float(h[2, 2]), float(h[2, 4])
    (1.0, 0.5)
    """
    ratio = _butterworth_ratio(shape, cutoff, order, center)
    return 1.0 / (1.0 + ratio)


def butterworth_highpass(
    shape: tuple[int, int],
    cutoff: float,
    order: int,
    center: tuple[float, float] | None = None,
) -> np.ndarray:
    """Butterworth high-pass filter on the fft-shifted frequency grid (Eq. 3.10).

    Parameters
    ----------
    shape : (int, int)
        Grid shape ``(H, W)``.
    cutoff : float
        Cutoff distance D0 in frequency-grid pixels, > 0.
    order : int
        Filter order n >= 1.
    center : (float, float), optional
        ``(row, col)`` of the centre; default ``(H // 2, W // 2)`` (DC).

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` float64 ``1 / (1 + (D0/D)^(2n))`` (0 at the centre),
        equal to ``1 - butterworth_lowpass(...)``.

    Raises
    ------
    ValueError
        For a bad shape, cutoff, order or centre.

    Examples
    --------
    >>> h = butterworth_highpass((5, 5), 2.0, 2)
    >>> float(h[2, 2]), float(h[2, 4])
    (0.0, 0.5)
    """
    ratio = _butterworth_ratio(shape, cutoff, order, center)
    with np.errstate(invalid="ignore"):
        out = ratio / (1.0 + ratio)
    out[np.isinf(ratio)] = 1.0
    return out


def _edge_taper(n: int, length: int) -> np.ndarray:
    """Raised-cosine taper over ``length`` px at both ends, never exactly zero."""
    w = np.ones(n)
    if length > 0:
        ramp = 0.5 * (1.0 - np.cos(np.pi * (np.arange(length) + 0.5) / length))
        w[:length] = ramp
        w[n - length :] = np.minimum(w[n - length :], ramp[::-1])
    return w


def phase_fft(
    image: np.ndarray,
    *,
    carrier: tuple[float, float] | None = None,
    window: str = "butterworth",
    order: int = 4,
    cutoff: float | None = None,
    highpass_cutoff: float | None = None,
    remove_carrier: bool = False,
) -> FFTPhaseResult:
    """Wrapped phase of a single fringe image by the Fourier-transform method.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W)`` fringe image ``a + b cos(Omega)``, at least 8 x 8, finite.
    carrier : (float, float), optional
        Carrier ``(f_u, f_v)`` in cycles/px; default `detect_carrier`. Its sign
        selects the lobe (``(1/P, 0)`` for fringes of period P along x).
    window : {"butterworth", "square"}, optional
        ``"butterworth"``: low-pass (Eq. 3.9) centred on the carrier times a
        high-pass (Eq. 3.10) centred on DC. ``"square"``: a square of
        half-width ``cutoff`` bins around the carrier, zero elsewhere (times
        the high-pass only if ``highpass_cutoff`` is given).
    order : int, optional
        Butterworth order n.
    cutoff : float, optional
        D0 of the carrier window in frequency-grid bins; default half the
        carrier's distance from DC, ``0.5 * hypot(f_u W, f_v H)``.
    highpass_cutoff : float, optional
        D0 of the DC high-pass in bins; default the same as ``cutoff`` for
        ``"butterworth"`` and no high-pass for ``"square"``.
    remove_carrier : bool, optional
        Subtract the linear carrier phase ``2*pi*(f_u u + f_v v)``.

    Returns
    -------
    FFTPhaseResult
        ``wrapped_phase`` in (-pi, pi] (``Omega``, or ``Omega`` minus the
        carrier), ``modulation`` ``2 |c|`` (b), and the ``carrier`` used.

    Raises
    ------
    ValueError
        For a bad image, carrier (within 1 bin of DC, or beyond Nyquist),
        window, order or cutoffs.

    Notes
    -----
    Eq. 3.5-3.8: ``I = a + c + c*`` with ``c = b/2 exp(i Omega)``; the lobe of
    c is isolated in the 2-D spectrum and ``Omega = arg(c)`` after the
    inverse FFT. The band-pass is normalised to 1 at the carrier.

    Edge ringing (the FFT treats the image as periodic, so a border is a
    jump): the mean is removed and the image apodised with a raised-cosine
    taper over four carrier periods at each border (at most a quarter of the
    side). Apodisation alone would bias the phase and the modulation near the
    borders, so the band-pass responses ``r+`` and ``r-`` to the tapered plain
    carrier ``exp(i psi)`` and to its conjugate are computed too
    (``psi = 2*pi*(f_u u + f_v v)``): for a plain pattern the filtered signal is
    ``s = z r+ + conj(z) r-`` with ``z = b/2 exp(i (Omega - psi))``, and this
    2 x 2 real system is solved per pixel,
    ``z = (s conj(r+) - conj(s) r-) / (|r+|^2 - |r-|^2)``. A plain pattern is
    then recovered exactly up to the border (errors ~1e-9 rad) and the
    modulation is not reduced by the taper; what remains is the band-pass's
    truncation of the object's own spectrum (three FFT pairs in all).

    Examples
    --------
    >>> u = np.arange(128)
    >>> img = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16.0 + 0.7), (64, 1))
    >>> res = phase_fft(img, carrier=(1 / 16, 0.0), remove_carrier=True)
    >>> float(np.abs(res.wrapped_phase - 0.7).max()) < 1e-6
    True
    >>> float(np.abs(res.modulation - 0.4).max()) < 1e-6
    True
    """
    img = _as_image(image)
    height, width = img.shape
    if carrier is None:
        f_u, f_v = detect_carrier(img)
    else:
        try:
            f_u, f_v = (float(c) for c in carrier)
        except (TypeError, ValueError):
            raise ValueError(f"carrier must be (f_u, f_v) cycles/px, got {carrier!r}") from None
        if not (math.isfinite(f_u) and math.isfinite(f_v)):
            raise ValueError(f"carrier must be finite, got {carrier!r}")
    if abs(f_u) > 0.5 or abs(f_v) > 0.5:
        raise ValueError(f"carrier ({f_u}, {f_v}) beyond the Nyquist limit 0.5 cycles/px")
    c_col, c_row = f_u * width, f_v * height  # carrier offset from DC in bins
    distance = math.hypot(c_col, c_row)
    if distance < 1.0:
        raise ValueError(
            f"carrier ({f_u:.4g}, {f_v:.4g}) cycles/px lies within one bin of DC: "
            "the lobe cannot be separated"
        )
    if window not in ("butterworth", "square"):
        raise ValueError(f"window must be 'butterworth' or 'square', got {window!r}")
    d0 = 0.5 * distance if cutoff is None else float(cutoff)
    dc_row, dc_col = height // 2, width // 2
    centre = (dc_row + c_row, dc_col + c_col)
    if window == "butterworth":
        band = butterworth_lowpass((height, width), d0, order, center=centre)
        hp_cutoff = d0 if highpass_cutoff is None else highpass_cutoff
    else:
        if not math.isfinite(d0) or d0 <= 0:
            raise ValueError(f"cutoff must be finite and > 0 grid pixels, got {d0}")
        rows = np.abs(np.arange(height)[:, None] - centre[0]) <= d0
        cols = np.abs(np.arange(width)[None, :] - centre[1]) <= d0
        band = (rows & cols).astype(np.float64)
        hp_cutoff = highpass_cutoff
    if hp_cutoff is not None:
        band = band * butterworth_highpass((height, width), hp_cutoff, order)
        # Normalise to unit gain at the carrier (Eq. 3.10 evaluated at its distance).
        band /= 1.0 / (1.0 + (float(hp_cutoff) / distance) ** (2 * int(order)))
    band = scipy.fft.ifftshift(band)

    period = 1.0 / math.hypot(f_u, f_v)
    taper_px = int(math.ceil(4.0 * period))
    taper = (
        _edge_taper(height, min(taper_px, height // 4))[:, None]
        * _edge_taper(width, min(taper_px, width // 4))[None, :]
    )
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    carrier_wave = np.exp(2j * np.pi * (f_u * u + f_v * v))

    def bandpass(x: np.ndarray) -> np.ndarray:
        return scipy.fft.ifft2(band * scipy.fft.fft2(x, workers=-1), workers=-1)

    analytic = bandpass((img - img.mean()) * taper)
    # Responses to the tapered plain carrier and to its conjugate. For a plain
    # pattern analytic = z r_plus + conj(z) r_minus with z = b/2 exp(i Omega0);
    # solving this 2 x 2 real system per pixel removes the taper's gain and
    # the conjugate lobe's leakage.
    spectrum = scipy.fft.fft2(taper * carrier_wave, workers=-1)
    r_plus = scipy.fft.ifft2(band * spectrum, workers=-1)
    # The taper is real, so F[conj(g)](k) = conj(F[g](-k)): the conjugate carrier's
    # spectrum is the plain one's reflected, with no second forward transform.
    reflected = np.roll(spectrum[::-1, ::-1], 1, axis=(0, 1))
    r_minus = scipy.fft.ifft2(band * np.conj(reflected), workers=-1)
    det = np.abs(r_plus) ** 2 - np.abs(r_minus) ** 2
    z = (analytic * np.conj(r_plus) - np.conj(analytic) * r_minus) / det  # b/2 exp(i Omega0)
    modulation = 2.0 * np.abs(z)
    if not remove_carrier:
        z = z * carrier_wave
    phase = np.arctan2(z.imag + 0.0, z.real)
    return FFTPhaseResult(phase, modulation, (float(f_u), float(f_v)))


# --------------------------------------------------------------------------- masks
def validity_mask(
    images: np.ndarray,
    modulation: np.ndarray,
    *,
    min_modulation: float,
    saturation_level: float | None = None,
    dark_level: float | None = None,
) -> np.ndarray:
    """Pixels whose phase can be trusted.

    Parameters
    ----------
    images : numpy.ndarray
        ``(N, H, W)`` raw frames of the phase sequence (N >= 1).
    modulation : numpy.ndarray
        ``(H, W)`` modulation b (same intensity units).
    min_modulation : float
        Smallest acceptable b (>= 0).
    saturation_level : float, optional
        A pixel is invalid if any frame reaches it (``>=``): clipping at the
        top distorts the sinusoid, e.g. 255 for uint8, 16383 for 14 bits.
    dark_level : float, optional
        A pixel is invalid if any frame is at or below it (``<=``): clipping
        at black distorts it too (thesis Table 4.2: use the full dynamic range
        without saturation).

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` bool, True where valid (NaN modulation is invalid).

    Raises
    ------
    ValueError
        For mismatched shapes or a negative/NaN ``min_modulation``.

    Examples
    --------
    >>> imgs = np.array([[[10, 255]], [[50, 200]], [[90, 100]]])
    >>> validity_mask(imgs, np.array([[40.0, 60.0]]), min_modulation=20, saturation_level=255)
    array([[ True, False]])
    """
    stack = np.asarray(images)
    if stack.ndim != 3 or stack.shape[0] < 1:
        raise ValueError(f"images must be a stack (n, H, W), got shape {stack.shape}")
    mod = np.asarray(modulation, dtype=np.float64)
    if mod.shape != stack.shape[1:]:
        raise ValueError(
            f"modulation shape {mod.shape} must equal the image shape {stack.shape[1:]}"
        )
    min_modulation = float(min_modulation)
    if not min_modulation >= 0:
        raise ValueError(f"min_modulation must be >= 0, got {min_modulation}")
    from fringescan.processing._kernels import validity_kernel

    high, low, use_high, use_low = clip_thresholds(stack.dtype, saturation_level, dark_level)
    out = np.empty(stack.shape[1:], dtype=bool)
    validity_kernel(stack, np.ascontiguousarray(mod), min_modulation, high, low,
                    use_high, use_low, out)
    return out


def clip_thresholds(dtype: np.dtype, saturation_level: float | None,
                    dark_level: float | None) -> tuple:
    """The clipping tests of a stack of ``dtype`` as the compiled kernels take them.

    Returns ``(high, low, use_high, use_low)``. For integer frames ``v >= s`` is
    ``v >= ceil(s)`` and ``v <= d`` is ``v <= floor(d)``, so the thresholds are
    given in the frames' own dtype (the comparisons stay integer and vectorise):
    a level above the dtype's range can never be reached (the test is dropped),
    one below it always is (clamped to the range). Float frames keep float64
    levels. A NaN level matches nothing, as ``v >= nan`` does.

    Examples
    --------
    >>> clip_thresholds(np.dtype(np.uint8), 254.5, -3.0)
    (np.uint8(255), np.uint8(0), True, False)
    """
    dtype = np.dtype(dtype)
    use_high = saturation_level is not None and not np.isnan(saturation_level)
    use_low = dark_level is not None and not np.isnan(dark_level)
    high = float(saturation_level) if use_high else 0.0
    low = float(dark_level) if use_low else 0.0
    if not np.issubdtype(dtype, np.integer):
        return np.float64(high), np.float64(low), use_high, use_low
    info = np.iinfo(dtype)
    hi = np.ceil(high)
    lo = np.floor(low)
    if hi > info.max:
        use_high, hi = False, info.max
    if lo < info.min:
        use_low, lo = False, info.min
    return (dtype.type(max(hi, info.min)), dtype.type(min(lo, info.max)), bool(use_high),
            bool(use_low))


def clipped_pixels(images: np.ndarray, saturation_level: float | None = None,
                   dark_level: float | None = None) -> np.ndarray:
    """Pixels that reach ``saturation_level`` or fall to ``dark_level`` in any frame.

    Parameters
    ----------
    images : numpy.ndarray
        ``(N, H, W)`` frames (any real dtype).
    saturation_level, dark_level : float, optional
        ``>=`` the first or ``<=`` the second in any frame counts; None skips a test.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` bool, True where clipped.

    Raises
    ------
    ValueError
        If ``images`` is not a non-empty 3-D stack.

    Notes
    -----
    One compiled pass over the stack (``_kernels.clip_flags_kernel``), comparing integer
    frames as integers (:func:`clip_thresholds`).

    Examples
    --------
    >>> clipped_pixels(np.array([[[10, 255, 0]], [[50, 200, 9]]]), 255, 0).tolist()
    [[False, True, True]]
    """
    from fringescan.processing._kernels import clip_flags_kernel

    stack = np.asarray(images)
    if stack.ndim != 3 or stack.shape[0] < 1:
        raise ValueError(f"images must be a stack (n, H, W), got shape {stack.shape}")
    out = np.empty(stack.shape[1:], dtype=bool)
    high, low, use_high, use_low = clip_thresholds(stack.dtype, saturation_level, dark_level)
    clip_flags_kernel(stack, high, low, use_high, use_low, out)
    return out
