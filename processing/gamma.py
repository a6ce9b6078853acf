"""Projector response (gamma) calibration and correction.

A projector's light is a nonlinear function of the commanded gray level
(``I_out ~ I_in ** gamma``, gamma ~ 2.2 for video projectors). Sinusoidal
fringes then carry harmonics, and an N-step phase shift turns the harmonics
``k = N - 1`` and ``k = N + 1`` into a phase ripple at ``N`` times the fringe
frequency (thesis section 4.4; Zhang & Huang 2007). The response is measured
by projecting a ramp of uniform gray levels; the camera-seen response,
normalised per pixel between the black and the white frame (which removes the
albedo, the Lambert factor and the ambient light), is fitted with a monotone
curve (and a power law, for the report). Then either the patterns are
pre-distorted with the inverse response before projection
(:func:`predistort_patterns`), or the captured intensities are linearised
(:func:`correct_intensities`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ProjectorResponse",
    "ramp_levels",
    "fit_response",
    "predistort_patterns",
    "correct_intensities",
    "linearize_counts",
    "phase_ripple",
]


def ramp_levels(n_levels: int = 18, bits: int = 8) -> np.ndarray:
    """Gray levels of a response ramp, on the projector's own level grid.

    Parameters
    ----------
    n_levels : int
        Number of levels (>= 4), from black (0) to full white (1).
    bits : int
        Projector bit depth (1..16); levels are multiples of ``1 / (2**bits - 1)``
        so that the projector shows exactly what was asked.

    Returns
    -------
    (n_levels,) float64
        Increasing levels in [0, 1], first 0 and last 1.

    Raises
    ------
    ValueError
        If ``n_levels < 4`` or more levels than the projector has, or bad ``bits``.

    Examples
    --------
    >>> (ramp_levels(6, 8) * 255).tolist()
    [0.0, 51.0, 102.0, 153.0, 204.0, 255.0]
    """
    if int(bits) != bits or not 1 <= int(bits) <= 16:
        raise ValueError(f"bits must be an integer in 1..16, got {bits}")
    top = (1 << int(bits)) - 1
    n = int(n_levels)
    if n < 4 or n > top + 1:
        raise ValueError(f"n_levels must lie in 4..{top + 1} for a {bits}-bit projector, "
                         f"got {n_levels}")
    return np.unique(np.round(np.linspace(0, top, n))) / top


@dataclass
class ProjectorResponse:
    """A fitted, monotone projector response ``y = f(x)`` on [0, 1].

    Attributes
    ----------
    levels : (n,) float64
        Commanded levels x (0 ... 1).
    response : (n,) float64
        Normalised camera-seen response y (0 ... 1, non-decreasing).
    gamma : float
        Exponent of the least-squares power law ``y = x ** gamma``.
    power_law_rms : float
        RMS deviation of the measured response from that power law.
    """

    levels: np.ndarray
    response: np.ndarray
    gamma: float
    power_law_rms: float

    @classmethod
    def power_law(cls, gamma: float) -> ProjectorResponse:
        """A pure power law ``y = x ** gamma`` (e.g. a gamma stated by the projector's maker).

        Examples
        --------
        >>> ProjectorResponse.power_law(2.0).inverse(np.array([0.25])).round(6).tolist()
        [0.5]
        """
        g = float(gamma)
        if not np.isfinite(g) or g <= 0:
            raise ValueError(f"gamma must be finite and > 0, got {gamma!r}")
        x = np.linspace(0.0, 1.0, 257)
        return cls(x, x ** g, g, 0.0)

    def _interp(self, x: np.ndarray, inverse: bool) -> np.ndarray:
        from scipy.interpolate import PchipInterpolator

        # Interpolate y ** (1 / gamma) against x: nearly a straight line, so PCHIP between
        # the ramp's knots is exact for a power law and smooth near black, where the
        # inverse of y itself has an infinite slope (its PCHIP there made a phase ripple).
        g = self.gamma if np.isfinite(self.gamma) and self.gamma > 0 else 1.0
        lv, rs = self.levels, self.response ** (1.0 / g)
        a, b = (rs, lv) if inverse else (lv, rs)
        keep = np.concatenate([[True], np.diff(a) > 0])  # strictly increasing knots
        f = PchipInterpolator(a[keep], b[keep], extrapolate=False)
        xx = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        if inverse:
            return f(np.clip(xx ** (1.0 / g), a[0], a[-1]))
        return np.clip(f(np.clip(xx, a[0], a[-1])), 0.0, 1.0) ** g

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Response to commanded levels ``x`` (monotone PCHIP through the measurement)."""
        return self._interp(x, inverse=False)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """Commanded level that gives the normalised response ``y`` (PCHIP of the inverse)."""
        return self._interp(y, inverse=True)


def fit_response(levels: np.ndarray, ramp_images: np.ndarray, *, mask: np.ndarray | None = None,
                 min_signal: float = 1.0) -> ProjectorResponse:
    """Fit the projector response from camera images of a uniform gray ramp.

    Parameters
    ----------
    levels : (n,) array
        Commanded levels, increasing, first 0 (black) and last 1 (white)
        (:func:`ramp_levels`).
    ramp_images : (n, H, W) array
        One camera image per level (camera counts).
    mask : (H, W) bool array, optional
        Pixels to use (default: all with signal).
    min_signal : float
        Pixels whose white - black difference is at most this (counts) are
        left out (shadow, off the projection).

    Returns
    -------
    ProjectorResponse

    Raises
    ------
    ValueError
        Shapes that do not match, levels not increasing from 0 to 1, fewer
        than 4 levels, or no pixel with signal.

    Notes
    -----
    Per pixel ``y_k = (I_k - I_0) / (I_(n-1) - I_0)``, which removes the
    ambient light and the albedo (``I = a + s f(x)``); the median over the
    pixels is the response, forced non-decreasing. The power law is fitted
    as ``log y = gamma log x`` over levels with ``y > 0.02``.

    References
    ----------
    S. Zhang, P. S. Huang, "Phase error compensation for a 3-D shape
    measurement system based on the phase-shifting method", Opt. Eng. 46 (2007).

    Examples
    --------
    >>> x = ramp_levels(18, 8)
    >>> imgs = 100 + 3000 * x[:, None, None] ** 2.2 * np.ones((1, 4, 4))
    >>> round(fit_response(x, imgs).gamma, 6)
    2.2
    """
    x = np.asarray(levels, dtype=np.float64).ravel()
    im = np.asarray(ramp_images, dtype=np.float64)
    if x.size < 4:
        raise ValueError(f"a response ramp needs at least 4 levels, got {x.size}")
    if im.ndim != 3 or im.shape[0] != x.size:
        raise ValueError(f"ramp_images must be ({x.size}, H, W) (one image per level), "
                         f"got shape {im.shape}")
    if not (np.all(np.diff(x) > 0) and x[0] == 0 and x[-1] == 1):
        raise ValueError("levels must increase from 0 (black) to 1 (white)")
    span = im[-1] - im[0]
    use = span > float(min_signal)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != im.shape[1:]:
            raise ValueError(f"mask must have shape {im.shape[1:]}, got {m.shape}")
        use &= m
    if not use.any():
        raise ValueError("no pixel changes between the black and the white ramp image: "
                         "is the projector on and aimed at the camera's field?")
    y = (im[:, use] - im[0, use]) / span[use]
    r = np.maximum.accumulate(np.clip(np.median(y, axis=1), 0.0, 1.0))
    r[0], r[-1] = 0.0, 1.0
    fit = (x > 0) & (r > 0.02)
    lx, ly = np.log(x[fit]), np.log(r[fit])
    gamma = float(np.sum(lx * ly) / np.sum(lx * lx))
    rms = float(np.sqrt(np.mean((x ** gamma - r) ** 2)))
    return ProjectorResponse(x, r, gamma, rms)


def predistort_patterns(patterns: np.ndarray, response: ProjectorResponse) -> np.ndarray:
    """Pre-distort patterns so that the projected light is linear in the intended value.

    Parameters
    ----------
    patterns : array in [0, 1]
        Intended (linear) patterns, any shape.
    response : ProjectorResponse

    Returns
    -------
    ndarray
        ``f^-1(p)`` in [0, 1], the same shape.

    Raises
    ------
    ValueError
        Values outside [0, 1] or non-finite.

    Notes
    -----
    The projector shows ``f(f^-1(p)) = p``; what remains is the rounding to
    the projector's levels (steepest where ``f^-1`` is, near black).

    Examples
    --------
    >>> x = ramp_levels(18, 8)
    >>> resp = ProjectorResponse(x, x ** 2, 2.0, 0.0)
    >>> predistort_patterns(np.array([0.25, 1.0]), resp).round(2).tolist()
    [0.5, 1.0]
    """
    p = np.asarray(patterns, dtype=np.float64)
    if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
        raise ValueError("patterns must be finite and lie in [0, 1]")
    return np.clip(response.inverse(p), 0.0, 1.0)


def correct_intensities(images: np.ndarray, black: np.ndarray, white: np.ndarray,
                        response: ProjectorResponse) -> np.ndarray:
    """Linearise captured images: the commanded level behind every pixel value.

    Parameters
    ----------
    images : (n, H, W) or (H, W) array
        Captures of patterns shown without pre-distortion (camera counts).
    black, white : (H, W) arrays
        Captures of level 0 and level 1 (the ramp's first and last frames).
    response : ProjectorResponse

    Returns
    -------
    ndarray
        ``f^-1((I - black) / (white - black))`` in [0, 1], float64, NaN where
        ``white <= black``.

    Raises
    ------
    ValueError
        Shapes that do not match.

    Notes
    -----
    With ``I = a + s f(x)`` (ambient/black ``a``, gain ``s``) the per-pixel
    normalisation gives ``f(x)``; the inverse response gives ``x``, which is
    linear in the fringe pattern, so the phase has no gamma ripple. It also
    removes the albedo (modulation then lies in pattern units, 0...0.5).

    Examples
    --------
    >>> x = ramp_levels(18, 8)
    >>> resp = ProjectorResponse(x, x ** 2, 2.0, 0.0)
    >>> correct_intensities(np.array([[[35.0]]]), np.array([[10.0]]), np.array([[110.0]]),
    ...                     resp).round(3).tolist()
    [[[0.5]]]
    """
    im = np.asarray(images, dtype=np.float64)
    bl = np.asarray(black, dtype=np.float64)
    wh = np.asarray(white, dtype=np.float64)
    if bl.shape != wh.shape or im.shape[-2:] != bl.shape or im.ndim not in (2, 3):
        raise ValueError(f"images (H, W) or (n, H, W) and black, white (H, W) must agree, got "
                         f"{im.shape}, {bl.shape}, {wh.shape}")
    span = wh - bl
    good = span > 0
    y = np.clip((im - bl) / np.where(good, span, 1.0), 0.0, 1.0)
    return np.where(good, response.inverse(y), np.nan)


def linearize_counts(images: np.ndarray, black: np.ndarray, white: np.ndarray,
                     response: ProjectorResponse) -> np.ndarray:
    """Linearised images in the camera counts of the originals (for the phase and its checks).

    Parameters
    ----------
    images : (n, H, W) or (H, W) array
        Captures of patterns shown without pre-distortion (camera counts).
    black, white : (H, W) arrays
        Captures of level 0 and level 1.
    response : ProjectorResponse

    Returns
    -------
    ndarray, float64
        ``black + (white - black) * f^-1((I - black) / (white - black))``: the
        image a linear projector would have given, on the same scale, so that
        modulation, saturation and dark thresholds in counts keep their
        meaning; the images unchanged where ``white <= black`` (no light).

    Raises
    ------
    ValueError
        Shapes that do not match.

    Notes
    -----
    For a linear response (gamma 1) this is the identity up to clipping at
    black and white; codes at the white level (saturated) stay there.

    Examples
    --------
    >>> resp = ProjectorResponse.power_law(2.0)
    >>> linearize_counts(np.array([[[35.0]]]), np.array([[10.0]]), np.array([[110.0]]),
    ...                  resp).round(3).tolist()
    [[[60.0]]]
    """
    im = np.asarray(images, dtype=np.float64)
    x = correct_intensities(im, black, white, response)
    bl = np.asarray(black, dtype=np.float64)
    span = np.asarray(white, dtype=np.float64) - bl
    return np.where(np.isfinite(x), bl + span * np.nan_to_num(x), im)


def phase_ripple(wrapped_phase: np.ndarray, true_phase: np.ndarray, n_steps: int, *,
                 mask: np.ndarray | None = None) -> dict:
    """Phase error statistics against a known phase: RMS and the N-th harmonic ripple.

    Parameters
    ----------
    wrapped_phase : (H, W) array
        Measured phase (rad), any wrapping.
    true_phase : (H, W) array
        True phase ``2 pi u_p / P`` (rad), e.g. from the virtual rig's ``projector_uv``.
    n_steps : int
        Phase steps N (>= 3); gamma ripple lies at ``N`` times the fringe phase.
    mask : (H, W) bool, optional
        Pixels to use (default: where both are finite).

    Returns
    -------
    dict
        ``rms`` (rad): RMS of the wrapped error after removing its mean;
        ``harmonic`` (rad): amplitude of the error's component
        ``cos(N Phi), sin(N Phi)`` (random noise averages out of it);
        ``n`` pixels used.

    Raises
    ------
    ValueError
        Shapes that differ, ``n_steps < 3`` or no usable pixel.

    Notes
    -----
    A harmonic ``k`` of the fringe intensity gives, through the N-step
    estimator, a phase error ``~ sin(N Phi)`` for ``k = N +- 1`` (Zhang &
    Huang 2007); the amplitude is ``2 |mean(e exp(-i N Phi))|``.

    Examples
    --------
    >>> phi = np.linspace(0, 20 * np.pi, 4000).reshape(40, 100)
    >>> r = phase_ripple(phi + 0.05 * np.sin(4 * phi), phi, 4)
    >>> round(r["harmonic"], 4)
    0.05
    """
    from fringescan.processing.unwrap import wrap

    w = np.asarray(wrapped_phase, dtype=np.float64)
    t = np.asarray(true_phase, dtype=np.float64)
    if w.shape != t.shape:
        raise ValueError(f"wrapped_phase {w.shape} and true_phase {t.shape} must have one shape")
    if int(n_steps) != n_steps or n_steps < 3:
        raise ValueError(f"n_steps must be an integer >= 3, got {n_steps}")
    m = np.isfinite(w) & np.isfinite(t)
    if mask is not None:
        mm = np.asarray(mask, dtype=bool)
        if mm.shape != w.shape:
            raise ValueError(f"mask must have shape {w.shape}, got {mm.shape}")
        m &= mm
    if not m.any():
        raise ValueError("no pixel where both phases are known")
    e = wrap(w[m] - t[m])
    e = wrap(e - np.angle(np.mean(np.exp(1j * e))))
    h = 2 * abs(np.mean(e * np.exp(-1j * int(n_steps) * t[m])))
    return {"rms": float(np.sqrt(np.mean(e ** 2))), "harmonic": float(h), "n": int(m.sum())}
