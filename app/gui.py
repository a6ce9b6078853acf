"""The fringescan desktop application: session panel, 3D viewport, image views, graph editor.

Start it with ``fringescan gui [PROJECT]`` (declared in ``app/cli_gui.py``,
which imports this module only when the command runs) or :func:`main`. The
window opens before the heavy modules load: the VTK viewport (pyvista, VTK) is
created just after the window is shown, and open3d loads when the first capture starts.

Layout: the session panel in a dock on the left (device, object, protocol, bit
depth with the Table 4.1 frame rate, exposure, live preview, the ring of
turntable views, capture, process, rescan, stitch + mesh and cancel), the
cutting plane and its cross-section profile in a dock on the right; both docks
scroll, can be closed (View menu brings them back), tabbed or floated, so the
window fits 1280 x 720 px (and 1920 x 1080 at 150 %). Tabs for the 3D
viewport, the image views, the processing-graph editor and the live camera
image; File menu for projects (new, open, save, recent), sessions, graphs and
exports (the stitched mesh as STL/PLY/OBJ/GLB/STEP, shown clouds and meshes as
PLY/OBJ/STL/VTP, screenshots); Session menu for the work with its keys
(:data:`SHORTCUTS`); View menu with the standard views, the docks and Show rig
(each camera's and the projector's frustum and the turntable axis, from the
session's calibration: :mod:`fringescan.app.rig_view`); Help menu with the
keyboard shortcuts and About.

The window remembers its geometry, its docks and the last project
(``QSettings``), asks before closing while work runs or edits are unsaved
(Save / Discard / Cancel), and autosaves an edited project to a recovery file
that the next start offers to restore (:meth:`MainWindow.offer_recovery`).
While Process runs, each view's cloud is drawn as soon as that view is done.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QDateTime, Qt, QThread, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (
    QApplication,
    QDialog,
    QDialogButtonBox,
    QDockWidget,
    QFileDialog,
    QHeaderView,
    QLabel,
    QMainWindow,
    QMessageBox,
    QScrollArea,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from fringescan.app.edit_tools import EditTools
from fringescan.app.graph_editor import GraphEditor
from fringescan.app.image_views import ImageViews
from fringescan.app.live_preview import LivePreview
from fringescan.app.project import Project, RecentFiles, load_project, save_project
from fringescan.app.section_view import SectionTool
from fringescan.app.session_panel import CaptureSettings, SessionPanel
from fringescan.app.viewport import STANDARD_VIEWS, VIEW_KEYS, Viewport

__all__ = ["AUTOSAVE_MS", "SHORTCUTS", "MainWindow", "component_versions", "main"]

TAB_VIEWPORT, TAB_IMAGES, TAB_GRAPH, TAB_LIVE, TAB_LIVE3D = 0, 1, 2, 3, 4

# The window's own keys. Function keys for the work, so that the digits 1-7 and the
# numeric keypad stay free for the 3D view's standard views, and no plain letter is
# taken from the viewport or the graph editor.
SHORTCUTS = {
    "capture": "F5",
    "process": "F6",
    "process_again": "Shift+F6",
    "model": "F7",
    "rescan": "F8",
    "live": "F9",
    "cancel": "Ctrl+.",
    "check": "Ctrl+Shift+K",
    "shortcuts": "F1",
}

AUTOSAVE_MS = 60_000  # an edited project is written to the recovery file once a minute


def component_versions() -> dict[str, str]:
    """Versions of fringescan and the libraries it measures with, for Help > About.

    Read from the installed distributions' metadata, so nothing heavy (VTK,
    Open3D) is imported to show them.

    Examples
    --------
    >>> v = component_versions()
    >>> list(v)[:3]
    ['fringescan', 'Python', 'Qt']
    """
    import importlib.metadata as md
    import platform

    from PySide6 import __version__ as pyside_version
    from PySide6.QtCore import qVersion

    def dist(*names: str) -> str:
        for name in names:
            try:
                return md.version(name)
            except md.PackageNotFoundError:
                continue
        return "not installed"

    return {"fringescan": dist("fringescan"),
            "Python": platform.python_version(),
            "Qt": f"{qVersion()} (PySide6 {pyside_version})",
            "VTK": dist("vtk"),
            "Open3D": dist("open3d", "open3d-cpu"),
            "OpenCV": dist("opencv-python", "opencv-python-headless",
                           "opencv-contrib-python", "opencv-contrib-python-headless"),
            "numpy": np.__version__}


def _scrolled(widget: QWidget) -> QScrollArea:
    """``widget`` in a scroll area: a long form stays reachable on a small screen."""
    area = QScrollArea()
    area.setWidget(widget)
    area.setWidgetResizable(True)
    area.setFrameShape(QScrollArea.NoFrame)
    return area


class _CloudReader(QThread):
    """Reads one processed view's cloud off the GUI thread, thinned and placed by the
    turntable as :meth:`Viewport.show_session` places it."""

    read = Signal(str, object, object)

    def __init__(self, name: str, path: Path, every: int, angle_deg: float, axis_point: Any,
                 axis_direction: Any, parent: Any = None) -> None:
        super().__init__(parent)
        self._args = (name, path, max(int(every), 1), angle_deg, axis_point, axis_direction)

    def run(self) -> None:  # noqa: D102
        from fringescan.app.viewport import cloud_in_object_frame
        from fringescan.processing.session import read_ply

        name, path, k, angle, c, d = self._args
        try:
            ply = read_ply(path)
        except (OSError, ValueError):  # replaced meanwhile: the final show_session draws it
            return
        pts = np.stack([ply["x"][::k], ply["y"][::k], ply["z"][::k]], axis=1).astype(float)
        if c is not None and d is not None:
            pts = cloud_in_object_frame(pts, angle, c, d)
        skip = {"x", "y", "z", "nx", "ny", "nz", "row", "col", "red", "green", "blue"}
        self.read.emit(name, pts, {key: v[::k] for key, v in ply.items() if key not in skip})


def _default_graph_document() -> dict:
    import json

    from fringescan.resources import graph_path

    return json.loads(graph_path("thesis-sculpture").read_text(encoding="utf-8"))


def _import_session_modules() -> None:
    """Import what opening a session needs, while the window idles after start-up.

    The first ``SessionPanel.open_session`` (at the end of a capture, or File > Open)
    imported these on the GUI thread: 50-85 ms of one event, the longest stall of the
    first capture (``benchmarks/bench_gui_stall.py``, first run of each window).
    """
    import fringescan.plugins.builtin  # noqa: F401
    import fringescan.processing.calibration_io  # noqa: F401
    import fringescan.processing.gamma  # noqa: F401
    import fringescan.processing.model  # noqa: F401
    import fringescan.processing.session  # noqa: F401
    import fringescan.processing.stereo  # noqa: F401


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
        self.project_path: Path | None = None
        self.recent = RecentFiles(settings)
        self.settings = self.recent.settings
        self.setDockOptions(QMainWindow.AnimatedDocks | QMainWindow.AllowTabbedDocks
                            | QMainWindow.AllowNestedDocks)

        self.session_panel = SessionPanel()
        self.session_dock = self._dock("Session", "session_dock", self.session_panel,
                                       Qt.LeftDockWidgetArea)
        self.viewport = Viewport()
        self.section_tool = SectionTool(self.viewport)
        self.section_dock = self._dock("Cutting plane", "section_dock", self.section_tool,
                                       Qt.RightDockWidgetArea)
        self.edit_tools = EditTools(self.viewport)
        self.edit_dock = self._dock("Edit and measure", "edit_dock", self.edit_tools,
                                    Qt.RightDockWidgetArea)
        self.tabifyDockWidget(self.section_dock, self.edit_dock)
        self.section_dock.raise_()
        self.images = ImageViews()
        self.editor = GraphEditor(registry=registry, document=_default_graph_document())
        self.editor.prepare_result = graph_result_cloud  # the numpy part, on the run thread
        self.live = LivePreview()
        self.tabs = QTabWidget()
        self.tabs.addTab(self.viewport, "3D view")
        self.tabs.addTab(_scrolled(self.images), "Images")
        self.tabs.addTab(self.editor, "Processing graph")
        self.tabs.addTab(_scrolled(self.live), "Live")  # appended: projects keep tab indices
        from fringescan.app.live_tab import LiveTab

        self.live3d = LiveTab(self)
        self.tabs.addTab(self.live3d, "Live 3D")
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
        self.edit_tools.measured.connect(lambda text: self.statusBar().showMessage(text, 20000))
        self.session_panel.export_finished.connect(self._export_finished)
        self.session_panel.view_processed.connect(self._draw_processed_view)
        self._readers: list[_CloudReader] = []
        self.rig: Any = None  # the RigGeometry drawn by View > Show rig (None: not shown)
        self._rig_names: list[str] = []
        self.viewport.clouds_shown.connect(lambda *_: self._refresh_rig())
        self._build_menus()
        self.statusBar().showMessage("ready")
        self._viewport_started = False
        self._restore_layout()
        self._saved_state = self._edit_state()
        self.autosave_timer = QTimer(self)
        self.autosave_timer.setInterval(AUTOSAVE_MS)
        self.autosave_timer.timeout.connect(self.autosave)
        self.autosave_timer.start()

    def _dock(self, title: str, name: str, widget: QWidget, area: Any) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(name)
        dock.setWidget(_scrolled(widget))
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable
                         | QDockWidget.DockWidgetClosable)
        self.addDockWidget(area, dock)
        return dock

    def _restore_layout(self) -> None:
        """The geometry and docks of the last session, else a size that fits the screen."""
        geometry = self.settings.value("window/geometry")
        state = self.settings.value("window/state")
        if geometry is not None:
            self.restoreGeometry(geometry)
        else:
            screen = QApplication.primaryScreen()
            avail = screen.availableGeometry() if screen is not None else None
            w, h = 1500, 920
            if avail is not None:
                w, h = min(w, avail.width()), min(h, avail.height())
            self.resize(w, h)
        if state is not None:
            self.restoreState(state)

    def _save_layout(self) -> None:
        self.settings.setValue("window/geometry", self.saveGeometry())
        self.settings.setValue("window/state", self.saveState())
        self.settings.sync()

    # ----------------------------------------------------------------- menus
    def _action(self, menu: Any, text: str, slot: Any, shortcut: Any = None,
                tip: str = "") -> QAction:
        a = QAction(text, self)
        if shortcut is not None:
            a.setShortcut(QKeySequence(shortcut))
        if tip:
            a.setStatusTip(tip)
        a.triggered.connect(lambda *_: slot())
        menu.addAction(a)
        return a

    def _work_action(self, menu: Any, key: str, text: str, slot: Any, button: Any = None
                     ) -> QAction:
        """A Session-menu action with its key; the panel's button shows the key too."""
        a = self._action(menu, text, slot, SHORTCUTS[key])
        keys = QKeySequence(SHORTCUTS[key]).toString(QKeySequence.NativeText)
        if button is not None:
            tip = button.toolTip()
            button.setToolTip(f"{tip} ({keys})" if tip else f"{text.rstrip('.')} ({keys})")
            a.setToolTip(button.toolTip())
        self.work_actions[key] = a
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
        self._action(m, "Quit", self.request_close, QKeySequence.Quit)
        e = self.menuBar().addMenu("&Edit")
        undo = self.editor.undo_stack.createUndoAction(self, "Undo")
        undo.setShortcut(QKeySequence.Undo)
        redo = self.editor.undo_stack.createRedoAction(self, "Redo")
        redo.setShortcut(QKeySequence.Redo)
        e.addAction(undo)
        e.addAction(redo)
        c = self.menuBar().addMenu("&Session")
        p = self.session_panel
        self.work_actions: dict[str, QAction] = {}
        self._work_action(c, "capture", "Capture", lambda: p.capture(), p.capture_button)
        self._work_action(c, "process", "Process", lambda: p.process(), p.process_button)
        self._work_action(c, "process_again", "Process again (every captured view)",
                          lambda: p.process(redo=True))
        self._work_action(c, "rescan", "Rescan the selected view", lambda: p.rescan(),
                          p.rescan_button)
        # a second turntable ring, the object tilted or turned over (its top and underside)
        self.new_pass_action = self._action(c, "New pass...", p.ask_new_pass,
                                            tip="capture another ring of views with the object "
                                                "tilted or turned over")
        self._work_action(c, "model", "Stitch + mesh", lambda: p.build_model(), p.model_button)
        self._work_action(c, "live", "Live preview", p.live_button.click, p.live_button)
        self._work_action(c, "cancel", "Cancel the running work", p.cancel, p.cancel_button)
        c.addSeparator()
        self._work_action(c, "check", "Check session...", self.check_session_dialog)
        r = self.menuBar().addMenu("&Rig")
        self._action(r, "Choose rig file...", lambda: self._choose_device("choose"))
        self._action(r, "New rig from the detected devices...",
                     lambda: self._choose_device("new"))
        self._action(r, "Calibration capture...", self.calibration_capture_dialog)
        v = self.menuBar().addMenu("&View")
        # The keys (1-7, r) belong to the 3D view (Viewport.eventFilter): shown after a tab,
        # not bound here, so typing digits in a spin box never turns the view.
        for i, name in enumerate(STANDARD_VIEWS):
            self._action(v, f"Look from the {name}\t{i + 1}",
                         lambda n=name: self.viewport.set_standard_view(n))
        self._action(v, "Reset view\tR", self.viewport.reset_view)
        # off by default: shown, the devices widen what Reset view frames (the object shrinks)
        self.show_rig_action = QAction("Show rig (cameras, projector, turntable axis)", self)
        self.show_rig_action.setCheckable(True)
        self.show_rig_action.setStatusTip("draw each camera's and the projector's frustum and "
                                          "the turntable axis from the session's calibration, "
                                          "in the clouds' frame (camera 1's), mm")
        self.show_rig_action.toggled.connect(self.show_rig)
        v.addAction(self.show_rig_action)
        v.addSeparator()
        for dock in (self.session_dock, self.section_dock, self.edit_dock):
            v.addAction(dock.toggleViewAction())  # a closed dock comes back from here
        h = self.menuBar().addMenu("&Help")
        self._work_action(h, "shortcuts", "Keyboard shortcuts", self.shortcuts_dialog)
        self._action(h, "About fringescan", self.about_dialog)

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
            QTimer.singleShot(1500, _import_session_modules)

    def closeEvent(self, event: Any) -> None:  # noqa: D102
        # The user's close (the window's close button) asks like File > Quit; a close
        # from the program itself (its shutdown, a script) does not.
        if event.spontaneous() and not self.confirm_close():
            event.ignore()
            return
        self._save_layout()
        self.autosave_timer.stop()
        self.remove_recovery()
        self.session_panel.cancel()
        self.editor.cancel()
        self.live.stop()
        self.live3d.stop()
        self.live3d.wait(5000)
        for reader in list(self._readers):  # one PLY read each: short
            reader.wait(10000)
        self.session_panel.wait(20000)
        self.editor.wait(20000)
        self.section_tool.set_enabled(False)
        self.viewport.close_interactor()
        super().closeEvent(event)

    # ----------------------------------------------------------------- closing, autosave
    def running_work(self) -> str:
        """What runs now, in words ("" when nothing does)."""
        parts = []
        if self.session_panel.is_busy:
            what = {"capture": "a capture", "process": "processing", "model": "stitch + mesh",
                    "export": "an export"}.get(self.session_panel._kind, "work")
            msg = self.session_panel.last_progress_message
            parts.append(what + (f" ({msg})" if msg else ""))
        if self.editor.is_running:
            parts.append("a graph run in the editor")
        return " and ".join(parts)

    def _edit_state(self) -> str:
        """What a save keeps of the user's edits (the camera pose is not an edit)."""
        p = self.project()
        return json.dumps({"session": p.session, "graph": p.graph,
                           "settings": p.session_settings}, sort_keys=True, default=str)

    def mark_saved(self) -> None:
        """Take what is shown now as the saved state (nothing to ask about on close)."""
        self._saved_state = self._edit_state()

    def is_modified(self) -> bool:
        """True when the project (session, settings or graph) changed since it was saved."""
        return self._edit_state() != self._saved_state

    def confirm_close(self) -> bool:
        """Ask before closing while work runs or edits are unsaved; True: go on closing.

        Save saves the project (asking for a file when it has none), Discard
        closes without saving; both stop the running work (finished frames and
        views stay on disk). Cancel keeps the window open.
        """
        work, modified = self.running_work(), self.is_modified()
        if not work and not modified:
            return True
        lines = []
        if work:
            lines.append(f"Running: {work}. Closing stops it; what is finished stays on "
                         "disk and Capture or Process resumes it.")
        if modified:
            name = self.project_path.name if self.project_path else "the new project"
            lines.append(f"{name} has unsaved changes (session, settings or graph).")
        box = QMessageBox(QMessageBox.Warning, "fringescan", "\n\n".join(lines),
                          QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel, self)
        box.setObjectName("close_question")
        box.setInformativeText("Save the project before closing?")
        box.setDefaultButton(QMessageBox.Save)
        box.exec()
        answer = box.standardButton(box.clickedButton())
        if answer == QMessageBox.Save:
            return self._save_project_dialog()
        return answer == QMessageBox.Discard

    def request_close(self) -> bool:
        """File > Quit: ask (:meth:`confirm_close`), then close; True when it closed."""
        if not self.confirm_close():
            return False
        return bool(self.close())

    def recovery_path(self) -> Path:
        """The autosave file, beside the settings file (a test's settings keep it apart)."""
        return Path(self.settings.fileName()).parent / "fringescan-recovery.fsproj"

    def autosave(self) -> Path | None:
        """Write the project to :meth:`recovery_path` when it has unsaved edits."""
        if not self.is_modified():
            return None
        proj = self.project()
        proj.view["project_file"] = os.fspath(self.project_path) if self.project_path else None
        proj.view["autosaved"] = QDateTime.currentDateTime().toString("yyyy-MM-dd hh:mm:ss")
        try:
            return save_project(self.recovery_path(), proj)
        except OSError as exc:  # a full disk must not stop the window; the user is told
            self.statusBar().showMessage(f"autosave failed: {exc}", 10000)
            return None

    def remove_recovery(self) -> None:
        """Forget the autosave (after a save, or a close that asked)."""
        self.recovery_path().unlink(missing_ok=True)

    def offer_recovery(self) -> bool:
        """On start: offer the project autosaved by a window that did not close normally.

        Returns True when it was restored (the project then counts as unsaved).
        """
        path = self.recovery_path()
        if not path.is_file():
            return False
        try:
            proj = load_project(path)
        except (ValueError, OSError) as exc:
            self.statusBar().showMessage(f"the autosaved project cannot be read: {exc}", 20000)
            path.unlink(missing_ok=True)
            return False
        when = proj.view.get("autosaved", "earlier")
        origin = proj.view.get("project_file")
        box = QMessageBox(QMessageBox.Question, "fringescan",
                          f"fringescan did not close normally. Restore the unsaved project "
                          f"autosaved at {when}"
                          + (f" (edits of {Path(origin).name})" if origin else "")
                          + (f", session {Path(proj.session).name}" if proj.session else "")
                          + "?", QMessageBox.Yes | QMessageBox.Discard, self)
        box.setObjectName("recovery_question")
        box.button(QMessageBox.Yes).setText("Restore")
        box.exec()
        if box.standardButton(box.clickedButton()) != QMessageBox.Yes:
            path.unlink(missing_ok=True)
            return False
        self.open_project(path, remember=False)
        self.project_path = Path(origin) if origin else None
        self._saved_state = ""  # restored edits are unsaved until the user saves them
        self.statusBar().showMessage(f"restored the project autosaved at {when}", 20000)
        return True

    def restore_last_project(self) -> bool:
        """Open the most recent project (on start, without a project argument)."""
        paths = self.recent.paths()
        if not paths:
            return False
        try:
            self.open_project(paths[0])
        except (ValueError, OSError) as exc:
            self.statusBar().showMessage(f"the last project cannot be opened: {exc}", 20000)
            return False
        return True

    # ----------------------------------------------------------------- help
    def shortcuts_dialog(self) -> QDialog:
        """Help > Keyboard shortcuts: every menu command that has a key."""
        rows = []
        for menu_action in self.menuBar().actions():
            menu = menu_action.menu()
            if menu is None:
                continue
            title = menu_action.text().replace("&", "")
            for a in menu.actions():
                if not a.shortcut().isEmpty():
                    rows.append((a.shortcut().toString(QKeySequence.NativeText),
                                 f"{title} > {a.text().replace('&', '')}"))
        rows.append(("right click", "3D view: read the point's coordinates (with Marker on: "
                                    "place a marker)"))
        for key, what in VIEW_KEYS.items():
            rows.append((key.upper(), f"3D view: {what}"))
        rows.append(("left drag", "3D view: rotate (with Lasso erase on: draw the lasso)"))
        rows.append(("wheel / middle drag", "3D view: zoom / pan"))
        dlg = QDialog(self)
        dlg.setObjectName("shortcuts_dialog")
        dlg.setWindowTitle("Keyboard shortcuts")
        table = QTableWidget(len(rows), 2, dlg)
        table.setHorizontalHeaderLabels(["key", "command"])
        table.verticalHeader().hide()
        table.setEditTriggers(QTableWidget.NoEditTriggers)
        for r, (key, what) in enumerate(rows):
            table.setItem(r, 0, QTableWidgetItem(key))
            table.setItem(r, 1, QTableWidgetItem(what))
        table.horizontalHeader().setSectionResizeMode(1, QHeaderView.Stretch)
        table.resizeColumnToContents(0)
        buttons = QDialogButtonBox(QDialogButtonBox.Close, parent=dlg)
        buttons.rejected.connect(dlg.reject)
        lay = QVBoxLayout(dlg)
        lay.addWidget(table)
        lay.addWidget(buttons)
        dlg.resize(520, 480)
        dlg.table = table
        dlg.show()
        return dlg

    def about_dialog(self) -> QDialog:
        """Help > About: what this is and the versions it runs with."""
        versions = component_versions()
        dlg = QDialog(self)
        dlg.setObjectName("about_dialog")
        dlg.setWindowTitle("About fringescan")
        rows = "".join(f"<tr><td>{k}</td><td>&nbsp;{v}</td></tr>" for k, v in versions.items())
        label = QLabel("<b>fringescan</b>: a fringe-projection 3D scanner "
                       "(MIT licence)<br><br><table>" + rows + "</table>", dlg)
        label.setTextInteractionFlags(Qt.TextSelectableByMouse)
        buttons = QDialogButtonBox(QDialogButtonBox.Close, parent=dlg)
        buttons.rejected.connect(dlg.reject)
        lay = QVBoxLayout(dlg)
        lay.addWidget(label)
        lay.addWidget(buttons)
        dlg.label = label
        dlg.versions = versions
        dlg.show()
        return dlg

    # ----------------------------------------------------------------- session and results
    def _session_changed(self, path: str) -> None:
        self.images.set_session(path)
        self.edit_tools.set_session(path)
        self.setWindowTitle(f"fringescan - {Path(path).name}")
        if self.viewport.plotter is None:  # the viewport starts after the window shows
            QTimer.singleShot(200, lambda: self._show_results(path))
        else:
            self._show_results(path)

    # ----------------------------------------------------------------- the rig in the 3D view
    def show_rig(self, visible: bool = True) -> Any:
        """View > Show rig: the session's cameras, projector and turntable axis in the 3D view.

        Each device's frustum (apex at its optical centre, edges through its
        image corners, out to the object's depth) and the turntable axis when
        calibrated, labelled, in camera 1's frame: where the view clouds are
        drawn (:mod:`fringescan.app.rig_view`). Returns the drawn
        ``RigGeometry``, or None (hidden, no session, or no calibration: the
        status bar says why).
        """
        if bool(visible) != self.show_rig_action.isChecked():
            self.show_rig_action.setChecked(bool(visible))  # toggled calls back here
            return self.rig
        from fringescan.app.rig_view import draw_rig, remove_rig, session_rig
        from fringescan.processing.session import SessionError

        plotter = self.viewport.plotter
        if plotter is None:  # before the window shows: _show_results draws it once it starts
            if not (visible and self.isVisible()):
                return None
            plotter = self.viewport.ensure_interactor()
        remove_rig(plotter, self._rig_names)
        self._rig_names, self.rig = [], None
        path = self.session_panel.session_path
        if visible and path:
            try:
                geometry = session_rig(path, working_point=self._shown_centre())
            except (SessionError, ValueError, OSError) as exc:
                self.statusBar().showMessage(f"no rig to show: {exc}", 15000)
            else:
                self._rig_names = draw_rig(plotter, geometry)
                self.rig = geometry
                names = ", ".join(f.label.split(" (")[0] for f in geometry.frustums)
                self.statusBar().showMessage(
                    f"rig: {names}{', turntable axis' if geometry.axis is not None else ''} "
                    f"in {geometry.frame}; {'; '.join(geometry.notes)}", 15000)
        elif visible:
            self.statusBar().showMessage("no rig to show: open or capture a session first", 10000)
        plotter.render()
        return self.rig

    def _refresh_rig(self) -> None:
        """Redraw a shown rig (a new session, or clouds that set the frustums' depth)."""
        if self.show_rig_action.isChecked():
            self.show_rig(True)

    def _shown_centre(self) -> np.ndarray | None:
        """Centre (mm) of the clouds and meshes shown, or None when nothing is."""
        boxes = []
        for name in self.viewport.actor_names():
            data = self.viewport.dataset(name)
            if data.n_points:
                boxes.append(np.asarray(data.bounds, dtype=np.float64).reshape(3, 2))
        if not boxes:
            return None
        lo = np.min([b[:, 0] for b in boxes], axis=0)
        hi = np.max([b[:, 1] for b in boxes], axis=0)
        return (lo + hi) / 2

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
        self._refresh_rig()

    def _start_live(self, obj: str, exposure_ms: float) -> None:
        """Show the live camera image of the session panel's rig (its object and exposure)."""
        self.tabs.setCurrentIndex(TAB_LIVE)
        self.live.set_rig_file(self.session_panel.rig_file())
        if self.live.is_running:
            self.live.set_object(obj)
            self.live.set_exposure(exposure_ms)
        else:
            self.live.start(object=obj, exposure_ms=exposure_ms)

    def _view_processed(self, view: int, result: dict) -> None:
        self.images.set_maps(view, result.get("maps", {}))

    def _draw_processed_view(self, view: int, result: dict) -> None:
        """Draw a view's cloud as soon as Process finished it (read on a thread).

        Thinned as :meth:`Viewport.show_session` will thin the whole session, so the
        display budget holds while the views arrive; a flagged view is not drawn.
        """
        session = self.images.session
        if session is None or result.get("problem") or self.viewport.plotter is None:
            return
        ply = next((Path(p) for p in result.get("paths", [])
                    if Path(p).name == "points.ply"), None)
        if ply is None or not ply.is_file():
            return
        from fringescan.app.viewport import display_budget

        n = int(result.get("n_points") or 0) * max(len(session.views), 1)
        every = max(1, int(np.ceil(n / display_budget())))
        entry = next((v for v in session.views if int(v["index"]) == int(view)), {})
        from fringescan.processing.session import SessionError

        try:
            cal = session.calibration
            axis = (cal.turntable_axis_point, cal.turntable_axis_direction)
        except SessionError:  # no calibration: shown in the camera frame
            axis = (None, None)
        reader = _CloudReader(f"view_{int(view):03d}", ply, every,
                              float(entry.get("angle_deg") or 0.0), *axis, self)
        reader.read.connect(self._processed_view_read)
        reader.finished.connect(lambda r=reader: self._reader_done(r))
        self._readers.append(reader)
        reader.start()

    def _processed_view_read(self, name: str, pts: Any, scalars: Any) -> None:
        first = not any(n.startswith("view_") for n in self.viewport.actor_names())
        self.viewport.show_cloud(name, pts, scalars)
        if first:
            self.viewport.reset_view()  # frame the first cloud; later ones join it
        self.statusBar().showMessage(f"{name.replace('_', ' ')} processed: {len(pts)} points "
                                     "shown", 5000)

    def _reader_done(self, reader: _CloudReader) -> None:
        if reader in self._readers:
            self._readers.remove(reader)
        reader.deleteLater()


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
        """Show the last cloud the graph produced, placed by the turntable like the views.

        The numpy work (masks and thinning over up to 1.3 M points) was done on the
        editor's run thread by :func:`graph_result_cloud` (``editor.prepare_result``),
        so the GUI thread only places and draws the thinned points.
        """
        shown = self.editor.last_prepared or graph_result_cloud(results)
        if shown is None:
            return
        pts, scal, every = shown["points"], shown["scalars"], shown["every"]
        session = self.images.session
        # Placed by the angle of the view the graph read (its source node's frames), never by
        # the ring's selection: a graph run on view 3 with view 0 selected drew a ghost head.
        if session is not None and shown["angle_deg"] is not None:
            from fringescan.app.viewport import cloud_in_object_frame
            from fringescan.processing.session import SessionError

            try:
                cal = session.calibration
            except SessionError:  # e.g. a two-camera calibration without the projector
                cal = None
            if cal is not None and cal.turntable_axis_point is not None:
                pts = cloud_in_object_frame(pts, shown["angle_deg"],
                                            cal.turntable_axis_point,
                                            cal.turntable_axis_direction)
        self.viewport.show_cloud("graph_result", pts, scal)
        self.statusBar().showMessage(f"graph result: {shown['n_valid']} points"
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
            elif g.node_type(n) == "session.views" and not g.params(n).get("path"):
                out[n] = {"path": os.fspath(path)}  # the whole session: every view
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
                             "image_kind": self.images.kind.currentText(),
                             "image_camera": self.images.camera.currentIndex(),
                             "show_rig": self.show_rig_action.isChecked()})

    def save_project(self, path: str | os.PathLike) -> Path:
        """Write the project file and remember it in the recent files."""
        p = save_project(path, self.project())
        self.project_path = p
        self.recent.add(p)
        self._saved_state = self._edit_state()
        self.remove_recovery()
        self.statusBar().showMessage(f"saved {p}", 5000)
        return p

    def open_project(self, path: str | os.PathLike, remember: bool = True) -> None:
        """Restore a project: settings, session, graph, viewport camera, open tab.

        ``remember=False`` (a recovery file) keeps it out of the recent files.
        """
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
        if v.get("image_camera") is not None:
            self.images.camera.setCurrentIndex(int(v["image_camera"]))
        self.show_rig_action.setChecked(bool(v.get("show_rig", False)))
        if v.get("selected_view") is not None and proj.session:
            self.session_panel.select_view(int(v["selected_view"]))
        self.tabs.setCurrentIndex(int(v.get("tab", 0)))
        self.project_path = Path(path)
        if remember:
            self.recent.add(path)
        self._saved_state = self._edit_state()

    def new_project(self) -> None:
        """Forget the session; start from the built-in graph."""
        self.project_path = None
        self.session_panel.session_path = None
        self.session_panel.folder.setText("")
        self.session_panel.ring.set_views({}, {})
        self.viewport.clear()
        self._refresh_rig()  # no session: the rig goes
        self.images.set_session(None)
        self.editor.new_graph(_default_graph_document())
        self._saved_state = self._edit_state()

    def _open_project_dialog(self) -> None:
        name, _ = QFileDialog.getOpenFileName(self, "Open project", "",
                                              "fringescan projects (*.fsproj *.json)")
        if name:
            try:
                self.open_project(name)
            except (ValueError, OSError) as exc:
                QMessageBox.warning(self, "fringescan", str(exc))

    def _save_project_dialog(self, ask: bool = False) -> bool:
        path = self.project_path
        if path is None or ask:
            name, _ = QFileDialog.getSaveFileName(self, "Save project", "",
                                                  "fringescan projects (*.fsproj)")
            if not name:
                return False
            path = Path(name)
            if not path.suffix:
                path = path.with_suffix(".fsproj")
        try:
            self.save_project(path)
        except OSError as exc:
            QMessageBox.warning(self, "fringescan", f"the project could not be saved: {exc}")
            return False
        return True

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
        fmt = "step" if fmt == "stp" else fmt
        from fringescan.app.export_dialog import ExportOptions

        dlg = ExportOptions(path, fmt, self)  # what will be written: triangles, frame, units
        if not dlg.exec():
            return
        o = dlg.options()
        self.session_panel.export_mesh(name, fmt, texture_px=o["texture_px"],
                                       triangles=o["triangles"], frame=o["frame"])

    def _export_finished(self, files: Any) -> None:
        from fringescan.app.export_dialog import export_result_text

        self.statusBar().showMessage(export_result_text(list(files or [])), 30000)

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


def graph_result_cloud(results: dict) -> dict | None:
    """The cloud a graph run drew, ready to show: its valid points thinned for the viewport.

    Run on the editor's run thread (``GraphEditor.prepare_result``) so the GUI thread
    does none of the numpy work. Returns None when no node produced a cloud, else a dict
    with ``points`` ((M, 3) float64, valid and finite only, every ``every``-th),
    ``scalars`` (intensity and modulation alike), ``n_valid`` (points before thinning),
    ``every`` and ``angle_deg`` (the turntable angle of the frames the graph read, 0 when
    their angle is unknown, None when no node read frames).
    """
    import numpy as np

    from fringescan.app.viewport import display_budget

    clouds = [outs["points"] for outs in results.values()
              if isinstance(outs, dict) and isinstance(outs.get("points"), dict)
              and "points" in outs["points"]]
    if not clouds:
        return None
    cloud = clouds[-1]
    pts = np.asarray(cloud["points"], dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(pts), axis=1)
    if cloud.get("valid") is not None:
        ok &= np.asarray(cloud["valid"]).reshape(-1)
    if cloud.get("normals") is not None:  # as the PLY writer keeps them
        ok &= np.all(np.isfinite(np.asarray(cloud["normals"]).reshape(-1, 3)), axis=1)
    # drawn thinned like the session's clouds: a quarter of the display budget
    n_valid = int(ok.sum())
    every = max(1, int(np.ceil(n_valid / (display_budget() // 4))))
    scal = {k: np.asarray(cloud[k]).reshape(-1)[ok][::every]
            for k in ("intensity", "modulation") if cloud.get(k) is not None}
    frames = next((o["frames"] for o in results.values()
                   if isinstance(o, dict) and isinstance(o.get("frames"), dict)
                   and "angle_deg" in o["frames"]), None)
    return {"points": pts[ok][::every], "scalars": scal, "n_valid": n_valid, "every": every,
            "angle_deg": None if frames is None else float(frames["angle_deg"] or 0.0)}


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
            win.mark_saved()  # only looked at: closing need not offer to save a project
        else:
            win.open_project(p)
    win.show()
    if not args.project and not args.exit_when_shown and not win.offer_recovery():
        win.restore_last_project()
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

