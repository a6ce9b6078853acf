"""Calibration files from other tools: every accepted form, every refused one by name.

Truth: a calibration with known models (the virtual rig's true camera and
projector) written in each tool's key names and read back, so the imported
models must equal the originals to the printing precision of the file
(FileStorage prints 16+ significant digits: 1e-9 relative is far above that);
and SLMaster's real ``caliInfo.yml`` (``../shared/data``, skipped when absent),
whose numbers the data README lists.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.processing.calibration_io import (
    import_calibration,
    read_calibration,
    read_projector_response,
    write_calibration,
)
from fringescan.processing.gamma import ProjectorResponse
from fringescan.processing.session import Calibration, SessionError, load_calibration

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CFG = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4)


@pytest.fixture(scope="module")
def truth() -> Calibration:
    rig = VirtualRig("plane", CFG, rng=0)
    cam, prj = rig.camera_model(), rig.projector_model()
    cam = type(cam)(cam.K, dist=np.array([-0.1, 0.05, 1e-4, -2e-4, 0.01]), size=cam.size)
    return Calibration(cam, prj, source="virtual rig truth")


def _same(a: Calibration, b: Calibration) -> None:
    for m, n in ((a.camera, b.camera), (a.projector, b.projector)):
        assert m.size == n.size
        np.testing.assert_allclose(m.K, n.K, rtol=1e-9)
        np.testing.assert_allclose(m.dist, n.dist, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(m.R, n.R, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(m.t, n.t, rtol=1e-9, atol=1e-9)


def _write_fs(path: Path, items: dict) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in items.items():
        fs.write(k, v)
    fs.release()
    return path


def _stereo_keys(c: Calibration, projector_first: bool = False) -> dict:
    cam, prj = c.camera, c.projector
    if not projector_first:
        return {"M1": cam.K, "D1": cam.dist.reshape(1, 5), "M2": prj.K,
                "D2": prj.dist.reshape(1, 5), "R": prj.R, "T": prj.t.reshape(3, 1)}
    # device 1 = projector: R, T map projector to camera (X_c = R' X_p + T')
    return {"M1": prj.K, "D1": prj.dist.reshape(1, 5), "M2": cam.K,
            "D2": cam.dist.reshape(1, 5), "R": prj.R.T, "T": (-prj.R.T @ prj.t).reshape(3, 1)}


def _yaml_list(a: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in np.ravel(a)) + "]"


# --------------------------------------------------------------------------- accepted forms
def test_fringescan_own_format_round_trip_with_response(truth, tmp_path):
    x = np.linspace(0, 1, 6)
    resp = ProjectorResponse(x, x ** 2.2, 2.2, 0.001)
    p = tmp_path / "cal.yml"
    write_calibration(p, truth, resp)
    imp = import_calibration(p)
    assert imp.form == "fringescan"
    _same(imp.calibration, truth)
    np.testing.assert_allclose(imp.response.response, resp.response, rtol=1e-12)
    assert imp.response.gamma == pytest.approx(2.2)
    # session.load_calibration still reads the file (the response is a second document)
    _same(load_calibration(p), truth)
    assert read_projector_response(p).gamma == pytest.approx(2.2)


def test_opencv_stereo_round_trip(truth, tmp_path):
    p = _write_fs(tmp_path / "stereo.yml", _stereo_keys(truth))
    with pytest.raises(SessionError, match=r"camera size .*--camera WxH"):
        read_calibration(p)
    back = import_calibration(p, camera_size=truth.camera.size,
                              projector_size=truth.projector.size)
    assert back.form == "opencv-stereo"
    _same(back.calibration, truth)


def test_opencv_stereo_projector_first_is_inverted(truth, tmp_path):
    p = _write_fs(tmp_path / "stereo.yml", {
        **_stereo_keys(truth, projector_first=True),
        "image_size": np.array([list(truth.camera.size)], np.int32)})
    back = import_calibration(p, projector_size=truth.projector.size, projector_first=True)
    assert any("inverted" in n for n in back.notes)
    # after the swap 'image_size' (device 1's) was taken as the camera's: same here
    _same(back.calibration, truth)


def test_slmaster_real_file(tmp_path):
    path = DATA / "slmaster_monocular" / "caliInfo.yml"
    if not path.is_file():
        pytest.skip("../shared/data/slmaster_monocular is absent")
    with pytest.raises(SessionError, match=r"projector size .*--projector WxH"):
        read_calibration(path)
    imp = import_calibration(path, projector_size=(1920, 1080))
    c = imp.calibration
    assert imp.form == "slmaster"
    assert c.camera.size == (1280, 1024)  # from its 'S' key
    # the README's numbers: fx 1754.11, projector fx 2496.63, Tlp (-108.18, -5.157, -15.73) mm
    assert c.camera.K[0, 0] == pytest.approx(1754.1123627841946)
    assert c.projector.K[0, 0] == pytest.approx(2496.6331464214777)
    np.testing.assert_allclose(c.projector.t, [-108.18012009065924, -5.1567303113233223,
                                               -15.731733622707548])
    # and the CLI writes fringescan's format from it
    from fringescan.app.cli import main

    out = tmp_path / "cal.yml"
    assert main(["calibrate", "import", str(path), "--projector", "1920x1080",
                 "--output", str(out)]) == 0
    _same(load_calibration(out), c)


def test_plain_yaml_sequences_accepted(truth, tmp_path):
    c, p = truth.camera, truth.projector
    text = (f"camera_matrix: {_yaml_list(c.K)}\n"
            f"camera_distortion: {_yaml_list(c.dist)}\n"
            f"camera_size: [{c.size[0]}, {c.size[1]}]\n"
            f"projector_matrix: [{', '.join(_yaml_list(r) for r in p.K)}]\n"
            f"projector_size: [{p.size[0]}, {p.size[1]}]\n"
            f"R: [{', '.join(_yaml_list(r) for r in p.R)}]\n"
            f"T: {_yaml_list(p.t)}\n")
    f = tmp_path / "plain.yml"
    f.write_text(text)
    imp = import_calibration(f)
    assert imp.notes[0].startswith("plain YAML")
    _same(imp.calibration, truth)


def test_opencv_dialect_with_plain_size_sequences(truth, tmp_path):
    """``%YAML:1.0`` with ``camera_size: [w, h]``: OpenCV's node.mat() asserts; we read it."""
    f = _write_fs(tmp_path / "cal.yml", {
        "camera_matrix": truth.camera.K, "projector_matrix": truth.projector.K,
        "R": truth.projector.R, "T": truth.projector.t.reshape(3, 1)})
    text = f.read_text() + (f"camera_size: [{truth.camera.size[0]}, {truth.camera.size[1]}]\n"
                            f"projector_size: [{truth.projector.size[0]}, "
                            f"{truth.projector.size[1]}]\n"
                            f"camera_distortion: {_yaml_list(truth.camera.dist)}\n")
    f.write_text(text)
    _same(read_calibration(f), truth)


# --------------------------------------------------------------------------- refused forms
@pytest.mark.parametrize("line, message", [
    ("camera_size: [1280]\n", r"'camera_size' must be two positive integers"),
    ("camera_size: [1280.5, 1024]\n", r"'camera_size' must be two positive integers"),
    ("camera_size: [1280, 1024\n", r"not valid YAML at line"),
    ("camera_size: [a, b]\n", r"'camera_size' must be numbers"),
])
def test_plain_yaml_refused_with_the_reason(truth, tmp_path, line, message):
    c, p = truth.camera, truth.projector
    f = tmp_path / "bad.yml"
    f.write_text(f"camera_matrix: {_yaml_list(c.K)}\nprojector_matrix: {_yaml_list(p.K)}\n"
                 f"projector_size: [1920, 1080]\nR: {_yaml_list(p.R)}\nT: {_yaml_list(p.t)}\n"
                 + line)
    with pytest.raises(SessionError, match=message):
        read_calibration(f)


def test_refusals_name_the_key(truth, tmp_path):
    base = {**_stereo_keys(truth), "image_size": np.array([[320, 256]], np.int32),
            "projector_size": np.array([[1920, 1080]], np.int32)}
    f = tmp_path / "c.yml"
    bad_t = base["T"].copy()
    bad_t[0, 0] = np.nan
    _write_fs(f, {**base, "T": bad_t})
    with pytest.raises(SessionError, match=r"'T' holds NaN"):
        read_calibration(f)
    _write_fs(f, {**base, "R": 2 * np.eye(3)})
    with pytest.raises(SessionError, match=r"'R' is not a rotation"):
        read_calibration(f)
    _write_fs(f, {**base, "T": np.zeros((3, 1))})
    with pytest.raises(SessionError, match=r"'T' is zero"):
        read_calibration(f)
    _write_fs(f, {**base, "M2": np.ones((3, 3))})
    with pytest.raises(SessionError, match=r"'M2' \(projector matrix\) is not a camera matrix"):
        read_calibration(f)
    _write_fs(f, {**base, "D1": np.array([[0.1, 0, 0, 0, 0, 0.3, 0, 0]])})
    with pytest.raises(SessionError, match=r"'D1' uses OpenCV's rational"):
        read_calibration(f)
    _write_fs(f, {k: v for k, v in base.items() if k not in ("R", "T")})
    with pytest.raises(SessionError, match=r"no extrinsics R, T"):
        read_calibration(f)
    _write_fs(f, {"K": np.eye(3)})
    with pytest.raises(SessionError, match=r"not a calibration fringescan knows .*keys found: K"):
        read_calibration(f)
    _write_fs(f, base)
    with pytest.raises(SessionError, match=r"for a 320x256 camera .*but the frames are 640x512"):
        read_calibration(f, camera_size=(640, 512))
    f.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(SessionError, match="neither OpenCV FileStorage nor YAML"):
        read_calibration(f)


def test_t_in_metres_refused_or_converted(truth, tmp_path):
    keys = {**_stereo_keys(truth), "image_size": np.array([[320, 256]], np.int32),
            "projector_size": np.array([[1920, 1080]], np.int32)}
    keys["T"] = keys["T"] / 1000.0  # the same rig, T in metres: |T| = 0.6
    f = _write_fs(tmp_path / "m.yml", keys)
    with pytest.raises(SessionError, match=r"'T' has a baseline of 0.6.*metres.*--units m"):
        read_calibration(f)
    _same(read_calibration(f, units="m"), truth)
    # said to be millimetres: accepted as given (the user's word)
    assert np.linalg.norm(read_calibration(f, units="mm").projector.t) == pytest.approx(0.6)


def test_cli_import_messages(truth, tmp_path, capsys):
    from fringescan.app.cli import main

    keys = {**_stereo_keys(truth), "image_size": np.array([[320, 256]], np.int32)}
    keys["T"] = keys["T"] / 1000.0
    f = _write_fs(tmp_path / "stereo.yml", keys)
    out = tmp_path / "cal.yml"
    assert main(["calibrate", "import", str(f), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: stereo.yml: 'T' has a baseline of 0.6")
    assert "--units m" in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert main(["calibrate", "import", str(f), "--output", str(out), "--units", "m"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: stereo.yml does not say the projector size")
    assert "--projector WxH" in err
    assert main(["calibrate", "import", str(f), "--output", str(out), "--projector",
                 "1920x1080", "--units", "m"]) == 0
    text = capsys.readouterr().out
    assert "converted from metres" in text and "X_p = R X_c + T" in text
    _same(load_calibration(out), truth)
    assert main(["calibrate", "import", str(f), "--output", str(out), "--projector",
                 "1920"]) == 2
    assert "--projector must look like WIDTHxHEIGHT" in capsys.readouterr().err
