"""Editing and measuring in the 3D view: crop box, lasso eraser, base plane, markers, deviation.

:class:`EditTools` is a panel bound to a :class:`~fringescan.app.viewport.Viewport`.
The edits themselves are data (:mod:`fringescan.processing.cloud_edit`), kept
in order, written to the session's ``model/edits.json`` after each change and
applied by ``fringescan mesh`` too, so what the window shows cut away is what
the mesh leaves out. The shown clouds are the window's thinned copies (at most
:func:`~fringescan.app.viewport.display_budget` points); the counts it reports
are of those, the CLI applies the same edits to every point.

Measuring: markers on picked points (right click with "Marker" on) labelled
with their coordinates, the distance between the last two markers, and a
deviation colour map: the view clouds against the shown mesh, or the shown
mesh (or clouds) against a reference mesh loaded from a file, in mm with a
symmetric scale.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QEvent, Qt, Signal
from PySide6.QtWidgets import (
    QFileDialog,
    QGridLayout,
    QLabel,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from fringescan.processing import cloud_edit as ce

__all__ = ["EditTools"]

_DESCRIBE = {"crop": "crop box", "erase": "lasso erase", "plane": "base plane removed"}


class EditTools(QWidget):
    """Crop, erase, base-plane removal, markers, distance and deviation for a viewport.

    Signals
    -------
    edits_changed(object)
        The list of edits after a change (also written to the session).
    measured(str)
        A line describing the last measurement (distance, deviation statistics).
    """

    edits_changed = Signal(object)
    measured = Signal(str)

    def __init__(self, viewport: Any, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.viewport = viewport
        self.session_path: Path | None = None
        self.edits: list[dict] = []
        self._originals: dict[str, tuple[np.ndarray, dict]] = {}
        self._box_widget: Any = None
        self._lasso: list[tuple[float, float]] | None = None
        self._lasso_on = False
        self._filter_installed = False
        self.reference: tuple[np.ndarray, np.ndarray, str] | None = None
        self.last_deviation: np.ndarray | None = None

        def button(text: str, tip: str, slot: Any, checkable: bool = False) -> QPushButton:
            b = QPushButton(text)
            b.setToolTip(tip)
            b.setCheckable(checkable)
            (b.toggled if checkable else b.clicked).connect(slot)
            return b

        self.crop_button = button("Crop box", "show a box around the clouds: drag its faces, "
                                  "then Apply crop keeps what is inside", self._toggle_box, True)
        self.apply_crop_button = button("Apply crop", "keep only the points inside the box",
                                        self.apply_crop)
        self.lasso_button = button("Lasso erase", "draw around points with the left mouse "
                                   "button: they are erased through the whole depth",
                                   self._toggle_lasso, True)
        self.plane_button = button("Remove base plane", "find the plane the object stands on "
                                   "and remove it and everything below (1 mm margin)",
                                   self.remove_base_plane)
        self.undo_button = button("Undo edit", "remove the last edit", self.undo)
        self.marker_button = button("Marker", "right-click points to place numbered markers",
                                    lambda *_: None, True)
        self.distance_button = button("Distance", "the distance between the last two markers",
                                      self.measure_distance)
        self.clear_button = button("Clear markers", "remove every marker and distance line",
                                   self.viewport.clear_markers)
        self.deviation_button = button("Deviation map", "colour by the signed distance (mm): "
                                       "the views against the mesh, or against a loaded "
                                       "reference mesh", self.show_deviation)
        self.reference_button = button("Load reference...", "a reference mesh (PLY, STL, OBJ; "
                                       "mm, model frame) for the deviation map",
                                       self._choose_reference)
        self.status = QLabel("no edits")
        self.status.setWordWrap(True)
        grid = QGridLayout()
        for i, b in enumerate((self.crop_button, self.apply_crop_button, self.lasso_button,
                               self.plane_button, self.undo_button, self.marker_button,
                               self.distance_button, self.clear_button, self.deviation_button,
                               self.reference_button)):
            grid.addWidget(b, i // 2, i % 2)  # two columns: the dock stays narrow
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(grid)
        lay.addWidget(self.status)
        viewport.clouds_shown.connect(self._clouds_arrived)
        viewport.picked.connect(self._picked)

    # ----------------------------------------------------------------- session
    def set_session(self, session_path: str | os.PathLike | None) -> None:
        """Bind to a session: its saved edits are loaded (and applied when its clouds show)."""
        self.session_path = None if session_path is None else Path(session_path)
        self._originals.clear()
        try:
            self.edits = ce.load_edits(self.session_path) if self.session_path else []
        except ce.EditError as exc:
            self.edits = []
            self.status.setText(f"edits not loaded: {exc}")
            return
        self._refresh(save=False)

    def _clouds_arrived(self, names: Any) -> None:
        self._originals.clear()
        self._capture_originals()
        if self.edits:
            self._refresh(save=False)

    def _capture_originals(self) -> None:
        vp = self.viewport
        for name in vp.actor_names():
            if vp._kinds.get(name) == "cloud" and name.startswith("view_") \
                    and name not in self._originals:
                d = vp.dataset(name)
                scal = {k: np.asarray(d.point_data[k]) for k in d.point_data.keys() if k != "z"}
                self._originals[name] = (np.asarray(d.points, dtype=np.float64).copy(), scal)

    # ----------------------------------------------------------------- edits
    def add_edit(self, edit: dict) -> None:
        """Append an edit (a :mod:`~fringescan.processing.cloud_edit` record) and apply it."""
        self.edits.append(ce._checked(edit, len(self.edits)))
        self._refresh()

    def undo(self) -> None:
        """Remove the last edit."""
        if self.edits:
            self.edits.pop()
            self._refresh()

    def counts(self) -> tuple[int, int]:
        """Shown points kept by the edits, and shown points in all (the window's thinned copy)."""
        self._capture_originals()
        total = kept = 0
        for pts, _ in self._originals.values():
            total += len(pts)
            kept += int(ce.apply_edits(pts, self.edits).sum())
        return kept, total

    def _refresh(self, save: bool = True) -> None:
        self._capture_originals()
        vp = self.viewport
        kept = total = 0
        redrawn = False
        for name, (pts, scal) in self._originals.items():
            keep = ce.apply_edits(pts, self.edits)
            kept += int(keep.sum())
            total += len(pts)
            if keep.all() and name in vp._data and vp.dataset(name).n_points == len(pts):
                continue  # drawn whole already: re-adding 12 clouds stalls the event loop
            vp.show_cloud(name, pts[keep], {k: v[keep] for k, v in scal.items()
                                            if np.asarray(v).shape[:1] == (len(pts),)},
                          render=False)
            redrawn = True
        if redrawn:
            vp.render_soon()
        what = ", ".join(_DESCRIBE[e["op"]] for e in self.edits) or "no edits"
        text = what + (f"; {kept:,} of {total:,} shown points kept" if total else "")
        if save and self.session_path is not None:
            text += self._save()
        self.status.setText(text)
        self.edits_changed.emit(list(self.edits))

    def _save(self) -> str:
        from fringescan.processing.locking import session_lock

        try:
            with session_lock(self.session_path, "fringescan gui (edits)"):
                path = ce.save_edits(self.session_path, self.edits)
        except Exception as exc:  # a busy session or a full disk: keep the edits, say so
            return f" (not saved: {exc})"
        return f" (saved in {path.parent.name}/{path.name}; `fringescan mesh` applies them)"

    # ----------------------------------------------------------------- crop box
    def _toggle_box(self, on: bool) -> None:
        p = self.viewport.ensure_interactor()
        if on and self._box_widget is None:
            c, d = self.viewport._bounds()
            self._capture_originals()
            pts = [o[0] for o in self._originals.values() if len(o[0])]
            if pts:
                allp = np.vstack(pts)
                lo, hi = allp.min(axis=0), allp.max(axis=0)
            else:
                lo, hi = c - d / 4, c + d / 4
            bounds = [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]
            self._box_widget = p.add_box_widget(lambda *_: None, bounds=bounds, factor=1.05,
                                                rotation_enabled=True, color="#d62728")
        elif not on and self._box_widget is not None:
            p.clear_box_widgets()
            self._box_widget = None
            p.render()

    def box_from_widget(self) -> dict | None:
        """The crop-box edit the box widget describes now (None when it is hidden)."""
        import vtk

        if self._box_widget is None:
            return None
        poly = vtk.vtkPolyData()
        self._box_widget.GetPolyData(poly)
        from vtk.util.numpy_support import vtk_to_numpy

        corners = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)[:8]
        # vtkBoxWidget's hexahedron: 0 (-,-,-) 1 (+,-,-) 2 (+,+,-) 3 (-,+,-) 4..7 the same at +z
        ex, ey, ez = corners[1] - corners[0], corners[3] - corners[0], corners[4] - corners[0]
        half = np.array([np.linalg.norm(ex), np.linalg.norm(ey), np.linalg.norm(ez)]) / 2
        axes = np.array([ex, ey, ez]) / (2 * half[:, None])
        # orthonormalise (the widget keeps the box rectangular; this removes rounding)
        u, _, vt = np.linalg.svd(axes)
        return ce.crop_box(corners.mean(axis=0), half, axes=u @ vt)

    def apply_crop(self) -> None:
        """Keep what is inside the box widget (or say how to get one)."""
        edit = self.box_from_widget()
        if edit is None:
            self.status.setText("press Crop box first, fit the box around the object, then "
                                "Apply crop")
            return
        self.crop_button.setChecked(False)
        self.add_edit(edit)

    # ----------------------------------------------------------------- lasso
    def _toggle_lasso(self, on: bool) -> None:
        p = self.viewport.ensure_interactor()
        self._lasso_on = bool(on)
        if on and not self._filter_installed:
            p.interactor.installEventFilter(self)
            self._filter_installed = True
        self.status.setText("draw around the points to erase with the left mouse button"
                            if on else self.status.text())

    def eventFilter(self, obj: Any, event: Any) -> bool:  # noqa: N802 - Qt's name
        """Lasso drawing on the 3D view while "Lasso erase" is on."""
        if not self._lasso_on:
            return False
        t = event.type()
        if t == QEvent.Type.MouseButtonPress and event.button() == Qt.MouseButton.LeftButton:
            pos = event.position()
            self._lasso = [(pos.x(), pos.y())]
            return True
        if t == QEvent.Type.MouseMove and self._lasso is not None:
            pos = event.position()
            self._lasso.append((pos.x(), pos.y()))
            self._draw_lasso(self._lasso)
            return True
        if t == QEvent.Type.MouseButtonRelease and self._lasso is not None:
            poly, self._lasso = self._lasso, None
            self._draw_lasso(None)
            if len(poly) >= 3:
                self.erase_polygon(poly)
            return True
        return False

    def view_projection(self) -> tuple[np.ndarray, tuple[int, int]]:
        """The 3D view's model-to-clip matrix and its size in (logical) pixels."""
        p = self.viewport.ensure_interactor()
        w = p.interactor.width()
        h = p.interactor.height()
        cam = p.renderer.GetActiveCamera()
        m = cam.GetCompositeProjectionTransformMatrix(w / max(h, 1), -1, 1)
        M = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
        return M, (w, h)

    def erase_polygon(self, polygon_px: Any) -> None:
        """Erase the points inside a polygon drawn on the 3D view (widget pixels, y down)."""
        M, size = self.view_projection()
        self.add_edit(ce.lasso(polygon_px, M, size))

    def _draw_lasso(self, pts: list[tuple[float, float]] | None) -> None:
        import vtk

        p = self.viewport.plotter
        if p is None:
            return
        old = getattr(self, "_lasso_actor", None)
        if old is not None:
            p.renderer.RemoveViewProp(old)
            self._lasso_actor = None
        if pts and len(pts) > 1:
            ratio = p.interactor.devicePixelRatioF()
            h = p.interactor.height()
            vp = vtk.vtkPoints()
            for x, y in pts + [pts[0]]:
                vp.InsertNextPoint(x * ratio, (h - y) * ratio, 0.0)  # VTK display: y up
            line = vtk.vtkPolyLine()
            line.GetPointIds().SetNumberOfIds(vp.GetNumberOfPoints())
            for i in range(vp.GetNumberOfPoints()):
                line.GetPointIds().SetId(i, i)
            cells = vtk.vtkCellArray()
            cells.InsertNextCell(line)
            poly = vtk.vtkPolyData()
            poly.SetPoints(vp)
            poly.SetLines(cells)
            mapper = vtk.vtkPolyDataMapper2D()
            mapper.SetInputData(poly)
            actor = vtk.vtkActor2D()
            actor.SetMapper(mapper)
            actor.GetProperty().SetColor(0.84, 0.15, 0.16)
            actor.GetProperty().SetLineWidth(2)
            p.renderer.AddActor2D(actor)
            self._lasso_actor = actor
        p.render()

    # ----------------------------------------------------------------- base plane
    def remove_base_plane(self, up: Any = None) -> None:
        """Fit the base plane to the shown (kept) points and add a plane cut (1 mm margin)."""
        self._capture_originals()
        pts = [o[0][ce.apply_edits(o[0], self.edits)] for o in self._originals.values()]
        pts = [x for x in pts if len(x)]
        if not pts:
            self.status.setText("no clouds shown: open a session with processed views first")
            return
        if up is None:
            up = self._axis_up()
        try:
            n, off, share = ce.fit_base_plane(np.vstack(pts), up, threshold_mm=1.0)
        except ce.EditError as exc:
            self.status.setText(str(exc))
            return
        self.add_edit(ce.plane_cut(n, off, margin_mm=1.0))
        self.measured.emit(f"base plane: {share:.0%} of the shown points within 1 mm of it")

    def _axis_up(self) -> np.ndarray | None:
        """The turntable axis direction (model frame) pointing up, when the session has one."""
        if self.session_path is None:
            return None
        try:
            from fringescan.processing.session import Session

            cal = Session.open(self.session_path).calibration
            d = np.asarray(cal.turntable_axis_direction, dtype=np.float64).reshape(3)
        except Exception:  # no calibration or no axis: fit without a hint
            return None
        d = d / np.linalg.norm(d)
        return -d if d[1] > 0 else d  # camera frame y is down: up has a negative y

    # ----------------------------------------------------------------- measuring
    def _picked(self, point: Any, text: str) -> None:
        if not self.marker_button.isChecked():
            return
        hit = self.viewport.nearest_shown_point(point)
        if hit is None:
            return
        self.add_marker(hit[2])

    def add_marker(self, point: Any) -> int:
        """Place a marker at ``point`` (mm, model frame), labelled with its coordinates."""
        x, y, z = np.asarray(point, dtype=np.float64).reshape(3)
        n = self.viewport.add_marker(point, f"({x:.1f}, {y:.1f}, {z:.1f}) mm")
        self.measured.emit(f"marker {n}: x {x:.3f} y {y:.3f} z {z:.3f} mm "
                           "(model frame: view 0's camera)")
        return n

    def measure_distance(self) -> float | None:
        """Draw and return the distance (mm) between the last two markers."""
        m = self.viewport.markers
        if len(m) < 2:
            self.status.setText("place two markers first (Marker on, right-click two points)")
            return None
        d = self.viewport.show_distance(m[-2][0], m[-1][0])
        text = f"distance from marker {len(m) - 1} to marker {len(m)}: {d:.3f} mm"
        self.status.setText(text)
        self.measured.emit(text)
        return d

    def _choose_reference(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Reference mesh", "",
                                              "Meshes (*.ply *.stl *.obj)")
        if path:
            self.load_reference(path)

    def load_reference(self, path: str | os.PathLike) -> None:
        """Read a reference triangle mesh (mm, model frame) for the deviation map."""
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(os.fspath(path))
        v, t = np.asarray(m.vertices), np.asarray(m.triangles)
        if not len(t):
            self.status.setText(f"{path}: no triangles read (a mesh file in mm is needed)")
            return
        self.reference = (v, t, Path(path).name)
        self.status.setText(f"reference {Path(path).name}: {len(t):,} triangles")

    def show_deviation(self) -> str:
        """Colour by signed deviation; returns the statistics line.

        With a reference loaded: the shown mesh (else the clouds) against it.
        Without: the view clouds against the shown mesh.
        """
        vp = self.viewport
        meshes = [n for n in vp.actor_names() if vp._kinds.get(n) == "mesh"
                  and not n.startswith("_")]
        clouds = [n for n in vp.actor_names() if vp._kinds.get(n) == "cloud"]
        if self.reference is not None:
            v, t, label = self.reference
            targets = meshes or clouds
        elif meshes:
            mesh = vp.dataset(meshes[0]).triangulate()
            v = np.asarray(mesh.points)
            t = np.asarray(mesh.faces).reshape(-1, 4)[:, 1:]
            label = meshes[0]
            targets = clouds
        else:
            text = ("a deviation map needs a mesh (Stitch + mesh) or a reference mesh "
                    "(Load reference...)")
            self.status.setText(text)
            return text
        if not targets:
            text = "nothing shown to compare"
            self.status.setText(text)
            return text
        all_d = []
        for name in targets:
            data = vp.dataset(name)
            dev = ce.deviation(np.asarray(data.points), v, t)
            all_d.append(dev)
            if vp._kinds[name] == "cloud":
                pts = np.asarray(data.points)
                scal = {k: np.asarray(data.point_data[k]) for k in data.point_data.keys()
                        if k != "z"}
                scal["deviation"] = dev
                vp.show_cloud(name, pts, scal, render=False)
            else:
                data["deviation"] = dev
                lim = float(np.percentile(np.abs(dev), 99)) or 1.0
                vp.show_mesh(data, name=name, scalars="deviation", cmap="coolwarm",
                             render=False)
                vp._mesh_style[name]["clim"] = (-lim, lim)
                vp._draw(name, render=False)
        if any(vp._kinds[n] == "cloud" for n in targets):
            if vp.color_by.findText("deviation") < 0:
                vp.color_by.addItem("deviation")
            vp.color_by.setCurrentText("deviation")  # restyles and renders
        elif vp.plotter is not None:
            vp.plotter.render()
        d = np.concatenate(all_d)
        self.last_deviation = d
        text = (f"deviation against {label}: mean {d.mean():+.3f} mm, RMS "
                f"{np.sqrt(np.mean(d ** 2)):.3f} mm, 95 % within {np.percentile(np.abs(d), 95):.3f}"
                f" mm ({len(d):,} points)")
        self.status.setText(text)
        self.measured.emit(text)
        return text
