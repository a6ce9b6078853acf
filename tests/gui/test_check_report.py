"""The check report in the window (app/check_report.py): the same findings as `fringescan check`."""

from __future__ import annotations

import json

import pytest
from PySide6.QtGui import QColor

from fringescan.app.check_report import LEVEL_COLOURS, CheckReportDialog, CheckReportWidget
from fringescan.processing.checks import Finding, Report


def test_widget_groups_errors_first_with_fix_and_colour(qtbot):
    rep = Report([
        Finding("warning", "saturated", "view_000/frames/0000_white.png", "2 % saturated",
                "lower the exposure a little", 0),
        Finding("error", "shift-sign", "frames 0010, 0011", "the shifts run the other way",
                "negate shift_rad of frames 0010, 0011", 0),
        Finding("error", "calibration-T-metres", "calibration.yml: T", "T looks like metres",
                "multiply T by 1000"),
    ])
    w = CheckReportWidget()
    qtbot.addWidget(w)
    w.set_report(rep)
    assert w.summary.text().startswith("NOT OK") and "(2 errors, 1 warnings)" in w.summary.text()
    # the session group first, then view 0 with its error before its warning
    assert [w.tree.topLevelItem(i).text(0) for i in range(w.tree.topLevelItemCount())] == \
        ["session", "view 0"]
    assert [r[0] for r in w.rows()] == ["error", "error", "warning"]
    err = w.tree.topLevelItem(1).child(0)
    assert err.text(1) == "frames 0010, 0011"
    assert err.child(0).text(0) == "fix"
    assert err.child(0).text(2) == "negate shift_rad of frames 0010, 0011"
    assert err.foreground(0).color() == QColor(LEVEL_COLOURS["error"])
    w.set_report(Report([]))
    assert w.summary.text().startswith("OK: no errors") and w.rows() == []


@pytest.fixture
def flipped_session(tmp_path):
    """A virtual-rig session (320 x 256, 'demo') whose 16 px shifts have the other sign."""
    from fringescan.app.cli import session_calibration
    from fringescan.devices.capture import capture_session
    from fringescan.devices.rig import build_rig, virtual_rig_spec
    from fringescan.processing.patterns import get_protocol
    from fringescan.processing.session import Session

    protocol = get_protocol("demo")
    rig = build_rig(virtual_rig_spec("sphere", 0, {"camera_size": [320, 256],
                                                   "camera_f_px": 2835.0 / 4}))
    with rig:
        s = Session.create(tmp_path / "s", protocol=protocol,
                           calibration=session_calibration(rig), angles_deg=[0.0],
                           camera_bit_depth=rig.camera.bit_depth, device=rig.describe())
        capture_session(s, rig)
    for f in s.manifest["views"][0]["frames"][10:14]:  # the 16 px period
        f["shift_rad"] = -f["shift_rad"]
    s.save_manifest()
    return s


def test_dialog_checks_a_session_on_a_thread(qtbot, flipped_session, capsys):
    from fringescan.app.cli_check import main_check

    dlg = CheckReportDialog(flipped_session.root)
    qtbot.addWidget(dlg)
    with qtbot.waitSignal(dlg.done_checking, timeout=60000) as sig:
        dlg.run_checks()
    rep = sig.args[0]
    assert rep is not None and not rep.ok
    # the window shows what the command line prints
    assert main_check([str(flipped_session.root), "--json"]) == 1
    cli = json.loads(capsys.readouterr().out)
    assert [(f.level, f.where, f.message) for f in rep.findings] == \
        [(f["level"], f["where"], f["message"]) for f in cli["findings"]]
    assert ("error", "frames 0010, 0011, 0012, 0013") in [r[:2] for r in dlg.view.rows()]


def test_dialog_names_an_unreadable_session(qtbot, tmp_path):
    dlg = CheckReportDialog(tmp_path / "nothing")
    qtbot.addWidget(dlg)
    with qtbot.waitSignal(dlg.done_checking, timeout=10000) as sig:
        dlg.run_checks()
    assert sig.args[0] is None
    assert "no session folder at" in dlg.view.summary.text()
