"""Image views: raw frames, wrapped and unwrapped phase, modulation and mask, histogram, profile.

A two-camera session (manifest ``cameras``, frames with ``camera: 0|1``;
:mod:`fringescan.processing.stereo`) gets a camera choice: camera 1, camera 2
or both side by side (camera 1 left), for the raw frames and for each camera's
maps (:meth:`ImageViews.set_maps` with ``camera=``, or a ``cameras`` list of
two map dicts; :func:`camera_phase_maps` makes them from a camera's absolute
phase), with a histogram and saturated share per camera. A one-camera session
shows no camera choice and behaves as before.

The raw frame's histogram (:func:`fringescan.processing.analysis.histogram`)
draws the bins at the top code in red with the saturated fraction
(:func:`~fringescan.processing.analysis.saturated_fraction`): the check the
thesis asks for before every measurement (use the full range, never saturate).
Drag a line across the image to draw its profile
(:func:`~fringescan.processing.analysis.line_profile`) and that profile's 1D
amplitude spectrum (:func:`~fringescan.processing.analysis.noise_spectrum`,
thesis Fig. 4.9).

Plots are drawn with ``QPainter`` (no plotting library is loaded).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QColor, QFont, QImage, QPainter, QPen, QPixmap
from PySide6.QtWidgets import (
    QComboBox,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

__all__ = ["CAMERA_CHOICES", "ImageCanvas", "ImageViews", "PlotWidget", "camera_phase_maps",
           "frame_histogram", "side_by_side", "to_display_image"]

MAP_KINDS = ("raw frame", "wrapped phase", "unwrapped phase", "modulation", "mask", "height")
_MAP_KEYS = {"wrapped phase": "wrapped", "unwrapped phase": "unwrapped",
             "modulation": "modulation", "mask": "mask", "height": "height"}
#: The camera box of a two-camera session: index 0, 1 = that camera, 2 = both side by side.
CAMERA_CHOICES = ("camera 1", "camera 2", "both side by side")
BOTH = 2
#: Columns between the two cameras' images side by side (drawn black, NaN in the values).
GAP_PX = 8
_UNITS = {"raw frame": "counts", "wrapped phase": "rad", "unwrapped phase": "rad",
          "modulation": "counts", "mask": "", "height": "mm"}


def to_display_image(values: np.ndarray, low: float | None = None,
                     high: float | None = None) -> np.ndarray:
    """An ``(H, W)`` map as 8-bit gray for display: ``low .. high`` to 0 .. 255, NaN black.

    Parameters
    ----------
    values : (H, W) array
        Any real or boolean map; NaN marks invalid pixels.
    low, high : float, optional
        Display range; default the 0.5 and 99.5 percentiles of the finite values.

    Returns
    -------
    (H, W) uint8

    Raises
    ------
    ValueError
        If ``values`` is not 2-D.

    Examples
    --------
    >>> to_display_image(np.array([[0.0, 1.0], [np.nan, 0.5]]), 0, 1).tolist()
    [[0, 255], [0, 128]]
    """
    a = np.asarray(values)
    if a.ndim != 2:
        raise ValueError(f"an image view needs an (H, W) map, got shape {a.shape}")
    a = a.astype(np.float64)
    ok = np.isfinite(a)
    if not ok.any():
        return np.zeros(a.shape, np.uint8)
    lo = float(np.percentile(a[ok], 0.5)) if low is None else float(low)
    hi = float(np.percentile(a[ok], 99.5)) if high is None else float(high)
    if hi <= lo:
        hi = lo + 1.0
    out = np.clip((np.where(ok, a, lo) - lo) / (hi - lo), 0.0, 1.0)
    return np.where(ok, np.rint(out * 255), 0).astype(np.uint8)


def frame_histogram(frame: np.ndarray, bit_depth: int, bins: int = 256
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Histogram of a raw frame with the saturated bins marked.

    Parameters
    ----------
    frame : (H, W) unsigned integer codes
    bit_depth : int
        Camera bits (14 for the virtual rig).
    bins : int

    Returns
    -------
    counts : (bins,) int64
    edges : (bins + 1,) float64, camera codes
    saturated : (bins,) bool
        True for the bin holding the top code ``2**bit_depth - 1``.
    fraction : float
        Saturated fraction of the pixels.

    Examples
    --------
    >>> c, e, sat, f = frame_histogram(np.array([[0, 4095]], np.uint16), 12, bins=4)
    >>> c.tolist(), sat.tolist(), f
    ([1, 0, 0, 1], [False, False, False, True], 0.5)
    """
    from fringescan.processing.analysis import histogram, saturated_fraction

    counts, edges = histogram(frame, bit_depth=bit_depth, bins=bins)
    top = float(2 ** int(bit_depth) - 1)
    saturated = (edges[:-1] <= top) & (edges[1:] > top)
    return counts, edges, saturated, saturated_fraction(frame, bit_depth=bit_depth)


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = GAP_PX,
                 fill: Any = np.nan) -> np.ndarray:
    """Two images next to each other, ``gap`` columns of ``fill`` between, the shorter padded below.

    Parameters
    ----------
    left, right : (H1, W1[, C]) and (H2, W2[, C]) arrays
        Same number of dimensions (gray maps, or RGB).
    gap : int
    fill : scalar
        Value of the gap and the padding (NaN for float maps: invalid, drawn black).

    Returns
    -------
    (max(H1, H2), W1 + gap + W2[, C]) array of the common dtype (float for NaN fill)

    Examples
    --------
    >>> side_by_side(np.ones((1, 2)), np.zeros((2, 1)), gap=1).tolist()
    [[1.0, 1.0, nan, 0.0], [nan, nan, nan, 0.0]]
    """
    a, b = np.asarray(left), np.asarray(right)
    if a.ndim != b.ndim or a.shape[2:] != b.shape[2:]:
        raise ValueError(f"side by side needs images of the same kind, got shapes {a.shape} "
                         f"and {b.shape}")
    h = max(a.shape[0], b.shape[0])
    dtype = np.result_type(a.dtype, b.dtype, np.asarray(fill).dtype)
    w1 = a.shape[1]
    # written once, not filled first: the composite of two 1280 x 1024 frames is 21 MB
    out = np.empty((h, w1 + gap + b.shape[1]) + a.shape[2:], dtype=dtype)
    out[:a.shape[0], :w1] = a
    out[a.shape[0]:, :w1] = fill
    out[:, w1:w1 + gap] = fill
    out[:b.shape[0], w1 + gap:] = b
    out[b.shape[0]:, w1 + gap:] = fill
    return out


def camera_phase_maps(phase: Any) -> dict[str, np.ndarray]:
    """One camera's maps for :meth:`ImageViews.set_maps` from its absolute phase.

    Parameters
    ----------
    phase : CameraPhase
        Of :func:`fringescan.processing.stereo.absolute_phase` (or
        ``StereoResult.phases[i]``): ``phase`` (rad, finest period, NaN where
        invalid), ``modulation`` (counts), ``valid``.

    Returns
    -------
    dict
        ``unwrapped`` (rad), ``wrapped`` (the absolute phase wrapped to
        (-pi, pi], rad), ``modulation`` (counts), ``mask`` (valid pixels).

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> m = camera_phase_maps(SimpleNamespace(phase=np.array([[7.0]]),
    ...                       modulation=np.array([[50.0]]), valid=np.array([[True]])))
    >>> round(float(m["wrapped"][0, 0]), 6), sorted(m)
    (0.716815, ['mask', 'modulation', 'unwrapped', 'wrapped'])
    """
    absolute = np.asarray(phase.phase, dtype=np.float64)
    return {"unwrapped": absolute,
            "wrapped": np.angle(np.exp(1j * absolute)),
            "modulation": np.asarray(phase.modulation, dtype=np.float64),
            "mask": np.asarray(phase.valid, dtype=bool)}


class PlotWidget(QWidget):
    """A small line or bar plot drawn with QPainter."""

    def __init__(self, title: str = "", xlabel: str = "", ylabel: str = "",
                 parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.x = np.zeros(0)
        self.y = np.zeros(0)
        self.bar_colours: Sequence[str] | None = None
        self.note = ""
        self.log_y = False
        self.setMinimumSize(260, 150)

    def set_line(self, x: np.ndarray, y: np.ndarray, note: str = "") -> None:
        """Draw ``y(x)`` as a line (NaN breaks it)."""
        self.x, self.y = np.asarray(x, float), np.asarray(y, float)
        self.bar_colours, self.note = None, note
        self.update()

    def set_bars(self, edges: np.ndarray, counts: np.ndarray, colours: Sequence[str],
                 note: str = "") -> None:
        """Draw a histogram: bins between ``edges`` with one colour per bar."""
        self.x, self.y = np.asarray(edges, float), np.asarray(counts, float)
        self.bar_colours, self.note = list(colours), note
        self.update()

    def paintEvent(self, event: Any) -> None:  # noqa: D102
        p = QPainter(self)
        p.fillRect(self.rect(), QColor("#ffffff"))
        p.setFont(QFont("Sans", 8))
        m_l, m_r, m_t, m_b = 48, 8, 18, 30
        w, h = self.width() - m_l - m_r, self.height() - m_t - m_b
        p.setPen(QColor("#000000"))
        p.drawText(QRectF(0, 0, self.width(), m_t), int(Qt.AlignCenter), self.title)
        p.drawText(QRectF(m_l, self.height() - 14, w, 14), int(Qt.AlignCenter), self.xlabel)
        p.drawRect(QRectF(m_l, m_t, w, h))
        if self.note:
            p.setPen(QColor("#c00000"))
            p.drawText(QRectF(m_l + 4, m_t + 2, w - 8, 14), int(Qt.AlignRight), self.note)
            p.setPen(QColor("#000000"))
        y = self.y
        if y.size == 0 or w <= 0 or h <= 0:
            p.end()
            return
        yy = np.log10(np.maximum(y, 1.0)) if self.log_y else y
        fin = np.isfinite(yy)
        if not fin.any():
            p.end()
            return
        x = self.x
        x0, x1 = float(np.nanmin(x)), float(np.nanmax(x))
        y0, y1 = min(0.0, float(np.min(yy[fin]))), float(np.max(yy[fin]))
        if x1 <= x0:
            x1 = x0 + 1
        if y1 <= y0:
            y1 = y0 + 1

        def sx(v: float) -> float:
            return m_l + (v - x0) / (x1 - x0) * w

        def sy(v: float) -> float:
            return m_t + h - (v - y0) / (y1 - y0) * h

        p.drawText(QRectF(0, m_t - 6, m_l - 4, 12), int(Qt.AlignRight), f"{y1:.3g}")
        p.drawText(QRectF(0, m_t + h - 6, m_l - 4, 12), int(Qt.AlignRight), f"{y0:.3g}")
        p.drawText(QRectF(m_l - 20, m_t + h + 2, 60, 12), int(Qt.AlignLeft), f"{x0:.4g}")
        p.drawText(QRectF(m_l + w - 60, m_t + h + 2, 60, 12), int(Qt.AlignRight), f"{x1:.4g}")
        if self.ylabel:
            p.save()
            p.translate(10, m_t + h / 2)
            p.rotate(-90)
            p.drawText(QRectF(-h / 2, -8, h, 14), int(Qt.AlignCenter), self.ylabel)
            p.restore()
        if self.bar_colours is not None:
            p.setPen(Qt.NoPen)
            for i in range(len(yy)):
                if not np.isfinite(yy[i]) or yy[i] <= y0:
                    continue
                left, right = sx(x[i]), sx(x[i + 1])
                p.setBrush(QColor(self.bar_colours[i]))
                p.drawRect(QRectF(left, sy(yy[i]), max(right - left, 1.5), sy(y0) - sy(yy[i])))
        else:
            p.setPen(QPen(QColor("#1f5fbf"), 1.3))
            prev = None
            for xi, yi in zip(x, yy, strict=False):
                if not np.isfinite(yi):
                    prev = None
                    continue
                pt = QPointF(sx(xi), sy(yi))
                if prev is not None:
                    p.drawLine(prev, pt)
                prev = pt
        p.end()


class ImageCanvas(QWidget):
    """Shows an 8-bit image scaled to fit; drag a line to ask for its profile."""

    line_drawn = Signal(object, object)  # (u, v) start and end, image pixels

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setMinimumSize(320, 256)
        self._image: QImage | None = None
        self._shape = (0, 0)
        self.line: tuple[tuple[float, float], tuple[float, float]] | None = None
        self._press: tuple[float, float] | None = None

    def set_image(self, gray: np.ndarray, colours: np.ndarray | None = None) -> None:
        """Show ``(H, W)`` uint8 gray, or ``(H, W, 3)`` uint8 ``colours``."""
        if colours is not None:
            arr = np.ascontiguousarray(colours, dtype=np.uint8)
            h, w = arr.shape[:2]
            self._image = QImage(arr.data, w, h, 3 * w, QImage.Format_RGB888).copy()
        else:
            arr = np.ascontiguousarray(gray, dtype=np.uint8)
            h, w = arr.shape
            self._image = QImage(arr.data, w, h, w, QImage.Format_Grayscale8).copy()
        self._shape = (h, w)
        self.update()

    def _target(self) -> QRectF:
        h, w = self._shape
        if not h or not w:
            return QRectF(0, 0, 0, 0)
        s = min(self.width() / w, self.height() / h)
        return QRectF((self.width() - w * s) / 2, (self.height() - h * s) / 2, w * s, h * s)

    def to_image(self, pos: QPointF) -> tuple[float, float] | None:
        """Widget position to image (u, v) pixels, clipped to the image."""
        t = self._target()
        h, w = self._shape
        if t.width() <= 0:
            return None
        u = (pos.x() - t.x()) / t.width() * w - 0.5
        v = (pos.y() - t.y()) / t.height() * h - 0.5
        return float(np.clip(u, 0, w - 1)), float(np.clip(v, 0, h - 1))

    def paintEvent(self, event: Any) -> None:  # noqa: D102
        p = QPainter(self)
        p.fillRect(self.rect(), QColor("#202020"))
        if self._image is not None:
            t = self._target()
            p.drawPixmap(t.toRect(), QPixmap.fromImage(self._image))
            if self.line is not None:
                h, w = self._shape
                (u0, v0), (u1, v1) = self.line
                p.setPen(QPen(QColor("#ffd54a"), 2))
                p.drawLine(QPointF(t.x() + (u0 + 0.5) / w * t.width(),
                                   t.y() + (v0 + 0.5) / h * t.height()),
                           QPointF(t.x() + (u1 + 0.5) / w * t.width(),
                                   t.y() + (v1 + 0.5) / h * t.height()))
        p.end()

    def mousePressEvent(self, event: Any) -> None:  # noqa: D102
        self._press = self.to_image(event.position())

    def mouseReleaseEvent(self, event: Any) -> None:  # noqa: D102
        end = self.to_image(event.position())
        if self._press is not None and end is not None and end != self._press:
            self.line = (self._press, end)
            self.update()
            self.line_drawn.emit(self._press, end)
        self._press = None


class ImageViews(QWidget):
    """Raw frames and the maps of a processed view, its histogram, a profile and its spectrum.

    For a two-camera session the camera box chooses camera 1, camera 2 or both
    side by side; :attr:`shown` then holds each shown camera's array and
    :attr:`saturated_by_camera` each one's saturated share of the raw frame.
    """

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session: Any = None
        self.view: int | None = None
        self.maps: dict[int, dict[str, np.ndarray]] = {}  # camera 1 (the only one, or the first)
        self.camera2_maps: dict[int, dict[str, np.ndarray]] = {}
        self.current: np.ndarray | None = None
        self.shown: dict[int, np.ndarray] = {}  # camera index -> the array shown of it
        self.profile: tuple[np.ndarray, np.ndarray] | None = None
        self.spectrum: tuple[np.ndarray, np.ndarray] | None = None
        self.saturated = 0.0
        self.saturated_by_camera: dict[int, float] = {}
        self._dirty = True
        self.kind = QComboBox()
        self.kind.addItems(list(MAP_KINDS))
        self.kind.currentTextChanged.connect(lambda *_: self.refresh())
        self.camera = QComboBox()
        self.camera.addItems(list(CAMERA_CHOICES))
        self.camera.setToolTip("which camera of the two-camera session to show (both: camera 1 "
                               "left, camera 2 right)")
        self.camera.currentIndexChanged.connect(lambda *_: self.refresh())
        self.camera_label = QLabel("camera")
        self.frame = QSpinBox()
        self.frame.setRange(0, 0)
        self.frame.setToolTip("frame index within the view (capture order)")
        self.frame.valueChanged.connect(lambda *_: self.refresh())
        self.caption = QLabel("no session")
        self.caption.setWordWrap(True)
        self.canvas = ImageCanvas()
        self.canvas.line_drawn.connect(self.set_profile)
        self.hist = PlotWidget("histogram of the raw frame", "camera code", "pixels (log)")
        self.hist.log_y = True
        self.hist2 = PlotWidget("histogram of camera 2's raw frame", "camera code",
                                "pixels (log)")
        self.hist2.log_y = True
        self.profile_plot = PlotWidget("line profile", "distance (px)", "value")
        self.spectrum_plot = PlotWidget("profile spectrum", "frequency (1/px)", "amplitude")
        top = QHBoxLayout()
        top.addWidget(QLabel("show"))
        top.addWidget(self.kind)
        top.addWidget(self.camera_label)
        top.addWidget(self.camera)
        top.addWidget(QLabel("frame"))
        top.addWidget(self.frame)
        top.addWidget(self.caption, 1)
        hists = QHBoxLayout()
        hists.setContentsMargins(0, 0, 0, 0)
        hists.addWidget(self.hist)
        hists.addWidget(self.hist2)
        grid = QGridLayout()
        grid.addWidget(self.canvas, 0, 0, 3, 1)
        grid.addLayout(hists, 0, 1)
        grid.addWidget(self.profile_plot, 1, 1)
        grid.addWidget(self.spectrum_plot, 2, 1)
        grid.setColumnStretch(0, 3)
        grid.setColumnStretch(1, 2)
        lay = QVBoxLayout(self)
        lay.addLayout(top)
        lay.addLayout(grid, 1)
        self._show_camera_box()

    # ----------------------------------------------------------------- the session
    @property
    def n_cameras(self) -> int:
        """2 for a two-camera session (manifest ``cameras``), else 1."""
        if self.session is None:
            return 1
        from fringescan.processing.stereo import is_two_camera_manifest

        return 2 if is_two_camera_manifest(self.session.manifest) else 1

    def _show_camera_box(self) -> None:
        two = self.n_cameras == 2
        self.camera_label.setVisible(two)
        self.camera.setVisible(two)
        self.hist2.setVisible(two and self.camera.currentIndex() == BOTH)
        self.frame.setToolTip("frame index within the view, per camera (capture order)" if two
                              else "frame index within the view (capture order)")

    def set_session(self, path: str | os.PathLike | None) -> None:
        """Show frames of the session at ``path`` (None clears)."""
        from fringescan.processing.session import Session

        same = (path is not None and self.session is not None
                and Path(path).resolve() == self.session.root.resolve())
        self.session = Session.open(path) if path else None
        if not same:
            self.maps = {}
            self.camera2_maps = {}
        self._show_camera_box()
        if self.session is not None and self.session.views:
            keep = same and self.view in self.session.view_indices
            self.set_view(self.view if keep else int(self.session.views[0]["index"]))
        else:
            self.view = None
            self.refresh()

    def _frame_indices(self, view: int, camera: int) -> list[int]:
        """Indices into the view's ``frames`` of one camera's frames (all, for one camera)."""
        frames = self.session._view(view)["frames"]
        if self.n_cameras == 1:
            return list(range(len(frames)))
        return [k for k, f in enumerate(frames) if f.get("camera") == camera]

    def set_view(self, view: int) -> None:
        """Show view ``view`` of the session."""
        self.view = view
        if self.session is not None:
            try:
                n = max(len(self._frame_indices(view, c)) for c in range(self.n_cameras))
            except ValueError:
                n = 1
            self.frame.setRange(0, max(n - 1, 0))
        self.refresh()

    def set_maps(self, view: int, maps: Mapping[str, Any], camera: int | None = None) -> None:
        """Attach a processed view's maps (``wrapped``, ``unwrapped``, ``modulation``, ``mask``).

        ``camera`` (0 or 1) says whose they are in a two-camera session; a
        ``maps`` holding ``cameras`` (a list of two such dicts, camera 1 first)
        attaches both at once. Without either they are camera 1's (a one-camera
        session's).
        """
        if camera is None and "cameras" in maps:
            for cam, m in enumerate(maps["cameras"]):
                if m:
                    self.set_maps(view, m, camera=cam)
            return
        if camera not in (None, 0, 1):
            raise ValueError(f"camera must be 0 or 1 (camera 1 or 2), got {camera!r}")
        (self.camera2_maps if camera == 1 else self.maps)[int(view)] = dict(maps)
        if view == self.view:
            self.refresh()

    def shown_cameras(self) -> list[int]:
        """The cameras shown now: ``[0]`` for one camera, ``[c]`` or ``[0, 1]`` for two."""
        if self.n_cameras == 1:
            return [0]
        i = self.camera.currentIndex()
        return [0, 1] if i == BOTH else [max(i, 0)]

    def _camera_array(self, camera: int) -> tuple[np.ndarray | None, str]:
        """The chosen kind's array of one camera, and its caption."""
        kind = self.kind.currentText()
        two = self.n_cameras == 2
        who = f"view {self.view}" + (f" camera {camera + 1}" if two else "")
        if kind == "raw frame":
            if self.session is None:
                return None, "no session"
            from fringescan.processing.session import read_image

            i = int(self.frame.value())
            indices = self._frame_indices(self.view, camera)
            if i >= len(indices):
                return None, f"{who} has no frame {i}"
            k = indices[i]
            try:
                path = self.session.frame_path(self.view, k)
            except (ValueError, IndexError):
                return None, f"{who} has no frame {i}"
            if not path.is_file():
                return None, f"{who} frame {i} is not captured yet"
            spec = self.session._view(self.view)["frames"][k]
            label = spec["kind"] + (f" P={spec['period_px']:g} px step {spec['step']}"
                                    if spec["kind"] == "fringe" else "")
            return read_image(path), f"{who} frame {i}: {label} ({path.name})"
        maps = (self.camera2_maps if camera == 1 else self.maps).get(self.view, {})
        key = _MAP_KEYS[kind]
        if key not in maps:
            if two and key == "height":
                return None, (f"{who}: a two-camera view has no height map (its depth is the "
                              "cloud in the 3D view)")
            return None, f"{who}: no {kind} yet (process the view)"
        arr = maps[key]
        note = ""
        if key in ("wrapped", "modulation") and "mask" in maps:
            # invalid pixels (no fringe contrast, shadow, saturation) as NaN, drawn black
            arr = np.where(maps["mask"], arr, np.nan)
            note = "; invalid pixels black"
        return arr, f"{who}: {kind}" + (f" ({_UNITS[kind]})" if _UNITS[kind] else "") + note

    def _bit_depth(self, camera: int) -> int:
        if self.n_cameras == 2:
            return int(self.session.manifest["cameras"][camera]["bit_depth"])
        return int(self.session.camera_bit_depth)

    def showEvent(self, event: Any) -> None:  # noqa: D102
        super().showEvent(event)
        if self._dirty:
            self.refresh()

    def refresh(self) -> None:
        """Redraw the image, histogram and profile for the current selection.

        While the views are hidden this only marks them for a redraw when shown
        (reading and histogramming a 1280 x 1024 frame takes ~0.1 s).
        """
        if not self.isVisible():
            self._dirty = True
            return
        self._dirty = False
        self._show_camera_box()
        if self.view is None:
            self.caption.setText("no view")
            self._clear()
            return
        cams = self.shown_cameras()
        got = [self._camera_array(c) for c in cams]
        self.caption.setText("; ".join(c for _, c in got)
                             + ("; camera 1 left, camera 2 right" if len(cams) == 2 else ""))
        self.shown = {c: np.asarray(a) for c, (a, _) in zip(cams, got, strict=True)
                      if a is not None}
        if not self.shown:
            self._clear()
            return
        kind = self.kind.currentText()
        if kind == "raw frame":
            self._draw_raw(cams)
        elif len(cams) == 1:  # as it always was: the map itself, bool for the mask
            arr = self.shown[cams[0]]
            self.current = arr
            if kind == "mask":
                self.canvas.set_image(np.where(arr, 255, 0).astype(np.uint8))
            else:
                self.canvas.set_image(to_display_image(arr))
        else:
            arrays = [self.shown.get(c) for c in cams]
            if kind == "mask":
                arrays = [None if a is None else np.where(a, 1.0, 0.0) for a in arrays]
            arrays = [np.full(self._blank_shape(c), np.nan) if a is None else
                      np.asarray(a, dtype=np.float64) for c, a in zip(cams, arrays, strict=True)]
            values = side_by_side(*arrays)
            self.current = values
            if kind == "mask":
                self.canvas.set_image(np.where(values == 1.0, 255, 0).astype(np.uint8))
            else:  # both cameras on one scale: equal phase, equal gray
                self.canvas.set_image(to_display_image(values))
        if self.canvas.line is not None:
            self.set_profile(*self.canvas.line)

    def _blank_shape(self, camera: int) -> tuple[int, int]:
        """A camera's image shape, for the black half when only the other one has data."""
        if self.session is not None and self.n_cameras == 2:
            c = self.session.manifest["cameras"][camera]
            return int(c["height"]), int(c["width"])
        return next(iter(self.shown.values())).shape[:2]

    def _clear(self) -> None:
        self.current = None
        self.shown = {}
        self.canvas.set_image(np.zeros((8, 8), np.uint8))

    def _draw_raw(self, cams: list[int]) -> None:
        """Raw frames: gray, saturated pixels red; one histogram per shown camera."""
        rgbs, values = [], []
        self.saturated_by_camera = {}
        plots = [self.hist, self.hist2]
        for slot, cam in enumerate(cams):
            arr = self.shown.get(cam)
            if arr is None:
                shape = self._blank_shape(cam)
                rgbs.append(np.zeros(shape + (3,), np.uint8))
                values.append(np.full(shape, np.nan))
                plots[slot].set_bars(np.zeros(1), np.zeros(0), [], note="no frame")
                continue
            bits = self._bit_depth(cam)
            top = 2**bits - 1
            gray = to_display_image(arr, 0, top)
            rgb = np.repeat(gray[..., None], 3, axis=2)
            rgb[arr >= top] = (255, 0, 0)  # saturated pixels in red, as in the histogram
            rgbs.append(rgb)
            values.append(arr)  # side by side: float with the NaN gap
            counts, edges, sat, frac = frame_histogram(arr, bits, bins=256)
            self.saturated_by_camera[cam] = frac
            who = f"camera {cam + 1}'s " if self.n_cameras == 2 else "the "
            plots[slot].title = f"histogram of {who}raw frame"
            plots[slot].set_bars(edges, counts, ["#d01010" if s else "#4060a0" for s in sat],
                                 note=f"saturated {100 * frac:.3f} %")
        # the first shown camera's share (the only one of a one-camera session)
        self.saturated = self.saturated_by_camera.get(cams[0], 0.0)
        if len(cams) == 1:
            self.current = values[0]
            gray = rgbs[0][..., 1].copy()
            self.canvas.set_image(gray, rgbs[0])
        else:
            self.current = side_by_side(*values)
            rgb = side_by_side(*rgbs, fill=0)
            self.canvas.set_image(rgb[..., 1].copy(), rgb)

    def set_profile(self, start: tuple[float, float], end: tuple[float, float]) -> None:
        """Profile of the shown map between two (u, v) pixels, and its spectrum."""
        from fringescan.processing.analysis import line_profile, noise_spectrum

        if self.current is None:
            return
        img = np.asarray(self.current, dtype=np.float64)
        self.canvas.line = (tuple(start), tuple(end))
        self.canvas.update()
        d, values = line_profile(img, tuple(start), tuple(end))
        self.profile = (d, values)
        unit = _UNITS[self.kind.currentText()]
        self.profile_plot.ylabel = unit or "value"
        self.profile_plot.set_line(d, values)
        try:
            f, a = noise_spectrum(values)
        except ValueError as exc:  # too few valid samples on the line
            self.spectrum = None
            self.spectrum_plot.set_line(np.zeros(0), np.zeros(0), note=str(exc)[:60])
            return
        self.spectrum = (f, a)
        self.spectrum_plot.set_line(f[1:], a[1:])
