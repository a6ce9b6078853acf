"""Two-camera calibrations: from board images of both cameras, OpenCV's stereo files, round trips.

Truths: the virtual rig's models (written and read back), OpenCV's stereo sample
(``../shared/data/opencv_chessboards``: reference baseline 83.6 mm and stereo RMS
0.433 px from OpenCV's own code, see its README), and the epipolar geometry
(rectified corners of one board share a row).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.processing.calibration import Board, calibrate_two_cameras_from_images
from fringescan.processing.calibration_io import (
    TwoCameraCalibration,
    import_calibration,
    is_two_camera_calibration,
    read_two_camera_calibration,
    write_two_camera_calibration,
)
from fringescan.processing.session import Calibration, SessionError, save_calibration
from fringescan.processing.stereo import rectify

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
CFG = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4,
                second_camera={"center_mm": [1200.0, 0.0, 0.0]})


@pytest.fixture(scope="module")
def truth() -> TwoCameraCalibration:
    rig = VirtualRig("plane", CFG)
    return TwoCameraCalibration(rig.camera_model(0), rig.camera_model(1), rig.projector_model(),
                                {"stereo": 0.1}, "virtual rig")


def _write_fs(path: Path, keys: dict) -> Path:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in keys.items():
        fs.write(k, v)
    fs.release()
    return path


def test_round_trip_with_the_projector(truth, tmp_path):
    p = tmp_path / "two.yml"
    write_two_camera_calibration(p, truth)
    assert is_two_camera_calibration(p)
    back = read_two_camera_calibration(p)
    for a, b in ((back.camera1, truth.camera1), (back.camera2, truth.camera2),
                 (back.projector, truth.projector)):
        # FileStorage writes doubles with 16 significant digits
        np.testing.assert_allclose(a.K, b.K, rtol=1e-14)
        np.testing.assert_allclose(a.R, b.R, atol=1e-14)
        np.testing.assert_allclose(a.t, b.t, atol=1e-10)
        assert a.size == b.size
    assert back.rms == {"stereo": 0.1} and back.source == "virtual rig"
    # the same file is camera 1 + projector for the camera-projector path
    imp = import_calibration(p)
    assert imp.form == "fringescan"
    np.testing.assert_allclose(imp.calibration.projector.t, truth.projector.t, atol=1e-10)


def test_camera_two_with_the_projector(truth):
    """procam(1) re-expresses the projector in camera 2's frame: the same world point lands on
    the same projector pixel either way."""
    X = np.array([[10.0, -20.0, 1090.0], [-40.0, 30.0, 1150.0]])
    pc = truth.procam(1)
    X2 = X @ truth.camera2.R.T + truth.camera2.t
    np.testing.assert_allclose(pc.projector.project(X2), truth.projector.project(X), atol=1e-9)
    assert np.allclose(pc.camera.R, np.eye(3)) and pc.camera.size == truth.camera2.size
    assert truth.procam(0).projector is truth.projector
    assert TwoCameraCalibration(truth.camera1, truth.camera2).procam(0) is None


def test_two_camera_file_without_projector_is_named_by_the_procam_reader(truth, tmp_path):
    p = tmp_path / "pair.yml"
    write_two_camera_calibration(p, TwoCameraCalibration(truth.camera1, truth.camera2))
    with pytest.raises(SessionError, match="is a two-camera calibration .* without a projector"):
        import_calibration(p)
    assert read_two_camera_calibration(p).projector is None


def test_opencv_stereo_results(truth, tmp_path):
    keys = {"M1": truth.camera1.K, "D1": truth.camera1.dist.reshape(1, 5),
            "M2": truth.camera2.K, "D2": truth.camera2.dist.reshape(1, 5),
            "R": truth.camera2.R, "T": truth.camera2.t.reshape(3, 1)}
    # no image size in the file: asked for by name (never "key 'camera_size' is missing")
    p = _write_fs(tmp_path / "stereo.yml", keys)
    with pytest.raises(SessionError, match=r"does not say the camera size .* give it with "
                                           r"--camera WxH"):
        read_two_camera_calibration(p)
    cal = read_two_camera_calibration(p, camera_size=(320, 256))
    assert cal.camera2.size == (320, 256) and cal.baseline_mm == pytest.approx(1200.0)
    np.testing.assert_allclose(cal.camera2.R, truth.camera2.R, atol=1e-14)
    p = _write_fs(tmp_path / "sized.yml", {**keys, "image_size": np.array([[320, 256]], np.int32)})
    assert read_two_camera_calibration(p).camera1.size == (320, 256)
    with pytest.raises(SessionError, match=r"is for a 320x256 camera \('image_size'\), but the "
                                           r"frames are 640x512"):
        read_two_camera_calibration(p, camera_size=(640, 512))
    # OpenCV's sample writes intrinsics.yml and extrinsics.yml
    intr = _write_fs(tmp_path / "intrinsics.yml", {k: keys[k] for k in ("M1", "D1", "M2", "D2")})
    extr = _write_fs(tmp_path / "extrinsics.yml", {"R": keys["R"], "T": keys["T"]})
    with pytest.raises(SessionError, match="no extrinsics R, T .* extrinsics.yml"):
        read_two_camera_calibration(intr, camera_size=(320, 256))
    both = read_two_camera_calibration(intr, extrinsics=extr, camera_size=(320, 256))
    np.testing.assert_allclose(both.camera2.t, truth.camera2.t, atol=1e-10)


def test_refusals_name_the_problem(truth, tmp_path):
    keys = {"M1": truth.camera1.K, "M2": truth.camera2.K, "R": truth.camera2.R,
            "T": truth.camera2.t.reshape(3, 1) / 1000.0, "image_size": np.array([[320, 256]])}
    p = _write_fs(tmp_path / "metres.yml", keys)
    with pytest.raises(SessionError, match=r"'T' has a baseline of 1\.2.* --units m"):
        read_two_camera_calibration(p)
    assert read_two_camera_calibration(p, units="m").baseline_mm == pytest.approx(1200.0)
    procam = tmp_path / "procam.yml"
    save_calibration(procam, Calibration(truth.camera1, truth.projector))
    with pytest.raises(SessionError, match="is a camera-projector calibration"):
        read_two_camera_calibration(procam)
    zero = _write_fs(tmp_path / "zero.yml", {**keys, "T": np.zeros((3, 1))})
    with pytest.raises(SessionError, match="'T' is zero: both cameras would sit at one point"):
        read_two_camera_calibration(zero)
    with pytest.raises(SessionError, match="calibration file is missing"):
        read_two_camera_calibration(tmp_path / "nothing.yml")


# --------------------------------------------------------------------------- real boards
@pytest.fixture(scope="module")
def opencv_pairs():
    import cv2

    folder = DATA / "opencv_chessboards"
    if not folder.is_dir():
        pytest.skip(f"{folder} is not here (real data lives in ../shared/data)")
    names = [f"{i:02d}" for i in range(1, 15) if i != 10]
    read = lambda p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)  # noqa: E731
    left = [read(folder / f"left{n}.jpg") for n in names]
    right = [read(folder / f"right{n}.jpg") for n in names]
    board = Board((9, 6), 25.0)
    cal, st = calibrate_two_cameras_from_images(left, right, board, names=names,
                                                flags=cv2.CALIB_FIX_ASPECT_RATIO)
    return folder, board, left, right, cal, st


def test_opencv_stereo_sample_from_board_images(opencv_pairs, tmp_path):
    folder, _, _, _, cal, st = opencv_pairs
    # README reference (OpenCV's own code): |T| 83.6 mm, stereo RMS 0.433 px with fixed
    # intrinsics; 1 % and 5 % as tests/test_calibration_real.py (the RMS depends on both
    # cameras' corner refinement)
    assert cal.baseline_mm == pytest.approx(83.6, rel=0.01)
    assert cal.rms["stereo"] == pytest.approx(0.433, rel=0.05)
    assert len(st.names) == 13
    p = tmp_path / "pair.yml"
    write_two_camera_calibration(p, cal)
    assert read_two_camera_calibration(p).baseline_mm == pytest.approx(cal.baseline_mm)
    # OpenCV's own intrinsics.yml of the sample (M1 D1 M2 D2, no size, no extrinsics)
    with pytest.raises(SessionError, match="no extrinsics R, T"):
        read_two_camera_calibration(folder / "intrinsics.yml", camera_size=(640, 480))


def test_rectified_real_boards_share_rows(opencv_pairs):
    """Rectified with the calibration from these images, each corner of a board has the same
    row in both images: to ~the stereo RMS (0.43 px); 1 px bounds the mean per pose."""
    import cv2

    from fringescan.processing.calibration import detect_board

    _, board, left, right, cal, _ = opencv_pairs
    rect = rectify(cal.camera1, cal.camera2)
    dy = []
    for a, b in zip(left, right, strict=True):
        da, db = detect_board(a, board), detect_board(b, board)
        ra = cv2.undistortPoints(da.corners.reshape(-1, 1, 2), cal.camera1.K, cal.camera1.dist,
                                 R=rect.R1, P=rect.P1).reshape(-1, 2)
        rb = cv2.undistortPoints(db.corners.reshape(-1, 1, 2), cal.camera2.K, cal.camera2.dist,
                                 R=rect.R2, P=rect.P2).reshape(-1, 2)
        dy.append(np.abs(ra[:, 1] - rb[:, 1]).mean())
    print(f"\nrectified row difference of the board corners: mean {np.mean(dy):.3f} px, "
          f"worst pose {np.max(dy):.3f} px")
    assert np.max(dy) < 1.0
