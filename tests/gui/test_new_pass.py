"""Session > "New pass...": a second turntable ring captured from the window (virtual rig).

The panel captures a first pass (2 views of the sphere, "demo" protocol), then
"New pass..." (the dialog answered as a person would: 3 views, 120 deg, tilt
45 deg) captures the second pass on the worker process. Checked: the manifest
(indices and folders continue, ``"pass": 1``, the tilt in ``passes``), the ring
(pass 1 on the inner circle, every view captured) and the refusals.
"""

from __future__ import annotations

import json
import math

import pytest
from PySide6.QtWidgets import QDialog

from fringescan.app.session_panel import CaptureSettings, NewPassDialog, SessionPanel


@pytest.fixture
def panel(qtbot):
    p = SessionPanel()
    qtbot.addWidget(p)
    p.resize(400, 700)
    p.show()
    qtbot.waitExposed(p)
    yield p
    if p.is_busy:
        p.cancel()
        p.wait()


def test_new_pass_dialog_captures_a_second_ring(panel, qtbot, tmp_path, monkeypatch):
    root = tmp_path / "s"
    panel.set_settings(CaptureSettings(object="sphere", protocol="demo", views=2,
                                       step_deg=180.0))
    panel.folder.setText(str(root))
    # without a session there is nothing to add a pass to: said, nothing started
    assert not panel.new_pass(views=2)
    assert "capture the first pass first" in panel.last_message
    with qtbot.waitSignal(panel.capture_finished, timeout=120000):
        assert panel.capture()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)

    dialog = panel.new_pass_dialog()
    assert isinstance(dialog, NewPassDialog) and dialog.tilt.isEnabled()  # the virtual rig
    assert dialog.windowTitle() == "New pass 1"

    def answer(self):  # what a person types into the dialog before OK
        self.views.setValue(3)
        self.step.setValue(120.0)
        self.tilt.setValue(45.0)
        return QDialog.Accepted

    monkeypatch.setattr(NewPassDialog, "exec", answer)
    with qtbot.waitSignal(panel.capture_finished, timeout=180000) as done:
        assert panel.new_pass_button.isEnabled()
        panel.new_pass_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert done.args[0] == [2, 3, 4]

    m = json.loads((root / "session.json").read_text())
    assert [(v["index"], v["folder"], v.get("pass", 0), v["angle_deg"]) for v in m["views"]] \
        == [(0, "view_000", 0, 0.0), (1, "view_001", 0, 180.0), (2, "view_002", 1, 0.0),
            (3, "view_003", 1, 120.0), (4, "view_004", 1, 240.0)]
    assert m["passes"][0]["pass"] == 1 and m["passes"][0]["virtual_tilt_deg"] == 45.0
    ring = panel.ring
    assert ring.states == dict.fromkeys(range(5), "captured")
    assert ring.passes == {0: 0, 1: 0, 2: 1, 3: 1, 4: 1}
    # pass 1 sits on the inner circle: its markers are 0.6 x as far from the centre
    centre, _ = ring._circle()
    at = ring._centres()
    dist = {v: math.hypot(p.x() - centre.x(), p.y() - centre.y()) for v, p in at.items()}
    assert dist[2] == pytest.approx(0.6 * dist[0], rel=1e-6)
    assert dist[3] == pytest.approx(dist[2], rel=1e-6)
    # the next pass's dialog is numbered 2
    assert panel.new_pass_dialog().windowTitle() == "New pass 2"


def test_new_pass_on_an_unfinished_session_is_refused_by_name(panel, qtbot, tmp_path):
    """A pass with missing frames must be finished (Capture resumes it) before a new one."""
    root = tmp_path / "s"
    panel.set_settings(CaptureSettings(object="sphere", protocol="demo", views=1))
    panel.folder.setText(str(root))
    with qtbot.waitSignal(panel.capture_finished, timeout=120000):
        assert panel.capture()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    next(iter((root / "view_000" / "frames").iterdir())).unlink()
    failed = []
    panel.work_failed.connect(failed.append)
    assert panel.new_pass(views=2, step_deg=180.0, tilt_deg=30.0)
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=60000)
    assert failed and "pass 0" in failed[0] and "not finished" in failed[0], failed
    assert len(json.loads((root / "session.json").read_text())["views"]) == 1


def test_the_session_menu_has_new_pass(qtbot, tmp_path):
    """The main window's Session menu carries "New pass..." (it opens the same dialog)."""
    from PySide6.QtCore import QSettings

    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=QSettings(str(tmp_path / "s.ini"), QSettings.IniFormat))
    qtbot.addWidget(w)
    menus = {a.text(): a.menu() for a in w.menuBar().actions()}
    texts = [a.text() for a in menus["&Session"].actions()]
    assert "New pass..." in texts
    assert w.new_pass_action.text() == "New pass..."
    w.close()
