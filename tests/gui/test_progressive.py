"""Work you can see and resume: clouds drawn per view while Process runs, Cancel and resume,
views that say why they are missing or refused, closing that asks, autosave and recovery,
the keys of the Session menu and Help.

The session is the virtual rig's sphere seen by a 320 x 256 camera (a quarter of the rig's
1280 x 1024 in each direction, focal length scaled alike, so the geometry is the full
rig's), captured by the command line: each view processes in well under a second.
"""

from __future__ import annotations

import json

import pytest
from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtWidgets import QApplication, QMessageBox

SMALL = {"camera_size": [320, 256], "camera_f_px": 2835.0 / 4}
N_VIEWS = 6


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    """A captured, unprocessed 6-view session (60 degrees apart) of the sphere."""
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    root = tmp_path_factory.mktemp("progressive")
    rig = root / "small.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, dict(SMALL, projector_bits=8)))
    assert main(["scan", str(root / "s"), "--rig", str(rig), "--views", str(N_VIEWS),
                 "--step-deg", "60", "--protocol", "demo", "--quiet"]) == 0
    return root / "s"


@pytest.fixture
def session(captured, tmp_path):
    import shutil

    shutil.copytree(captured, tmp_path / "s")
    return tmp_path / "s"


@pytest.fixture
def settings(tmp_path):
    return QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)


def _window(qtbot, settings):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=settings)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    qtbot.waitUntil(lambda: w.viewport.plotter is not None, timeout=30000)
    return w


@pytest.fixture
def window(qtbot, settings):
    w = _window(qtbot, settings)
    yield w
    w.close()


def _answer(box_name: str, button: QMessageBox.StandardButton, seen: list) -> None:
    """Click ``button`` of the message box called ``box_name`` once it is open (the box is
    modal: this runs from the event loop its ``exec`` spins)."""
    def attempt(tries: int = 100) -> None:
        box = QApplication.activeModalWidget()
        if isinstance(box, QMessageBox) and box.objectName() == box_name:
            seen.append(box.text())
            box.button(button).click()
        elif tries:
            QTimer.singleShot(50, lambda: attempt(tries - 1))
    QTimer.singleShot(50, attempt)


def _points(session, v):
    return session / f"view_{v:03d}" / "results" / "points.ply"


@pytest.mark.slow
def test_clouds_appear_per_view_cancel_keeps_them_and_process_resumes(window, qtbot, session):
    w, panel = window, window.session_panel
    w.open_session(session)
    assert panel.ring.states == dict.fromkeys(range(N_VIEWS), "captured")
    assert panel.ring.reasons[2] == "view 2: captured, not processed"
    processed = []
    panel.view_processed.connect(lambda v, r: processed.append(v))
    assert panel.process()
    # cancel once the first view is done: whatever finished before the child saw the
    # cancellation stays processed and shown, the rest stays captured
    qtbot.waitUntil(lambda: len(processed) >= 1, timeout=60000)
    panel.cancel()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=60000)
    done = [v for v in range(N_VIEWS) if _points(session, v).is_file()]
    assert 1 <= len(done) < N_VIEWS, done
    assert processed == done  # every view finished was reported as it finished
    left = [v for v in range(N_VIEWS) if v not in done]
    assert panel.ring.states == {v: "processed" if v in done else "captured"
                                 for v in range(N_VIEWS)}
    assert all(panel.ring.reasons[v] == f"view {v}: captured, not processed" for v in left)
    assert panel.ring.reasons[done[0]].startswith(f"view {done[0]}: processed \u2014 ")
    from fringescan.app.session_panel import views_text

    assert panel.status.text() == (f"processing cancelled: views {views_text(done)} "
                                   f"processed, {views_text(left)} not processed (Process "
                                   "resumes with them)")
    # no show_session ran (Process did not finish): these clouds were drawn view by view
    names = [f"view_{v:03d}" for v in done]
    qtbot.waitUntil(lambda: w.viewport.actor_names() == names, timeout=20000)
    from fringescan.app.viewport import display_budget

    # thinned for the whole session's budget: N_VIEWS views of about this size fit it
    assert N_VIEWS * w.viewport.dataset(names[0]).n_points <= display_budget()

    # Process resumes: only the views left are processed, the finished files untouched
    stamps = {v: _points(session, v).stat().st_mtime_ns for v in done}
    with qtbot.waitSignal(panel.process_finished, timeout=120000) as blocker:
        assert panel.process()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert sorted(blocker.args[0]) == left
    assert {v: _points(session, v).stat().st_mtime_ns for v in done} == stamps
    assert panel.ring.states == dict.fromkeys(range(N_VIEWS), "processed")
    qtbot.waitUntil(lambda: len(w.viewport.actor_names()) == N_VIEWS, timeout=20000)
    # nothing left: Process says so instead of redoing the work; Process again redoes it
    assert not panel.process()
    assert panel.status.text().startswith("every captured view is processed already")
    with qtbot.waitSignal(panel.process_finished, timeout=120000) as blocker:
        assert panel.process(redo=True)
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert sorted(blocker.args[0]) == list(range(N_VIEWS))


def test_missing_and_refused_views_say_why(window, qtbot, session):
    from fringescan.processing.session import Session

    s = Session.open(session)
    n = len(s.views[1]["frames"])
    for i in (n - 3, n - 2, n - 1):  # the last three frames of view 1 are lost
        s.frame_path(1, i).unlink()
    # view 4 as process_view leaves a mostly invalid result: its quality names the problem
    m = json.loads((session / "session.json").read_text())
    m["views"][4]["status"] = "processed"
    m["views"][4].setdefault("results", {})["quality"] = {
        "n_points": 120, "valid_fraction": 0.41,
        "problem": "only 41.0 % of the lit area is valid (at least 50 % expected)"}
    (session / "session.json").write_text(json.dumps(m))
    panel = window.session_panel
    window.open_session(session)
    assert panel.ring.states[1] == "missing" and panel.ring.states[4] == "flagged"
    first = s.views[1]["frames"][n - 3]["file"].split("/")[-1][:4]
    last = s.views[1]["frames"][n - 1]["file"].split("/")[-1][:4]
    assert panel.ring.reasons[1] == (f"view 1: 3 of {n} frames missing (frames {first}.."
                                     f"{last}); Capture resumes it")
    assert panel.ring.reasons[4] == ("view 4: refused \u2014 only 41.0 % of the lit area is "
                                     "valid (at least 50 % expected)")
    # the tooltip says it once, in words, with the angle in degrees
    from PySide6.QtCore import QPointF

    centre = panel.ring._centres()[1]

    class _Move:
        def position(self):
            return QPointF(centre)

    panel.ring.mouseMoveEvent(_Move())
    tip = panel.ring.toolTip()
    assert tip.startswith("view 1 at 60\u00b0: missing frames\n3 of ")
    assert "view view" not in tip and "[" not in tip
    # Process leaves the incomplete view out and names it with its frame counts
    with qtbot.waitSignal(panel.process_finished, timeout=120000) as blocker:
        assert panel.process()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert sorted(blocker.args[0]) == [0, 2, 3, 5]
    assert panel.status.text().endswith("; left out: " + panel.ring.reasons[1])


def test_close_asks_when_edited_and_autosave_is_offered_on_start(qtbot, settings, tmp_path):
    w = _window(qtbot, settings)
    assert not w.is_modified() and w.autosave() is None  # nothing edited, nothing written
    assert w.request_close() and not w.isVisible()  # closes without asking
    w = _window(qtbot, settings)
    w.session_panel.n_views.setValue(5)  # an edit
    assert w.is_modified()
    seen: list = []
    _answer("close_question", QMessageBox.Cancel, seen)
    assert not w.request_close()
    assert w.isVisible() and "unsaved changes" in seen[0]
    recovery = w.autosave()
    assert recovery == w.recovery_path() and recovery.parent == tmp_path
    # the window dies without closing (a crash): the next start offers the edits
    w.autosave_timer.stop()
    w.hide()
    w2 = _window(qtbot, settings)
    seen2: list = []
    _answer("recovery_question", QMessageBox.Yes, seen2)
    assert w2.offer_recovery()
    assert "did not close normally" in seen2[0]
    assert w2.session_panel.n_views.value() == 5 and w2.is_modified()
    # Discard closes, and a close that asked forgets the recovery file
    _answer("close_question", QMessageBox.Discard, [])
    assert w2.request_close()
    assert not recovery.exists()
    # Save from the question writes the project first
    w3 = _window(qtbot, settings)
    w3.project_path = tmp_path / "p.fsproj"
    w3.session_panel.n_views.setValue(7)
    _answer("close_question", QMessageBox.Save, [])
    assert w3.request_close()
    from fringescan.app.project import load_project

    assert load_project(tmp_path / "p.fsproj").session_settings["views"] == 7


@pytest.mark.slow
def test_keys_start_the_work_and_close_asks_while_it_runs(window, qtbot, session):
    from fringescan.app.gui import SHORTCUTS

    w, panel = window, window.session_panel
    w.open_session(session)
    w.mark_saved()  # the session is this project's: nothing unsaved
    assert "(F6)" in panel.process_button.toolTip() and "(F5)" in panel.capture_button.toolTip()
    assert "(F7)" in panel.model_button.toolTip()
    assert w.work_actions["process"].shortcut().toString() == SHORTCUTS["process"]
    w.activateWindow()  # shortcuts go to the active window
    qtbot.waitUntil(lambda: QApplication.activeWindow() is w, timeout=5000)
    qtbot.keyClick(w, Qt.Key_F6)  # Process, from the keyboard
    qtbot.waitUntil(lambda: panel.is_busy, timeout=5000)
    qtbot.keyClick(w, Qt.Key_Period, Qt.ControlModifier)  # Cancel the running work
    assert panel.last_message == "cancelling..."
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=60000)
    qtbot.keyClick(w, Qt.Key_F6)  # resumes
    qtbot.waitUntil(lambda: panel.is_busy, timeout=5000)
    seen: list = []
    _answer("close_question", QMessageBox.Cancel, seen)
    assert not w.request_close()
    # (the work may have finished while the question was open: only the question is checked)
    assert seen[0].startswith("Running: processing") and w.isVisible()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=60000)


def test_help_shortcuts_and_about(window):
    import numpy as np

    table = window.shortcuts_dialog().table
    rows = {table.item(r, 1).text(): table.item(r, 0).text() for r in range(table.rowCount())}
    assert rows["Session > Capture"] == "F5"
    assert rows["Session > Process"] == "F6"
    assert rows["Session > Stitch + mesh"] == "F7"
    assert rows["Help > Keyboard shortcuts"] == "F1"
    # the digits are the 3D view's standard views only (no menu command is bound to one)
    assert all(what.startswith("3D view:") for what, k in rows.items() if k.isdigit())
    assert rows["3D view: look from the top"] == "5"
    assert window.work_actions and all(not a.shortcut().toString().isdigit()
                                       for a in window.work_actions.values())
    about = window.about_dialog()
    assert list(about.versions) == ["fringescan", "Python", "Qt", "VTK", "Open3D", "OpenCV",
                                    "numpy"]
    assert about.versions["numpy"] == np.__version__
    text = about.label.text()
    assert np.__version__ in text and "None" not in text
