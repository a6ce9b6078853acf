"""A cutting plane for the 3D viewport, with the cross-section profile drawn in 2D.

:class:`SectionTool` cuts everything the :class:`~fringescan.app.viewport.Viewport`
shows by a plane: meshes exactly (:func:`~fringescan.processing.section.mesh_section`),
clouds as a slab of a chosen thickness projected onto the plane
(:func:`~fringescan.processing.section.cloud_section`). The plane's normal is
the scene's x, y or z axis or the camera's view direction; its offset is the
signed distance from the world origin along the normal, ``X . n = offset``
(mm), within the span of what is shown. The section is drawn in the 3D view as
a red actor ``"section"`` (and a translucent ``"section_plane"``); neither
enters the viewport's datasets, so exports and picking ignore them. The
profile is drawn beside it in plane coordinates ``(u, v)`` mm, equal aspect,
origin at the foot of the scene's centre on the plane, with its total length,
extent and number of points.

Dragging the offset slider coalesces the changes with a 50 ms single-shot
timer: at most one section and one render per 50 ms. The sectioning is
vectorised numpy (a 330k-triangle mesh in 10-20 ms), so it runs on the GUI
thread; the render of the scene costs more than the cut.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, QTimer
from PySide6.QtGui import QColor, QFont, QPainter, QPen, QPolygonF
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QHBoxLayout,
    QLabel,
    QSlider,
    QVBoxLayout,
    QWidget,
)

from fringescan.processing.section import Section, cloud_section, merge_sections, mesh_section

__all__ = ["NORMALS", "ProfilePlot", "SectionTool", "nice_step"]

NORMALS = ("x", "y", "z", "view direction")
_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0.0, 1, 0]), "z": np.array([0.0, 0, 1])}
_SLIDER_STEPS = 1000
_DEBOUNCE_MS = 50
_SCENE_MS = 100  # after the viewport's content changes, recompute once it is quiet this long
_MAX_PLOT_POINTS = 50_000  # cloud points drawn in the 2D profile (evenly subsampled beyond)
SECTION_COLOUR = "#e00000"


def nice_step(span: float, ticks: int = 5) -> float:
    """A 1, 2 or 5 times a power of ten step giving about ``ticks`` ticks over ``span``.

    Examples
    --------
    >>> nice_step(100.0), nice_step(7.3), nice_step(0.0)
    (20.0, 2.0, 1.0)
    """
    if not np.isfinite(span) or span <= 0:
        return 1.0
    raw = span / max(int(ticks), 1)
    p = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if raw <= m * p * (1 + 1e-9):
            return float(m * p)
    return float(10 * p)


class ProfilePlot(QWidget):
    """The section profile in plane coordinates ``(u, v)`` mm, equal aspect, drawn with QPainter.

    Lines (mesh sections) are drawn as polylines, cloud sections as dots.
    """

    margins = (52, 12, 22, 34)  # left, right, top, bottom, px

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.lines: list[np.ndarray] = []
        self.points = np.zeros((0, 2))
        self.note = ""
        self.title = "section profile"
        self.setMinimumSize(200, 160)  # the tool's dock scrolls; the plot may be small

    def set_profile(self, lines: Sequence[np.ndarray], points: np.ndarray,
                    note: str = "") -> None:
        """Show polylines ``(K, 2)`` and points ``(N, 2)`` in mm."""
        self.lines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines]
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(pts) > _MAX_PLOT_POINTS:
            pts = pts[:: int(np.ceil(len(pts) / _MAX_PLOT_POINTS))]
        self.points = pts
        self.note = note
        self.update()

    def data_bounds(self) -> np.ndarray | None:
        """``[u_min, v_min, u_max, v_max]`` of what is drawn, mm; None when empty."""
        arrays = [p for p in self.lines if len(p)] + ([self.points] if len(self.points) else [])
        if not arrays:
            return None
        a = np.concatenate(arrays)
        return np.concatenate([a.min(axis=0), a.max(axis=0)])

    def _frame(self) -> tuple[QRectF, float, float, float] | None:
        """Plot rectangle, scale (px per mm, the same on both axes) and the centre in mm."""
        b = self.data_bounds()
        left, right, top, bottom = self.margins
        rect = QRectF(left, top, self.width() - left - right, self.height() - top - bottom)
        if b is None or rect.width() <= 0 or rect.height() <= 0:
            return None
        du, dv = max(b[2] - b[0], 1e-6), max(b[3] - b[1], 1e-6)
        span = max(du, dv)
        du, dv = max(du, 1e-3 * span), max(dv, 1e-3 * span)  # a straight profile stays visible
        scale = 0.92 * min(rect.width() / du, rect.height() / dv)
        return rect, float(scale), float((b[0] + b[2]) / 2), float((b[1] + b[3]) / 2)

    def to_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Plane coordinates ``(..., 2)`` mm to widget pixels ``(..., 2)`` (v upwards)."""
        f = self._frame()
        a = np.asarray(uv, dtype=np.float64)
        if f is None:
            return np.full(a.shape, np.nan)
        rect, s, cu, cv = f
        x = rect.center().x() + (a[..., 0] - cu) * s
        y = rect.center().y() - (a[..., 1] - cv) * s
        return np.stack([x, y], axis=-1)

    def paintEvent(self, event: Any) -> None:  # noqa: D102
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing, True)
        p.fillRect(self.rect(), QColor("#ffffff"))
        p.setFont(QFont("Sans", 8))
        left, right, top, bottom = self.margins
        rect = QRectF(left, top, self.width() - left - right, self.height() - top - bottom)
        p.setPen(QColor("#000000"))
        title = p.fontMetrics().elidedText(self.title, Qt.ElideRight, max(int(self.width()) - 4,
                                                                        20))
        p.drawText(QRectF(0, 2, self.width(), top - 4), int(Qt.AlignCenter), title)
        p.drawText(QRectF(left, self.height() - 15, rect.width(), 14), int(Qt.AlignCenter),
                   "u (mm)")
        p.save()
        p.translate(11, top + rect.height() / 2)
        p.rotate(-90)
        p.drawText(QRectF(-rect.height() / 2, -8, rect.height(), 14), int(Qt.AlignCenter),
                   "v (mm)")
        p.restore()
        p.drawRect(rect)
        f = self._frame()
        if f is None:
            p.drawText(rect, int(Qt.AlignCenter), "no section")
            p.end()
            return
        _, s, cu, cv = f
        u0 = cu - rect.width() / 2 / s
        u1 = cu + rect.width() / 2 / s
        v0 = cv - rect.height() / 2 / s
        v1 = cv + rect.height() / 2 / s
        step = nice_step(max(u1 - u0, v1 - v0), 6)
        grid = QPen(QColor("#e4e4e4"))
        for k in np.arange(np.ceil(u0 / step), np.floor(u1 / step) + 1):
            x = rect.center().x() + (k * step - cu) * s
            p.setPen(grid)
            p.drawLine(QPointF(x, rect.top()), QPointF(x, rect.bottom()))
            p.setPen(QColor("#000000"))
            p.drawText(QRectF(x - 30, rect.bottom() + 2, 60, 12), int(Qt.AlignCenter),
                       f"{k * step:.4g}")
        for k in np.arange(np.ceil(v0 / step), np.floor(v1 / step) + 1):
            y = rect.center().y() - (k * step - cv) * s
            p.setPen(grid)
            p.drawLine(QPointF(rect.left(), y), QPointF(rect.right(), y))
            p.setPen(QColor("#000000"))
            p.drawText(QRectF(0, y - 6, left - 4, 12), int(Qt.AlignRight | Qt.AlignVCenter),
                       f"{k * step:.4g}")
        p.setClipRect(rect)
        pen = QPen(QColor(SECTION_COLOUR))
        pen.setWidthF(1.6)
        p.setPen(pen)
        for line in self.lines:
            px = self.to_pixels(line)
            p.drawPolyline(QPolygonF([QPointF(x, y) for x, y in px.tolist()]))
        if len(self.points):
            pen.setWidthF(2.5)
            p.setPen(pen)
            px = self.to_pixels(self.points).tolist()
            p.drawPoints(QPolygonF([QPointF(x, y) for x, y in px]))
        p.setClipping(False)
        if self.note:
            p.setPen(QColor("#000000"))
            p.drawText(QRectF(rect.left() + 4, rect.top() + 2, rect.width() - 8, 14),
                       int(Qt.AlignLeft), self.note)
        p.end()


class SectionTool(QWidget):
    """A cutting plane through what ``viewport`` shows, with its 2D profile and figures.

    Parameters
    ----------
    viewport : fringescan.app.viewport.Viewport
    parent : QWidget, optional
    """

    def __init__(self, viewport: Any, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.viewport = viewport
        self._section: Section | None = None
        self._parts: dict[str, Section] = {}
        self._custom_normal: np.ndarray | None = None
        self._view: tuple[np.ndarray, np.ndarray] | None = None  # normal, up of the camera
        self._range = (-100.0, 100.0)
        self._triangles: dict[str, tuple[tuple[int, int, int], np.ndarray, np.ndarray]] = {}
        self._scene_key: tuple = ()
        self._points_cache: tuple[tuple, np.ndarray, np.ndarray] | None = None
        self.last_time_ms = 0.0  # the cut of the last update, ms
        self.last_update_ms = 0.0  # the whole last update: cut, chaining, 2D and 3D drawing

        self.enabled_box = QCheckBox("show section")
        self.enabled_box.toggled.connect(self.set_enabled)
        self.plane_box = QCheckBox("show plane")
        self.plane_box.setChecked(True)
        self.plane_box.toggled.connect(lambda *_: self._schedule())
        self.normal_box = QComboBox()
        self.normal_box.addItems(list(NORMALS))
        self.normal_box.setCurrentText("z")
        self.normal_box.setToolTip("plane normal: a scene axis or the camera's view direction "
                                   "(taken when chosen)")
        self.normal_box.activated.connect(self._normal_chosen)
        self.slider = QSlider(Qt.Horizontal)
        self.slider.setRange(0, _SLIDER_STEPS)
        self.slider.valueChanged.connect(self._slider_moved)
        self.offset = QDoubleSpinBox()
        self.offset.setDecimals(3)
        self.offset.setSuffix(" mm")
        self.offset.setKeyboardTracking(False)
        self.offset.setToolTip("plane offset along the normal from the world origin: X . n")
        self.offset.valueChanged.connect(self._offset_typed)
        self._offset = 0.0  # exact; the spin box shows it rounded to 3 decimals
        self.thickness = QDoubleSpinBox()
        self.thickness.setDecimals(3)
        self.thickness.setRange(0.001, 1000.0)
        self.thickness.setValue(1.0)
        self.thickness.setSuffix(" mm")
        self.thickness.setToolTip("slab thickness for point clouds")
        self.thickness.valueChanged.connect(lambda *_: self._schedule())
        self.plot = ProfilePlot()
        self.readout = QLabel("section off")
        self.readout.setWordWrap(True)

        form = QFormLayout()
        form.addRow("normal", self.normal_box)
        row = QHBoxLayout()
        row.addWidget(self.slider, 1)
        row.addWidget(self.offset)
        form.addRow("offset", row)
        form.addRow("cloud slab", self.thickness)
        checks = QHBoxLayout()
        checks.addWidget(self.enabled_box)
        checks.addWidget(self.plane_box)
        checks.addStretch(1)
        layout = QVBoxLayout(self)
        layout.addLayout(checks)
        layout.addLayout(form)
        layout.addWidget(self.plot, 1)
        layout.addWidget(self.readout)

        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(_DEBOUNCE_MS)
        self._timer.timeout.connect(self.update_section)
        # The viewport says when what it shows changes; a burst of changes (a session's
        # views arriving one by one) gives one recomputation.
        self._scene_timer = QTimer(self)
        self._scene_timer.setSingleShot(True)
        self._scene_timer.setInterval(_SCENE_MS)
        self._scene_timer.timeout.connect(self._check_scene)
        viewport.contents_changed.connect(self._scene_signal)
        self._set_range(self._compute_range(self.normal()), keep=False)

    # ----------------------------------------------------------------- public API
    def section(self) -> Section | None:
        """The last section (all shown datasets merged), or None before the first."""
        return self._section

    def sections(self) -> dict[str, Section]:
        """The last section of each shown dataset, by its viewport name."""
        return dict(self._parts)

    def is_enabled(self) -> bool:
        """Whether the section is shown."""
        return self.enabled_box.isChecked()

    def set_enabled(self, on: bool) -> None:
        """Show (compute and draw) or hide the section."""
        on = bool(on)
        if self.enabled_box.isChecked() != on:
            self.enabled_box.setChecked(on)  # comes back here through toggled
            return
        if on:
            self._scene_key = self._current_scene_key()
            self._set_range(self._compute_range(self.normal()), keep=True)
            self.update_section()
        else:
            self._timer.stop()
            self._scene_timer.stop()
            self._remove_actors(render=True)
            self.plot.set_profile([], np.zeros((0, 2)))
            self.readout.setText("section off")

    def normal(self) -> np.ndarray:
        """The plane's unit normal."""
        mode = self.normal_box.currentText()
        if mode in _AXES:
            return _AXES[mode].copy()
        if mode == "view direction":
            if self._view is None:
                self._view = self._camera_direction()
            return self._view[0].copy()
        assert self._custom_normal is not None
        return self._custom_normal.copy()

    def offset_mm(self) -> float:
        """The plane's offset ``X . n`` (mm)."""
        return self._offset

    def offset_range(self) -> tuple[float, float]:
        """Span of ``X . n`` over what is shown (mm): the offset's range."""
        return self._range

    def set_plane(self, normal: str | Sequence[float] | np.ndarray, offset_mm: float) -> None:
        """Put the plane at ``X . n = offset_mm`` and recompute now (when enabled).

        Parameters
        ----------
        normal : "x", "y", "z", "view direction" (or "view"), or a 3-vector
            A vector is normalised; "view direction" takes the camera's.
        offset_mm : float
            Widens the offset range when outside the span of what is shown.
        """
        if isinstance(normal, str):
            mode = "view direction" if normal == "view" else normal
            if mode not in NORMALS:
                raise ValueError(f"normal must be one of {NORMALS} or a 3-vector, got {normal!r}")
            if mode == "view direction":
                self._view = self._camera_direction()
            self.normal_box.setCurrentText(mode)
        else:
            n = np.asarray(normal, dtype=np.float64).reshape(-1)
            if n.shape != (3,) or not np.isfinite(n).all() or not np.linalg.norm(n) > 0:
                raise ValueError(f"normal must be a finite non-zero 3-vector, got {normal!r}")
            self._custom_normal = n / np.linalg.norm(n)
            if self.normal_box.findText("custom") < 0:
                self.normal_box.addItem("custom")
            self.normal_box.setCurrentText("custom")
        lo, hi = self._compute_range(self.normal())
        off = float(offset_mm)
        if not np.isfinite(off):
            raise ValueError(f"offset_mm must be finite, got {offset_mm!r}")
        self._set_range((min(lo, off), max(hi, off)), keep=False, value=off)
        if self.is_enabled():
            self.update_section()

    def refresh(self) -> None:
        """Recompute after the viewport's content changed.

        The tool also does this by itself while enabled, 0.1 s after the
        viewport's ``contents_changed`` (when the shown datasets, their sizes or
        visibility changed).
        """
        self._scene_key = self._current_scene_key()
        self._set_range(self._compute_range(self.normal()), keep=True)
        if self.is_enabled():
            self.update_section()

    # ----------------------------------------------------------------- geometry
    def _camera_direction(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.viewport.plotter
        if p is None:
            return _AXES["z"].copy(), np.array([0.0, -1.0, 0.0])
        pos, focal, up = (np.asarray(a, dtype=np.float64) for a in p.camera_position)
        n = focal - pos
        if not np.linalg.norm(n) > 0:
            return _AXES["z"].copy(), np.array([0.0, -1.0, 0.0])
        n /= np.linalg.norm(n)
        up = up - n * float(up @ n)
        if not np.linalg.norm(up) > 1e-9:
            up = np.array([0.0, -1.0, 0.0]) if abs(n[1]) < 0.999 else np.array([0.0, 0, 1])
        return n, up / np.linalg.norm(up)

    def _up(self) -> np.ndarray | None:
        if self.normal_box.currentText() == "view direction" and self._view is not None:
            return self._view[1]
        return None  # plane_basis's default: -y up (z up for a y normal)

    def _shown(self) -> list[tuple[str, Any, str]]:
        """``(name, dataset, kind)`` of what the viewport shows (hidden actors left out)."""
        kinds = getattr(self.viewport, "_kinds", {})
        actors = self.viewport.plotter.renderer.actors if self.viewport.plotter is not None \
            else {}
        out = []
        for name in self.viewport.actor_names():
            actor = actors.get(name)
            if actor is not None and not actor.GetVisibility():
                continue  # e.g. view clouds hidden under a model
            ds = self.viewport.dataset(name)
            kind = kinds.get(name)
            if kind is None:  # infer: a surface has polygons
                kind = "mesh" if getattr(ds, "n_faces_strict", 0) else "cloud"
            out.append((name, ds, kind))
        return out

    def _current_scene_key(self) -> tuple:
        return tuple((name, id(ds), int(ds.n_points), kind) for name, ds, kind in self._shown())

    def _all_points(self) -> np.ndarray:
        """Every shown point (cached until the viewport shows something else)."""
        return self._scene_points()[0]

    def _scene_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Every shown point and the centre of their bounding box (cached per scene)."""
        key = self._current_scene_key()
        if self._points_cache is None or self._points_cache[0] != key:
            parts = [np.asarray(ds.points, dtype=np.float64) for _, ds, _ in self._shown()
                     if ds.n_points]
            pts = np.concatenate(parts) if parts else np.zeros((0, 3))
            if len(pts):
                centre = (np.nanmin(pts, axis=0) + np.nanmax(pts, axis=0)) / 2
            else:
                centre = np.array([0.0, 0.0, 1100.0])  # the working distance, as the viewport
            self._points_cache = (key, pts, centre)
        return self._points_cache[1], self._points_cache[2]

    def _centre(self) -> np.ndarray:
        return self._scene_points()[1]

    def _compute_range(self, n: np.ndarray) -> tuple[float, float]:
        pts = self._all_points()
        if not len(pts):
            c = float(self._centre() @ n)
            return c - 100.0, c + 100.0
        d = pts @ n
        lo, hi = float(np.nanmin(d)), float(np.nanmax(d))
        if hi - lo < 1e-6:
            lo, hi = lo - 1.0, hi + 1.0
        return lo, hi

    def _set_range(self, rng: tuple[float, float], keep: bool, value: float | None = None
                   ) -> None:
        lo, hi = rng
        self._range = (lo, hi)
        old = self._offset
        self.offset.blockSignals(True)
        self.slider.blockSignals(True)
        self.offset.setRange(lo, hi)
        self.offset.setSingleStep(nice_step(hi - lo, 100))
        if value is not None:
            new = value
        elif keep and lo <= old <= hi and self._section is not None:
            new = old
        else:
            new = (lo + hi) / 2
        self._offset = float(new)
        self.offset.setValue(new)
        self.slider.setValue(self._to_slider(new))
        self.offset.blockSignals(False)
        self.slider.blockSignals(False)

    def _to_slider(self, off: float) -> int:
        lo, hi = self._range
        return int(round((off - lo) / (hi - lo) * _SLIDER_STEPS)) if hi > lo else 0

    def _plane(self) -> tuple[np.ndarray, np.ndarray]:
        """Origin (the foot of the scene centre) and unit normal of the plane."""
        n = self.normal()
        c = self._centre()
        return c + (self.offset_mm() - float(c @ n)) * n, n

    def _mesh_arrays(self, name: str, ds: Any) -> tuple[np.ndarray, np.ndarray]:
        key = (id(ds), int(ds.n_points), int(ds.n_cells))
        hit = self._triangles.get(name)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
        surf = ds if hasattr(ds, "triangulate") and hasattr(ds, "faces") else ds.extract_surface()
        tri = surf if getattr(surf, "is_all_triangles", False) else surf.triangulate()
        faces = np.asarray(tri.faces)
        if faces.size % 4 == 0 and (faces.size == 0 or np.all(faces[::4] == 3)):
            f = faces.reshape(-1, 4)[:, 1:]
        else:  # mixed cells left (lines, vertices): keep the triangles
            f = _triangles_from_cells(faces)
        v = np.asarray(tri.points, dtype=np.float64)
        self._triangles[name] = (key, v, f)
        return v, f

    # ----------------------------------------------------------------- updates
    def _schedule(self) -> None:
        # Coalesce: while dragging, one update per 50 ms with the latest value.
        if self.is_enabled() and not self._timer.isActive():
            self._timer.start()

    def _slider_moved(self, k: int) -> None:
        lo, hi = self._range
        self._offset = lo + (hi - lo) * k / _SLIDER_STEPS
        self.offset.blockSignals(True)
        self.offset.setValue(self._offset)
        self.offset.blockSignals(False)
        self._schedule()

    def _offset_typed(self, value: float) -> None:
        self._offset = float(value)
        self.slider.blockSignals(True)
        self.slider.setValue(self._to_slider(value))
        self.slider.blockSignals(False)
        self._schedule()

    def _normal_chosen(self, index: int) -> None:
        if self.normal_box.itemText(index) == "view direction":
            self._view = self._camera_direction()
        self._set_range(self._compute_range(self.normal()), keep=False)
        self._schedule()

    def _scene_signal(self, *_: Any) -> None:
        if self.is_enabled():
            self._scene_timer.start()

    def _check_scene(self) -> None:
        if self.is_enabled() and self._current_scene_key() != self._scene_key:
            self.refresh()

    def update_section(self) -> Section | None:
        """Cut every shown dataset now, draw the section in 3D and 2D (one render)."""
        self._timer.stop()
        if not self.is_enabled():
            return None
        t0 = time.perf_counter()
        origin, n = self._plane()
        up = self._up()
        parts: dict[str, Section] = {}
        shown = self._shown()
        for name in set(self._triangles) - {name for name, _, _ in shown}:
            del self._triangles[name]  # no longer shown
        for name, ds, kind in shown:
            if kind == "mesh":
                v, f = self._mesh_arrays(name, ds)
                parts[name] = mesh_section(v, f, origin, n, up=up)
            else:
                parts[name] = cloud_section(np.asarray(ds.points), origin, n,
                                            float(self.thickness.value()), up=up)
        sec = (merge_sections(list(parts.values())) if parts else
               cloud_section(np.zeros((0, 3)), origin, n, float(self.thickness.value()), up=up))
        self.last_time_ms = 1000 * (time.perf_counter() - t0)
        self._parts, self._section = parts, sec
        self._draw_2d(sec)
        self._draw_3d(sec)
        self.last_update_ms = 1000 * (time.perf_counter() - t0)
        return sec

    def _draw_2d(self, sec: Section) -> None:
        lines = []
        for part in self._parts.values():
            if part.kind == "mesh":
                lines += part.polylines(plane=True)
        pts = np.concatenate([p.uv for p in self._parts.values() if p.kind == "cloud"]
                             or [np.zeros((0, 2))])
        n = sec.normal
        self.plot.title = (f"section  n = ({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}),  "
                           f"offset {self.offset_mm():.3f} mm")
        self.plot.set_profile(lines, pts)
        w, h = sec.extent_mm()
        text = (f"length {sec.length_mm():.3f} mm · extent {w:.3f} × {h:.3f} mm · "
                f"{sec.n_points} points")
        if sec.n_segments:
            text += (f" ({sec.n_segments} segments, {len(lines)} "
                     f"polyline{'s' if len(lines) != 1 else ''})")
        self.readout.setText(text + f" · cut in {self.last_time_ms:.1f} ms")

    def _remove_actors(self, render: bool) -> None:
        p = self.viewport.plotter
        if p is None:
            return
        for name in ("section", "section_plane"):
            if name in p.renderer.actors:
                p.remove_actor(name, render=False)
        if render:
            p.render()

    def _draw_3d(self, sec: Section) -> None:
        import pyvista as pv

        p = self.viewport.ensure_interactor()
        if not sec.n_points and not sec.n_segments:
            self._remove_actors(render=False)
        else:
            # segments as 2-point lines, cloud points as vertices, in one red actor
            seg_pts = sec.segments.reshape(-1, 3)
            cloud_pts = np.concatenate([s.points for s in self._parts.values()
                                        if s.kind == "cloud"] or [np.zeros((0, 3))])
            pts = np.concatenate([seg_pts, cloud_pts])
            k = len(seg_pts)
            kw: dict[str, Any] = {}
            if sec.n_segments:
                i = np.arange(0, k, 2)
                kw["lines"] = np.column_stack([np.full(len(i), 2), i, i + 1]).ravel()
            if len(cloud_pts):
                j = np.arange(k, len(pts))
                kw["verts"] = np.column_stack([np.ones(len(j), np.int64), j]).ravel()
            actor = pv.PolyData(pts, **kw)
            p.add_mesh(actor, name="section", color=SECTION_COLOUR, line_width=3.0,
                       render_lines_as_tubes=True, point_size=5.0,
                       render_points_as_spheres=False, pickable=False,
                       reset_camera=False, render=False, show_scalar_bar=False)
        if self.plane_box.isChecked():
            allp = self._all_points()
            size = 1.2 * max(float(np.ptp(allp, axis=0).max()) if len(allp) else 200.0, 1.0)
            plane = pv.Plane(center=sec.origin, direction=sec.normal, i_size=size, j_size=size)
            p.add_mesh(plane, name="section_plane", color="#4a90d9", opacity=0.18,
                       pickable=False, reset_camera=False, render=False,
                       show_scalar_bar=False)
        elif "section_plane" in p.renderer.actors:
            p.remove_actor("section_plane", render=False)
        p.render()


def _triangles_from_cells(cells: np.ndarray) -> np.ndarray:
    """The triangles of a VTK cell array ``[n, i0, .., i_{n-1}, n, ...]`` (others skipped)."""
    out = []
    i = 0
    cells = np.asarray(cells)
    while i < len(cells):
        m = int(cells[i])
        if m == 3:
            out.append(cells[i + 1:i + 4])
        i += m + 1
    return np.asarray(out, dtype=np.int64).reshape(-1, 3)
