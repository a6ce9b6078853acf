"""The capture loop: show, settle, trigger, grab, check, write — one loop for every rig.

The loop knows nothing of any vendor (the Bluesky/ophyd split: drivers talk to
hardware, one plan drives them). Per view it turns the turntable and waits for
it to settle; per pattern it

1. shows the pattern and waits until the projector reports it on screen,
2. waits the projector's ``latency_ms`` plus the rig's ``capture.settle_ms``,
3. drops frames a trigger-less camera buffered (:meth:`Camera.flush`),
4. triggers and grabs (software trigger), or in hardware-trigger mode lets the
   projector's trigger line fire the camera and collects the frame,
5. checks the frame (:func:`check_frame`: size, bit depth, a dropped frame by
   the camera's frame counter, timestamp order, all dark, saturated) and
   takes it again up to ``capture.retries`` times,
6. writes it atomically into the session with what captured it (driver,
   timestamps, exposure, presentation time, retries).

A cancelled or interrupted capture keeps every frame already written; the
session's ``--resume`` and ``--rescan`` continue it with the same loop. The
exposure follows Table 4.1 for the projector bit depth when the rig asks for
it (``capture.exposure_ms: table``). A session's second turntable pass
(:func:`plan_pass`: the object tilted or turned over, views with ``"pass": N``)
is captured by the same loop: a virtual scene is mounted with the pass's tilt,
a person is asked to remount the object before the pass's first view.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fringescan.devices.base import DeviceError, DeviceTimeout, Frame

__all__ = ["CaptureError", "CaptureReport", "FrameCheckError", "capture_session", "check_frame",
           "choose_exposure", "plan_pass"]


class CaptureError(DeviceError):
    """The capture stopped: a frame failed its checks after every retry, or a device failed."""


class FrameCheckError(DeviceError):
    """One frame is unusable (named in the message); the loop retries it."""


@dataclass
class CaptureReport:
    """What a capture did: counts, timing and what went wrong on the way."""

    frames: int = 0
    views: list = field(default_factory=list)
    retries: int = 0
    dropped: int = 0
    saturated_frames: int = 0
    warnings: list = field(default_factory=list)
    seconds: float = 0.0
    exposure_ms: float = 0.0
    overhead_ms: list = field(default_factory=list)

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def median_overhead_ms(self) -> float:
        """Median time per frame beyond the exposure: pattern, show, wait, trigger,
        transfer, check and write (the turntable's moves are not in it)."""
        return float(np.median(self.overhead_ms)) if self.overhead_ms else 0.0

    def summary(self) -> str:
        text = (f"{self.frames} frames in {self.seconds:.1f} s ({self.frames_per_second:.1f} "
                f"frames/s, exposure {self.exposure_ms:g} ms, median overhead "
                f"{self.median_overhead_ms:.1f} ms per frame); {self.dropped} dropped, "
                f"{self.retries} retried")
        if self.saturated_frames:
            text += f"; {self.saturated_frames} frames with saturated pixels"
        return text


def choose_exposure(rig: Any, protocol: Any) -> float:
    """The exposure of a capture (ms): the camera's, Table 4.1's for the bit depth, or fixed.

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> from fringescan.devices.rig import CaptureOptions
    >>> from fringescan.processing.patterns import get_protocol
    >>> rig = SimpleNamespace(capture=CaptureOptions(exposure_ms="table"),
    ...                       camera=SimpleNamespace(exposure_ms=10.0))
    >>> choose_exposure(rig, get_protocol("thesis-sculpture"))  # 9-bit: Table 4.1
    4.22
    """
    mode = rig.capture.exposure_ms
    if mode == "camera":
        return float(rig.camera.exposure_ms)
    if mode == "table":
        return float(protocol.timing().exposure_ms)
    return float(mode)


def check_frame(frame: Frame, *, kind: str, shape: tuple[int, int], bit_depth: int,
                previous: Frame | None = None, dark_fraction: float = 0.02,
                saturated_fraction: float = 0.5, lit: bool | None = None) -> dict:
    """Check one captured frame; returns its statistics, raises :class:`FrameCheckError`.

    Parameters
    ----------
    frame : Frame
        As grabbed (image and metadata).
    kind : {"white", "black", "fringe", "gray"}
        What was projected.
    lit : bool, optional
        Whether the frame must show light: default True for ``white`` only. A
        coarse fringe (one fringe over the projector) at one phase step, or a
        Gray-code bit, can leave a small object dark; the capture loop also
        checks fringe frames whose period is at most an eighth of the
        projector, which light any object over several fringes.
    shape : (H, W)
        The session's camera size.
    bit_depth : int
        Significant bits the session declares (codes above ``2**bit_depth - 1``
        mean a wrong pixel format or codes stored in the top bits).
    previous : Frame, optional
        The frame before (timestamps must increase; the device frame counter,
        where the driver reports one as ``frame_id``, must advance by one).
    dark_fraction, saturated_fraction : float
        See :class:`~fringescan.devices.rig.CaptureOptions`.

    Returns
    -------
    dict
        ``max_code``, ``p999`` (99.9th percentile code), ``saturated`` (fraction).

    Raises
    ------
    FrameCheckError
        With the reason and the fix.

    Examples
    --------
    >>> img = np.full((4, 4), 3000, np.uint16)
    >>> check_frame(Frame(img, {"timestamp": 1.0}), kind="white", shape=(4, 4),
    ...             bit_depth=12)["saturated"]
    0.0
    >>> try:
    ...     check_frame(Frame(img, {}), kind="white", shape=(4, 4), bit_depth=8)
    ... except FrameCheckError as exc:
    ...     print(str(exc)[:48])
    codes up to 3000 exceed the 8-bit range (max 255
    """
    img = frame.image
    lit = (kind == "white") if lit is None else bool(lit)
    if img.shape != tuple(shape):
        raise FrameCheckError(f"frame is {img.shape[1]}x{img.shape[0]}, the session's camera is "
                              f"{shape[1]}x{shape[0]}")
    top = (1 << int(bit_depth)) - 1
    mx = int(img.max())
    if mx > top:
        raise FrameCheckError(f"codes up to {mx} exceed the {bit_depth}-bit range (max {top}): "
                              "the camera's pixel format or the rig's bit_depth is wrong")
    # A coarse percentile on a subsample: cheap, and the checks need no precision.
    sub = img[::4, ::4]
    p999 = float(np.percentile(sub, 99.9))
    saturated = float(np.count_nonzero(sub >= top)) / sub.size
    md, pm = frame.metadata, (previous.metadata if previous is not None else None)
    if int(md.get("dropped_frames") or 0) > 0:  # the driver saw its counter skip
        raise FrameCheckError(f"the camera dropped {int(md['dropped_frames'])} frames before "
                              "this one (bandwidth, or a trigger while busy)")
    if pm is not None:
        if "timestamp" in md and "timestamp" in pm and md["timestamp"] <= pm["timestamp"]:
            raise FrameCheckError("frame timestamp does not increase (a stale buffered frame)")
        # A driver that numbers frames itself reports frame_id (a consecutive counter);
        # one that only sees the device's block ids reports the gap as dropped_frames.
        fid, pid = md.get("frame_id"), pm.get("frame_id")
        # GigE Vision's 16-bit block ids wrap from 65535 to 1 (0 is reserved).
        if fid is not None and pid is not None and int(fid) != int(pid) + 1 and not (
                int(pid) == 65535 and int(fid) == 1):
            raise FrameCheckError(f"camera frame counter jumped from {pid} to {fid}: "
                                  f"{int(fid) - int(pid) - 1} frames dropped")
    if lit and p999 < dark_fraction * top:
        raise FrameCheckError(f"a lit frame is all dark (99.9 % of pixels below "
                              f"{p999:.0f} of {top}): is the projector on, the lens cap off, "
                              "the exposure long enough?")
    if saturated > saturated_fraction:
        raise FrameCheckError(f"{saturated:.0%} of the pixels are saturated: lower the "
                              "exposure or the gain")
    return {"max_code": mx, "p999": p999, "saturated": saturated}


def _sleep_ms(ms: float) -> None:
    if ms > 0:
        time.sleep(ms / 1000.0)


def capture_session(session: Any, rig: Any, *, protocol: Any = None,
                    views: list | None = None, rescan: bool = False,
                    progress: Any = None,
                    on_view: Callable[[Any, str], None] | None = None,
                    on_frame: Callable[[Any, int, np.ndarray], None] | None = None,
                    ask: Callable[[str], bool] | None = None) -> CaptureReport:
    """Capture the missing frames of a session with a rig (opened here if it is not).

    Parameters
    ----------
    session : fringescan.processing.session.Session
    rig : fringescan.devices.rig.Rig
    protocol : Protocol, optional
        Default: the session's.
    views : list, optional
        View indices (and/or ``"reference"``) to capture; default every view
        with frames missing, then the reference plane if the session plans one.
    rescan : bool
        Capture the given views again (their frames and results are discarded first).
    progress : Progress, optional
        ``update(fraction, message)``; ``cancelled()`` is checked before each
        frame (raises :class:`~fringescan.processing.progress.Cancelled`).
    on_view : callable, optional
        ``on_view(view, "captured")`` after each view.
    on_frame : callable, optional
        ``on_frame(view, i, image)`` after each frame is written (live display).
    ask : callable, optional
        ``ask(message) -> bool`` for steps a person must do (place the
        reference plane on a real rig); False stops the capture.

    Returns
    -------
    CaptureReport

    Raises
    ------
    CaptureError
        A frame failed its checks ``retries + 1`` times, or a device failed (named).
    Cancelled
        When the progress object asks to stop; finished frames stay on disk.
    """
    from fringescan.devices.virtual import frame_seed
    from fringescan.processing.progress import check_cancelled, ensure_progress

    progress = ensure_progress(progress)
    protocol = session.protocol if protocol is None else protocol
    specs = protocol.frames()
    n = len(specs)
    cam_cfg = session.manifest["camera"]
    shape = (int(cam_cfg["height"]), int(cam_cfg["width"]))
    bits = int(cam_cfg["bit_depth"])
    if views is None:
        views = [v for v in session.view_indices
                 if rescan or not all(session.frame_done(v, i) for i in range(n))]
        if "reference" in session.manifest and not rescan and \
                not all(session.frame_done("reference", i) for i in range(n)):
            views.append("reference")
    for v in views:
        session._view(v)  # SessionError naming an unknown view
    if rescan:
        for v in views:
            session.discard_view(v)
    todo = sum(1 for v in views for i in range(n) if not session.frame_done(v, i))
    report = CaptureReport()
    opened_here = not all(d.is_open for d in rig.devices())
    if opened_here:
        progress.update(0.0, "opening the rig")
        rig.open()
    t0 = time.time()
    try:
        cam, proj, tt = rig.camera, rig.projector, rig.turntable
        if (proj.resolution[0], proj.resolution[1]) != tuple(
                int(session.manifest["projector"][k]) for k in ("width", "height")):
            raise CaptureError(
                f"the projector is {proj.resolution[0]}x{proj.resolution[1]} but the session "
                f"was planned for {session.manifest['projector']['width']}x"
                f"{session.manifest['projector']['height']}")
        if protocol.bit_depth > proj.bit_depth:
            report.warnings.append(
                f"the protocol's patterns have {protocol.bit_depth}-bit gray levels but the "
                f"projector shows {proj.bit_depth} bits: fringes are quantised to "
                f"{proj.bit_depth} bits")
        exposure = choose_exposure(rig, protocol)
        cam.exposure_ms = exposure
        report.exposure_ms = exposure
        hardware = rig.capture.trigger == "hardware"
        cam.trigger_mode = "hardware" if hardware else cam.trigger_mode
        if hardware and not getattr(proj, "trigger_out", False):
            raise CaptureError("capture.trigger is 'hardware' but the projector's trigger_out "
                               "is off: set projector.trigger_out: true and wire its trigger "
                               "line to the camera")
        seed = int((rig.spec.get("scene") or {}).get("seed", 0))
        size = proj.resolution
        patterns = _Patterns(protocol, size)
        done = 0
        for v in views:
            entry = session._view(v)
            frames = [i for i in range(n) if not session.frame_done(v, i)]
            if not frames:
                continue
            if v != "reference":  # the object as this view's pass has it mounted
                _mount_for_pass(session, rig, entry, fresh=len(frames) == n, ask=ask)
            if v == "reference":
                if tt is not None:  # the reference plane is measured at angle 0
                    tt.rotate_to(0.0)
                _prepare_reference(rig, ask)
            elif tt is not None:
                progress.update(done / max(todo, 1), f"turning to {entry['angle_deg']:g} deg")
                tt.rotate_to(float(entry["angle_deg"]))
                _sleep_ms(getattr(tt, "settle_ms", 0.0))
            elif float(entry["angle_deg"]) != 0.0 and len(session.views) > 1:
                raise CaptureError(f"view {v} is at {entry['angle_deg']:g} deg but the rig has "
                                   "no turntable: add a turntable section (driver: manual to "
                                   "turn by hand)")
            rescans = int(entry.get("rescans", 0))
            previous: Frame | None = None
            try:
                for i in frames:
                    check_cancelled(progress)
                    t_frame = time.perf_counter()
                    spec = specs[i]
                    pattern = patterns.get(i, spec)
                    key = frame_seed(seed, v, i, rescans)
                    frame, stats, tries = _take(rig, pattern, spec, key, v, i, shape, bits,
                                                previous, report)
                    previous = frame
                    md = frame.metadata
                    meta = {"exposure_ms": exposure, "timestamp": md.get("timestamp"),
                            "presented_at": md.get("presented_at"),
                            "device_timestamp": md.get("device_timestamp"),
                            "frame_id": md.get("frame_id", md.get("block_id")),
                            "retries": tries,
                            "saturated": round(stats["saturated"], 6)}
                    session.write_frame(v, i, frame.image, meta)
                    report.overhead_ms.append(max(
                        (time.perf_counter() - t_frame) * 1000.0 - exposure, 0.0))
                    if stats["saturated"] > 0:
                        report.saturated_frames += 1
                    report.frames += 1
                    done += 1
                    if on_frame is not None:
                        on_frame(v, i, frame.image)
                    progress.update(done / max(todo, 1), f"view {v} frame {i + 1}/{n}")
            finally:
                session.save_manifest()  # the frame metadata written so far
            session.mark_view_complete(v)
            report.views.append(v)
            if v == "reference":
                rig.restore_scene()
            if on_view is not None:
                on_view(v, "captured")
    finally:
        report.seconds = time.time() - t0
        rig.restore_scene()
        if opened_here:
            rig.close()
    session.save_manifest()
    progress.update(1.0, f"captured {report.frames} frames")
    return report


class _Patterns:
    """The protocol's patterns, made once per capture where they fit a memory budget.

    Every view shows the same sequence; a 1920 x 1080 pattern takes ~13 ms to make.
    They are kept as integer gray levels (8 or 16 bits) and turned back into the
    exact values :meth:`Protocol.pattern` gives (``level / (2**bits - 1)``, the
    same division as ``quantize``), so a cached capture is bit-identical.
    """

    BUDGET_BYTES = 256 * 2**20

    def __init__(self, protocol: Any, size: tuple[int, int]) -> None:
        self.protocol, self.size = protocol, size
        bits = int(protocol.bit_depth)
        self.levels = float((1 << bits) - 1)
        self.dtype = np.uint8 if bits <= 8 else np.uint16
        per = size[0] * size[1] * np.dtype(self.dtype).itemsize
        self.enabled = per * protocol.n_frames <= self.BUDGET_BYTES
        self._codes: dict[int, np.ndarray] = {}

    def get(self, i: int, spec: Any) -> np.ndarray:
        if not self.enabled:
            return self.protocol.pattern(spec, size=self.size)
        codes = self._codes.get(i)
        if codes is None:
            p = self.protocol.pattern(spec, size=self.size)
            codes = np.rint(p * self.levels).astype(self.dtype)
            if not np.array_equal(codes / self.levels, p):  # not on the gray-level grid
                self.enabled = False
                return p
            self._codes[i] = codes
        return codes / self.levels


def _take(rig, pattern, spec, key, view, i, shape, bits, previous, report):
    """Show one pattern and grab its frame, retrying a dropped or failed one."""
    cam, proj = rig.camera, rig.projector
    opts = rig.capture
    md = {"kind": spec.kind, "axis": spec.axis, "period_px": spec.period_px,
          "step": spec.step, "shift_rad": spec.shift_rad, "bit": spec.bit,
          "view": view, "frame": i, "frame_key": key}
    last_error = ""
    for attempt in range(opts.retries + 1):
        try:
            proj.show(pattern, md)
            _sleep_ms(float(getattr(proj, "latency_ms", 0.0)) + opts.settle_ms)
            cam.flush()
            frame = cam.grab({"presented_at": proj.presented_at})
            extent = proj.resolution[0 if spec.axis == "x" else 1]
            lit = spec.kind == "white" or (spec.kind == "fringe"
                                           and spec.period_px * 8 <= extent)
            stats = check_frame(frame, kind=spec.kind, shape=shape, bit_depth=bits,
                                previous=previous, dark_fraction=opts.dark_fraction,
                                saturated_fraction=opts.saturated_fraction, lit=lit)
        except (FrameCheckError, DeviceTimeout) as exc:
            last_error = str(exc)
            report.retries += 1
            if isinstance(exc, DeviceTimeout) or "dropped" in last_error:
                report.dropped += 1
            # A frame counter that jumped stays jumped: compare the retry with this frame.
            previous = None
            continue
        return frame, stats, attempt
    name = f"view {view} frame {i} ({spec.kind}" + (
        f" P{spec.period_px:g} step {spec.step}" if spec.kind == "fringe" else "") + ")"
    raise CaptureError(f"{name} failed {opts.retries + 1} times: {last_error}")


def plan_pass(session: Any, rig_spec: dict, *, views: int, step_deg: float,
              tilt_deg: float | None = None) -> list[int]:
    """Append a new turntable pass to a session (the object tilted or turned over); its views.

    The command line's ``scan --new-pass`` and the window's "New pass..." both
    plan through here; :func:`capture_session` then captures the new views
    (a virtual scene mounted with the pass's tilt; on a real rig the person is
    asked to turn the object over before the pass's first view).

    Parameters
    ----------
    session : fringescan.processing.session.Session
    rig_spec : dict
        The rig that captures (a ``scene`` section makes it virtual).
    views : int
        Views of the pass, ``step_deg`` apart from 0.
    tilt_deg : float, optional
        Virtual rig only: the object's tilt about its mount axis (default 0).

    Returns
    -------
    list of int
        The indices of the new views.

    Raises
    ------
    ValueError
        Fewer than one view, a tilt on a real rig, or a tilt outside -180 .. 180 (by name).
    SessionError
        See :meth:`~fringescan.processing.session.Session.append_pass`.
    """
    import math

    if int(views) < 1:
        raise ValueError("--views must be at least 1 (the views of the new pass)")
    virtual = rig_spec.get("scene") is not None
    if tilt_deg is not None and not virtual:
        raise ValueError("--tilt-deg mounts the virtual rig's object; on a real rig tilt or "
                         "turn the object over by hand (you are asked to confirm before the "
                         "pass)")
    tilt = 0.0 if tilt_deg is None else float(tilt_deg)
    if not (math.isfinite(tilt) and abs(tilt) <= 180):
        raise ValueError(f"--tilt-deg must be a finite angle within -180 .. 180, got {tilt:g}")
    if virtual:
        info = {"virtual_tilt_deg": tilt,
                "note": f"virtual rig: object tilted by {tilt:g} deg about its mount's axis"}
    else:
        info = {"note": "object tilted or turned over by hand"}
    session.append_pass([k * float(step_deg) for k in range(int(views))], info=info)
    return [int(v["index"]) for v in session.views[-int(views):]]


def _pass_info(session: Any, number: int) -> dict:
    for p in session.manifest.get("passes") or []:
        if int(p.get("pass", -1)) == number:
            return p
    return {}


def _mount_for_pass(session: Any, rig: Any, entry: dict, *, fresh: bool, ask) -> None:
    """Mount the object as the view's pass says: the virtual scene's tilt, or a person.

    A virtual scene takes the pass's ``virtual_tilt_deg`` (and
    ``virtual_tilt_axis``), else its own configured mount. On a real rig the
    person turns the object over once, before the first frame of a pass
    other than 0 (``ask``; False stops the capture).
    """
    number = int(entry.get("pass", 0))
    info = _pass_info(session, number)
    scene = rig.scene
    if scene is not None and hasattr(scene, "set_object_tilt"):
        tilt = info.get("virtual_tilt_deg", scene.config.object_tilt_deg)
        scene.set_object_tilt(float(tilt), info.get("virtual_tilt_axis",
                                                     scene.config.object_tilt_axis))
        return
    if scene is not None or number == 0 or not fresh:
        return
    first = min(v["index"] for v in session.views if int(v.get("pass", 0)) == number)
    if entry["index"] != first:
        return
    note = info.get("note")
    if ask is None or not ask(f"Pass {number}: tilt or turn the object over on the turntable"
                              + (f" ({note})" if note else "") + ", then confirm"):
        raise CaptureError(f"the object was not remounted for pass {number}; the capture "
                           "stopped (continue with --resume)")


def _prepare_reference(rig, ask) -> None:
    """Put the reference plane in front of the rig: the scene's, or ask the person."""
    if rig.scene is not None:
        from fringescan.devices.virtual import VirtualRig

        own = rig.context.scene
        plane = VirtualRig("plane", own.config, rng=getattr(own, "seed", 0))
        plane.seed = getattr(own, "seed", 0)
        rig.set_scene(plane)
        return
    if ask is None or not ask("Place the flat reference plane where the object stands, "
                              "then confirm"):
        raise CaptureError("the reference plane was not placed; the capture stopped")
