"""Live height maps: single frames to reference-plane heights, at the source's rate or saying not.

:class:`HeightMapper` turns one fringe frame into a height map above the
reference plane (thesis section 2.2, Eq. 2.5), with everything that does not
depend on the frame computed once: the FFT plan (:mod:`fringescan.processing.ftp`)
and the reference plane's analytic lobe. The phase difference is taken as
``arg(c conj(c_ref))`` (one arctangent, no re-wrapping), so no unwrapping is
needed while every height stays within the unambiguous range
``|Omega| < pi`` (:attr:`HeightMapper.unambiguous_mm`); pixels near that
limit are counted as ambiguous in each map's quality.

:func:`run_stream` drives a frame source through a mapper: the source is paced
at its frame rate on its own thread (as a camera delivers), frames wait in a
bounded queue, workers turn them into height maps, and a frame that finds the
queue full is dropped and counted, as a live camera's would be. The report
says the achieved rate, the drops and, when frames were dropped, that the
pipeline cannot keep up, with what to change.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from fringescan.processing.ftp import FTPPlan

__all__ = ["HeightMap", "HeightMapper", "StreamReport", "run_stream"]

#: Share of |Omega| above which a pixel may have wrapped (0.9 pi: the noise of a
#: useful map is a few hundredths of a radian, so a true phase this close to pi
#: is as likely to be one from the other side).
AMBIGUOUS_FRACTION = 0.9


class HeightMap(NamedTuple):
    """One frame's height map and its quality.

    Attributes
    ----------
    height : (H, W) float32
        Height above the reference plane (mm, towards the camera), NaN where invalid.
    quality : dict
        ``valid_share`` (of the frame), ``modulation_median`` (camera codes),
        ``ambiguous_share`` (of the valid pixels, ``|Omega| > 0.9 pi``).
    """

    height: np.ndarray
    quality: dict


class HeightMapper:
    """Reference-plane height maps of single fringe frames, planned once.

    Parameters
    ----------
    reference_frame : (H, W) array
        The reference plane under the same pattern (ideally averaged over frames).
    reference_plane : dict
        Eq. 2.5's ``L_mm``, ``D_mm``, ``f0_per_mm`` and ``phase_sign`` (``"+1"`` or
        ``"-1"``), the manifest's ``reference_plane`` entry
        (``fringescan calibrate reference-plane``, or
        ``VirtualRig.reference_plane_parameters``).
    carrier : (float, float), optional
        ``(f_u, f_v)`` cycles/px; default detected on the reference frame.
    min_modulation : float, optional
        Pixels whose modulation is below this (camera codes) are invalid;
        default a quarter of the reference's median modulation.
    border_px : int, optional
        Columns (rows, for a carrier along y) dropped at both ends of the
        transform axis; default those where the plan's end correction more than
        doubles the noise (``FTPPlan.noise_gain > 2``: typically 2 px).
    workers : int, optional
        Threads of each FFT (1 when several frames run in parallel).
    f0_map : (H, W) array, optional
        Fringes per mm on the reference plane at each pixel, instead of the one
        ``f0_per_mm``: with an oblique projector the fringe pitch on the plane
        changes across the field (by -17 % ... +22 % on the virtual rig's 0.5 m
        field), and Eq. 2.5 with one ``f0`` scales every height by that error.
        A calibrated rig knows the map (:meth:`RoadScene.f0_map
        <fringescan.devices.virtual_road.RoadScene.f0_map>` for the virtual one).

    Raises
    ------
    ValueError
        If the reference frame is not a finite 2-D image, a parameter is
        missing or not positive, or the phase sign is not ``"+1"``/``"-1"``.

    Notes
    -----
    ``Omega = sign * arg(c c_ref*)``, ``Z = L Omega / (2 pi f0 D + Omega)`` (Eq. 2.5).
    The unambiguous range is ``|Omega| < pi``: heights from
    ``L pi / (2 pi f0 D + pi)`` down to ``-L pi / (2 pi f0 D - pi)``.

    Examples
    --------
    >>> u = np.arange(256)[None, :]
    >>> ref = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16), (64, 1))
    >>> obj = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16 - 0.5), (64, 1))
    >>> hm = HeightMapper(ref, {"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1,
    ...                         "phase_sign": "-1"})
    >>> z = hm(obj).height
    >>> bool(np.allclose(z, 1000 * 0.5 / (2 * np.pi * 0.1 * 500 + 0.5), atol=1e-3))
    True
    """

    def __init__(self, reference_frame: np.ndarray, reference_plane: dict, *,
                 carrier: tuple[float, float] | None = None,
                 min_modulation: float | None = None, border_px: int | None = None,
                 workers: int | None = None, f0_map: np.ndarray | None = None) -> None:
        ref = np.asarray(reference_frame)
        if ref.ndim != 2 or ref.dtype.kind not in "uif":
            raise ValueError(f"the reference frame must be a 2-D image, got shape {ref.shape} "
                             f"dtype {ref.dtype}")
        ref = ref.astype(np.float64)
        if not np.all(np.isfinite(ref)):
            raise ValueError("the reference frame holds NaN or infinite values")
        if not isinstance(reference_plane, dict):
            raise ValueError("reference_plane must be a dict with L_mm, D_mm, f0_per_mm, "
                             "phase_sign")
        missing = [k for k in ("L_mm", "D_mm", "f0_per_mm") if k not in reference_plane]
        if missing:
            raise ValueError(f"the reference-plane parameters lack {', '.join(missing)}: "
                             "calibrate them with 'fringescan calibrate reference-plane'")
        vals = {}
        for k in ("L_mm", "D_mm", "f0_per_mm"):
            v = float(reference_plane[k])
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"reference-plane parameter {k} must be finite and > 0, got "
                                 f"{reference_plane[k]!r}")
            vals[k] = v
        sign = str(reference_plane.get("phase_sign", "+1"))
        if sign not in ("+1", "-1"):
            raise ValueError(f"reference-plane phase_sign must be '+1' or '-1', got {sign!r}")
        self.L, self.D, self.f0 = vals["L_mm"], vals["D_mm"], vals["f0_per_mm"]
        self.sign = 1.0 if sign == "+1" else -1.0
        if carrier is None:
            from fringescan.processing.phase import detect_carrier

            carrier = detect_carrier(ref)
        self.shape = ref.shape
        self.plan = FTPPlan(ref.shape, carrier, workers=workers)
        c_ref = self.plan.analytic(ref)
        ref_mod = 2.0 * np.abs(c_ref)
        median = float(np.median(ref_mod))
        if not median > 0:
            raise ValueError("the reference frame shows no fringes (zero modulation): check "
                             "that the pattern was on when it was captured")
        self.reference_modulation = median
        self.min_modulation = 0.25 * median if min_modulation is None else float(min_modulation)
        # Fold the phase sign into the reference: arg(c conj(c_ref)) for +1, arg(conj(c) c_ref)
        # = -arg(c conj(c_ref)) for -1; conj of the product is one flipped sign, done in place.
        self._c_ref_conj = np.conj(c_ref).astype(c_ref.dtype)
        self._k = np.float32(2.0 * np.pi * self.f0 * self.D)
        self._k_map: np.ndarray | None = None
        if f0_map is not None:
            fm = np.asarray(f0_map, dtype=np.float64)
            if fm.shape != ref.shape or not np.all(np.isfinite(fm) & (fm > 0)):
                raise ValueError(f"f0_map must be a finite positive {ref.shape} map (fringes "
                                 f"per mm), got shape {fm.shape}")
            self._k_map = (2.0 * np.pi * self.D * fm).astype(np.float32)
            self._k = np.float32(np.min(self._k_map))  # the tightest unambiguous range
        # |c|^2 >= (min_mod / 2)^2 tests the modulation without a square root.
        self._min_c2 = np.float32((self.min_modulation / 2.0) ** 2)
        if border_px is None:
            noisy = np.flatnonzero(self.plan.noise_gain[: self.plan.length // 2] > 2.0)
            border_px = int(noisy.max() + 1) if noisy.size else 0
        self.border_px = int(border_px)
        if self.border_px < 0 or 2 * self.border_px >= self.plan.length:
            raise ValueError(f"border_px must be in 0 .. {self.plan.length // 2 - 1}, got "
                             f"{border_px!r}")

    @property
    def unambiguous_mm(self) -> tuple[float, float]:
        """``(lowest, highest)`` height (mm) measurable without a 2 pi ambiguity."""
        return (-self.L * math.pi / (float(self._k) - math.pi),
                self.L * math.pi / (float(self._k) + math.pi))

    def __call__(self, frame: np.ndarray) -> HeightMap:
        """Height map of one frame (see the class)."""
        img = np.asarray(frame)
        if img.shape != self.shape:
            raise ValueError(f"frame shape {img.shape} does not match the reference's "
                             f"{self.shape}")
        c = self.plan.analytic(img)
        d = c * self._c_ref_conj
        omega = np.arctan2(d.imag, d.real)
        if self.sign < 0:
            np.negative(omega, out=omega)
        c2 = c.real * c.real
        c2 += c.imag * c.imag
        valid = c2 >= self._min_c2
        if self.border_px:
            b = self.border_px
            if self.plan.axis == 1:
                valid[:, :b] = False
                valid[:, -b:] = False
            else:
                valid[:b] = False
                valid[-b:] = False
        n_valid = int(np.count_nonzero(valid))
        ambiguous = np.abs(omega) > np.float32(AMBIGUOUS_FRACTION * np.pi)
        n_amb = int(np.count_nonzero(ambiguous & valid))
        # Eq. 2.5, in place: Z = L omega / (k + omega).
        den = omega + (self._k if self._k_map is None else self._k_map)
        height = np.multiply(omega, np.float32(self.L), out=omega)
        np.divide(height, den, out=height)
        height[~valid] = np.nan
        mod_median = float(2.0 * np.sqrt(np.median(c2[::4, ::4]))) if n_valid else 0.0
        return HeightMap(height, {
            "valid_share": n_valid / valid.size,
            "modulation_median": mod_median,
            "ambiguous_share": n_amb / n_valid if n_valid else 0.0,
        })


@dataclass
class StreamReport:
    """What a stream achieved.

    Attributes
    ----------
    frames : int
        Frames the source delivered.
    processed : int
        Height maps made.
    dropped : int
        Frames that found the queue full and were discarded.
    elapsed_s : float
        From the first frame to the last height map.
    source_rate_hz : float or None
        The rate the source was paced at (None: as fast as it could).
    achieved_rate_hz : float
        ``processed / elapsed_s``.
    processing_ms : float
        Median time of one height map on one worker.
    kept_up : bool
        No frame dropped.
    message : str
        One line for the user; when frames were dropped it says so and what to change.
    errors : list of str
        Frames that could not be processed (wrong shape, ...), by index.
    """

    frames: int
    processed: int
    dropped: int
    elapsed_s: float
    source_rate_hz: float | None
    achieved_rate_hz: float
    processing_ms: float
    kept_up: bool
    message: str
    errors: list = field(default_factory=list)


_STOP = object()


def run_stream(source: Iterable[Any], mapper: Callable[[np.ndarray], HeightMap], *,
               fps: float | None = None, queue_size: int = 4, workers: int = 2,
               on_result: Callable[[int, Any, HeightMap], None] | None = None,
               stop: threading.Event | None = None,
               counters: dict | None = None) -> StreamReport:
    """Run frames from ``source`` through ``mapper`` live, dropping what cannot be kept up with.

    Parameters
    ----------
    source : iterable
        Frames: ``(H, W)`` arrays, or objects with an ``image`` attribute (the
        item is passed to ``on_result`` as it came, so its truth travels along).
    mapper : callable
        Frame -> :class:`HeightMap` (a :class:`HeightMapper`).
    fps : float, optional
        Pace the source at this rate, as a camera would deliver (None: push
        frames as fast as the source yields them, which never drops: the
        producer then waits for room in the queue).
    queue_size : int
        Frames that may wait; a paced frame that finds it full is dropped.
    workers : int
        Threads making height maps (the FFTs and numpy release the GIL).
    on_result : callable, optional
        ``on_result(index, item, heightmap)``, called from the worker threads
        in completion order (serialise yourself if needed).
    stop : threading.Event, optional
        Set it to end the stream early.
    counters : dict, optional
        Updated in place while the stream runs (``frames``, ``dropped``,
        ``processed``), for a display of the drops as they happen.

    Returns
    -------
    StreamReport

    Raises
    ------
    ValueError
        On a non-positive ``fps``, ``queue_size`` or ``workers``.

    Examples
    --------
    >>> frames = [np.zeros((4, 4))] * 3
    >>> rep = run_stream(frames, lambda f: HeightMap(f, {}), workers=1)
    >>> rep.processed, rep.dropped, rep.kept_up
    (3, 0, True)
    """
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be finite and > 0, got {fps!r}")
    if int(queue_size) < 1 or int(workers) < 1:
        raise ValueError(f"queue_size and workers must be >= 1, got {queue_size}, {workers}")
    q: queue.Queue = queue.Queue(maxsize=int(queue_size))
    stop = stop or threading.Event()
    lock = threading.Lock()
    state = counters if counters is not None else {}
    state.update({"frames": 0, "dropped": 0, "processed": 0, "last": 0.0, "source_error": None})
    times: list[float] = []
    errors: list[str] = []

    def produce() -> None:
        t0 = time.perf_counter()
        try:
            for i, item in enumerate(source):
                if stop.is_set():
                    break
                if fps is not None:
                    due = t0 + i / fps
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                state["frames"] += 1
                state["source_last"] = time.perf_counter() - t0
                if fps is None:
                    q.put((i, item))
                else:
                    try:
                        q.put_nowait((i, item))
                    except queue.Full:
                        state["dropped"] += 1
        except Exception as exc:  # a camera timeout or a unreadable file ends the stream
            state["source_error"] = f"the source failed after {state['frames']} frames: {exc}"
        finally:
            for _ in range(int(workers)):
                q.put(_STOP)

    def consume() -> None:
        while True:
            job = q.get()
            if job is _STOP:
                return
            i, item = job
            image = getattr(item, "image", item)
            t = time.perf_counter()
            try:
                result = mapper(image)
            except ValueError as exc:
                with lock:
                    errors.append(f"frame {i}: {exc}")
                continue
            dt = time.perf_counter() - t
            with lock:
                state["processed"] += 1
                state["last"] = time.perf_counter()
                times.append(dt)
            if on_result is not None:
                on_result(i, item, result)

    start = time.perf_counter()
    threads = [threading.Thread(target=consume, daemon=True) for _ in range(int(workers))]
    for th in threads:
        th.start()
    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    producer.join()
    for th in threads:
        th.join()
    end = state["last"] or time.perf_counter()
    elapsed = max(end - start, 1e-9)
    processed, dropped, frames = state["processed"], state["dropped"], state["frames"]
    rate = processed / elapsed
    ms = 1e3 * float(np.median(times)) if times else float("nan")
    kept_up = dropped == 0 and not errors and state["source_error"] is None
    src = f"a {fps:g} fps source" if fps else "the source"
    if dropped:
        message = (f"cannot keep up: {dropped} of {frames} frames dropped from {src} "
                   f"({rate:.1f} height maps/s achieved, {ms:.1f} ms per map on one of "
                   f"{workers} workers); lower the frame rate, bin the camera or crop the frame")
    else:
        message = (f"kept up with {src}: {processed} height maps, {rate:.1f}/s, {ms:.1f} ms "
                   "per map")
    delivered = state["frames"] - 1
    if fps is not None and delivered > 0 and state.get("source_last", 0) > 0:
        src_rate = delivered / state["source_last"]
        if src_rate < 0.9 * fps:
            message += (f"; the source itself delivered only {src_rate:.1f} frames/s of the "
                        f"{fps:g} asked")
    if state["source_error"]:
        message += "; " + state["source_error"]
        errors.append(state["source_error"])
    return StreamReport(frames, processed, dropped, elapsed, fps, rate, ms, kept_up, message,
                        errors)
