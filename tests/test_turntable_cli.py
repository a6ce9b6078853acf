"""`fringescan calibrate turntable`: the axis from a board at several turntable angles."""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.devices.virtual import RigConfig
from fringescan.processing.camera import PinholeModel
from fringescan.processing.session import Calibration, load_calibration, save_calibration


@pytest.mark.slow
def test_virtual_turntable_axis_is_written_into_a_calibration(tmp_path, capsys):
    cfg = RigConfig()
    cam = PinholeModel.from_fov(cfg.camera_size, cfg.camera_f_px)
    prj = PinholeModel.from_fov(cfg.projector_size, cfg.projector_f_px, t=[-600.0, 0, 0])
    path = tmp_path / "calibration.yml"
    save_calibration(path, Calibration(cam, prj))
    assert main(["calibrate", "turntable", "--virtual", "--update", str(path)]) == 0
    out = capsys.readouterr().out
    assert "against the virtual rig's true axis" in out
    back = load_calibration(path)
    p, d = np.array(cfg.turntable_axis_point_mm), np.array(cfg.turntable_axis_direction)
    off = (back.turntable_axis_point - p) - np.dot(back.turntable_axis_point - p, d) * d
    # The functions' own test bounds the estimate at 0.05 deg and 0.5 mm (10x the PnP
    # pose noise of ~0.02 px corners over a 240 mm board); the file must carry it intact.
    assert np.rad2deg(np.arccos(np.clip(back.turntable_axis_direction @ d, -1, 1))) < 0.05
    assert np.linalg.norm(off) < 0.5
    np.testing.assert_allclose(back.camera.K, cam.K)  # the rest of the file is kept


def test_turntable_from_images_needs_angles_and_a_camera(tmp_path, capsys):
    assert main(["calibrate", "turntable", "a.png"]) == 2
    assert "--calibration" in capsys.readouterr().err
    assert main(["calibrate", "turntable", "a.png", "--calibration", "c.yml"]) == 2
    assert "--angles" in capsys.readouterr().err
