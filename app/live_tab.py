"""Live 3D: height maps of single fringe frames as they come, with the achieved rate on screen.

:class:`LiveTab` shows the newest height map of a stream
(:func:`fringescan.processing.stream.run_stream`) as a colour image with its
scale, the rate of height maps actually made and shown, the frames dropped so
far and each map's quality (valid share, ambiguous share). The stream runs on
a :class:`StreamWorker` thread (the FFTs and numpy release the GIL); the
worker keeps only the newest map and hands it over by a signal once the
window has drawn the previous one, so a fast stream never floods the event
queue and a slow window never slows the stream.

Sources: any frames and :class:`~fringescan.processing.stream.HeightMapper`
(:meth:`LiveTab.set_source`), or the virtual moving road
(:meth:`LiveTab.load_virtual_road`), rendered in a separate process because
the ray caster holds the GIL and would freeze the window.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np
from PySide6.QtCore import QThread, QTimer, Signal
from PySide6.QtGui import QImage, QPixmap
from PySide6.QtWidgets import (
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSizePolicy,
    QVBoxLayout,
    QWidget,
)

__all__ = ["LiveTab", "StreamWorker", "height_image", "render_virtual_road"]


def height_image(height: np.ndarray, lo: float, hi: float) -> QImage:
    """A colour image of a height map: ``lo .. hi`` mm over the turbo colour map, NaN black.

    Parameters
    ----------
    height : (H, W) array
        mm, NaN where invalid.
    lo, hi : float
        The heights drawn at the two ends of the colour map (``hi > lo``).
    """
    import cv2

    h = np.asarray(height, dtype=np.float32)
    span = max(float(hi) - float(lo), 1e-6)
    scaled = np.nan_to_num((h - float(lo)) * (255.0 / span), nan=0.0)
    codes = np.clip(scaled, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(codes, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(h)] = 0
    rgb = np.ascontiguousarray(rgb)
    img = QImage(rgb.data, rgb.shape[1], rgb.shape[0], 3 * rgb.shape[1], QImage.Format_RGB888)
    return img.copy()  # owns its pixels: rgb goes out of scope


def render_virtual_road(size: tuple[int, int], n_frames: int, fps: float, seed: int = 0
                        ) -> dict:
    """Frames of the virtual road and what a mapper needs (run in a separate process).

    Returns
    -------
    dict
        ``frames`` (list of uint16 images), ``reference`` (float64), ``params``
        (Eq. 2.5's), ``f0_map``, ``truth`` (list of height maps).
    """
    from fringescan.devices.virtual import RigConfig
    from fringescan.devices.virtual_road import RoadScene, RoadSurface

    w, h = size
    cfg = RigConfig(camera_size=(w, h), camera_f_px=2835.0 * w / 1280)
    speed = 16.8 * 1609344.0 / 3600.0
    length = speed / fps * n_frames + h * 1100.0 / cfg.camera_f_px + 80.0
    road = RoadScene(RoadSurface(length_mm=length, spacing_mm=max(1.0, 1100 / cfg.camera_f_px)),
                     cfg, fps=fps, rng=seed)
    frames = list(road.frames(n_frames))
    return {"frames": [f.image for f in frames], "truth": [f.height for f in frames],
            "reference": road.reference_frame(), "params": road.reference_plane_parameters(),
            "f0_map": road.f0_map()}


class StreamWorker(QThread):
    """Runs a stream and hands the newest height map to the GUI, one at a time.

    Signals
    -------
    map_ready(int, object)
        Frame index and its :class:`~fringescan.processing.stream.HeightMap`.
    finished_report(object)
        The :class:`~fringescan.processing.stream.StreamReport` at the end.
    """

    map_ready = Signal(int, object)
    finished_report = Signal(object)

    def __init__(self, frames: Any, mapper: Any, fps: float | None) -> None:
        super().__init__()
        self.frames, self.mapper, self.fps = frames, mapper, fps
        self.stop_event = threading.Event()
        self.counters: dict = {}
        self._lock = threading.Lock()
        self._newest: tuple | None = None
        self._shown = True  # the GUI has drawn the last map handed over

    def gui_drew(self) -> None:
        """Called by the GUI after drawing a map: hand over the newest one, if any."""
        with self._lock:
            item, self._newest = self._newest, None
            self._shown = item is None
        if item is not None:
            self.map_ready.emit(*item)

    def _on_result(self, i: int, item: Any, hm: Any) -> None:
        with self._lock:
            if self._shown:
                self._shown = False
                emit = True
            else:
                self._newest = (i, hm)  # an older undrawn map is simply replaced
                emit = False
        if emit:
            self.map_ready.emit(i, hm)

    def run(self) -> None:  # noqa: D102 (the stream's thread)
        from fringescan.processing.stream import run_stream

        report = run_stream(self.frames, self.mapper, fps=self.fps, workers=2,
                            on_result=self._on_result, stop=self.stop_event,
                            counters=self.counters)
        self.finished_report.emit(report)


class LiveTab(QWidget):
    """The Live 3D tab: the newest height map, its scale, the rate and the drops.

    Parameters
    ----------
    parent : QWidget, optional

    Signals
    -------
    map_shown(object)
        Each :class:`~fringescan.processing.stream.HeightMap` once drawn.
    running_changed(bool)
    finished(object)
        The stream's :class:`~fringescan.processing.stream.StreamReport`.
    """

    map_shown = Signal(object)
    running_changed = Signal(bool)
    finished = Signal(object)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._frames: Any = None
        self._mapper: Any = None
        self._worker: StreamWorker | None = None
        self._future: Future | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._shown_times: deque = deque(maxlen=120)
        self.last_report: Any = None
        self.shown_count = 0

        self.image = QLabel("no stream")
        self.image.setMinimumSize(320, 240)
        self.image.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Expanding)
        self.image.setScaledContents(True)
        self.rate_label = QLabel("")
        self.quality_label = QLabel("")
        self.scale_label = QLabel("")
        self.status_label = QLabel("")
        self.fps = QDoubleSpinBox()
        self.fps.setRange(1.0, 1000.0)
        self.fps.setValue(60.0)
        self.fps.setSuffix(" fps")
        self.road_button = QPushButton("Virtual road")
        self.start_button = QPushButton("Start")
        self.stop_button = QPushButton("Stop")
        self.start_button.setEnabled(False)
        self.stop_button.setEnabled(False)
        self.road_button.clicked.connect(lambda: self.load_virtual_road())
        self.start_button.clicked.connect(self.start)
        self.stop_button.clicked.connect(self.stop)

        controls = QHBoxLayout()
        for w in (self.road_button, QLabel("source rate"), self.fps, self.start_button,
                  self.stop_button):
            controls.addWidget(w)
        controls.addStretch(1)
        info = QHBoxLayout()
        for w in (self.rate_label, self.quality_label, self.scale_label):
            info.addWidget(w)
        info.addStretch(1)
        layout = QVBoxLayout(self)
        layout.addLayout(controls)
        layout.addWidget(self.image, 1)
        layout.addLayout(info)
        layout.addWidget(self.status_label)
        self._poll = QTimer(self)
        self._poll.setInterval(100)
        self._poll.timeout.connect(self._check_render)

    # --- sources ---------------------------------------------------------------------------
    def set_source(self, frames: Any, mapper: Any, fps: float | None = None) -> None:
        """Stream ``frames`` (a re-iterable sequence) through ``mapper`` at ``fps``."""
        if self.is_running():
            raise RuntimeError("stop the stream before changing its source")
        self._frames, self._mapper = frames, mapper
        if fps is not None:
            self.fps.setValue(float(fps))
        lo, hi = getattr(mapper, "unambiguous_mm", (-10.0, 10.0))
        self._range = (max(lo, -10.0), min(hi, 10.0))
        self.scale_label.setText(f"colour scale {self._range[0]:.1f} .. {self._range[1]:.1f} mm")
        self.start_button.setEnabled(True)
        self.status_label.setText(f"source ready: {len(frames)} frames")

    def load_virtual_road(self, size: tuple[int, int] = (320, 256), n_frames: int = 60) -> None:
        """Render the virtual moving road in another process, then make it the source."""
        import multiprocessing

        if self._future is not None:
            return
        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        self._future = self._pool.submit(render_virtual_road, tuple(size), int(n_frames),
                                         float(self.fps.value()))
        self.road_button.setEnabled(False)
        self.status_label.setText(f"rendering {n_frames} frames of the virtual road "
                                  f"({size[0]}x{size[1]}) ...")
        self._poll.start()

    def _check_render(self) -> None:
        fut = self._future
        if fut is None or not fut.done():
            return
        self._poll.stop()
        self._future = None
        self.road_button.setEnabled(True)
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        try:
            data = fut.result()
            from fringescan.processing.stream import HeightMapper

            mapper = HeightMapper(data["reference"], data["params"], f0_map=data["f0_map"],
                                  workers=1)
        except Exception as exc:  # shown, not raised: the window stays usable
            self.status_label.setText(f"the virtual road failed: {exc}")
            return
        self.set_source(data["frames"], mapper)

    # --- running ---------------------------------------------------------------------------
    def is_running(self) -> bool:
        """Whether a stream is running."""
        return self._worker is not None and self._worker.isRunning()

    def start(self) -> None:
        """Start streaming the source."""
        if self._frames is None or self.is_running():
            return
        self._shown_times.clear()
        self.shown_count = 0
        self._worker = StreamWorker(self._frames, self._mapper, float(self.fps.value()))
        self._worker.map_ready.connect(self._show)
        self._worker.finished_report.connect(self._done)
        self._worker.start()
        self.start_button.setEnabled(False)
        self.stop_button.setEnabled(True)
        self.running_changed.emit(True)

    def stop(self) -> None:
        """Ask the stream to stop after the frames in flight (returns at once)."""
        if self._worker is not None:
            self._worker.stop_event.set()

    def wait(self, timeout_ms: int = 10000) -> bool:
        """Wait for the stream's thread to end (for closing and tests)."""
        return self._worker.wait(timeout_ms) if self._worker is not None else True

    def _show(self, index: int, hm: Any) -> None:
        self.image.setPixmap(QPixmap.fromImage(height_image(hm.height, *self._range)))
        now = time.perf_counter()
        self._shown_times.append(now)
        self.shown_count += 1
        c = self._worker.counters if self._worker is not None else {}
        made = c.get("processed", 0)
        rate = self.rate_shown()
        self.rate_label.setText(f"{rate:.1f} maps/s shown, {made} made, "
                                f"{c.get('dropped', 0)} dropped")
        q = hm.quality
        self.quality_label.setText(f"frame {index}: valid {100 * q['valid_share']:.1f} %, "
                                   f"ambiguous {100 * q['ambiguous_share']:.2f} %")
        self.map_shown.emit(hm)
        if self._worker is not None:
            self._worker.gui_drew()

    def rate_shown(self) -> float:
        """Height maps drawn per second over the last (up to) 120 draws."""
        t = self._shown_times
        if len(t) < 2 or t[-1] <= t[0]:
            return 0.0
        return (len(t) - 1) / (t[-1] - t[0])

    def _done(self, report: Any) -> None:
        self.last_report = report
        self.status_label.setText(report.message)
        self.start_button.setEnabled(self._frames is not None)
        self.stop_button.setEnabled(False)
        self.running_changed.emit(False)
        self.finished.emit(report)

    def closeEvent(self, event: Any) -> None:  # noqa: N802 (Qt's name)
        self.stop()
        self.wait(5000)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        super().closeEvent(event)
