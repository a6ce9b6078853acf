"""The window with a rig file: the emulated rig from the session panel, its live camera, and
the dialog that writes a rig file from the detected devices.

The emulated rig (examples/rigs/emulated.yml, camera binned by 2 as in
tests/test_emulated_rig.py, the projector on a private two-screen Xvfb) renders
the virtual rig's frames bit for bit, so a capture from the window must equal
the command line's virtual capture frame for frame, and the model built from it
meets the virtual rig's mesh bounds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QSettings

pytest.importorskip("pypylon", reason="pypylon is not installed (pip install fringescan[basler])")
pytest.importorskip("serial", reason="pyserial is not installed (pip install fringescan[serial])")

ROOT = Path(__file__).resolve().parents[2]
BINNED = {"camera_size": [640, 512], "camera_f_px": 2835.0 / 2}


@pytest.fixture()
def emulated_rig(tmp_path, two_screen_display, monkeypatch):
    from fringescan.devices.rig import load_rig_file, save_rig_file

    monkeypatch.setenv("PYLON_CAMEMU", "1")  # inherited by the panel's worker process
    spec = load_rig_file(ROOT / "examples" / "rigs" / "emulated.yml")
    spec["scene"]["config"] = dict(BINNED)
    spec["projector"]["display"] = two_screen_display
    path = tmp_path / "emulated.yml"
    save_rig_file(path, spec)
    return path


@pytest.fixture
def window(qtbot, tmp_path):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat))
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.live.stop()
    w.close()


@pytest.mark.slow
def test_emulated_rig_from_the_session_panel(window, qtbot, tmp_path, emulated_rig, shots):
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    panel = window.session_panel
    panel.set_rig_file(emulated_rig)
    assert panel.rig_file() == str(emulated_rig) and not panel.object.isEnabled()
    assert "emulated.yml" in panel.device.currentText()
    panel.set_settings(panel.settings().__class__(protocol="demo", views=12, step_deg=30.0,
                                                  rig=str(emulated_rig)))
    panel.folder.setText(str(tmp_path / "w"))
    with qtbot.waitSignal(panel.capture_finished, timeout=240000):
        panel.capture_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    assert panel.ring.states == dict.fromkeys(range(12), "captured")
    window.screenshot(shots / "rig_session.png")
    dev = json.loads((tmp_path / "w" / "session.json").read_text())["device"]
    assert dev["camera_device"]["driver"] == "basler" and dev["rig_file"] == str(emulated_rig)
    # the same frames as the command line's virtual rig
    save_rig_file(tmp_path / "virtual.yml",
                  virtual_rig_spec("bunny", 0, dict(BINNED, projector_bits=8)))
    assert main(["scan", str(tmp_path / "v"), "--rig", str(tmp_path / "virtual.yml"),
                 "--views", "12", "--protocol", "demo", "--quiet"]) == 0
    w_frames = sorted((tmp_path / "w").glob("view_*/frames/*.png"))
    assert len(w_frames) == 12 * 14
    differ = [p.name for p in w_frames
              if p.read_bytes() != (tmp_path / "v" / p.relative_to(tmp_path / "w")).read_bytes()]
    assert differ == []
    # process, stitch and mesh from the panel: the virtual rig's mesh bounds
    with qtbot.waitSignal(panel.process_finished, timeout=300000):
        panel.process_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    with qtbot.waitSignal(panel.model_finished, timeout=300000):
        panel.model_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    import open3d as o3d

    from fringescan.devices.virtual import RigConfig, load_mesh
    from fringescan.processing.meshing import Mesh, compare_meshes

    m = o3d.io.read_triangle_mesh(str(tmp_path / "w" / "model" / "mesh.ply"))
    cfg = RigConfig()
    gt = load_mesh("bunny")
    ref = Mesh(np.asarray(gt.vertices) + np.asarray(cfg.turntable_axis_point_mm),
               np.asarray(gt.triangles))
    res = compare_meshes(np.asarray(m.vertices), ref, max_distance_mm=3.0)
    print(f"\nemulated rig from the window: mesh RMS {res['rms_mm']:.3f} mm, "
          f"p95 {res['p95_mm']:.3f} mm")
    assert res["rms_mm"] <= 0.3 and res["p95_mm"] <= 0.6


def test_live_preview_of_the_rig_camera(window, qtbot, emulated_rig, shots):
    """The live tab streams the rig's camera (pylon's emulation through the SDK) while the
    rig's projector shows the chosen pattern: white is bright, black is dark."""
    live = window.live
    window.session_panel.set_rig_file(emulated_rig)
    window._start_live("bunny", 10.0)
    assert live.rig_file == str(emulated_rig) and not live.object.isEnabled()
    qtbot.waitUntil(lambda: live.last_frame is not None, timeout=60000)
    white = live.last_frame.astype(float)
    assert white.shape == (512, 640) and live.last_meta["bit_depth"] == 14
    assert live.saturated_fraction == 0.0
    seq = live.last_meta["seq"]
    live.set_pattern("black")
    qtbot.waitUntil(lambda: live.last_meta["seq"] > seq + 2
                    and live.last_meta["pattern"] == "black", timeout=30000)
    black = live.last_frame.astype(float)
    assert np.percentile(white, 99) > 4 * np.percentile(black, 99)
    live.set_pattern("fringe", period_px=32.0, step=1)
    qtbot.waitUntil(lambda: live.last_meta["pattern"] == "fringe", timeout=30000)
    window.screenshot(shots / "live_rig.png")
    assert live.stop(wait=True)


def test_rig_dialog_writes_a_rig_file_from_detected_devices(qtbot, tmp_path, monkeypatch):
    from fringescan.app.rig_dialog import RigDialog
    from fringescan.devices.rig import load_rig_file

    monkeypatch.setenv("PYLON_CAMEMU", "1")
    dlg = RigDialog()
    qtbot.addWidget(dlg)
    qtbot.waitUntil(lambda: dlg.registry is not None, timeout=60000)
    cams = [dlg.driver["camera"].itemData(i) for i in range(dlg.driver["camera"].count())]
    assert {"basler", "aravis", "opencv", "virtual"} <= set(cams)
    dlg.driver["camera"].setCurrentIndex(cams.index("basler"))
    assert dlg.device["camera"].currentText() == "0815-0000"  # the emulated camera
    prj = [dlg.driver["projector"].itemData(i) for i in range(dlg.driver["projector"].count())]
    dlg.driver["projector"].setCurrentIndex(prj.index("virtual"))
    tts = [dlg.driver["turntable"].itemData(i) for i in range(dlg.driver["turntable"].count())]
    assert None in tts  # a rig may have no turntable
    dlg.driver["turntable"].setCurrentIndex(tts.index("grbl-serial"))
    dlg.device["turntable"].setCurrentText("emulator")
    cal = tmp_path / "cal" / "rig.yml"
    dlg.calibration.setText(str(cal))
    dlg.save_to(str(tmp_path / "new.yml"))
    spec = load_rig_file(tmp_path / "new.yml")
    assert spec["camera"] == {"driver": "basler", "serial": "0815-0000"}
    assert spec["turntable"] == {"driver": "grbl-serial", "port": "emulator"}
    assert spec["calibration"] == "cal/rig.yml"  # relative to the rig file
    assert spec["scene"]["object"] == "bunny"  # the virtual projector needs a scene
    dlg.reject()


def test_rig_menu_opens_the_calibration_capture(window, qtbot, tmp_path, monkeypatch):
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    told = []
    monkeypatch.setattr("fringescan.app.gui.QMessageBox.information",
                        lambda *a: told.append(a[2]))
    assert window.calibration_capture_dialog(str(tmp_path / "cal")) is None
    assert "Choose a rig file first" in told[0]
    menus = [a.text() for a in window.menuBar().actions()]
    assert "&Rig" in menus
    save_rig_file(tmp_path / "v.yml", virtual_rig_spec("plane", 0, BINNED))
    window.session_panel.set_rig_file(tmp_path / "v.yml")
    dlg = window.calibration_capture_dialog(str(tmp_path / "cal"))
    qtbot.waitUntil(dlg.isVisible, timeout=5000)
    assert dlg.rig_file == str(tmp_path / "v.yml")
    dlg.reject()


def test_session_menu_checks_the_open_session(window, qtbot, tmp_path):
    """Session > Check shows `fringescan check`'s report for the session in the panel."""
    import json as _json

    from fringescan.app.cli import main

    s = tmp_path / "s"
    assert main(["scan", str(s), "--object", "sphere", "--views", "1", "--protocol", "demo",
                 "--quiet"]) == 0
    m = _json.loads((s / "session.json").read_text())
    for f in m["views"][0]["frames"][6:10]:
        f["shift_rad"] = -f["shift_rad"]  # the other sign convention
    (s / "session.json").write_text(_json.dumps(m))
    window.session_panel.open_session(s)
    dlg = window.check_session_dialog()
    with qtbot.waitSignal(dlg.done_checking, timeout=60000) as sig:
        pass
    report = sig.args[0]
    assert [f.code for f in report.errors] == ["shift-sign"]
    dlg.close()
