"""The fringescan desktop application: session panel, 3D viewport, image views, graph editor.

Start it with ``fringescan gui [PROJECT]`` (declared in ``app/cli_gui.py``,
which imports this module only when the command runs) or :func:`main`. The
window opens before the heavy modules load: the VTK viewport (pyvista, VTK) is
created just after the window is shown, and open3d loads when the first capture starts.

Layout: the session panel on the left (device, object, protocol, bit depth
with the Table 4.1 frame rate, exposure, live preview, the ring of turntable
views, capture, process, rescan, stitch + mesh and cancel); tabs for the 3D
viewport with its cutting plane and cross-section profile, the image views,
the processing-graph editor and the live camera image; File menu for projects
(new, open, save, recent), sessions, graphs and exports (the stitched mesh as
STL/PLY/OBJ/GLB/STEP, shown clouds and meshes as PLY/OBJ/STL/VTP, screenshots).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from PySide6.QtCore import Qt, QTimer
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (
    QApplication,
    QDockWidget,
    QFileDialog,
    QMainWindow,
    QMessageBox,
    QSplitter,
    QTabWidget,
)

from fringescan.app.graph_editor import GraphEditor
from fringescan.app.image_views import ImageViews
from fringescan.app.live_preview import LivePreview
from fringescan.app.project import Project, RecentFiles, load_project, save_project
from fringescan.app.section_view import SectionTool
from fringescan.app.session_panel import CaptureSettings, SessionPanel
from fringescan.app.viewport import Viewport

__all__ = ["MainWindow", "main"]

TAB_VIEWPORT, TAB_IMAGES, TAB_GRAPH, TAB_LIVE = 0, 1, 2, 3


def _default_graph_document() -> dict:
    import json

    from fringescan.resources import graph_path

    return json.loads(graph_path("thesis-sculpture").read_text(encoding="utf-8"))


class MainWindow(QMainWindow):
    """The application window; all views observe the same session and graph.

    Parameters
    ----------
    settings : QSettings, optional
        Where recent files are kept (tests pass a temporary one).
    registry : Registry, optional
        Node types of the graph editor (default: every registered plugin).
    """

    def __init__(self, settings: Any = None, registry: Any = None) -> None:
        super().__init__()
        self.setWindowTitle("fringescan")
        self.resize(1500, 920)
        self.project_path: Path | None = None
        self.recent = RecentFiles(settings)

        self.session_panel = SessionPanel()
        dock = QDockWidget("Session", self)
        dock.setObjectName("session_dock")
        dock.setWidget(self.session_panel)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable)
        self.addDockWidget(Qt.LeftDockWidgetArea, dock)

        self.viewport = Viewport()
        self.section_tool = SectionTool(self.viewport)
        view3d = QSplitter(Qt.Horizontal)
        view3d.addWidget(self.viewport)
        view3d.addWidget(self.section_tool)
        view3d.setStretchFactor(0, 1)
        view3d.setStretchFactor(1, 0)
        view3d.setCollapsible(0, False)
        view3d.setSizes([1000, 380])
        self.images = ImageViews()
        self.editor = GraphEditor(registry=registry, document=_default_graph_document())
        self.live = LivePreview()
        self.tabs = QTabWidget()
        self.tabs.addTab(view3d, "3D view")
        self.tabs.addTab(self.images, "Images")
        self.tabs.addTab(self.editor, "Processing graph")
        self.tabs.addTab(self.live, "Live")  # last: saved projects keep their tab indices
        self.setCentralWidget(self.tabs)
        self.session_panel.live_requested.connect(self._start_live)
        # the preview never competes with a capture or a stitch for the CPU
        self.session_panel.busy_changed.connect(lambda busy: busy and self.live.stop(wait=False))
        # the exposure chosen live is the exposure captured with
        self.live.exposure.valueChanged.connect(self.session_panel.exposure.setValue)

        self.session_panel.graph_provider = self.editor.graph_copy
        self.editor.overrides_provider = self.run_overrides
        self.session_panel.session_changed.connect(self._session_changed)
        self.session_panel.view_selected.connect(self.images.set_view)
        self.session_panel.view_processed.connect(self._view_processed)
        self.session_panel.process_finished.connect(self._process_finished)
        self.session_panel.model_finished.connect(self._model_finished)
        self.session_panel.capture_finished.connect(lambda *_: self.images.refresh())
        self.session_panel.work_failed.connect(lambda m: self.statusBar().showMessage(m, 10000))
        self.editor.run_finished.connect(self._graph_run_finished)
        self.viewport.picked.connect(lambda p, text: self.statusBar().showMessage(text))
        self._build_menus()
        self.statusBar().showMessage("ready")
        self._viewport_started = False

    # ----------------------------------------------------------------- menus
    def _action(self, menu: Any, text: str, slot: Any, shortcut: Any = None) -> QAction:
        a = QAction(text, self)
        if shortcut is not None:
            a.setShortcut(QKeySequence(shortcut))
        a.triggered.connect(lambda *_: slot())
        menu.addAction(a)
        return a

    def _build_menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        self._action(m, "New project", self.new_project, QKeySequence.New)
        self._action(m, "Open project...", self._open_project_dialog, QKeySequence.Open)
        self.recent_menu = m.addMenu("Recent projects")
        self.recent_menu.aboutToShow.connect(self._fill_recent)
        self._action(m, "Save project", self._save_project_dialog, QKeySequence.Save)
        self._action(m, "Save project as...", lambda: self._save_project_dialog(True))
        m.addSeparator()
        self._action(m, "Open session folder...", self._open_session_dialog)
        self._action(m, "Open graph...", self.editor.open_dialog)
        self._action(m, "Save graph as...", self.editor.save_dialog)
        m.addSeparator()
        self._action(m, "Export mesh (STL, PLY, OBJ, GLB, STEP)...", self._export_mesh_dialog)
        self._action(m, "Export shown clouds and meshes...", self._export_dialog)
        self._action(m, "Export screenshot...", self._screenshot_dialog)
        m.addSeparator()
        self._action(m, "Quit", self.close, QKeySequence.Quit)
        e = self.menuBar().addMenu("&Edit")
        undo = self.editor.undo_stack.createUndoAction(self, "Undo")
        undo.setShortcut(QKeySequence.Undo)
        redo = self.editor.undo_stack.createRedoAction(self, "Redo")
        redo.setShortcut(QKeySequence.Redo)
        e.addAction(undo)
        e.addAction(redo)
        c = self.menuBar().addMenu("&Session")
        self._action(c, "Check session...", self.check_session_dialog)
        r = self.menuBar().addMenu("&Rig")
        self._action(r, "Choose rig file...", lambda: self._choose_device("choose"))
        self._action(r, "New rig from the detected devices...",
                     lambda: self._choose_device("new"))
        self._action(r, "Calibration capture...", self.calibration_capture_dialog)
        v = self.menuBar().addMenu("&View")
        for name in ("camera", "top", "side", "isometric"):
            self._action(v, f"Look from {name}", lambda n=name: self.viewport.set_standard_view(n))
        self._action(v, "Reset view", self.viewport.reset_view)

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        for p in self.recent.paths():
            self._action(self.recent_menu, p, lambda p=p: self.open_project(p))

    # ----------------------------------------------------------------- lifetime
    def showEvent(self, event: Any) -> None:  # noqa: D102
        super().showEvent(event)
        if not self._viewport_started:
            self._viewport_started = True
            # VTK loads after the window is on screen, so start-up stays fast.
            QTimer.singleShot(100, self.viewport.ensure_interactor)

    def closeEvent(self, event: Any) -> None:  # noqa: D102
        self.session_panel.cancel()
        self.editor.cancel()
        self.live.stop()
        self.session_panel.wait(20000)
        self.editor.wait(20000)
        self.section_tool.set_enabled(False)
        self.viewport.close_interactor()
        super().closeEvent(event)

    # ----------------------------------------------------------------- session and results
    def _session_changed(self, path: str) -> None:
        self.images.set_session(path)
        self.setWindowTitle(f"fringescan - {Path(path).name}")
        if self.viewport.plotter is None:  # the viewport starts after the window shows
            QTimer.singleShot(200, lambda: self._show_results(path))
        else:
            self._show_results(path)

    def _show_results(self, path: str) -> None:
        """Show a session's view clouds and, when it has one, its textured model."""
        if path != self.session_panel.session_path:
            return
        self.viewport.ensure_interactor()
        from fringescan.processing.model import model_paths

        if model_paths(path)["textured"].is_file():
            self.viewport.show_clouds.setChecked(False)  # the model hides the clouds
        if any((Path(path) / v["folder"] / "results" / "points.ply").is_file()
               for v in self.images.session.views):
            self.viewport.show_session(path)
        if "model" in self.viewport.actor_names():
            self.viewport.remove("model")
        self.viewport.show_model(path)

    def _start_live(self, obj: str, exposure_ms: float) -> None:
        """Show the live camera image of the session panel's rig (its object and exposure)."""
        self.tabs.setCurrentWidget(self.live)
        self.live.set_rig_file(self.session_panel.rig_file())
        if self.live.is_running:
            self.live.set_object(obj)
            self.live.set_exposure(exposure_ms)
        else:
            self.live.start(object=obj, exposure_ms=exposure_ms)

    def _view_processed(self, view: int, result: dict) -> None:
        self.images.set_maps(view, result.get("maps", {}))

    def _process_finished(self, results: dict) -> None:
        if self.session_panel.session_path:
            self.session_panel.open_session(self.session_panel.session_path)
            self.statusBar().showMessage(f"processed {len(results)} views", 10000)

    def _model_finished(self, result: dict) -> None:
        path = self.session_panel.session_path
        if path:
            self.viewport.show_model(path)  # hides the clouds before the tab shows them
            self.tabs.setCurrentIndex(TAB_VIEWPORT)
            self.statusBar().showMessage(self.session_panel.last_message, 20000)

    def _graph_run_finished(self, results: dict) -> None:
        """Show the last cloud the graph produced, placed by the turntable like the views."""
        import numpy as np

        clouds = [outs["points"] for outs in results.values()
                  if isinstance(outs.get("points"), dict) and "points" in outs["points"]]
        if not clouds:
            return
        cloud = clouds[-1]
        pts = np.asarray(cloud["points"], dtype=np.float64).reshape(-1, 3)
        ok = np.all(np.isfinite(pts), axis=1)
        if cloud.get("valid") is not None:
            ok &= np.asarray(cloud["valid"]).reshape(-1)
        if cloud.get("normals") is not None:  # as the PLY writer keeps them
            ok &= np.all(np.isfinite(np.asarray(cloud["normals"]).reshape(-1, 3)), axis=1)
        # drawn thinned like the session's clouds: a quarter of the display budget
        from fringescan.app.viewport import DISPLAY_BUDGET

        every = max(1, int(np.ceil(int(ok.sum()) / (DISPLAY_BUDGET // 4))))
        scal = {k: np.asarray(cloud[k]).reshape(-1)[ok][::every]
                for k in ("intensity", "modulation") if cloud.get(k) is not None}
        pts = pts[ok][::every]
        session = self.images.session
        view = self.session_panel.selected_view()
        if session is not None and view is not None:
            from fringescan.app.viewport import cloud_in_object_frame

            cal = session.calibration
            if cal.turntable_axis_point is not None:
                angle = float(session._view(view).get("angle_deg", 0.0))
                pts = cloud_in_object_frame(pts, angle, cal.turntable_axis_point,
                                            cal.turntable_axis_direction)
        self.viewport.show_cloud("graph_result", pts, scal)
        self.statusBar().showMessage(f"graph result: {int(ok.sum())} points"
                                     + (f" (every {every}th shown)" if every > 1 else ""), 10000)

    def run_overrides(self) -> dict:
        """Run-only values for the graph editor: the open session and selected view for
        every ``source.session_view`` whose path is empty."""
        out: dict = {}
        path = self.session_panel.session_path
        if not path:
            return out
        view = self.session_panel.selected_view() or 0
        g = self.editor.graph
        for n in g.node_ids:
            if g.node_type(n) == "source.session_view" and not g.params(n).get("path"):
                out[n] = {"path": os.fspath(path)}
                if not g.params(n).get("reference"):
                    out[n]["view"] = int(view)
        return out

    def open_session(self, path: str | os.PathLike) -> None:
        """Show an existing session folder."""
        self.session_panel.open_session(path)

    # ----------------------------------------------------------------- projects
    def project(self) -> Project:
        """The window's state as a :class:`Project`."""
        return Project(session=self.session_panel.session_path,
                       graph=self.editor.document(),
                       session_settings=self.session_panel.settings().to_dict(),
                       view={"camera": self.viewport.camera_state(),
                             "color_by": self.viewport.color_by.currentText(),
                             "point_size": float(self.viewport.point_size.value()),
                             "tab": int(self.tabs.currentIndex()),
                             "selected_view": self.session_panel.selected_view(),
                             "image_kind": self.images.kind.currentText()})

    def save_project(self, path: str | os.PathLike) -> Path:
        """Write the project file and remember it in the recent files."""
        p = save_project(path, self.project())
        self.project_path = p
        self.recent.add(p)
        self.statusBar().showMessage(f"saved {p}", 5000)
        return p

    def open_project(self, path: str | os.PathLike) -> None:
        """Restore a project: settings, session, graph, viewport camera, open tab."""
        proj = load_project(path)
        self.session_panel.set_settings(CaptureSettings.from_dict(proj.session_settings))
        if proj.graph is not None:
            self.editor._apply(proj.graph)
            self.editor.undo_stack.clear()
        if proj.session and (Path(proj.session) / "session.json").is_file():
            self.session_panel.open_session(proj.session)
        elif proj.session:
            self.session_panel.folder.setText(proj.session)
        v = proj.view
        if v.get("color_by"):
            self.viewport.color_by.setCurrentText(v["color_by"])
        if v.get("point_size"):
            self.viewport.point_size.setValue(float(v["point_size"]))
        if v.get("camera"):
            self.viewport.set_camera_state(v["camera"])
        if v.get("image_kind"):
            self.images.kind.setCurrentText(v["image_kind"])
        if v.get("selected_view") is not None and proj.session:
            self.session_panel.select_view(int(v["selected_view"]))
        self.tabs.setCurrentIndex(int(v.get("tab", 0)))
        self.project_path = Path(path)
        self.recent.add(path)

    def new_project(self) -> None:
        """Forget the session; start from the built-in graph."""
        self.project_path = None
        self.session_panel.session_path = None
        self.session_panel.folder.setText("")
        self.session_panel.ring.set_views({}, {})
        self.viewport.clear()
        self.images.set_session(None)
        self.editor.new_graph(_default_graph_document())

    def _open_project_dialog(self) -> None:
        name, _ = QFileDialog.getOpenFileName(self, "Open project", "",
                                              "fringescan projects (*.fsproj *.json)")
        if name:
            try:
                self.open_project(name)
            except (ValueError, OSError) as exc:
                QMessageBox.warning(self, "fringescan", str(exc))

    def _save_project_dialog(self, ask: bool = False) -> None:
        path = self.project_path
        if path is None or ask:
            name, _ = QFileDialog.getSaveFileName(self, "Save project", "",
                                                  "fringescan projects (*.fsproj)")
            if not name:
                return
            path = Path(name)
        self.save_project(path)

    def _open_session_dialog(self) -> None:
        name = QFileDialog.getExistingDirectory(self, "Session folder")
        if name:
            try:
                self.open_session(name)
            except ValueError as exc:
                QMessageBox.warning(self, "fringescan", str(exc))

    def check_session_dialog(self, path: str | None = None) -> Any:
        """Session > Check: the report of `fringescan check` for the open session."""
        path = path or self.session_panel.session_path
        if not path:
            QMessageBox.information(self, "fringescan", "Open or capture a session first.")
            return None
        from fringescan.app.check_report import CheckReportDialog

        dlg = CheckReportDialog(path, self)
        dlg.show()
        dlg.run_checks()
        return dlg

    def _choose_device(self, what: str) -> None:
        box = self.session_panel.device
        box.setCurrentIndex(box.findData(what))
        self.session_panel._device_chosen(box.currentIndex())

    def calibration_capture_dialog(self, out_folder: str | None = None) -> Any:
        """Capture board poses with the session panel's rig (Rig > Calibration capture)."""
        rig = self.session_panel.rig_file()
        if rig is None:
            QMessageBox.information(self, "fringescan", "Choose a rig file first (Rig > Choose "
                                    "rig file, or the session panel's device box): the "
                                    "calibration is of that rig's camera and projector.")
            return None
        if out_folder is None:
            out_folder = QFileDialog.getExistingDirectory(self, "Folder for the board poses")
            if not out_folder:
                return None
        from fringescan.app.calibration_dialog import CalibrationCaptureDialog

        self.live.stop(wait=True)  # the camera belongs to the calibration now
        dlg = CalibrationCaptureDialog(rig, out_folder, self)
        dlg.open()
        return dlg

    def _export_mesh_dialog(self) -> None:
        from fringescan.processing.model import model_paths

        path = self.session_panel.session_path
        if not path or not model_paths(path)["mesh"].is_file():
            QMessageBox.information(self, "fringescan", "No mesh yet: capture, process, then "
                                    "Stitch + mesh in the session panel.")
            return
        filters = ("STL (*.stl);;PLY with colours (*.ply);;OBJ textured (*.obj);;"
                   "glTF binary textured (*.glb);;STEP (*.step)")
        name, chosen = QFileDialog.getSaveFileName(self, "Export mesh (mm)",
                                                   str(model_paths(path)["mesh"].parent),
                                                   filters)
        if not name:
            return
        fmt = Path(name).suffix.lstrip(".").lower()
        if fmt not in ("stl", "ply", "obj", "glb", "step", "stp"):
            fmt = chosen.split("*.")[-1].rstrip(")")
            name = f"{name}.{fmt}"
        self.session_panel.export_mesh(name, fmt, texture_px=2048 if fmt in ("obj", "glb")
                                       else 0)

    def _export_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export into folder")
        if folder:
            for name in self.viewport.actor_names():
                self.viewport.export(name, Path(folder) / f"{name}.ply")

    def _screenshot_dialog(self) -> None:
        name, _ = QFileDialog.getSaveFileName(self, "Screenshot", "", "PNG (*.png)")
        if name:
            self.screenshot(name)

    def screenshot(self, path: str | os.PathLike) -> Path:
        """Save the whole window (Qt widgets and the VTK view) as PNG."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if self.viewport.plotter is not None:
            self.viewport.plotter.render()
        QApplication.processEvents()
        self.grab().save(os.fspath(path), "PNG")
        return path


# --------------------------------------------------------------------------- entry points
def main(argv: list[str] | None = None) -> int:
    """Run the application: ``main(["project.fsproj"])``; returns the exit status."""
    t0 = time.perf_counter()
    ap = argparse.ArgumentParser(prog="fringescan gui", description="the fringescan window")
    ap.add_argument("project", nargs="?", default=None,
                    help="project file (.fsproj) or session folder to open")
    ap.add_argument("--exit-when-shown", action="store_true",
                    help="print the launch-to-window time and quit once the window is shown "
                         "(for measurements and smoke tests)")
    args = ap.parse_args(argv)
    os.environ.setdefault("QT_API", "pyside6")
    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("fringescan")
    win = MainWindow()
    if args.project:
        p = Path(args.project)
        if p.is_dir():
            win.open_session(p)
        else:
            win.open_project(p)
    win.show()
    if args.exit_when_shown:
        def report() -> None:
            print(f"fringescan gui: window shown {time.perf_counter() - t0:.3f} s after main()",
                  flush=True)
            win.close()
            app.quit()
        QTimer.singleShot(0, report)
    return int(app.exec())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
