"""The calibration capture dialog driven as an operator would: capture poses, see the board, done.

The poses are captured by a spawned worker process on a rig file with a
virtual scene (the board is placed by the rig); the folders it writes must be
what ``calibrate capture`` writes, and the window must keep processing events
while a pose is captured (the click returns at once).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

# Spawn + imports + open3d + the scene per pose, on a machine shared with other work.
POSE_MS = 120000


@pytest.fixture
def rig_file(tmp_path):
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    path = tmp_path / "rig.yml"
    save_rig_file(path, virtual_rig_spec("plane", seed=0, config={
        "camera_size": [320, 256], "camera_f_px": 2835.0 / 4}))
    return path


@pytest.mark.slow
def test_dialog_captures_poses_and_shows_the_board(qtbot, tmp_path, rig_file, shots):
    from fringescan.app.calibration_dialog import CalibrationCaptureDialog
    from fringescan.devices.calibration_capture import finished_poses

    out = tmp_path / "cal"
    dlg = CalibrationCaptureDialog(rig_file, out, n_poses=3)
    qtbot.addWidget(dlg)
    dlg.resize(720, 520)
    dlg.show()
    assert dlg.pose_label.text() == "pose 1 of 3 (0 captured)"
    for k in range(2):
        dlg.capture_button.click()
        assert not dlg.capture_button.isEnabled()  # busy: the click returned at once
        qtbot.waitUntil(lambda: dlg.worker is None, timeout=POSE_MS)
        assert dlg.message.text().startswith(f"pose {k + 1} of 3: board found"), \
            dlg.message.text()
    assert dlg.pose_label.text() == "pose 3 of 3 (2 captured)"
    assert finished_poses(out) == [0, 1] and len(list((out / "pose_001").iterdir())) == 46
    assert json.loads((out / "capture.json").read_text())["poses"]["pose_001"]["corners"] == 63
    img = dlg.canvas._image
    assert img is not None and (img.width(), img.height()) == (320, 256)
    assert "calibrate procam" in dlg.procam
    dlg.grab().save(str(shots / "calibration_dialog.png"))
    dlg.done_button.click()
    assert dlg.result() == dlg.DialogCode.Accepted


def test_dialog_reports_a_failing_rig(qtbot, tmp_path):
    from fringescan.app.calibration_dialog import CalibrationCaptureDialog

    dlg = CalibrationCaptureDialog(tmp_path / "missing.yml", tmp_path / "cal")
    qtbot.addWidget(dlg)
    dlg.capture_button.click()
    qtbot.waitUntil(lambda: dlg.worker is None, timeout=POSE_MS)
    assert dlg.message.text().startswith("the capture failed: RigFileError: rig file not found")
    assert dlg.capture_button.isEnabled()
    assert np.isfinite(dlg.progress.value())
