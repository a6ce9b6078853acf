"""Fast single-frame Fourier-transform profilometry (Takeda), planned once per frame size.

The single-frame mode (the thesis's road at video rate) needs the wrapped phase
of one frame in a few milliseconds. :class:`FTPPlan` precomputes, for one frame
shape and carrier, everything that does not depend on the image: the thesis's
Butterworth band-pass (Eq. 3.9 centred on the carrier times the DC high-pass of
Eq. 3.10) on the half spectrum of a real FFT, the raised-cosine edge taper and
the per-column correction that removes the taper's bias near the borders. Each
frame then costs one real FFT and one inverse complex FFT per row (1-D, along
the fringe direction, ``scipy.fft`` with ``workers``), in float32.

Why 1-D along the fringe direction: the carrier lies (almost) along one axis,
so the lobe is separated from DC and from its conjugate by filtering each row
alone; a tilted pattern only adds a constant phase per row. Half the work of a
2-D transform, and no column transforms at all.

References
----------
Thesis section 3.2 (Eq. 3.2-3.11). M. Takeda, H. Ina and S. Kobayashi, JOSA 72
(1982) 156-160.
"""

from __future__ import annotations

import math
import os
import threading
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
import scipy.fft

__all__ = ["DETAIL_BINS", "FTPPlan", "FTPResult", "ftp_phase", "ftp_plan", "wrapped_difference"]

#: Columns whose correction differs from the plain lobe by less than this (relative)
#: are treated as interior: float32 carries ~6e-8 relative, so 1e-6 changes nothing
#: that float32 could show.
_INTERIOR_TOL = 1e-4

#: The default band's largest half-width, in cycles per frame side (rfft bins). The phase
#: noise variance is sigma^2 sum|H|^2 / n * sum(tri^2) / 2 / |c|^2, i.e. proportional to the
#: band's width along the rows times the triangle's across (both in cycles/px). A camera with
#: more pixels over the same field of view samples the same object detail more finely: a band
#: fixed in cycles per frame keeps that detail and divides the noise variance by the square
#: of the pixel ratio (RMS halved at 1280 x 1024 against 640 x 480), where a band fixed
#: relative to the carrier (0.5 f0) only spends the extra pixels on noise. 20 is what the
#: 16 px protocol gets at 640 px (0.5 k0 = 0.5 * 640 / 16), so every side up to 640 px (and
#: any coarser carrier) keeps 0.5 k0 as before; it resolves features of about 1/40 of the
#: side (2 periods at 640 px). Pass ``cutoff`` for a wider band on a long side.
DETAIL_BINS = 20.0


def _workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


class FTPResult(NamedTuple):
    """Wrapped phase ``Omega`` in (-pi, pi] and modulation ``b`` (float32 maps)."""

    wrapped_phase: np.ndarray
    modulation: np.ndarray


def _taper(n: int, length: int) -> np.ndarray:
    """Raised-cosine taper over ``length`` px at both ends, never exactly zero."""
    w = np.ones(n)
    if length > 0:
        ramp = 0.5 * (1.0 - np.cos(np.pi * (np.arange(length) + 0.5) / length))
        w[:length] = ramp
        w[n - length:] = np.minimum(w[n - length:], ramp[::-1])
    return w


class FTPPlan:
    """Single-frame FFT phase for one frame shape and carrier, everything precomputed.

    Parameters
    ----------
    shape : (int, int)
        ``(H, W)`` of the frames, each side >= 16.
    carrier : (float, float)
        ``(f_u, f_v)`` in cycles per camera pixel, as
        :func:`fringescan.processing.phase.detect_carrier` returns it. The
        larger component picks the transform axis (rows for ``f_u``); its sign
        picks the lobe (the phase grows along it). Its magnitude must give at
        least 4 fringes across that side and at most 0.4 cycles/px.
    order : int, optional
        Butterworth order n (Eq. 3.9, 3.10), default 4.
    cutoff : float, optional
        D0 in frequency bins of the low-pass around the carrier and of the DC
        high-pass; default half the carrier's distance from DC (as
        :func:`~fringescan.processing.phase.phase_fft`), at most
        :data:`DETAIL_BINS` (20) cycles per frame side: on a side longer than
        640 px at 16 px fringes the default band is fixed in cycles per frame
        (the same object detail), not relative to the carrier, which halves the
        phase noise RMS at 1280 px.
    taper_periods : float, optional
        Length of the raised-cosine end taper, in fringe periods (0.5: the end
        correction then amplifies the noise by at most ~2 on the first columns).
    smooth_across : bool, optional
        Low-pass the lobe across the rows too (two box filters of ``across_px``,
        an odd length near ``0.1375 n / D0`` px, i.e. 0.55 periods at the widest
        band, after demodulating any carrier along that axis). A row transform
        alone passes noise at every vertical frequency; the thesis's 2-D window
        (Eq. 3.9) limits both axes, and so does OpenCV's FTP. Without it the
        phase noise is ~3x higher.
    dtype : {numpy.float32, numpy.float64}, optional
        Working precision; float32 (default) keeps the phase within ~1e-6 rad
        of float64, far below any camera's noise.
    workers : int, optional
        Threads of ``scipy.fft``; default the CPU count (at most 8).

    Raises
    ------
    ValueError
        On a bad shape, carrier, order, cutoff or dtype, naming it.

    Notes
    -----
    Per row, ``s = IFFT(H . RFFT((I - mean) w))`` over the positive frequencies
    only is the analytic lobe ``c = b/2 exp(i Omega)`` (Eq. 3.5-3.8), with ``H``
    the band-pass normalised to 1 at the carrier and ``w`` a raised-cosine taper
    over half a period at each end (the FFT treats the row as periodic; without
    the taper its ends are a jump that rings). The taper and the filter bias the
    phase and the modulation near the ends; as in ``phase_fft``, the responses
    ``r+``, ``r-`` of the filter to the tapered plain carrier and its conjugate
    are precomputed and ``z = (s conj(r+) - conj(s) r-) / (|r+|^2 - |r-|^2)`` is
    solved there, which recovers a plain pattern exactly up to the ends. Those
    responses depend only on the column, so they are computed once here, and
    the correction is applied only to the columns where it differs from the
    identity (the interior is left as the filter gave it).

    Examples
    --------
    >>> u = np.arange(256)
    >>> img = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16.0 + 0.7), (32, 1))
    >>> plan = FTPPlan(img.shape, (1 / 16, 0.0))
    >>> res = plan.phase(img)
    >>> expected = np.angle(np.exp(1j * (2 * np.pi * u / 16.0 + 0.7)))
    >>> err = np.angle(np.exp(1j * (res.wrapped_phase - expected)))
    >>> float(np.abs(err).max()) < 1e-4, float(np.abs(res.modulation - 0.4).max()) < 1e-4
    (True, True)
    """

    def __init__(self, shape: tuple[int, int], carrier: tuple[float, float], *,
                 order: int = 4, cutoff: float | None = None, taper_periods: float = 0.5,
                 smooth_across: bool = True, dtype: type = np.float32,
                 workers: int | None = None) -> None:
        try:
            height, width = (int(s) for s in shape)
        except (TypeError, ValueError):
            raise ValueError(f"shape must be (H, W), got {shape!r}") from None
        if min(height, width) < 16:
            raise ValueError(f"frames must be at least 16 x 16 px for the FFT phase, got "
                             f"{height} x {width}")
        try:
            f_u, f_v = (float(c) for c in carrier)
        except (TypeError, ValueError):
            raise ValueError(f"carrier must be (f_u, f_v) cycles/px, got {carrier!r}") from None
        if not (math.isfinite(f_u) and math.isfinite(f_v)):
            raise ValueError(f"carrier must be finite, got {carrier!r}")
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
            raise ValueError(f"order must be an integer >= 1, got {order!r}")
        if np.dtype(dtype) not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
        self.shape = (height, width)
        self.carrier = (f_u, f_v)
        self.axis = 1 if abs(f_u) >= abs(f_v) else 0  # transform along rows for f_u
        f = f_u if self.axis == 1 else f_v
        n = width if self.axis == 1 else height
        if abs(f) > 0.4:
            raise ValueError(f"carrier ({f_u:.4g}, {f_v:.4g}) cycles/px is above 0.4 (periods "
                             "under 2.5 px): the lobe reaches the Nyquist limit; use a longer "
                             "fringe period")
        k0 = abs(f) * n  # carrier bin
        if k0 < 4.0:
            raise ValueError(f"carrier ({f_u:.4g}, {f_v:.4g}) cycles/px gives {k0:.2f} fringes "
                             f"across {n} px: at least 4 are needed to separate the lobe from "
                             "DC; use a shorter fringe period")
        # The widest band the carrier allows is 0.5 k0 (beyond it the lobe meets DC); on a
        # long side it is capped at DETAIL_BINS cycles per frame side (see the constant).
        d0 = min(0.5 * k0, DETAIL_BINS) if cutoff is None else float(cutoff)
        if not math.isfinite(d0) or d0 <= 0:
            raise ValueError(f"cutoff must be finite and > 0 bins, got {cutoff!r}")
        self.order, self.cutoff = int(order), d0
        self.conjugate = f < 0
        self.dtype = np.dtype(dtype)
        self.complex_dtype = np.result_type(self.dtype, np.complex64)
        self.workers = _workers() if workers is None else max(1, int(workers))
        self.length = n

        # Band-pass on the rfft bins 0 .. n // 2 (Eq. 3.9 times Eq. 3.10, unit gain at k0).
        k = np.arange(n // 2 + 1, dtype=np.float64)
        with np.errstate(divide="ignore", over="ignore"):
            low = 1.0 / (1.0 + ((k - k0) / d0) ** (2 * self.order))
            high = np.where(k > 0, 1.0 / (1.0 + (d0 / np.maximum(k, 1e-300)) ** (2 * self.order)),
                            0.0)
        band = low * high
        band /= 1.0 / (1.0 + (d0 / k0) ** (2 * self.order))
        self._band = band.astype(self.complex_dtype)

        period = n / k0
        taper_px = min(int(math.ceil(float(taper_periods) * period)), n // 4)
        taper = _taper(n, taper_px)
        self.taper_px = taper_px
        # The background of each row is its least-squares constant in a fit of
        # a0 + C cos(psi) + S sin(psi) (one dot product per row with the first row of the
        # fit's pseudo-inverse): a plain mean over a partial period keeps b P / (2 pi n) of
        # the fringe (0.7 % of b at 13.7 px over 320 px), which the short end taper spreads
        # into the band (2e-2 rad at the ends); the fit is exact for a plain pattern.
        psi_fit = 2.0 * np.pi * k0 * np.arange(n) / n
        design = np.stack([np.ones(n), np.cos(psi_fit), np.sin(psi_fit)], axis=1)
        self._background_weights = np.linalg.pinv(design)[0].astype(self.dtype)
        # The responses to the tapered carrier exp(i psi) and its conjugate (float64, once).
        psi = 2.0 * np.pi * k0 * np.arange(n) / n
        full = np.zeros(n, dtype=np.complex128)
        full[: n // 2 + 1] = band

        def bandpass(x: np.ndarray) -> np.ndarray:
            return np.fft.ifft(full * np.fft.fft(x))

        carrier_wave = np.exp(1j * psi)
        r_plus = bandpass(taper * carrier_wave)
        r_minus = bandpass(taper * np.conj(carrier_wave))
        det = np.abs(r_plus) ** 2 - np.abs(r_minus) ** 2
        if np.any(det <= 1e-6):
            raise ValueError("the band-pass cannot separate the lobe at the frame ends; use a "
                             "smaller cutoff or a shorter fringe period")
        # c = z exp(i psi) = s A - conj(s) B: fold the carrier into the coefficients.
        a = np.conj(r_plus) * carrier_wave / det
        b = r_minus * carrier_wave / det
        #: How much each column's correction amplifies the noise (1 in the interior): the
        #: taper weighs the first and last samples almost to zero, so solving for them
        #: there multiplies the noise by up to ~1e4.
        self.noise_gain = np.abs(a) + np.abs(b)
        edge = (np.abs(a - 1.0) > _INTERIOR_TOL) | (np.abs(b) > _INTERIOR_TOL)
        idx = np.flatnonzero(edge)
        # Edge columns are contiguous at both ends: the first and the last run.
        left = int(idx[idx < n // 2].max() + 1) if np.any(idx < n // 2) else 0
        right = int(idx[idx >= n // 2].min()) if np.any(idx >= n // 2) else n
        self.edge_columns = (left, n - right)
        shape_ab = (1, n) if self.axis == 1 else (n, 1)
        self._a_left = a[:left].astype(self.complex_dtype).reshape(
            (1, left) if self.axis == 1 else (left, 1))
        self._b_left = b[:left].astype(self.complex_dtype).reshape(self._a_left.shape)
        self._a_right = a[right:].astype(self.complex_dtype).reshape(
            (1, n - right) if self.axis == 1 else (n - right, 1))
        self._b_right = b[right:].astype(self.complex_dtype).reshape(self._a_right.shape)
        self._right = right
        self._taper = taper.astype(self.dtype).reshape(shape_ab)
        # Across the rows: a triangle (two boxes) of odd length near 0.55 periods. Chosen on
        # Gaussian domes of 25-80 px (benchmarks/bench_stream.py): 0.7 periods and more
        # smooth the smaller domes visibly, shorter leaves most of the row band's noise. An
        # odd length keeps the filter centred (an even box shifts by half a pixel).
        # The length follows the band (0.55 periods at d0 = 0.5 k0, i.e. 0.1375 n / d0), so
        # the smoothing stays isotropic in cycles/px when the band is capped or set; at most
        # the frame across (a very narrow explicit cutoff would otherwise reflect beyond it).
        m_across = height if self.axis == 1 else width
        self.across_px = (min(2 * int(round(0.1375 * n / d0)) + 1, 2 * ((m_across - 1) // 2) + 1)
                          if smooth_across else 1)
        f_across = f_v if self.axis == 1 else f_u
        m = height if self.axis == 1 else width
        k = self.across_px
        # The triangle's gain at the carrier's component across the rows: all the filters
        # are linear, separable and act per row or per column, so they commute, and when
        # that gain is ~1 the real frame is smoothed before the FFT (one float32 channel:
        # 4x cheaper than the complex lobe after it). A tilted pattern (gain < 0.99)
        # smooths the lobe after demodulating the tilt instead.
        with np.errstate(invalid="ignore", divide="ignore"):
            gain = (math.sin(math.pi * f_across * k) / (k * math.sin(math.pi * f_across))) ** 2 \
                if f_across != 0.0 else 1.0
        self._smooth_real = k > 1 and gain >= 0.99
        self._across_gain = gain
        if k > 1 and f_across != 0.0:
            w_across = np.exp(-2j * np.pi * f_across * np.arange(m))
            self._demod = w_across.astype(self.complex_dtype).reshape(
                (m, 1) if self.axis == 1 else (1, m))
        else:
            self._demod = None
        self._band_shaped = self._band.reshape((1, -1) if self.axis == 1 else (-1, 1))
        # The band's support (gain above 1e-7; beyond it float32 cannot tell): only those
        # bins are multiplied and written into a zeroed, padded spectrum kept per thread,
        # so the inverse transform needs no padding copy.
        support = np.flatnonzero(np.abs(band) > 1e-7 * np.abs(band).max())
        self._support = slice(int(support.min()), int(support.max()) + 1)
        self._buffers = threading.local()
        # Smoothing the real frame attenuates a tilted carrier by its gain: the band
        # used after it gives it back (the strips of the complex path use the plain band).
        self._band_real = (self._band_shaped / self._across_gain if self._smooth_real
                           else self._band_shaped).astype(self.complex_dtype)

    def _check(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        if img.shape != self.shape:
            raise ValueError(f"frame shape {img.shape} does not match the plan's {self.shape}")
        if img.dtype.kind not in "uif":
            raise ValueError(f"frame must be numeric, got dtype {img.dtype}")
        return img

    def _arrays(self, xp: Any) -> dict:
        """The precomputed arrays on ``xp``'s device (numpy: as they are; CuPy: copied once)."""
        names = ("_background_weights", "_taper", "_band_shaped", "_a_left", "_b_left",
                 "_a_right", "_b_right", "_band_real") + (
                     ("_demod",) if self._demod is not None else ())
        if xp is np:
            return {n: getattr(self, n) for n in names}
        key = id(xp)
        cache = self.__dict__.setdefault("_device_cache", {})
        if key not in cache:
            cache[key] = {n: xp.asarray(getattr(self, n)) for n in names}
        return cache[key]

    def analytic(self, image: Any, *, xp: Any = np) -> Any:
        """The analytic lobe ``c = b/2 exp(i Omega)`` of one frame, ``(H, W)`` complex.

        Parameters
        ----------
        image : array
            ``(H, W)`` frame (any integer or float dtype), the plan's shape.
        xp : module, optional
            The array module to compute with: numpy (``scipy.fft`` with the
            plan's workers) or cupy (``cupy.fft``, the result stays on the GPU;
            :mod:`fringescan.processing.gpu`). One code path for both.

        Returns
        -------
        array
            complex64 (complex128 for a float64 plan); non-finite pixels spread
            along their row (replace them first).

        Raises
        ------
        ValueError
            On a shape or dtype that does not match.
        """
        img = self._check(image) if xp is np else xp.asarray(image)
        if xp is not np and tuple(img.shape) != self.shape:
            raise ValueError(f"frame shape {tuple(img.shape)} does not match the plan's "
                             f"{self.shape}")
        arr = self._arrays(xp)
        x = xp.array(img, dtype=self.dtype, order="C", copy=True)
        k = self.across_px
        strips = None
        if self._smooth_real:
            if self._demod is not None:
                # The reflecting border of a tilted pattern is a phase jump that the
                # smoothing of the real frame turns into a bias over its first k rows (0.07
                # rad for 0.03 rad/row): those rows come from the complex path, on strips.
                m2 = min(2 * k, x.shape[1 - self.axis])
                strips = ((x[:m2].copy(), x[-m2:].copy()) if self.axis == 1 else
                          (x[:, :m2].copy(), x[:, -m2:].copy()))
            self._box_across(x, xp)
        c = self._lobe(x, xp, arr, arr["_band_real"])
        if k > 1 and not self._smooth_real:
            self._smooth_across(c, xp, arr.get("_demod"))
        if strips is not None:
            demod = arr["_demod"]
            m2 = strips[0].shape[1 - self.axis]
            top = self._lobe(strips[0], xp, arr, arr["_band_shaped"])
            bottom = self._lobe(strips[1], xp, arr, arr["_band_shaped"])
            if self.axis == 1:
                self._smooth_across(top, xp, demod[:m2])
                self._smooth_across(bottom, xp, demod[-m2:])
                c[:k] = top[:k]
                c[-k:] = bottom[-k:]
            else:
                self._smooth_across(top, xp, demod[:, :m2])
                self._smooth_across(bottom, xp, demod[:, -m2:])
                c[:, :k] = top[:, :k]
                c[:, -k:] = bottom[:, -k:]
        if self.conjugate:
            xp.conjugate(c, out=c)
        return c

    def _lobe(self, x: Any, xp: Any, arr: dict, band: Any) -> Any:
        """Background, taper, band-pass and end correction of frame rows ``x`` (in place)."""
        # einsum, not @: BLAS's threads cost 10x more than the work on a loaded machine.
        if self.axis == 1:
            x -= xp.einsum("ij,j->i", x, arr["_background_weights"])[:, None]
        else:
            x -= xp.einsum("ij,i->j", x, arr["_background_weights"])[None, :]
        t, taper = self.taper_px, arr["_taper"]
        if self.axis == 1:
            x[:, :t] *= taper[:, :t]
            x[:, -t:] *= taper[:, -t:]
        else:
            x[:t] *= taper[:t]
            x[-t:] *= taper[-t:]
        if xp is np:
            s = scipy.fft.rfft(x, axis=self.axis, workers=self.workers)
            shape = list(x.shape)
            shape[self.axis] = self.length
            key = tuple(shape)
            bufs = self._buffers.__dict__.setdefault("by_shape", {})
            if key not in bufs:
                bufs[key] = np.zeros(key, dtype=self.complex_dtype)
            buf = bufs[key]
            sel = ((slice(None), self._support) if self.axis == 1
                   else (self._support, slice(None)))
            np.multiply(s[sel], band[sel], out=buf[sel])
            c = scipy.fft.ifft(buf, axis=self.axis, workers=self.workers)
        else:
            s = xp.fft.rfft(x, axis=self.axis)
            s *= band
            c = xp.fft.ifft(s, n=self.length, axis=self.axis).astype(self.complex_dtype,
                                                                     copy=False)
        left, right = self.edge_columns[0], self._right
        al, bl, ar, br = arr["_a_left"], arr["_b_left"], arr["_a_right"], arr["_b_right"]
        if self.axis == 1:
            c[:, :left] = c[:, :left] * al - xp.conj(c[:, :left]) * bl
            c[:, right:] = c[:, right:] * ar - xp.conj(c[:, right:]) * br
        else:
            c[:left] = c[:left] * al - xp.conj(c[:left]) * bl
            c[right:] = c[right:] * ar - xp.conj(c[right:]) * br
        return c

    def _box_across(self, x: Any, xp: Any) -> None:
        """Two box filters of ``across_px`` across the transform axis on the real frame."""
        k = self.across_px
        across = 0 if self.axis == 1 else 1
        if xp is np:
            import cv2

            ksize = (1, k) if across == 0 else (k, 1)
            for _ in range(2):
                cv2.boxFilter(x, -1, ksize, dst=x, normalize=True, borderType=cv2.BORDER_REFLECT)
        else:
            from cupyx.scipy.ndimage import uniform_filter1d

            for _ in range(2):
                x[...] = uniform_filter1d(x, k, axis=across, mode="reflect")

    def _smooth_across(self, c: Any, xp: Any, demod: Any) -> None:
        """Two box filters of ``across_px`` across the transform axis, in place."""
        if demod is not None:
            c *= demod  # the carrier along this axis to DC, so the low-pass keeps the lobe
        k = self.across_px
        across = 0 if self.axis == 1 else 1
        if xp is np:
            import cv2

            # complex64 viewed as two float32 channels: one OpenCV call per pass.
            f = c.view(self.dtype).reshape(c.shape + (2,))
            ksize = (1, k) if across == 0 else (k, 1)
            for _ in range(2):
                cv2.boxFilter(f, -1, ksize, dst=f, normalize=True,
                              borderType=cv2.BORDER_REFLECT)
        else:
            from cupyx.scipy.ndimage import uniform_filter1d

            for _ in range(2):
                re = uniform_filter1d(c.real, k, axis=across, mode="reflect")
                im = uniform_filter1d(c.imag, k, axis=across, mode="reflect")
                c[...] = re + 1j * im
        if demod is not None:
            c *= xp.conj(demod)

    def phase(self, image: np.ndarray) -> FTPResult:
        """Wrapped phase and modulation of one frame (see :meth:`analytic`)."""
        c = self.analytic(image)
        return FTPResult(np.arctan2(c.imag, c.real), 2.0 * np.abs(c))


@lru_cache(maxsize=8)
def _cached_plan(shape: tuple[int, int], carrier: tuple[float, float], order: int,
                 cutoff: float | None, dtype: str) -> FTPPlan:
    return FTPPlan(shape, carrier, order=order, cutoff=cutoff, dtype=np.dtype(dtype).type)


def ftp_plan(shape: tuple[int, int], carrier: tuple[float, float], *, order: int = 4,
             cutoff: float | None = None, dtype: type = np.float32) -> FTPPlan:
    """The :class:`FTPPlan` for these arguments, built once and cached (the last 8).

    Examples
    --------
    >>> ftp_plan((64, 128), (1 / 16, 0.0)) is ftp_plan((64, 128), (1 / 16, 0.0))
    True
    """
    return _cached_plan(tuple(int(s) for s in shape), tuple(float(c) for c in carrier),
                        int(order), None if cutoff is None else float(cutoff),
                        np.dtype(dtype).name)


def ftp_phase(image: np.ndarray, carrier: tuple[float, float] | None = None, *,
              order: int = 4, cutoff: float | None = None, dtype: type = np.float32
              ) -> FTPResult:
    """Wrapped phase of one fringe frame by the planned 1-D FFT method.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W)`` fringe image ``a + b cos(Omega)``, finite.
    carrier : (float, float), optional
        ``(f_u, f_v)`` cycles/px; default
        :func:`fringescan.processing.phase.detect_carrier` (a 2-D FFT of its
        own: pass the carrier for speed).
    order, cutoff, dtype
        As :class:`FTPPlan`.

    Returns
    -------
    FTPResult
        ``wrapped_phase`` (``Omega``, carrier included, in (-pi, pi]) and
        ``modulation`` ``b``, in ``dtype``.

    Raises
    ------
    ValueError
        As :class:`FTPPlan`, or for a non-finite image.

    Examples
    --------
    >>> v = np.arange(128)[:, None]
    >>> img = np.tile(100 + 50 * np.cos(2 * np.pi * v / 10.0), (1, 48))
    >>> res = ftp_phase(img, (0.0, 0.1))
    >>> bool(np.allclose(res.modulation, 50, rtol=1e-2))
    True
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        raise ValueError("image holds NaN or infinite values; replace them before the FFT "
                         "phase (they would spread along their rows)")
    if carrier is None:
        from fringescan.processing.phase import detect_carrier

        carrier = detect_carrier(img.astype(np.float64))
    return ftp_plan(img.shape, carrier, order=order, cutoff=cutoff, dtype=dtype).phase(img)


def wrapped_difference(c: np.ndarray, c_ref: np.ndarray) -> np.ndarray:
    """``wrap(Omega - Omega_ref)`` from two analytic lobes, with one arctangent.

    ``arg(c conj(c_ref))``: subtracting the reference phase before taking the
    angle halves the arctangents and needs no re-wrapping.

    Examples
    --------
    >>> c = np.exp(1j * np.array([3.0, -3.0]))
    >>> r = np.exp(1j * np.array([-3.0, 3.0]))
    >>> np.round(wrapped_difference(c, r), 6).tolist()
    [-0.283185, 0.283185]
    """
    d = c * np.conj(c_ref)
    return np.arctan2(d.imag, d.real)
