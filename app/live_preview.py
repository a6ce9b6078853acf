"""Live camera preview: the rig's image and histogram, updated while the operator sets exposure.

The thesis's capture module showed the live camera image with its histogram
(saturated codes in red) so that the exposure is set before measuring: use the
full range, never saturate. :class:`LivePreview` does the same on the virtual
rig (:class:`~fringescan.devices.virtual.VirtualRig`): a spawned process renders
frames continuously (:func:`_preview_main`; the rig's ray casting holds the GIL,
a thread would freeze the window) with the exposure, the projected pattern
(white, black, or one fringe of period P px and phase step k of N) and the
turntable angle read from shared values at every frame, so they change while
the preview runs.

Transport, and why it never blocks anyone for long:

- settings go parent -> child through :class:`multiprocessing.Value` s (no queue
  to fill, the child reads the newest at each frame);
- frames go child -> parent through a one-way ``Pipe`` whose only write end is
  the child's (the parent closes its copy): one frame in flight, a send waits
  only while the relay thread reads the previous one, a dead child is an EOF
  (never a half-read frame that hangs the reader, as a ``Queue`` whose feeder
  thread dies mid-message can) and a dead parent is a ``BrokenPipeError`` in the
  child;
- the relay (:class:`PreviewWorker`, a ``QThread``) keeps only the newest frame
  and hands it to the GUI by a Qt signal when the GUI has drawn the previous
  one, so stale frames are dropped and the event queue never fills: at most one
  frame in the pipe and one held by the relay (a bounded queue of depth 2);
- stop is a shared ``Event``: the child ends after its current frame; the relay
  drains the pipe until the EOF, and terminates (then kills) the child if it
  has not ended within :attr:`PreviewWorker.stop_timeout_s`. The preview stops
  when its window closes and when the application quits; the child also ends
  by itself when it finds its parent gone.

The virtual camera, like a real one, delivers at most one frame per exposure
time; ``max_fps`` caps the rate further to leave the CPU to the window.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from PySide6.QtCore import QEvent, QObject, QThread, Signal
from PySide6.QtWidgets import (
    QApplication,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from fringescan.app.image_views import ImageCanvas, PlotWidget, frame_histogram, to_display_image
from fringescan.app.widgets import exposure_spin_box

__all__ = ["PATTERNS", "LivePreview", "PreviewSettings", "PreviewWorker", "preview_pattern"]

PATTERNS = ("white", "black", "fringe")
_OBJECT_BYTES = 1024  # room for the object name or mesh path in shared memory


@dataclass(frozen=True)
class PreviewSettings:
    """What the live preview renders.

    Attributes
    ----------
    object : str
        Built-in mesh of the virtual rig (``available_meshes()``) or a mesh file (mm).
    exposure_ms : float
        Camera exposure (> 0); 10 ms fills 82 % of the full well on white
        (:class:`~fringescan.devices.virtual.RigConfig`), the signal scales with it.
    pattern : {"white", "black", "fringe"}
        Projected pattern.
    period_px : float
        Fringe period P in projector pixels (>= 2), for ``"fringe"``.
    step, n_steps : int
        Phase step k of N: shift ``alpha_k = 2 pi k / N`` (``0 <= k < N``).
    angle_deg : float
        Turntable angle, degrees.
    seed : int
        Seed of the camera noise (each frame draws new noise).
    max_fps : float
        Upper bound on the frame rate (> 0), to leave CPU to the window.

    Raises
    ------
    ValueError
        On a non-positive or non-finite exposure or ``max_fps``, an unknown
        pattern, a period below 2 px, a step outside ``[0, n_steps)`` or a
        non-finite angle.

    Examples
    --------
    >>> s = PreviewSettings(exposure_ms=40.0)
    >>> PreviewSettings.from_dict(s.to_dict()) == s
    True
    >>> PreviewSettings(step=4, n_steps=4)
    Traceback (most recent call last):
    ...
    ValueError: the phase step must lie in [0, n_steps) = [0, 4), got 4
    """

    object: str = "bunny"
    exposure_ms: float = 10.0
    pattern: str = "white"
    period_px: float = 32.0
    step: int = 0
    n_steps: int = 4
    angle_deg: float = 0.0
    seed: int = 0
    max_fps: float = 30.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.exposure_ms) and self.exposure_ms > 0):
            raise ValueError(f"exposure_ms must be finite and > 0, got {self.exposure_ms!r}")
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if not (math.isfinite(self.period_px) and self.period_px >= 2):
            raise ValueError(f"period_px must be >= 2, got {self.period_px!r}")
        if int(self.n_steps) < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps!r}")
        if not 0 <= int(self.step) < int(self.n_steps):
            raise ValueError(f"the phase step must lie in [0, n_steps) = [0, {self.n_steps}), "
                             f"got {self.step}")
        if not math.isfinite(self.angle_deg):
            raise ValueError(f"angle_deg must be finite, got {self.angle_deg!r}")
        if not (math.isfinite(self.max_fps) and self.max_fps > 0):
            raise ValueError(f"max_fps must be finite and > 0, got {self.max_fps!r}")
        if len(self.object.encode()) >= _OBJECT_BYTES:
            raise ValueError(f"the object name is longer than {_OBJECT_BYTES - 1} bytes")

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> PreviewSettings:
        """Inverse of :meth:`to_dict` (unknown keys are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in dict(d).items() if k in names})


def preview_pattern(pattern: str, size: tuple[int, int], *, period_px: float = 32.0,
                    step: int = 0, n_steps: int = 4) -> np.ndarray:
    """The projector image of a preview pattern.

    Parameters
    ----------
    pattern : {"white", "black", "fringe"}
    size : (int, int)
        Projector ``(width, height)`` px.
    period_px : float
        Fringe period P, projector px (``"fringe"``).
    step, n_steps : int
        Phase step k of N: ``alpha_k = 2 pi k / N``.

    Returns
    -------
    (height, width) float64 in [0, 1]
        White 1, black 0, fringe ``0.5 + 0.5 cos(2 pi u / P + alpha_k)`` (vertical
        fringes, :func:`~fringescan.processing.patterns.fringe_patterns`).

    Raises
    ------
    ValueError
        On an unknown pattern, or as ``fringe_patterns``.

    Examples
    --------
    >>> p = preview_pattern("fringe", (8, 2), period_px=4, step=1, n_steps=4)
    >>> p.shape, np.round(p[0], 6).tolist()
    ((2, 8), [0.5, 0.0, 0.5, 1.0, 0.5, 0.0, 0.5, 1.0])
    >>> float(preview_pattern("white", (8, 2)).min())
    1.0
    """
    from fringescan.processing.patterns import fringe_patterns

    width, height = int(size[0]), int(size[1])
    if pattern == "white":
        return np.ones((height, width))
    if pattern == "black":
        return np.zeros((height, width))
    if pattern == "fringe":
        alpha = 2 * np.pi * int(step) / int(n_steps)
        return fringe_patterns(float(period_px), shifts=[alpha], size=(width, height))[0]
    raise ValueError(f"pattern must be one of {PATTERNS}, got {pattern!r}")


# --------------------------------------------------------------------------- the child process
class _SharedSettings:
    """A :class:`PreviewSettings` in shared memory: the parent writes, the child reads per frame."""

    _NUMERIC = {"exposure_ms": "d", "pattern": "i", "period_px": "d", "step": "i",
                "n_steps": "i", "angle_deg": "d", "seed": "q", "max_fps": "d"}

    def __init__(self, ctx: Any, settings: PreviewSettings) -> None:
        self._lock = ctx.Lock()  # one lock for all fields: the child reads a consistent set
        self._values = {k: ctx.Value(t, 0, lock=False) for k, t in self._NUMERIC.items()}
        self._object = ctx.Array("c", _OBJECT_BYTES, lock=False)
        self.write(settings)

    def write(self, s: PreviewSettings) -> None:
        with self._lock:
            for k in self._NUMERIC:
                v = getattr(s, k)
                self._values[k].value = PATTERNS.index(v) if k == "pattern" else v
            self._object.value = s.object.encode()

    def read(self) -> PreviewSettings:
        with self._lock:
            d = {k: v.value for k, v in self._values.items()}
            d["object"] = self._object.value.decode()
        d["pattern"] = PATTERNS[d["pattern"]]
        return PreviewSettings(**d)


def _preview_main(config: dict, shared: _SharedSettings, conn: Any, stop: Any) -> None:
    """Entry point of the preview process: render frames until ``stop`` is set.

    Sends ``("status", text)``, ``("warning", text)``, ``("frame", (H, W) uint16,
    meta)`` and, on failure, ``("error", text)`` through ``conn``.
    """
    import multiprocessing as mp

    if hasattr(os, "nice"):
        os.nice(5)  # background work: the window (and the X server) keep the CPU first
    parent = mp.parent_process()

    def send(msg: tuple) -> bool:
        try:
            conn.send(msg)
            return True
        except (BrokenPipeError, EOFError, OSError):  # the parent is gone
            return False

    if "rig_file" in config:
        try:
            _rig_preview(config["rig_file"], shared, send, stop, parent)
        except Exception as exc:  # reported to the window, never lost in the child
            send(("error", f"{type(exc).__name__}: {exc}"))
        finally:
            conn.close()
        return
    try:
        from fringescan.devices.virtual import RigConfig, VirtualRig

        cfg = RigConfig.from_dict(config)
        s = shared.read()
        send(("status", f"preparing the virtual rig ({s.object})"))
        rig = VirtualRig(mesh=s.object, config=cfg, rng=int(s.seed))
        obj, refused = s.object, ""
        size = rig.projector_model().size
        key, pattern = None, None
        cast: list[float] = []  # angles whose geometry the rig holds (it caches the last two)
        seq, last_sent = 0, None
        while not stop.is_set():
            if parent is not None and not parent.is_alive():
                break
            t0 = time.perf_counter()
            s = shared.read()
            if s.object not in (obj, refused):
                send(("status", f"preparing the virtual rig ({s.object})"))
                try:
                    rig = VirtualRig(mesh=s.object, config=cfg, rng=int(s.seed))
                    obj, refused, cast = s.object, "", []
                except Exception as exc:  # keep showing the previous object
                    refused = s.object
                    send(("warning", f"cannot load {s.object!r} ({type(exc).__name__}: {exc}); "
                                     f"still showing {obj!r}"))
                    continue
            k = (s.pattern, s.period_px, s.step, s.n_steps)
            if k != key:
                pattern = preview_pattern(s.pattern, size, period_px=s.period_px,
                                          step=s.step, n_steps=s.n_steps)
                key = k
            if s.angle_deg in cast:
                cast.remove(s.angle_deg)
            else:
                send(("status", f"ray casting the view at {s.angle_deg:g}\u00b0"))
            cast = (cast + [s.angle_deg])[-2:]
            rig.set_turntable(s.angle_deg)
            frame = rig.render(pattern, exposure_ms=s.exposure_ms)
            t1 = time.perf_counter()
            meta = {"seq": seq, "object": obj, "exposure_ms": s.exposure_ms,
                    "pattern": s.pattern, "period_px": s.period_px, "step": s.step,
                    "n_steps": s.n_steps, "angle_deg": s.angle_deg,
                    "bit_depth": cfg.camera_bits, "render_ms": 1000 * (t1 - t0),
                    "frame_interval_ms": None if last_sent is None else 1000 * (t1 - last_sent)}
            if not send(("frame", frame, meta)):
                break
            last_sent, seq = t1, seq + 1
            # a camera delivers at most one frame per exposure; max_fps leaves CPU to the window
            rest = max(s.exposure_ms / 1000.0, 1.0 / s.max_fps) - (time.perf_counter() - t0)
            if rest > 0:
                stop.wait(rest)
    except Exception as exc:  # reported to the window, never lost in the child
        send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _rig_preview(rig_file: str, shared: _SharedSettings, send: Any, stop: Any,
                 parent: Any) -> None:
    """The preview loop for a rig file's camera: the projector shows the chosen pattern,
    the turntable (if any) goes to the chosen angle, the camera's frames stream back."""
    from fringescan.devices.rig import build_rig, load_rig_file

    send(("status", f"opening the rig {os.path.basename(rig_file)}"))
    rig = build_rig(load_rig_file(rig_file), path=rig_file)
    with rig:
        cam, proj, tt = rig.camera, rig.projector, rig.turntable
        send(("status", f"camera {cam.driver_name} {cam.resolution[0]}x{cam.resolution[1]} "
                        f"{cam.bit_depth}-bit, projector {proj.driver_name}"))
        key, angle, seq, last_sent = None, None, 0, None
        while not stop.is_set():
            if parent is not None and not parent.is_alive():
                break
            t0 = time.perf_counter()
            s = shared.read()
            k = (s.pattern, s.period_px, s.step, s.n_steps)
            if k != key:
                proj.show(preview_pattern(s.pattern, proj.resolution, period_px=s.period_px,
                                          step=s.step, n_steps=s.n_steps))
                time.sleep(proj.latency_ms / 1000.0)
                cam.flush()
                key = k
            # A manual turntable would ask at every change: the user turns it by hand here.
            if tt is not None and tt.driver_name != "manual" and s.angle_deg != angle:
                tt.rotate_to(s.angle_deg)
                angle = s.angle_deg
            if cam.exposure_ms != s.exposure_ms:
                cam.exposure_ms = s.exposure_ms
            frame = cam.grab().image
            t1 = time.perf_counter()
            meta = {"seq": seq, "object": rig.name, "exposure_ms": cam.exposure_ms,
                    "pattern": s.pattern, "period_px": s.period_px, "step": s.step,
                    "n_steps": s.n_steps, "angle_deg": tt.angle_deg if tt else 0.0,
                    "bit_depth": cam.bit_depth, "render_ms": 1000 * (t1 - t0),
                    "frame_interval_ms": None if last_sent is None else 1000 * (t1 - last_sent)}
            if not send(("frame", frame, meta)):
                break
            last_sent, seq = t1, seq + 1
            rest = 1.0 / s.max_fps - (time.perf_counter() - t0)
            if rest > 0:
                stop.wait(rest)


# --------------------------------------------------------------------------- the relay thread
class PreviewWorker(QThread):
    """Runs the preview process and relays its newest frame to the GUI thread.

    Parameters
    ----------
    settings : PreviewSettings
        Initial settings (change them with :meth:`update_settings` while it runs).
    config : dict, optional
        ``RigConfig.to_dict()`` of the virtual rig (default ``RigConfig()``), or
        ``{"rig_file": PATH}`` to stream a rig file's camera (a real one, or an
        emulator fed by the rig's scene) while its projector shows the pattern.

    Signals
    -------
    frame_ready(object, object)
        ``(frame (H, W) uint16, meta dict)``; the next one comes only after
        :meth:`frame_done` (older frames are dropped meanwhile).
    status(str)
        Progress of the child (rig preparation, ray casting) and warnings.
    failed(str)
        The child failed or ended without being asked to.
    """

    frame_ready = Signal(object, object)
    status = Signal(str)
    failed = Signal(str)

    stop_timeout_s = 3.0

    def __init__(self, settings: PreviewSettings, config: Mapping | None = None,
                 parent: Any = None) -> None:
        super().__init__(parent)
        import multiprocessing as mp

        from fringescan.devices.virtual import RigConfig

        self._ctx = mp.get_context("spawn")
        self._config = dict(config) if config is not None else RigConfig().to_dict()
        self._shared = _SharedSettings(self._ctx, settings)
        self._stop = self._ctx.Event()
        self._free = threading.Event()
        self._free.set()
        self.process: Any = None
        self.dropped = 0
        self.received = 0

    def update_settings(self, settings: PreviewSettings) -> None:
        """Settings for the next frames (takes effect at the child's next frame)."""
        self._shared.write(settings)

    def request_stop(self) -> None:
        """Ask the child to end after its current frame (the thread ends after it)."""
        self._stop.set()

    def frame_done(self) -> None:
        """The GUI has drawn the last frame: the next one may be emitted."""
        self._free.set()

    def run(self) -> None:  # noqa: D102 (the relay thread)
        reader, writer = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_preview_main, daemon=True,
                                 name="fringescan-live-preview",
                                 args=(self._config, self._shared, writer, self._stop))
        try:
            proc.start()
        except Exception as exc:
            reader.close()
            writer.close()
            self.failed.emit(f"cannot start the preview process: {type(exc).__name__}: {exc}")
            return
        self.process = proc
        writer.close()  # the child holds the only write end: its exit is our EOF
        error, pending, deadline = None, None, None
        while True:
            if self._stop.is_set() and deadline is None:
                deadline = time.monotonic() + self.stop_timeout_s
                pending = None
            if deadline is not None and time.monotonic() > deadline:
                break
            if pending is not None and self._free.is_set():
                self._free.clear()
                self.frame_ready.emit(*pending)
                pending = None
            try:
                if not reader.poll(0.01):
                    continue
                msg = reader.recv()
            except (EOFError, OSError):  # the child has ended
                break
            except Exception as exc:  # a garbled message: give up on this child, never hang
                error = f"bad message from the preview process: {type(exc).__name__}: {exc}"
                break
            if deadline is not None:
                continue  # stopping: drain so that the child's last send completes
            if msg[0] == "frame":
                self.received += 1
                if pending is not None:
                    self.dropped += 1
                pending = (msg[1], msg[2])
            elif msg[0] in ("status", "warning"):
                self.status.emit(msg[1])
            elif msg[0] == "error":
                error = msg[1]
        reader.close()
        proc.join(max(0.05, (deadline or time.monotonic()) - time.monotonic()))
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)
        if error is not None:
            self.failed.emit(error)
        elif not self._stop.is_set():
            self.failed.emit(f"the preview process ended unexpectedly (exit code {proc.exitcode})")


# --------------------------------------------------------------------------- the widget
class LivePreview(QWidget):
    """Live image of the virtual rig with its histogram (saturation in red) and frame rate.

    Parameters
    ----------
    parent : QWidget, optional
    config : RigConfig, optional
        The virtual rig (default ``RigConfig()``: 1280 x 1024 14-bit camera).

    Signals
    -------
    frame_shown(object)
        The ``(H, W)`` uint16 frame just drawn.
    running_changed(bool)
    failed(str)
        The preview process failed or ended unexpectedly.
    """

    frame_shown = Signal(object)
    running_changed = Signal(bool)
    failed = Signal(str)

    def __init__(self, parent: QWidget | None = None, config: Any = None) -> None:
        super().__init__(parent)
        from fringescan.devices.virtual import RigConfig, available_meshes

        self.config = RigConfig() if config is None else config
        #: A rig file whose camera (and projector, turntable) the preview uses; None: the
        #: virtual rig of ``config``.
        self.rig_file: str | None = None
        self._worker: PreviewWorker | None = None
        self._last_process: Any = None
        self._watched: QObject | None = None
        self._shown_at: deque[float] = deque(maxlen=30)
        self.last_frame: np.ndarray | None = None
        self.last_meta: dict | None = None
        self.saturated_fraction: float | None = None
        self.histogram: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.last_message = ""
        self._luts: tuple[int, np.ndarray] | None = None

        self.start_button = QPushButton("Start live preview")
        self.start_button.clicked.connect(self._toggle)
        self.object = QComboBox()
        self.object.addItems(available_meshes())
        self.object.setEditable(True)
        self.object.setCurrentText("bunny")
        self.object.setToolTip("built-in mesh of the virtual rig, or a mesh file in mm "
                               "(press Enter)")
        self._object_name = "bunny"  # the committed name, not a half-typed path
        self.exposure = exposure_spin_box("watch the red saturated bins of the histogram")
        self.pattern = QComboBox()
        self.pattern.addItems(list(PATTERNS))
        self.period = QDoubleSpinBox()
        self.period.setRange(2.0, 4096.0)
        self.period.setDecimals(1)
        self.period.setValue(32.0)
        self.period.setSuffix(" px")
        self.period.setToolTip("fringe period P, projector pixels")
        self.step = QSpinBox()
        self.step.setRange(0, 3)
        self.step.setToolTip("phase step k: shift 2 pi k / N")
        self.n_steps = QSpinBox()
        self.n_steps.setRange(1, 64)
        self.n_steps.setValue(4)
        self.n_steps.setToolTip("number of phase steps N")
        self.angle = QDoubleSpinBox()
        self.angle.setRange(-360.0, 360.0)
        self.angle.setDecimals(1)
        self.angle.setSuffix("\u00b0")
        self.angle.setToolTip("turntable angle (a new angle is ray cast once, ~1 s)")
        for w in (self.exposure, self.period, self.step, self.n_steps, self.angle):
            w.setKeyboardTracking(False)  # typing "40" must not render at 4 ms first
        self.fps_label = QLabel("stopped")
        self.saturation_label = QLabel("")
        self.status = QLabel("")
        self.status.setWordWrap(True)
        self.canvas = ImageCanvas()
        self.hist = PlotWidget("histogram of the live frame", "camera code", "pixels (log)")
        self.hist.log_y = True

        form = QFormLayout()
        form.addRow("object", self.object)
        form.addRow("exposure", self.exposure)
        form.addRow("pattern", self.pattern)
        fringe = QHBoxLayout()
        fringe.addWidget(self.period)
        fringe.addWidget(QLabel("step"))
        fringe.addWidget(self.step)
        fringe.addWidget(QLabel("of"))
        fringe.addWidget(self.n_steps)
        form.addRow("fringe", fringe)
        form.addRow("turntable", self.angle)
        side = QVBoxLayout()
        side.addWidget(self.start_button)
        side.addLayout(form)
        side.addWidget(self.hist, 1)
        side.addWidget(self.saturation_label)
        side.addWidget(self.fps_label)
        side.addWidget(self.status)
        grid = QGridLayout(self)
        grid.addWidget(self.canvas, 0, 0)
        grid.addLayout(side, 0, 1)
        grid.setColumnStretch(0, 3)
        grid.setColumnStretch(1, 1)

        self.object.activated.connect(lambda *_: self._commit_object())
        self.object.lineEdit().editingFinished.connect(self._commit_object)
        self.exposure.valueChanged.connect(self._push_settings)
        self.pattern.currentTextChanged.connect(self._pattern_changed)
        self.period.valueChanged.connect(self._push_settings)
        self.step.valueChanged.connect(self._push_settings)
        self.n_steps.valueChanged.connect(self._steps_changed)
        self.angle.valueChanged.connect(self._push_settings)
        self._pattern_changed(self.pattern.currentText())
        app = QApplication.instance()
        if app is not None:
            app.aboutToQuit.connect(self._shutdown)

    # ----------------------------------------------------------------- settings
    def settings(self) -> PreviewSettings:
        """The settings shown."""
        return PreviewSettings(object=self._object_name,
                               exposure_ms=float(self.exposure.value()),
                               pattern=self.pattern.currentText(),
                               period_px=float(self.period.value()),
                               step=int(self.step.value()), n_steps=int(self.n_steps.value()),
                               angle_deg=float(self.angle.value()))

    def set_settings(self, s: PreviewSettings) -> None:
        """Show ``s`` (and render with it if the preview runs)."""
        self.object.setCurrentText(s.object)
        self._object_name = s.object
        self.n_steps.setValue(int(s.n_steps))
        self.step.setValue(int(s.step))
        self.period.setValue(float(s.period_px))
        self.pattern.setCurrentText(s.pattern)
        self.angle.setValue(float(s.angle_deg))
        self.exposure.setValue(float(s.exposure_ms))
        self._push_settings()

    def set_exposure(self, ms: float) -> None:
        """Camera exposure in ms (while running, from the next frame on)."""
        self.exposure.setValue(float(ms))

    def set_pattern(self, pattern: str, period_px: float | None = None, step: int | None = None,
                    n_steps: int | None = None) -> None:
        """Projected pattern: ``"white"``, ``"black"`` or ``"fringe"`` (period P, step k of N)."""
        if pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {pattern!r}")
        if n_steps is not None:
            self.n_steps.setValue(int(n_steps))
        if step is not None:
            self.step.setValue(int(step))
        if period_px is not None:
            self.period.setValue(float(period_px))
        self.pattern.setCurrentText(pattern)

    def set_angle(self, angle_deg: float) -> None:
        """Turntable angle in degrees."""
        self.angle.setValue(float(angle_deg))

    def set_rig_file(self, path: str | None) -> None:
        """Preview a rig file's camera (None: the virtual rig); restarts a running preview."""
        path = None if not path else os.fspath(path)
        if path == self.rig_file:
            return
        running = self.is_running
        if running:
            self.stop(wait=True)
        self.rig_file = path
        self.object.setEnabled(path is None)
        self.object.setToolTip("built-in mesh of the virtual rig, or a mesh file in mm "
                               "(press Enter)" if path is None else
                               f"the rig file {os.path.basename(path)} decides what is seen")
        if running:
            self.start()

    def set_object(self, name: str) -> None:
        """Object of the virtual rig (a built-in mesh name or a mesh file)."""
        self.object.setCurrentText(name)
        self._commit_object()

    def _commit_object(self) -> None:
        name = self.object.currentText().strip()
        if name and name != self._object_name:
            self._object_name = name
            self._push_settings()

    def _pattern_changed(self, name: str) -> None:
        fringe = name == "fringe"
        for w in (self.period, self.step, self.n_steps):
            w.setEnabled(fringe)
        self._push_settings()

    def _steps_changed(self, n: int) -> None:
        self.step.setMaximum(max(int(n) - 1, 0))
        self._push_settings()

    def _push_settings(self, *_: Any) -> None:
        if self._worker is None:
            return
        try:
            self._worker.update_settings(self.settings())
        except ValueError as exc:  # e.g. an object path too long: keep the previous settings
            self._say(str(exc), error=True)

    # ----------------------------------------------------------------- running
    @property
    def is_running(self) -> bool:
        """True from :meth:`start` until the preview process has ended."""
        return self._worker is not None

    @property
    def process(self) -> Any:
        """The last preview process started (a ``multiprocessing.Process``), or None."""
        if self._worker is not None and self._worker.process is not None:
            self._last_process = self._worker.process
        return self._last_process

    @property
    def camera_fps(self) -> float:
        """Frame rate of the (virtual) camera: 1 / the interval between its last two frames."""
        interval = (self.last_meta or {}).get("frame_interval_ms")
        return 1000.0 / interval if interval else 0.0

    @property
    def fps(self) -> float:
        """Frames drawn per second, measured over the last (up to) 30 frames; 0 before two."""
        t = self._shown_at
        if len(t) < 2 or t[-1] <= t[0]:
            return 0.0
        return (len(t) - 1) / (t[-1] - t[0])

    def start(self, object: str | None = None, exposure_ms: float | None = None) -> bool:
        """Start the preview (optionally with another object and exposure); False if running."""
        if self._worker is not None:
            return False
        if object is not None:
            self.set_object(object)
        if exposure_ms is not None:
            self.set_exposure(exposure_ms)
        try:
            settings = self.settings()
        except ValueError as exc:
            self._say(str(exc), error=True)
            return False
        config = {"rig_file": self.rig_file} if self.rig_file else self.config.to_dict()
        w = PreviewWorker(settings, config, self)
        # partial, not sender(): a late signal of a stopped worker is recognised as such
        w.frame_ready.connect(functools.partial(self._on_frame, w))
        w.status.connect(self._say)
        w.failed.connect(self._on_failed)
        w.finished.connect(functools.partial(self._on_thread_finished, w))
        self._worker = w
        self._shown_at.clear()
        self.start_button.setText("Stop live preview")
        self.fps_label.setText("starting...")
        self._say("starting the preview process")
        self.running_changed.emit(True)
        w.start()
        return True

    def stop(self, wait: bool = True, timeout_s: float = 5.0) -> bool:
        """Stop the preview; with ``wait``, block until its process has ended.

        Returns
        -------
        bool
            True if nothing runs any more (always False with ``wait=False``
            while the process is still ending).
        """
        w = self._worker
        if w is None:
            return True
        w.request_stop()
        if not wait:
            return False
        if not w.wait(int(timeout_s * 1000)):
            return False
        self._on_thread_finished(w)
        return True

    def _toggle(self) -> None:
        if self._worker is None:
            self.start()
        else:
            self.stop(wait=False)
            self._say("stopping...")

    def _shutdown(self) -> None:
        self.stop(wait=True)

    def _on_thread_finished(self, w: PreviewWorker) -> None:
        if w is not self._worker:
            return  # already handled by stop(wait=True)
        if w.process is not None:
            self._last_process = w.process
        self._worker = None
        w.deleteLater()
        self.start_button.setText("Start live preview")
        self.fps_label.setText(f"stopped ({self.fps:.1f} fps shown)" if self.fps else "stopped")
        self.running_changed.emit(False)

    def _on_failed(self, message: str) -> None:
        self._say(message, error=True)
        self.failed.emit(message)

    def _say(self, text: str, error: bool = False) -> None:
        self.last_message = text
        self.status.setStyleSheet("color: #d04040" if error else "")
        self.status.setText(text)

    # ----------------------------------------------------------------- drawing
    def _lut(self, bits: int) -> np.ndarray:
        """Code -> RGB for display: gray 0 .. 255 over the full range, the top code red."""
        if self._luts is None or self._luts[0] != bits:
            top = 2**bits - 1
            gray = to_display_image(np.arange(top + 1, dtype=np.float64)[None, :], 0, top)[0]
            rgb = np.repeat(gray[:, None], 3, axis=1)
            rgb[top] = (255, 0, 0)  # saturated pixels in red, as in the histogram
            self._luts = (bits, rgb)
        return self._luts[1]

    def _on_frame(self, w: PreviewWorker, frame: np.ndarray, meta: dict) -> None:
        if w is not self._worker:
            return  # a late frame of a stopped preview
        try:
            self.show_frame(frame, meta)
        finally:
            w.frame_done()

    def show_frame(self, frame: np.ndarray, meta: Mapping | None = None) -> None:
        """Draw one camera frame with its histogram and saturated fraction (also used live)."""
        meta = dict(meta or {})
        bits = int(meta.get("bit_depth", self.config.camera_bits))
        frame = np.asarray(frame)
        counts, edges, sat, frac = frame_histogram(frame, bits, bins=256)
        self.histogram = (counts, edges, sat)
        self.saturated_fraction = frac
        self.hist.set_bars(edges, counts, ["#d01010" if s else "#4060a0" for s in sat],
                           note=f"saturated {100 * frac:.3f} %")
        self.saturation_label.setText(f"saturated: {100 * frac:.3f} % of the pixels"
                                      + ("  (lower the exposure)" if frac > 0 else ""))
        self.saturation_label.setStyleSheet("color: #d01010" if frac > 0 else "")
        if self.isVisible():  # hidden (another tab): skip the display conversion
            lut = self._lut(bits)
            if frac > 0:  # colour only when something saturates (the RGB gather costs ~13 ms)
                self.canvas.set_image(lut[frame, 0], lut[frame])
            else:
                self.canvas.set_image(lut[frame, 0])
        self.last_frame, self.last_meta = frame, meta
        self._shown_at.append(time.perf_counter())
        interval = meta.get("frame_interval_ms")
        rendered = f", camera {1000 / interval:.1f} fps" if interval else ""
        render = f", render {meta['render_ms']:.0f} ms" if "render_ms" in meta else ""
        self.fps_label.setText(f"{self.fps:.1f} fps shown{rendered}{render}")
        if "pattern" in meta:
            what = meta["pattern"] + (f" P={meta['period_px']:g} px step {meta['step']}/"
                                      f"{meta['n_steps']}" if meta["pattern"] == "fringe" else "")
            self._say(f"live: {meta['object']}, {meta['exposure_ms']:g} ms, {what}, "
                      f"{meta['angle_deg']:g}\u00b0 (frame {meta['seq']})")
        self.frame_shown.emit(frame)

    # ----------------------------------------------------------------- closing
    def showEvent(self, event: Any) -> None:  # noqa: D102
        super().showEvent(event)
        # Closing the top-level window never reaches a child widget's closeEvent:
        # watch the window itself so the preview process ends with it.
        win = self.window()
        if win is not self and win is not self._watched:
            if self._watched is not None:
                self._watched.removeEventFilter(self)
            win.installEventFilter(self)
            self._watched = win

    def eventFilter(self, obj: QObject, event: QEvent) -> bool:  # noqa: D102
        if obj is self._watched and event.type() == QEvent.Close:
            self.stop(wait=True)
        return False

    def closeEvent(self, event: Any) -> None:  # noqa: D102
        self.stop(wait=True)
        super().closeEvent(event)
