"""The 3D viewport: pyvistaqt's ``QtInteractor`` showing per-view point clouds and meshes.

Per-view clouds (``results/points.ply`` of a session, camera frame, mm) are
placed in the object frame of view 0 by the turntable axis and angle of the
session's calibration, ``X_0 = R(-angle) (X - c) + c`` (as
``scripts/render_preview.py``), so the views overlap as the initial poses of a
stitching would; this is the turntable prior, not a registration. A mesh
(:meth:`Viewport.show_mesh`, any ``pyvista.PolyData``) is shown with its
texture (texture coordinates plus an image) or a scalar colour map with a scale
bar in mm. Picking a point reports its coordinates (mm) and the values of its
scalars; standard views look from the camera, the top, the side, or
isometrically, and reset fits everything.

pyvista and VTK are imported when the interactor is first needed
(:meth:`Viewport.ensure_interactor`), not when the window opens.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

__all__ = ["STANDARD_VIEWS", "Viewport", "cloud_in_object_frame", "nearest_point_text"]

# Camera placements relative to the scene centre c and size d (camera frame: y down).
STANDARD_VIEWS = ("camera", "top", "side", "isometric")

SCALAR_UNITS = {"z": "mm", "depth": "mm", "deviation": "mm", "uncertainty": "mm",
                "height": "mm", "intensity": "counts", "modulation": "counts"}


def cloud_in_object_frame(points: np.ndarray, angle_deg: float, axis_point: np.ndarray,
                          axis_direction: np.ndarray) -> np.ndarray:
    """Bring a view's camera-frame points back to the object pose of turntable angle 0.

    Parameters
    ----------
    points : (M, 3) array
        Points in the camera frame, mm.
    angle_deg : float
        The view's turntable angle, degrees.
    axis_point, axis_direction : (3,) arrays
        The turntable axis in the camera frame (mm; any length).

    Returns
    -------
    (M, 3) array
        ``R(-angle) (X - c) + c`` with ``R`` the rotation about the axis.

    Examples
    --------
    >>> p = cloud_in_object_frame(np.array([[100.0, 0, 1100]]), 90, np.array([0, 0, 1100.0]),
    ...                           np.array([0, -1.0, 0]))
    >>> p.round(9).tolist()
    [[0.0, 0.0, 1000.0]]
    """
    from fringescan.devices.virtual import rotation_about_axis

    c = np.asarray(axis_point, dtype=np.float64).reshape(3)
    R = rotation_about_axis(np.asarray(axis_direction, dtype=np.float64), -float(angle_deg))
    return (np.asarray(points, dtype=np.float64) - c) @ R.T + c


def nearest_point_text(point: np.ndarray, points: np.ndarray,
                       scalars: Mapping[str, np.ndarray] | None = None, name: str = ""
                       ) -> tuple[int, str]:
    """The nearest of ``points`` to a picked ``point`` and a line describing it.

    Returns
    -------
    (index, text)
        ``text`` gives x, y, z in mm and each scalar with its unit.

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0], [10, 0, 0]])
    >>> nearest_point_text(np.array([9.0, 0, 0]), pts, {"uncertainty": np.array([0.1, 0.02])})
    (1, 'x 10.000 y 0.000 z 0.000 mm; uncertainty 0.02 mm')
    """
    pts = np.asarray(points, dtype=np.float64)
    i = int(np.argmin(np.sum((pts - np.asarray(point, dtype=np.float64)) ** 2, axis=1)))
    x, y, z = pts[i]
    text = (f"{name}: " if name else "") + f"x {x:.3f} y {y:.3f} z {z:.3f} mm"
    for key, arr in (scalars or {}).items():
        arr = np.asarray(arr)
        if arr.ndim == 1 and arr.size == len(pts):
            unit = SCALAR_UNITS.get(key, "")
            text += f"; {key} {float(arr[i]):.4g}" + (f" {unit}" if unit else "")
    return i, text


class Viewport(QWidget):
    """A VTK viewport of point clouds and meshes with a colour map, picking and standard views.

    Signals
    -------
    picked(object, str)
        The picked point (3,) in mm and a line describing it.
    """

    picked = Signal(object, str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.plotter: Any = None
        self._data: dict[str, Any] = {}  # name -> pyvista dataset shown
        self._kinds: dict[str, str] = {}  # name -> "cloud" | "mesh"
        self.pick_text = ""
        self.color_by = QComboBox()
        self.color_by.addItems(["z", "intensity", "modulation", "uncertainty", "solid"])
        self.color_by.setToolTip("colour map of the clouds; lengths in mm")
        self.color_by.currentTextChanged.connect(lambda *_: self._restyle())
        self.point_size = QDoubleSpinBox()
        self.point_size.setRange(1.0, 20.0)
        self.point_size.setValue(2.0)
        self.point_size.setSuffix(" px")
        self.point_size.valueChanged.connect(lambda *_: self._restyle())
        self.view_box = QComboBox()
        self.view_box.addItems(list(STANDARD_VIEWS))
        self.view_box.activated.connect(lambda i: self.set_standard_view(STANDARD_VIEWS[i]))
        reset = QPushButton("Reset view")
        reset.clicked.connect(self.reset_view)
        self.info = QLabel("pick a point (right click) to read its coordinates")
        self.info.setWordWrap(True)
        bar = QHBoxLayout()
        bar.addWidget(QLabel("colour"))
        bar.addWidget(self.color_by)
        bar.addWidget(QLabel("points"))
        bar.addWidget(self.point_size)
        bar.addWidget(QLabel("view"))
        bar.addWidget(self.view_box)
        bar.addWidget(reset)
        bar.addStretch(1)
        self._layout = QVBoxLayout(self)
        self._layout.setContentsMargins(0, 0, 0, 0)
        self._layout.addLayout(bar)
        self._placeholder = QLabel("3D viewport (starts when first shown)")
        self._layout.addWidget(self._placeholder, 1)
        self._layout.addWidget(self.info)

    # ----------------------------------------------------------------- lifetime
    def ensure_interactor(self) -> Any:
        """Create the ``QtInteractor`` on first use (imports pyvista and VTK); returns it."""
        if self.plotter is None:
            import pyvista as pv
            from pyvistaqt import QtInteractor

            pv.global_theme.allow_empty_mesh = True
            # No auto-update timer: renders happen after changes, on the GUI thread only
            # (a 5 Hz re-render of a large cloud would hold the GIL and slow the workers).
            self.plotter = QtInteractor(self, auto_update=False)
            self.plotter.set_background("#f4f4f4")
            self.plotter.show_axes()
            self._layout.replaceWidget(self._placeholder, self.plotter.interactor)
            self._placeholder.deleteLater()
            self._placeholder = None
            self.plotter.enable_point_picking(callback=self._on_pick, show_message=False,
                                              use_picker=True, left_clicking=False,
                                              show_point=False)
        return self.plotter

    def close_interactor(self) -> None:
        """Close the VTK render window and interactor (call before the window goes)."""
        if self.plotter is not None:
            self.plotter.close()
            self.plotter = None

    def closeEvent(self, event: Any) -> None:  # noqa: D102
        self.close_interactor()
        super().closeEvent(event)

    # ----------------------------------------------------------------- content
    def actor_names(self) -> list[str]:
        """Names of what is shown (clouds ``view_NNN``, meshes by their name)."""
        return sorted(self._data)

    def clear(self) -> None:
        """Remove every cloud and mesh."""
        for name in list(self._data):
            self.remove(name)

    def remove(self, name: str) -> None:
        """Remove one cloud or mesh."""
        self._data.pop(name, None)
        self._kinds.pop(name, None)
        if self.plotter is not None:
            self.plotter.remove_actor(name, render=False)
            self.plotter.render()

    def show_cloud(self, name: str, points: np.ndarray,
                   scalars: Mapping[str, np.ndarray] | None = None, render: bool = True) -> None:
        """Show a point cloud ``(M, 3)`` mm with per-point scalars (replaces ``name``)."""
        import pyvista as pv

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cloud = pv.PolyData(pts)
        cloud["z"] = pts[:, 2]
        for key, arr in (scalars or {}).items():
            arr = np.asarray(arr, dtype=np.float64).reshape(-1)
            if arr.size == len(pts):
                cloud[key] = arr
        self._data[name] = cloud
        self._kinds[name] = "cloud"
        self._draw(name, render=render)

    def show_session(self, session_path: str | os.PathLike, every: int = 2) -> list[str]:
        """Show the ``results/points.ply`` of every processed view of a session.

        Clouds are placed by the turntable (module docstring) when the
        calibration has its axis; ``every`` keeps every n-th point. Returns the
        names shown (``view_NNN``).
        """
        from fringescan.processing.session import Session

        s = Session.open(session_path)
        calib = s.calibration
        shown = []
        for v in s.views:
            ply = s.results_dir(v["index"]) / "points.ply"
            name = f"view_{int(v['index']):03d}"
            if not ply.is_file():
                if name in self._data:
                    self.remove(name)
                continue
            self.show_view_ply(name, ply, float(v.get("angle_deg", 0.0)),
                               calib.turntable_axis_point, calib.turntable_axis_direction,
                               every=every, render=False)
            shown.append(name)
        if shown:
            self.reset_view()  # the one render of the new clouds
        return shown

    def show_view_ply(self, name: str, path: str | os.PathLike, angle_deg: float = 0.0,
                      axis_point: np.ndarray | None = None,
                      axis_direction: np.ndarray | None = None, every: int = 1,
                      render: bool = True) -> int:
        """Show one view's PLY cloud, turned back by its turntable angle; returns the count."""
        from fringescan.processing.session import read_ply

        ply = read_ply(Path(path))
        pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)[::every]
        if axis_point is not None and axis_direction is not None:
            pts = cloud_in_object_frame(pts, angle_deg, axis_point, axis_direction)
        skip = {"x", "y", "z", "nx", "ny", "nz", "row", "col", "red", "green", "blue"}
        scalars = {k: v[::every] for k, v in ply.items() if k not in skip}
        self.show_cloud(name, pts, scalars, render=render)
        return len(pts)

    def show_mesh(self, mesh: Any, name: str = "mesh", scalars: str | None = None,
                  texture: Any = None, cmap: str = "viridis", unit: str = "mm") -> None:
        """Show a ``pyvista.PolyData`` mesh: textured, colour-mapped or plain (replaces ``name``).

        Parameters
        ----------
        mesh : pyvista.PolyData (or anything ``pyvista.wrap`` accepts)
        name : str
        scalars : str, optional
            A point or cell array of ``mesh`` to colour by (deviation, uncertainty,
            ...), drawn with a scale bar titled ``"<scalars> (<unit>)"``.
        texture : numpy (H, W, 3) uint8, pyvista.Texture or path, optional
            Needs texture coordinates on the mesh (``mesh.active_texture_coordinates``).
        cmap, unit : str
        """
        import pyvista as pv

        mesh = pv.wrap(mesh)
        if scalars is not None and scalars not in mesh.array_names:
            raise ValueError(f"the mesh has no array {scalars!r}; it has {mesh.array_names}")
        if texture is not None:
            if mesh.active_texture_coordinates is None:
                raise ValueError("a texture needs texture coordinates on the mesh "
                                 "(mesh.active_texture_coordinates is None)")
            if not isinstance(texture, pv.Texture):
                texture = pv.Texture(os.fspath(texture) if isinstance(texture, (str, Path))
                                     else np.asarray(texture))
        self._data[name] = mesh
        self._kinds[name] = "mesh"
        self._mesh_style = getattr(self, "_mesh_style", {})
        self._mesh_style[name] = {"scalars": scalars, "texture": texture, "cmap": cmap,
                                  "unit": unit}
        self._draw(name)

    add_mesh = show_mesh

    def dataset(self, name: str) -> Any:
        """The pyvista dataset shown as ``name``."""
        return self._data[name]

    # ----------------------------------------------------------------- drawing
    def _draw(self, name: str, render: bool = True) -> None:
        p = self.ensure_interactor()
        data = self._data[name]
        if self._kinds[name] == "cloud":
            key = self.color_by.currentText()
            kw: dict[str, Any] = {"point_size": float(self.point_size.value()),
                                  "render_points_as_spheres": False, "name": name,
                                  "reset_camera": False, "pickable": True, "render": False}
            if key != "solid" and key in data.array_names:
                unit = SCALAR_UNITS.get(key, "")
                kw.update(scalars=key, cmap="gray" if key == "intensity" else "viridis",
                          scalar_bar_args={"title": f"{key} ({unit})" if unit else key,
                                           "vertical": True, "position_x": 0.88,
                                           "position_y": 0.1, "fmt": "%.5g"},
                          show_scalar_bar=(name == min(n for n, k in self._kinds.items()
                                                       if k == "cloud")))
            else:
                kw.update(color=_view_colour(name), show_scalar_bar=False)
            p.add_mesh(data, **kw)
        else:
            st = self._mesh_style[name]
            kw = {"name": name, "reset_camera": False, "pickable": True,
                  "smooth_shading": True, "render": False}
            if st["texture"] is not None:
                kw["texture"] = st["texture"]
            elif st["scalars"] is not None:
                kw.update(scalars=st["scalars"], cmap=st["cmap"],
                          scalar_bar_args={"title": f"{st['scalars']} ({st['unit']})",
                                           "vertical": True})
            else:
                kw["color"] = "#d8c8a8"
            p.add_mesh(data, **kw)
        if render:
            p.render()

    def _restyle(self) -> None:
        if self.plotter is None:
            return
        for title in list(self.plotter.scalar_bars):
            self.plotter.remove_scalar_bar(title, render=False)
        for name in list(self._data):
            if self._kinds[name] == "cloud":
                self._draw(name, render=False)
        self.plotter.render()

    # ----------------------------------------------------------------- camera
    def _bounds(self) -> tuple[np.ndarray, float]:
        pts = [np.asarray(d.points) for d in self._data.values() if d.n_points]
        if not pts:
            return np.array([0.0, 0.0, 1100.0]), 300.0
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        return (lo + hi) / 2, float(max(np.linalg.norm(hi - lo), 1.0))

    def set_standard_view(self, which: str, render: bool = True) -> None:
        """Look from ``"camera"`` (along +z, y down), ``"top"``, ``"side"`` or ``"isometric"``."""
        if which not in STANDARD_VIEWS:
            raise ValueError(f"standard view must be one of {STANDARD_VIEWS}, got {which!r}")
        p = self.ensure_interactor()
        c, d = self._bounds()
        eye = {"camera": (0.0, 0.0, -1.6 * d), "top": (0.0, -1.6 * d, 0.0),
               "side": (1.6 * d, 0.0, 0.0), "isometric": (0.9 * d, -0.9 * d, -0.9 * d)}[which]
        up = (0.0, 0.0, 1.0) if which == "top" else (0.0, -1.0, 0.0)
        p.camera_position = [tuple(c + np.array(eye)), tuple(c), up]
        p.reset_camera_clipping_range()
        if render:
            p.render()

    def reset_view(self) -> None:
        """Show everything from the camera's side."""
        self.set_standard_view("camera", render=False)
        self.plotter.reset_camera(render=False)
        self.plotter.render()

    def camera_state(self) -> list[list[float]] | None:
        """Camera position, focal point and up vector (for the project file)."""
        if self.plotter is None:
            return None
        return [list(map(float, v)) for v in self.plotter.camera_position]

    def set_camera_state(self, state: list[list[float]] | None) -> None:
        """Restore :meth:`camera_state`."""
        if state:
            p = self.ensure_interactor()
            p.camera_position = [tuple(v) for v in state]
            p.render()

    def screenshot(self, path: str | os.PathLike) -> Path:
        """Save the viewport as PNG."""
        p = self.ensure_interactor()
        p.render()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        p.screenshot(os.fspath(path))
        return path

    def export(self, name: str, path: str | os.PathLike) -> Path:
        """Write a shown cloud or mesh (PLY, OBJ, STL, VTP, VTK: by the suffix; mm)."""
        data = self._data[name]
        path = Path(path)
        if path.suffix.lower() == ".obj":
            data = data.extract_surface() if hasattr(data, "extract_surface") else data
        data.save(os.fspath(path))
        return path

    # ----------------------------------------------------------------- picking
    def pick(self, point: Any) -> str:
        """Describe the shown point nearest ``point`` (mm); what a right click does."""
        best: tuple[float, str, str] | None = None
        q = np.asarray(point, dtype=np.float64).reshape(3)
        for name, d in self._data.items():
            if not d.n_points:
                continue
            pts = np.asarray(d.points, dtype=np.float64)
            scal = {k: np.asarray(d.point_data[k]) for k in d.point_data.keys()
                    if k != "z" and np.asarray(d.point_data[k]).ndim == 1}
            i, text = nearest_point_text(q, pts, scal, name)
            dist = float(np.sum((pts[i] - q) ** 2))
            if best is None or dist < best[0]:
                best = (dist, text, name)
        text = best[1] if best else "nothing shown"
        self.pick_text = text
        self.info.setText(text)
        self.picked.emit(q, text)
        return text

    def _on_pick(self, point: Any, *args: Any) -> None:
        if point is not None:
            self.pick(point)


def _view_colour(name: str) -> str:
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
               "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#637939"]
    digits = "".join(ch for ch in name if ch.isdigit())
    return palette[int(digits or 0) % len(palette)]
