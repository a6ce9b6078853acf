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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import Qt, QThread, QTimer, Signal
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

__all__ = ["DISPLAY_BUDGET", "GPU_DISPLAY_BUDGET", "STANDARD_VIEWS", "VIEW_KEYS", "Viewport",
           "cloud_in_object_frame", "display_budget", "nearest_point_text",
           "renderer_is_software", "scale_bar_title", "vertex_normals"]

# Points drawn at most for a session's view clouds with software OpenGL (llvmpipe, no
# multisampling): a frame costs about 0.2-0.25 us a point on the 2-core machine, 31 ms for
# 100k and 46 ms for 200k (``benchmarks/bench_viewport.py``); at 200k, one frame beside
# the work of a processing made stalls of 110-150 ms. With a GPU the frame is a few ms.
DISPLAY_BUDGET = 100_000
GPU_DISPLAY_BUDGET = 1_000_000
#: OpenGL renderers that rasterise on the CPU (``glGetString(GL_RENDERER)``)
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "swiftshader", "software rasterizer",
                      "basic render driver", "gdi generic")
_BUDGET: dict[str, int] = {}


def display_budget() -> int:
    """Points drawn at most for a session's clouds in this process.

    ``FRINGESCAN_DISPLAY_POINTS`` when set (a whole number, at least 1000); else
    :data:`GPU_DISPLAY_BUDGET` once the first 3D view found a hardware OpenGL
    renderer, :data:`DISPLAY_BUDGET` until then and with software OpenGL.
    """
    env = os.environ.get("FRINGESCAN_DISPLAY_POINTS", "").strip()
    if env:
        try:
            n = int(float(env))
        except ValueError:
            n = 0
        if n >= 1000:
            return n
        import logging

        logging.getLogger(__name__).warning(
            "FRINGESCAN_DISPLAY_POINTS=%r is not a whole number >= 1000; using %d", env,
            _BUDGET.get("points", DISPLAY_BUDGET))
    return _BUDGET.get("points", DISPLAY_BUDGET)


def renderer_is_software(capabilities: str) -> bool:
    """True when VTK's ``ReportCapabilities()`` names a CPU renderer (or none)."""
    line = next((ln for ln in capabilities.splitlines() if "renderer string" in ln.lower()), "")
    return not line or any(name in line.lower() for name in SOFTWARE_RENDERERS)

# Camera placements relative to the scene centre c and size d (model frame = view 0's camera
# frame: x right, y down, z away from the camera; the turntable axis is near -y). Keys 1-7 in
# the 3D view pick them in this order.
STANDARD_VIEWS = ("front", "back", "left", "right", "top", "bottom", "isometric")
VIEW_ALIASES = {"camera": "front", "side": "right"}
_EYES = {"front": ((0.0, 0.0, -1.6), (0.0, -1.0, 0.0)), "back": ((0.0, 0.0, 1.6), (0.0, -1.0, 0.0)),
         "left": ((-1.6, 0.0, 0.0), (0.0, -1.0, 0.0)), "right": ((1.6, 0.0, 0.0), (0.0, -1.0, 0.0)),
         "top": ((0.0, -1.6, 0.0), (0.0, 0.0, 1.0)), "bottom": ((0.0, 1.6, 0.0), (0.0, 0.0, -1.0)),
         "isometric": ((0.9, -0.9, -0.9), (0.0, -1.0, 0.0))}

# The keys the 3D view answers to (VTK's own defaults are switched off: `3` turned the view
# into red-blue stereo, `w`/`s` into wireframe/surface, `e`/`q` closed the render window,
# `f` flew the camera, `j`/`t` changed the mouse mode, `p` picked). README: "3D view keys".
VIEW_KEYS = {**{str(i + 1): f"look from the {v}" for i, v in enumerate(STANDARD_VIEWS)},
             "r": "reset the view (fit everything)"}

# Filled (not measured) surface: the colour the OBJ/GLB exports give its material too.
FILLED_COLOUR = "#fa8072"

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


def scale_bar_title(key: str, unit: str = "") -> str:
    r"""A scale-bar title on two lines (the name, then the unit), so a narrow bar shows it whole.

    Examples
    --------
    >>> scale_bar_title("uncertainty", "mm")
    'uncertainty\n(mm)'
    """
    return f"{key}\n({unit})" if unit else key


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
    clouds_shown(object)
        A session's view clouds are all drawn (their names).
    model_shown(str)
        A session's textured model is drawn (its name).
    contents_changed()
        A cloud or mesh was added, replaced or removed, or the clouds were
        shown or hidden (what a cutting plane must recompute on).
    """

    picked = Signal(object, str)
    clouds_shown = Signal(object)
    model_shown = Signal(str)
    contents_changed = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.plotter: Any = None
        self._generation = 0
        self._loader: Any = None
        self._mesh_loader: Any = None
        self._pending: list[str] = []
        self._expected: list[str] = []
        self._first_cloud = True
        self._camera_set = False
        self._mesh_style: dict[str, dict] = {}
        self._cloud_bar: str | None = None  # title of the clouds' scale bar
        self._arrivals: list[tuple[Any, tuple]] = []
        self._drain_timer = QTimer(self)
        self._drain_timer.setSingleShot(True)
        self._drain_timer.setInterval(0)
        self._drain_timer.timeout.connect(self._drain)
        # a frame asked for by show_cloud / remove: drawn in the next event-loop turn, so the
        # caller's own work and the frame (up to DISPLAY_BUDGET points) are not one stall,
        # and several requests in one turn make one frame
        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self._render_now)
        self._frames = 0  # VTK frames drawn (any cause: render(), the widget's paints)
        self._render_asked_at = -1
        self.warmed = False  # the first frames (shader compilation) are drawn
        self._warm_tries = 0
        self._data: dict[str, Any] = {}  # name -> pyvista dataset shown
        self._markers: list[tuple[np.ndarray, str]] = []
        self._model_session: Path | None = None
        self._distance: tuple[np.ndarray, np.ndarray] | None = None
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
        self.show_clouds = QCheckBox("view clouds")
        self.show_clouds.setChecked(True)
        self.show_clouds.setToolTip("show the per-view point clouds (placed by the turntable)")
        self.show_clouds.toggled.connect(self._set_clouds_visible)
        reset = QPushButton("Reset view")
        reset.clicked.connect(self.reset_view)
        self.info = QLabel("pick a point (right click) to read its coordinates")
        self.info.setWordWrap(True)
        # Two lines high whatever it says: a note that wrapped to one more line shrank the
        # 3D view, and every resize of the OpenGL widget is a full frame (59 ms with
        # llvmpipe) in the middle of the work. Longer text shows whole in the tooltip.
        self.info.setFixedHeight(2 * self.info.fontMetrics().lineSpacing() + 4)
        self.info.setAlignment(Qt.AlignLeft | Qt.AlignTop)
        bar = QHBoxLayout()
        bar.addWidget(QLabel("colour"))
        bar.addWidget(self.color_by)
        bar.addWidget(QLabel("points"))
        bar.addWidget(self.point_size)
        bar.addWidget(QLabel("view"))
        bar.addWidget(self.view_box)
        bar.addWidget(reset)
        bar.addWidget(self.show_clouds)
        bar.addStretch(1)
        self._layout = QVBoxLayout(self)
        self._layout.setContentsMargins(0, 0, 0, 0)
        self._layout.addLayout(bar)
        self._placeholder = QLabel("3D viewport (starts when first shown)")
        self._layout.addWidget(self._placeholder, 1)
        self._layout.addWidget(self.info)

    def render_soon(self) -> None:
        """Draw a frame in the next turn of the event loop (requests in one turn: one frame)."""
        if self.plotter is not None:
            # the frame count when the latest request came: a frame drawn after it (a paint
            # of the widget, an explicit render) already shows every change made before it
            self._render_asked_at = self._frames
            if not self._render_timer.isActive():
                self._render_timer.start()

    def _render_now(self) -> None:
        if self.plotter is not None and self._frames <= self._render_asked_at:
            self.plotter.render()

    def _count_frame(self, *_args: Any) -> None:
        self._frames += 1

    # ----------------------------------------------------------------- lifetime
    def ensure_interactor(self) -> Any:
        """Create the ``QtInteractor`` on first use (imports pyvista and VTK); returns it."""
        if self.plotter is None:
            import pyvista as pv
            from pyvistaqt import QtInteractor

            pv.global_theme.allow_empty_mesh = True
            # No auto-update timer: renders happen after changes, on the GUI thread only
            # (a 5 Hz re-render of a large cloud would hold the GIL and slow the workers).
            # No multisampling by default: with software OpenGL (llvmpipe, no GPU) 4x MSAA
            # makes every frame 3-8 times slower (an empty frame 36 ms instead of 4 ms, 200k
            # points 180 ms instead of 58). FRINGESCAN_MULTISAMPLES=4 turns it back on.
            self.plotter = QtInteractor(
                self, auto_update=False,
                multi_samples=int(os.environ.get("FRINGESCAN_MULTISAMPLES", "1")))
            self.plotter.set_background("#f4f4f4")
            self.plotter.show_axes()
            self._layout.replaceWidget(self._placeholder, self.plotter.interactor)
            self._placeholder.deleteLater()
            self._placeholder = None
            # VTK's default keys are replaced by VIEW_KEYS (module docstring of VIEW_KEYS)
            self.plotter.interactor.installEventFilter(self)
            # A paint of the widget (Qt asks for one after some layout and repaint events)
            # renders the scene too: counted, so a coalesced render after it is skipped.
            self.plotter.ren_win.AddObserver("EndEvent", self._count_frame)
            self.plotter.enable_point_picking(callback=self._on_pick, show_message=False,
                                              use_picker=True, left_clicking=False,
                                              show_point=False)
            QTimer.singleShot(300, self._warm_up)
        return self.plotter

    def _warm_up(self) -> None:
        """Draw a tiny cloud and a tiny textured mesh once, the way real ones are drawn.

        The first frame of each kind compiles its shaders and sets up the colour
        lookup (0.1-0.2 s with software OpenGL); paying that just after start-up
        keeps it out of the moment a capture's clouds or a stitched mesh first
        appear. Runs once the interactor is on screen (a hidden one draws nothing).
        """
        import cv2  # noqa: F401 (the first session read loads it: here, not then)
        import pyvista as pv

        if self.plotter is None:
            return
        if not self.plotter.interactor.isVisible():
            self._warm_tries += 1
            if self._warm_tries < 20:
                QTimer.singleShot(500, self._warm_up)
            return
        pts = np.array([[0.0, 0, 1000], [1, 0, 1000], [0, 1, 1000]])
        self.show_cloud("_warm_cloud", pts, {"intensity": np.arange(3.0)}, render=False)
        tri = pv.Plane(center=(0, 0, 1000), i_resolution=1, j_resolution=1)
        self.show_mesh(tri, name="_warm_mesh", texture=np.full((4, 4, 3), 128, np.uint8),
                       render=False)
        # and the opaque one-colour actor of a model's filled surface
        self.show_mesh(tri.translate((2.0, 0.0, 0.0)), name="_warm_overlay", render=False)
        self._mesh_style["_warm_overlay"]["color"] = FILLED_COLOUR
        self._draw("_warm_overlay", render=False)
        # framed, or nothing is rasterised: llvmpipe compiles a fragment shader's code when
        # it first draws a fragment with it, and the default camera does not see z = 1000 mm
        # (unframed, this warm-up compiled nothing: with Mesa's shader cache disabled the first
        # cloud then took 100 ms and the first textured mesh 140-220 ms; framed, 15-37 and 8-36)
        camera = self.plotter.camera_position
        self.plotter.reset_camera(render=False)
        self.plotter.render()
        if "points" not in _BUDGET:  # the renderer is known once a frame was drawn
            try:
                caps = str(self.plotter.ren_win.ReportCapabilities())
            except Exception:  # noqa: BLE001 - an odd VTK build: keep the software budget
                caps = ""
            _BUDGET["points"] = (DISPLAY_BUDGET if renderer_is_software(caps)
                                 else GPU_DISPLAY_BUDGET)
        for name in ("_warm_cloud", "_warm_mesh", "_warm_overlay"):
            self.remove(name, render=False)
        self.plotter.camera_position = camera
        for title in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(title, render=False)
        self.plotter.render()
        self.warmed = True

    def close_interactor(self) -> None:
        """Stop the loaders; close the VTK render window and interactor (before the window goes)."""
        for loader in (self._loader, self._mesh_loader):
            try:
                if loader is not None:
                    loader.requestInterruption()
                    loader.wait(10000)
            except RuntimeError:  # already deleted by Qt (deleteLater after it finished)
                pass
        self._loader = self._mesh_loader = None
        self._arrivals.clear()
        self._drain_timer.stop()
        self._render_timer.stop()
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
        """Remove every cloud and mesh (and forget a restored camera)."""
        self._generation += 1
        self._pending = []
        self._arrivals.clear()
        self._camera_set = False
        for name in list(self._data):
            self.remove(name)

    def remove(self, name: str, render: bool = True) -> None:
        """Remove one cloud or mesh."""
        self._data.pop(name, None)
        self._kinds.pop(name, None)
        if self.plotter is not None:
            self.plotter.remove_actor(name, render=False)
            if render:
                self.render_soon()
        self.contents_changed.emit()

    def _set_clouds_visible(self, visible: bool, render: bool = True) -> None:
        if self.plotter is None:
            return
        actors = self.plotter.renderer.actors  # pyvista builds this dict on each access
        for name, kind in self._kinds.items():
            if kind == "cloud" and name in actors:
                actors[name].SetVisibility(bool(visible))
        if self._cloud_bar in self.plotter.scalar_bars.keys():
            self.plotter.scalar_bars[self._cloud_bar].SetVisibility(bool(visible))
        if render:
            self.plotter.render()
        self.contents_changed.emit()

    def show_cloud(self, name: str, points: np.ndarray,
                   scalars: Mapping[str, np.ndarray] | None = None, render: bool = True) -> None:
        """Show a point cloud ``(M, 3)`` mm with per-point scalars (replaces ``name``).

        With ``render`` the frame is drawn in the next event-loop turn
        (:meth:`render_soon`); the actor is in the scene when this returns.
        """
        import pyvista as pv

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        arrays = {}
        for key, arr in (scalars or {}).items():
            arr = np.asarray(arr, dtype=np.float64).reshape(-1)
            if arr.size == len(pts):
                arrays[key] = arr
        if self._shows_already(name, pts, arrays):
            # the same points and values (a tool re-applying no edits): no new VTK actor
            if render:
                self.render_soon()
            return
        cloud = pv.PolyData(pts)
        cloud["z"] = pts[:, 2]
        for key, arr in arrays.items():
            cloud[key] = arr
        self._data[name] = cloud
        self._kinds[name] = "cloud"
        self._draw(name, render=False)
        if render:
            self.render_soon()

    def _shows_already(self, name: str, pts: np.ndarray, arrays: Mapping[str, np.ndarray]
                       ) -> bool:
        """True when cloud ``name`` is drawn with exactly these points and scalars."""
        old = self._data.get(name)
        if (old is None or self._kinds.get(name) != "cloud" or self.plotter is None
                or name not in self.plotter.renderer.actors or old.n_points != len(pts)):
            return False
        keys = set(old.point_data.keys()) - {"z"}
        if keys != set(arrays):
            return False
        return (np.array_equal(np.asarray(old.points), pts)
                and all(np.array_equal(np.asarray(old.point_data[k]), arrays[k])
                        for k in arrays))

    def show_session(self, session_path: str | os.PathLike, budget: int | None = None,
                     block: bool = False) -> list[str]:
        """Show the ``results/points.ply`` of every processed view of a session.

        Clouds are placed by the registration's poses once the session is
        stitched (where the mesh and the edits put them), else by the
        turntable (module docstring) when the calibration has its axis. At
        most ``budget`` points are drawn in all (default :func:`display_budget`;
        every n-th point of each view, the same n for all): a software-rendered
        frame of 100k points takes about 25 ms, of a million 0.25 s. The files
        are read and thinned on a worker thread and handed to VTK one view per
        event-loop turn, so the window stays responsive; :attr:`clouds_shown`
        fires with the names once all are drawn (``block=True``: read here and
        return when drawn). Returns the names that will be shown (``view_NNN``).
        """
        from fringescan.processing.session import Session, SessionError

        s = Session.open(session_path)
        try:
            calib = s.calibration
            axis = (calib.turntable_axis_point, calib.turntable_axis_direction)
        except SessionError:  # e.g. two cameras, no projector calibrated: camera 1's frame
            axis = (None, None)
        poses = _registered_poses(session_path)
        jobs = []
        for v in s.views:
            ply = s.results_dir(v["index"]) / "points.ply"
            if ply.is_file():
                jobs.append(_ViewJob(f"view_{int(v['index']):03d}", ply,
                                     float(v.get("angle_deg") or 0.0),
                                     *axis,
                                     pose=poses.get(int(v["index"]))))
        total = sum(_ply_vertex_count(j.path) for j in jobs)
        budget = display_budget() if budget is None else int(budget)
        every = max(1, int(np.ceil(total / max(budget, 1))))
        for j in jobs:
            j.every = every
        names = [j.name for j in jobs]
        for name in [n for n, k in self._kinds.items() if k == "cloud" and n.startswith("view_")
                     and n not in names]:
            self.remove(name, render=False)
        self._generation += 1
        if self._loader is not None:
            self._loader.requestInterruption()
        self._pending = list(names)
        self._expected = list(names)
        self._first_cloud = not any(n.startswith("view_") for n in self._data)
        if block or not jobs:
            for j in jobs:
                self._view_loaded(self._generation, *_load_view(j))
            if not jobs:
                self.clouds_shown.emit([])
            return names
        loader = _ViewLoader(jobs, self._generation, self)
        loader.loaded.connect(lambda *args: self._arrive(self._view_loaded, *args))
        loader.finished.connect(loader.deleteLater)
        self._loader = loader
        loader.start()
        return names

    def _arrive(self, handler: Any, *args: Any) -> None:
        """Queue what a loader thread read; :meth:`_drain` hands it to VTK one item a turn.

        Loaders read faster than VTK takes the data: their signals would pile up and
        be delivered in one batch, holding the event loop for the sum of them.
        """
        self._arrivals.append((handler, args))
        if not self._drain_timer.isActive():
            self._drain_timer.start()

    def _drain(self) -> None:
        if self._arrivals:
            handler, args = self._arrivals.pop(0)
            handler(*args)
        if self._arrivals:
            self._drain_timer.start()

    def _view_loaded(self, generation: int, name: str, pts: np.ndarray, scalars: dict) -> None:
        if generation != self._generation:
            return  # a newer show_session replaced this one
        self.show_cloud(name, pts, scalars, render=False)  # hidden if the box is unticked
        if name in self._pending:
            self._pending.remove(name)
        # One frame per view: each uploads one view's points, so no single frame stalls
        # the window as drawing all of them at once would (VBO upload plus the frame). The
        # frame comes in the next turn (render_soon), not in this one that built the actor:
        # the two together were one stall of 90-130 ms with llvmpipe on a busy machine.
        if not self._pending:
            self._loader = None
            if self._first_cloud:
                self._auto_camera()
            else:
                self.render_soon()
            self.clouds_shown.emit(sorted(n for n in self._data if n.startswith("view_")))
        elif self._first_cloud and len(self._pending) == len(self._expected) - 1:
            self._auto_camera()  # frame the first view; the last one frames them all
        else:
            self.render_soon()

    @property
    def is_loading(self) -> bool:
        """True while view clouds are still being read for display."""
        return bool(self._pending)

    def show_view_ply(self, name: str, path: str | os.PathLike, angle_deg: float = 0.0,
                      axis_point: np.ndarray | None = None,
                      axis_direction: np.ndarray | None = None, every: int = 1,
                      render: bool = True) -> int:
        """Show one view's PLY cloud, turned back by its turntable angle; returns the count."""
        _, pts, scalars = _load_view(_ViewJob(name, Path(path), angle_deg, axis_point,
                                              axis_direction, every))
        self.show_cloud(name, pts, scalars, render=render)
        return len(pts)

    def show_model(self, session_path: str | os.PathLike, name: str = "model") -> bool:
        """Show a session's stitched, textured mesh (``model/textured/``).

        Its arrays (``mesh.npz``, the same as ``mesh.obj``) and PNG atlas are
        read on a worker thread; the view clouds are hidden (the "view clouds"
        box shows them again) and :attr:`model_shown` fires once the mesh is
        drawn. Returns False when the session has no textured mesh yet.
        """
        from fringescan.processing.model import model_paths

        npz = model_paths(session_path)["textured"].with_suffix(".npz")
        if not npz.is_file():
            return False
        self._model_session = Path(session_path)
        # hidden now, not when the mesh arrives: a repaint meanwhile (a tab switch to this
        # view) then draws no clouds, one frame of up to DISPLAY_BUDGET points saved
        self.show_clouds.blockSignals(True)
        self.show_clouds.setChecked(False)
        self.show_clouds.blockSignals(False)
        self._set_clouds_visible(False, render=False)
        loader = _MeshLoader(npz, self)
        loader.loaded.connect(lambda arrays, image: self._arrive(self._model_loaded, name,
                                                                 arrays, image))
        loader.finished.connect(loader.deleteLater)
        self._mesh_loader = loader
        loader.start()
        return True

    def _model_loaded(self, name: str, built: dict, image: Any) -> None:
        """Add the model the loader built; the overlay and the first frame in later turns.

        Each step is its own event-loop turn (the textured actor, the filled overlay,
        the first frame with its texture upload), so no turn holds the window for
        the sum of them.
        """
        if "mesh" not in built:  # raw arrays (a caller of the old form)
            built = _textured_model(built, image)
        self._mesh_loader = None
        self.show_mesh(built["mesh"], name=name, texture=built["texture"], render=False)
        self.remove(f"{name}_filled", render=False)
        note = self.model_note(built["triangles"])
        if built["filled"] is not None:
            note += (f"; {built['n_filled']:,} filled (not measured) triangles in salmon")
        self.info.setText(note)
        self.info.setToolTip(note)
        QTimer.singleShot(0, lambda: self._overlay_loaded(name, built))

    def _overlay_loaded(self, name: str, built: dict) -> None:
        if self.plotter is None:
            return
        if built["filled"] is not None and name in self._data:
            # surface no view measured (Poisson's closure, filled holes): drawn in one
            # colour in place of its texture, so nobody takes it for measured shape
            self._data[f"{name}_filled"] = built["filled"]
            self._kinds[f"{name}_filled"] = "mesh"
            self._mesh_style[f"{name}_filled"] = {"scalars": None, "texture": None,
                                                  "cmap": "viridis", "unit": "mm",
                                                  "color": FILLED_COLOUR}
            self._draw(f"{name}_filled", render=False)
        # the first frame of the new mesh (texture and vertex upload) in the next turn of the
        # event loop, so that neither turn holds the window for long
        QTimer.singleShot(0, lambda: self._model_drawn(name))

    def model_note(self, shown_triangles: int) -> str:
        """Say that the view shows a lighter textured copy, and what Export writes."""
        import json

        from fringescan.processing.model import model_paths

        text = f"showing the textured copy of the mesh: {shown_triangles:,} triangles"
        if self._model_session is not None:
            info = model_paths(self._model_session)["mesh_info"]
            try:
                full = int(json.loads(info.read_text(encoding="utf-8"))["triangles"])
            except (OSError, ValueError, KeyError, TypeError):
                return text
            if full != shown_triangles:
                text += f"; Export writes the full mesh, {full:,} triangles"
        return text

    def _model_drawn(self, name: str) -> None:
        if self.plotter is None:
            return
        self._auto_camera()
        self.model_shown.emit(name)

    def _auto_camera(self) -> None:
        """Fit the view to new content, unless a saved camera was restored (a project)."""
        if self._camera_set:
            self.plotter.render()
        else:
            self.reset_view()

    def show_mesh(self, mesh: Any, name: str = "mesh", scalars: str | None = None,
                  texture: Any = None, cmap: str = "viridis", unit: str = "mm",
                  render: bool = True) -> None:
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
        self._mesh_style[name] = {"scalars": scalars, "texture": texture, "cmap": cmap,
                                  "unit": unit}
        self._draw(name, render=render)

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
            if key != "solid" and key in data.array_names and data.n_points:  # (empty: no map)
                unit = SCALAR_UNITS.get(key, "")
                self._cloud_bar = scale_bar_title(key, unit)
                kw.update(scalars=key, cmap="coolwarm" if key == "deviation" else
                          "gray" if key == "intensity" else "viridis",
                          scalar_bar_args=_BAR_ARGS | {"title": self._cloud_bar},
                          show_scalar_bar=(name == min(n for n, k in self._kinds.items()
                                                       if k == "cloud")))
            else:
                kw.update(color=_view_colour(name), show_scalar_bar=False)
            actor = self._add_quietly(data, kw)
            if not self.show_clouds.isChecked():  # a redrawn cloud keeps the box's choice
                actor.SetVisibility(False)
                if self._cloud_bar in p.scalar_bars.keys():
                    p.scalar_bars[self._cloud_bar].SetVisibility(False)
        else:
            st = self._mesh_style[name]
            kw = {"name": name, "reset_camera": False, "pickable": True,
                  "smooth_shading": True, "render": False}
            if data.point_data.active_normals is not None:
                # smooth (Phong) shading from the mesh's own normals: pyvista's
                # smooth_shading would run VTK's normals filter here, on the GUI thread
                kw.update(smooth_shading=False, interpolation="Phong")
            if st["texture"] is not None:
                kw["texture"] = st["texture"]
            elif st["scalars"] is not None:
                kw.update(scalars=st["scalars"], cmap=st["cmap"],
                          scalar_bar_args=_BAR_ARGS | {
                              "title": scale_bar_title(st["scalars"], st["unit"])},
                          clim=st.get("clim"))
            else:
                kw["color"] = st.get("color", "#d8c8a8")
            self._add_quietly(data, kw)
        if render:
            p.render()
        self.contents_changed.emit()

    def _add_quietly(self, data: Any, kw: dict) -> Any:
        """``add_mesh`` without the render pyvista makes when it adds a scalar bar; the actor."""
        p = self.plotter
        p.suppress_rendering = True
        try:
            return p.add_mesh(data, **kw)
        finally:
            p.suppress_rendering = False

    def _restyle(self) -> None:
        if self.plotter is None:
            return
        for title in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(title, render=False)
        for name in list(self._data):
            if self._kinds[name] == "cloud":
                self._draw(name, render=False)
        self.plotter.render()

    # ----------------------------------------------------------------- camera
    def _bounds(self) -> tuple[np.ndarray, float]:
        """Centre and diagonal (mm) of what is visible, from VTK's cached dataset bounds."""
        actors = self.plotter.renderer.actors if self.plotter is not None else {}
        boxes = [np.asarray(d.bounds, dtype=np.float64).reshape(3, 2)
                 for n, d in self._data.items()
                 if d.n_points and (n not in actors or actors[n].GetVisibility())]
        if not boxes:
            return np.array([0.0, 0.0, 1100.0]), 300.0
        lo = np.min([b[:, 0] for b in boxes], axis=0)
        hi = np.max([b[:, 1] for b in boxes], axis=0)
        return (lo + hi) / 2, float(max(np.linalg.norm(hi - lo), 1.0))

    def set_standard_view(self, which: str, render: bool = True) -> None:
        """Look from one of :data:`STANDARD_VIEWS` (``"front"`` is the camera's side, y down).

        ``"camera"`` and ``"side"`` are kept as names of ``"front"`` and ``"right"``.
        """
        which = VIEW_ALIASES.get(which, which)
        if which not in STANDARD_VIEWS:
            raise ValueError(f"standard view must be one of {', '.join(STANDARD_VIEWS)}; "
                             f"got {which!r}")
        p = self.ensure_interactor()
        c, d = self._bounds()
        eye, up = _EYES[which]
        p.camera_position = [tuple(c + d * np.array(eye)), tuple(c), up]
        p.reset_camera_clipping_range()
        if render:
            p.render()

    def reset_view(self) -> None:
        """Show everything from the camera's side."""
        self.set_standard_view("front", render=False)
        # VTK's own reset: pyvista's reset_camera renders even with render=False
        self.plotter.renderer.ResetCamera()
        self.plotter.renderer.ResetCameraClippingRange()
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
            self._camera_set = True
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

    # ----------------------------------------------------------------- keys
    def eventFilter(self, obj: Any, event: Any) -> bool:  # noqa: N802 - Qt's name
        """Answer :data:`VIEW_KEYS` in the 3D view and swallow VTK's other single keys."""
        from PySide6.QtCore import QEvent, Qt

        if self.plotter is None or obj is not self.plotter.interactor:
            return False
        if event.type() not in (QEvent.Type.KeyPress, QEvent.Type.KeyRelease):
            return False
        mods = event.modifiers() & ~Qt.KeyboardModifier.KeypadModifier
        if mods not in (Qt.KeyboardModifier.NoModifier, Qt.KeyboardModifier.ShiftModifier):
            return False  # Ctrl/Alt combinations are the window's shortcuts
        text = event.text().lower()
        if not text or not text.isprintable():
            return False  # arrows, Escape, ...: VTK's camera keys are harmless
        if event.type() == QEvent.Type.KeyPress:
            if text in VIEW_KEYS and text.isdigit():
                self.set_standard_view(STANDARD_VIEWS[int(text) - 1])
            elif text == "r":
                self.reset_view()
        return True  # every other printable key: not to VTK (stereo, wireframe, exit, ...)

    # ----------------------------------------------------------------- markers
    def add_marker(self, point: Any, label: str = "", render: bool = True) -> int:
        """Draw a marker (a red dot with its label) at ``point`` (mm); returns its number."""
        self._markers.append((np.asarray(point, dtype=np.float64).reshape(3), str(label)))
        self._draw_markers(render)
        return len(self._markers)

    @property
    def markers(self) -> list[tuple[np.ndarray, str]]:
        """The markers shown: (point mm, label)."""
        return list(self._markers)

    def clear_markers(self, render: bool = True) -> None:
        """Remove every marker and distance line."""
        self._markers.clear()
        self._distance = None
        self._draw_markers(render)

    def show_distance(self, a: Any, b: Any, render: bool = True) -> float:
        """Draw the segment between two points with its length; returns the length in mm."""
        a = np.asarray(a, dtype=np.float64).reshape(3)
        b = np.asarray(b, dtype=np.float64).reshape(3)
        self._distance = (a, b)
        self._draw_markers(render)
        return float(np.linalg.norm(b - a))

    def _draw_markers(self, render: bool) -> None:
        import pyvista as pv

        p = self.ensure_interactor()
        for name in ("_markers", "_distance", "_distance_label"):
            p.remove_actor(name, render=False)
        if self._markers:
            pts = np.array([m[0] for m in self._markers])
            labels = [f"{i + 1} {m[1]}".strip() for i, m in enumerate(self._markers)]
            p.add_point_labels(pts, labels, name="_markers", point_size=12,
                               point_color="#d62728", render_points_as_spheres=True,
                               font_size=12, shape_opacity=0.6, always_visible=True,
                               pickable=False, render=False)
        if self._distance is not None:
            a, b = self._distance
            p.add_mesh(pv.Line(a, b), color="#d62728", line_width=3, name="_distance",
                       pickable=False, reset_camera=False, render=False)
            p.add_point_labels(((a + b) / 2)[None], [f"{np.linalg.norm(b - a):.3f} mm"],
                               name="_distance_label", font_size=14, shape_opacity=0.8,
                               show_points=False, always_visible=True, pickable=False,
                               render=False)
        if render:
            p.render()

    # ----------------------------------------------------------------- picking
    def nearest_shown_point(self, point: Any) -> tuple[str, int, np.ndarray] | None:
        """The shown cloud or mesh point nearest ``point``: (name, index, xyz mm), or None."""
        best: tuple[float, str, int, np.ndarray] | None = None
        q = np.asarray(point, dtype=np.float64).reshape(3)
        actors = self.plotter.renderer.actors if self.plotter is not None else {}
        for name, d in self._data.items():
            if not d.n_points or (name in actors and not actors[name].GetVisibility()):
                continue
            pts = np.asarray(d.points, dtype=np.float64)
            i = int(np.argmin(np.sum((pts - q) ** 2, axis=1)))
            dist = float(np.sum((pts[i] - q) ** 2))
            if best is None or dist < best[0]:
                best = (dist, name, i, pts[i])
        return None if best is None else best[1:]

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
                best = (dist, text, name, pts[i])
        text = best[1] if best else "nothing shown"
        self.pick_text = text
        self.info.setText(text)
        self.info.setToolTip(text)
        if best is not None and self.plotter is not None:
            # a small cross-hair dot where the reading was taken (replaced by the next pick)
            self.plotter.add_points(best[3][None], color="#ff00ff", point_size=14,
                                    render_points_as_spheres=True, name="_pick",
                                    pickable=False, reset_camera=False, render=False)
            self.plotter.render()
        self.picked.emit(q, text)
        return text

    def _on_pick(self, point: Any, *args: Any) -> None:
        if point is not None:
            self.pick(point)


# Vertical scale bars at the right edge, narrow enough for the title to stay inside the window:
# the title is centred over the bar and VTK clips what leaves the viewport ("uncertainty (m").
_BAR_ARGS = {"vertical": True, "position_x": 0.86, "position_y": 0.12, "width": 0.08,
             "height": 0.7, "fmt": "%.4g", "title_font_size": 14, "label_font_size": 12,
             "n_labels": 5}


def _view_colour(name: str) -> str:
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
               "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#637939"]
    digits = "".join(ch for ch in name if ch.isdigit())
    return palette[int(digits or 0) % len(palette)]


# ------------------------------------------------------------ loading off the GUI thread
@dataclass
class _ViewJob:
    name: str
    path: Path
    angle_deg: float = 0.0
    axis_point: Any = None
    axis_direction: Any = None
    every: int = 1
    pose: Any = None  # (4, 4) view -> model frame from the registration (takes precedence)


def _registered_poses(session_path: str | os.PathLike) -> dict[int, np.ndarray]:
    """View -> model-frame poses of the views the registration merged (``{}`` before a stitch).

    Views placed by these are where the mesh and the edits (``model/edits.json``) put
    them; without a registration the turntable prior places them.
    """
    import json

    from fringescan.processing.model import model_paths

    path = model_paths(session_path)["registration"]
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        views, poses = doc["views"], doc["poses"]
        merged = [d.get("merged", True) for d in doc.get("diagnostics", [{}] * len(views))]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    out = {}
    for v, T, ok in zip(views, poses, merged, strict=False):
        T = np.asarray(T, dtype=np.float64)
        if ok and T.shape == (4, 4) and np.all(np.isfinite(T)):
            out[int(v)] = T
    return out


def _ply_vertex_count(path: str | os.PathLike) -> int:
    """The vertex count in a PLY header (reads only the header)."""
    with open(path, "rb") as f:
        head = f.read(4096)
    for line in head.split(b"\n"):
        parts = line.split()
        if parts[:2] == [b"element", b"vertex"]:
            return int(parts[2])
        if line.strip() == b"end_header":
            break
    return 0


def _load_view(job: _ViewJob) -> tuple[str, np.ndarray, dict]:
    """Read, thin and place one view's cloud: ``(name, points (M, 3) mm, scalars)``."""
    from fringescan.processing.session import read_ply

    ply = read_ply(job.path)
    k = max(int(job.every), 1)
    pts = np.stack([ply["x"][::k], ply["y"][::k], ply["z"][::k]], axis=1).astype(np.float64)
    if job.pose is not None:
        T = np.asarray(job.pose, dtype=np.float64).reshape(4, 4)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    elif job.axis_point is not None and job.axis_direction is not None:
        pts = cloud_in_object_frame(pts, job.angle_deg, job.axis_point, job.axis_direction)
    skip = {"x", "y", "z", "nx", "ny", "nz", "row", "col", "red", "green", "blue"}
    scalars = {key: val[::k] for key, val in ply.items() if key not in skip}
    return job.name, pts, scalars


class _ViewLoader(QThread):
    """Reads the view clouds of a session for display; one signal per view."""

    loaded = Signal(int, str, object, object)

    def __init__(self, jobs: list[_ViewJob], generation: int, parent: Any = None) -> None:
        super().__init__(parent)
        self._jobs, self._generation = jobs, generation

    def run(self) -> None:  # noqa: D102
        for job in self._jobs:
            if self.isInterruptionRequested():
                return
            self.loaded.emit(self._generation, *_load_view(job))


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals of a triangle mesh: the area-weighted mean of its faces' normals.

    What smooth shading needs, computed with numpy (which releases the GIL for
    the array work) so a loader thread can do it while the window keeps
    running; VTK's normals filter would hold the GIL for its whole run.
    A vertex that no triangle uses gets a zero normal.

    Examples
    --------
    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> vertex_normals(v, np.array([[0, 1, 2]])).tolist()
    [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # 2 x area, outward
    n = np.zeros_like(v)
    for k in range(3):  # one bincount per component: the sum over each vertex's faces
        w = np.repeat(face[:, k], 3)
        n[:, k] = np.bincount(t.ravel(), weights=w, minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _textured_model(arrays: Mapping[str, np.ndarray], image: np.ndarray) -> dict[str, Any]:
    """The display objects of a textured model: the mesh, its texture, the filled overlay.

    Built on the loader thread: the arrays are copied and the vertex normals
    computed by numpy with the GIL released, so the GUI thread only adds actors.
    """
    import pyvista as pv

    verts = np.ascontiguousarray(arrays["vertices"], dtype=np.float64)
    tri = np.ascontiguousarray(arrays["triangles"], dtype=np.int64).reshape(-1, 3)
    normals = vertex_normals(verts, tri)
    filled = arrays.get("triangle_filled")
    filled = (np.asarray(filled, bool).reshape(-1) if filled is not None
              else np.zeros(len(tri), bool))
    # the textured actor holds the measured triangles only, and the filled ones are a
    # separate opaque actor: each triangle is drawn once, with no translucent pass (with
    # llvmpipe a translucent overlay drawn over the whole textured model made a 40k-triangle
    # frame 31 ms, the split one 21 ms: bench_viewport.py's "filled cap" rows). The
    # measured part keeps every vertex, so its bounds are the whole model's.
    shown = tri[~filled]
    mesh = pv.PolyData(verts, np.hstack([np.full((len(shown), 1), 3), shown]).ravel())
    mesh.active_texture_coordinates = np.asarray(arrays["uvs"], dtype=np.float32)
    mesh.point_data["Normals"] = normals
    mesh.point_data.active_normals_name = "Normals"
    out: dict[str, Any] = {"mesh": mesh, "texture": pv.Texture(image), "triangles": len(tri),
                           "filled": None, "n_filled": 0}
    if np.any(filled):
        sub = tri[filled]
        used, local = np.unique(sub, return_inverse=True)
        overlay = pv.PolyData(verts[used],
                              np.hstack([np.full((len(sub), 1), 3),
                                         local.reshape(-1, 3)]).ravel())
        overlay.point_data["Normals"] = normals[used]
        overlay.point_data.active_normals_name = "Normals"
        out["filled"], out["n_filled"] = overlay, len(sub)
    return out


class _MeshLoader(QThread):
    """Reads a textured mesh (the NPZ arrays of ``texture_session``) and its PNG atlas (RGB).

    ``np.load`` and ``cv2.imread`` spend their time outside Python, so the
    window keeps the GIL (a VTK OBJ reader on a thread holds it for the whole read);
    the display objects are built here too (:func:`_textured_model`).
    """

    loaded = Signal(object, object)

    def __init__(self, path: Path, parent: Any = None) -> None:
        super().__init__(parent)
        self._path = Path(path)

    def run(self) -> None:  # noqa: D102
        import cv2

        with np.load(self._path) as d:
            arrays = {k: d[k] for k in ("vertices", "triangles", "uvs", "triangle_filled")
                      if k in d.files}
        png = self._path.with_suffix(".png")
        image = cv2.imread(os.fspath(png), cv2.IMREAD_COLOR)[:, :, ::-1].copy()
        self.loaded.emit(_textured_model(arrays, image), image)
