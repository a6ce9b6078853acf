"""Calibration on real images from other labs (``../shared/data``); skips cleanly when absent.

The reference figures are those of ``../shared/data/README.md``: OpenCV's own
``left_intrinsics.yml`` and the kamino410 procam-calibration reference
(``reference_calibration_opencv5.xml``), both obtained by running the authors'
code on these files; a correct implementation reproduces them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.calibration import (
    Board,
    calibrate_camera_from_images,
    calibrate_procam,
    calibrate_stereo,
    check_calibration,
    decode_gray_code_pairs,
    make_procam_view,
    read_opencv_procam_xml,
)
from fringescan.processing.session import SessionError, load_calibration, save_calibration

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
pytestmark = pytest.mark.realdata

#: The README asks for 1 % on the OpenCV chessboards and 5 % on the procam RMS.
TOL_OPENCV = 0.01
TOL_PROCAM_RMS = 0.05


def _need(folder: str) -> Path:
    path = DATA / folder
    if not path.is_dir():
        pytest.skip(f"{path} is not here (real data lives in ../shared/data)")
    return path


def _read(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img


def _ref(path: Path) -> dict:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    out = {"K": fs.getNode("camera_matrix").mat(),
           "dist": fs.getNode("distortion_coefficients").mat().ravel(),
           "rms": fs.getNode("avg_reprojection_error").real()}
    fs.release()
    return out


@pytest.fixture(scope="module")
def chessboards():
    import cv2

    folder = _need("opencv_chessboards")
    names = [f"{i:02d}" for i in range(1, 15) if i != 10]
    left = [_read(folder / f"left{n}.jpg") for n in names]
    right = [_read(folder / f"right{n}.jpg") for n in names]
    board = Board((9, 6), 25.0)
    kw = dict(flags=cv2.CALIB_FIX_ASPECT_RATIO)
    cl, dl = calibrate_camera_from_images(left, board, names=[f"left{n}.jpg" for n in names], **kw)
    cr, dr = calibrate_camera_from_images(right, board, names=[f"right{n}.jpg" for n in names],
                                          **kw)
    return folder, board, cl, dl, cr, dr


def test_all_26_boards_detected(chessboards):
    _, _, cl, dl, cr, dr = chessboards
    assert sum(d.found for d in dl + dr) == 26
    assert not cl.rejected and not cr.rejected


def test_left_intrinsics_match_opencv(chessboards):
    folder, _, cl, *_ = chessboards
    ref = _ref(folder / "left_intrinsics.yml")
    assert cl.rms == pytest.approx(ref["rms"], rel=TOL_OPENCV)
    for (i, j) in [(0, 0), (0, 2), (1, 2)]:  # fx, cx, cy
        assert cl.K[i, j] == pytest.approx(ref["K"][i, j], rel=TOL_OPENCV)
    assert cl.dist[0] == pytest.approx(ref["dist"][0], rel=TOL_OPENCV)  # k1
    # Per-view errors are OpenCV's too (left02 is the worst view, 1.18 px).
    assert cl.names[int(np.argmax(cl.per_view_rms))] == "left02.jpg"
    assert all(r.shape == (54, 2) for r in cl.residuals)


def test_stereo_baseline(chessboards):
    _, board, cl, dl, cr, dr = chessboards
    obj = [board.object_points()] * len(dl)
    st = calibrate_stereo(obj, [d.corners for d in dl], [d.corners for d in dr], cl, cr,
                          names=cl.names)
    assert st.baseline_mm == pytest.approx(83.6, rel=TOL_OPENCV)
    # README: stereo RMS 0.433 px with fixed intrinsics; 5 % since it depends on
    # the corner refinement of both cameras (the 1 % figures are the left one's).
    assert st.rms == pytest.approx(0.433, rel=0.05)
    assert st.per_view_rms.shape == (13, 2)


def test_board_not_found_names_image():
    folder = _need("opencv_chessboards")
    img = _read(folder / "left01.jpg")
    with pytest.raises(ValueError, match=r"too few usable board views: 2.*black\.png: no 9 x 6"):
        calibrate_camera_from_images([img, img, np.zeros_like(img)], Board((9, 6), 25.0),
                                     names=["a.jpg", "b.jpg", "black.png"])
    # the wrong pattern size is reported with the hint to count inner corners
    cal_err = None
    try:
        calibrate_camera_from_images([img] * 3, Board((10, 7), 25.0),
                                     names=["x.jpg", "y.jpg", "z.jpg"])
    except ValueError as exc:
        cal_err = str(exc)
    assert cal_err is not None and "count inner corners" in cal_err and "x.jpg" in cal_err


# --------------------------------------------------------------------------- procam
PROJECTOR = (1024, 768)
PNP_DEPTHS = [3643, 3200, 3172, 3525, 3390]  # README, camera alone (solvePnP)


@pytest.fixture(scope="module")
def procam():
    folder = _need("procam_graycode_kamino410")
    board = Board((9, 7), 75.0)
    views = []
    for k in range(5):
        ims = np.stack([_read(folder / f"capture_{k}" / f"graycode_{i:02d}.png")
                        for i in range(42)])
        dec = decode_gray_code_pairs(ims[:40], n_col_bits=10, n_row_bits=10,
                                     projector_size=PROJECTOR, white=ims[40], black=ims[41],
                                     white_threshold=5, black_threshold=40)
        # refine=False: the reference implementation uses the raw
        # findChessboardCorners corners (Moreno-Taubin window half size 8).
        views.append(make_procam_view(f"capture_{k}", ims[40], dec.u, dec.v, board,
                                      half_window=8, refine=False))
    cal = calibrate_procam(views, board, (1280, 1024), PROJECTOR)
    return folder, board, views, cal


def test_procam_rms_reproduce_reference(procam):
    _, _, views, cal = procam
    for key, ref in (("camera", 0.316), ("projector", 0.203), ("stereo", 0.311)):
        assert cal.rms[key] <= ref * (1 + TOL_PROCAM_RMS), key
    K = cal.camera.K
    for got, ref in ((K[0, 0], 3452.4), (K[1, 1], 3449.9), (K[0, 2], 587.2), (K[1, 2], 521.5)):
        assert got == pytest.approx(ref, rel=0.001)  # README gives 4-5 digits
    # two corners lie where too little is decoded, as in the reference run
    assert sum(int((~v.mapped).sum()) for v in views) == 2


def test_procam_triangulated_depth_matches_pnp(procam):
    _, board, views, cal = procam
    cam, prj = cal.models()
    chk = check_calibration(cam, prj, views, board)
    assert chk.ok, chk.report()
    assert np.all(np.abs(chk.depth_ratio - 1) < 0.005)
    # the camera-only depths are the README's; it quotes them to 2-4 significant
    # figures (3200 for capture_1), so compare to 0.5 %
    assert chk.pnp_depth_mm == pytest.approx(PNP_DEPTHS, rel=0.005)


def test_shipped_calibration_is_diagnosed_wrong(procam):
    folder, board, views, _ = procam
    cam, prj, _ = read_opencv_procam_xml(folder / "calibration_result.xml", PROJECTOR)
    chk = check_calibration(cam, prj, views, board)
    assert not chk.ok
    # README: the shipped projector part puts the boards at about 2330 units.
    assert np.all(np.abs(chk.triangulated_depth_mm - 2330) < 0.05 * 2330)
    text = chk.report()
    assert "FAIL" in text and "recalibrate the projector" in text
    assert "focal length is 3953.7 px in the calibration but 1895.6 px" in text
    # the reference calibration passes the same check
    cam, prj, rms = read_opencv_procam_xml(folder / "reference_calibration_opencv5.xml",
                                           PROJECTOR)
    assert check_calibration(cam, prj, views, board).ok


def test_procam_calibration_file_roundtrip(procam, tmp_path):
    import cv2

    _, _, _, cal = procam
    path = tmp_path / "rig.yml"
    save_calibration(path, cal.to_calibration())
    back = load_calibration(path, camera_size=(1280, 1024))
    assert np.allclose(back.camera.K, cal.camera.K)
    assert np.allclose(back.projector.t, cal.stereo.T)
    assert back.rms["projector"] == pytest.approx(cal.rms["projector"])
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # readable by OpenCV itself
    assert fs.getNode("rms_stereo").real() == pytest.approx(cal.rms["stereo"])
    fs.release()
    with pytest.raises(SessionError, match=r"1280x1024 camera .*but the frames are 640x480"):
        load_calibration(path, camera_size=(640, 480))
    # the kamino410 XML is a FileStorage file of another layout, without the projector size
    with pytest.raises(SessionError, match=r"does not say the projector size .*--projector WxH"):
        load_calibration(procam[0] / "calibration_result.xml")


# --------------------------------------------------------------------------- command line
def _cli(*argv: str) -> int:
    import argparse

    from fringescan.app.cli_calibrate import add_commands

    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers(dest="command"))
    args = ap.parse_args(list(argv))
    return args.func(args)


def test_cli_camera_writes_opencv_file(tmp_path, capsys):
    import cv2

    folder = _need("opencv_chessboards")
    out = tmp_path / "left.yml"
    files = sorted(str(p) for p in folder.glob("left*.jpg"))
    assert _cli("calibrate", "camera", *files, "--board", "9x6", "--square-mm", "25",
                "--fix-aspect-ratio", "--output", str(out)) == 0
    text = capsys.readouterr().out
    assert "board found in 13 of 13 images" in text and "RMS 0.393 px" in text
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_matrix").mat()[0, 0] == pytest.approx(535.92, rel=TOL_OPENCV)
    fs.release()


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    folder = _need("procam_graycode_kamino410")
    assert _cli("calibrate", "camera", str(tmp_path), "--board", "9by6", "--square-mm",
                "25") == 2
    assert "--board must look like COLSxROWS" in capsys.readouterr().err
    (tmp_path / "pose").mkdir()
    assert _cli("calibrate", "procam", str(tmp_path / "pose"), "--board", "9x7", "--square-mm",
                "75", "--projector", "1024x768") == 2
    err = capsys.readouterr().err
    assert "pose holds 0 images, expected 42" in err and err.count("\n") == 1
    # a calibration file of the wrong format
    (tmp_path / "not_a_calibration.yml").write_text("hello\n")
    assert _cli("calibrate", "check", str(tmp_path / "not_a_calibration.yml"),
                str(folder / "capture_0"), "--board", "9x7", "--square-mm", "75",
                "--projector", "1024x768") == 2
    assert "not an OpenCV FileStorage file" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_check_flags_shipped_calibration(capsys):
    folder = _need("procam_graycode_kamino410")
    caps = [str(folder / f"capture_{k}") for k in range(5)]
    rc = _cli("calibrate", "check", str(folder / "calibration_result.xml"), *caps,
              "--board", "9x7", "--square-mm", "75", "--projector", "1024x768", "--no-subpix")
    assert rc == 1
    assert "FAIL" in capsys.readouterr().out


def test_calibration_file_node_checks_size(procam, tmp_path):
    from fringescan.plugins.calibration_nodes import CalibrationFileNode
    from fringescan.processing.progress import NullProgress

    _, _, _, cal = procam
    path = tmp_path / "rig.yml"
    save_calibration(path, cal.to_calibration())
    params = {p.name: p.default for p in CalibrationFileNode.params}
    out = CalibrationFileNode().run({}, dict(params, path=str(path)), NullProgress())
    assert np.allclose(out["calibration"]["projector"].K, cal.projector.K)
    with pytest.raises(SessionError, match="frames are 640x480"):
        CalibrationFileNode().run({}, dict(params, path=str(path), camera_width=640,
                                           camera_height=480), NullProgress())
