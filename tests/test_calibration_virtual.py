"""Camera-projector calibration from boards rendered by the virtual rig.

Truth: the rig's own camera and projector models (``camera_model()``,
``projector_model()``) and the board poses it was given; the rendered corners
and the decoded projector coordinates are checked against their projections,
and the calibration against the models.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.boards import board_poses, board_rig, capture_board_pose
from fringescan.devices.virtual import RigConfig
from fringescan.processing.calibration import (
    Board,
    calibrate_procam,
    check_calibration,
    detect_board,
    make_procam_view,
)
from fringescan.processing.session import load_calibration, save_calibration

BOARD = Board((9, 7), 30.0)
#: Half the rig's resolution with the same field of view (f = 2835 / 2 px):
#: the corner and phase accuracy per pixel are the same, at a quarter of the cost.
CONFIG = RigConfig(camera_size=(640, 512), camera_f_px=2835.0 / 2)
#: Rendered corners are exact (symmetric texture filter, see devices/boards.py),
#: so a tight sub-pixel stopping criterion is used instead of OpenCV's 0.1 px.
DETECT = dict(subpix_eps=1e-3, subpix_iterations=100)


def _flags() -> int:
    """Radial distortion k1, k2 only (``CALIB_FIX_K3 | CALIB_ZERO_TANGENT_DIST``).

    The rig's lenses are ideal pinholes; a free tangential term (p1, p2) acts
    like a small sensor tilt and trades off against the camera-projector
    rotation: with it free, the 12 views leave the rotation uncertain by
    ~0.02 degrees (measured 0.021), with it fixed at its true value 0 by
    ~0.002 degrees. Well-centred real lenses are usually calibrated this way too.
    """
    import cv2

    return cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST


def _truth(R, t, cam, prj, corners):
    """True camera and projector pixels of the board corners, in the detected order."""
    X = BOARD.object_points() @ R.T + t
    tc, tp = cam.project(X), prj.project(X)
    # a 10 x 8-square board is symmetric under a half turn: OpenCV may number
    # its corners from either end
    if np.linalg.norm(corners[0] - tc[0]) > np.linalg.norm(corners[0] - tc[-1]):
        tc, tp = tc[::-1], tp[::-1]
    return tc, tp


def test_rendered_board_corners_are_true():
    R, t = board_poses(BOARD, 12, rng=0)[0]  # 30 degrees tilted
    rig = board_rig(BOARD, R, t, CONFIG, rng=1)
    det = detect_board(rig.render(np.ones(CONFIG.projector_size[::-1])), BOARD, **DETECT)
    assert det.found
    tc, _ = _truth(R, t, rig.camera_model(), rig.projector_model(), det.corners)
    err = np.linalg.norm(det.corners - tc, axis=1)
    # shot noise (~1 % per pixel at the edges) and the texture's residual
    # aliasing give ~0.02-0.03 px; 0.1 px is where a systematic error would show
    assert np.sqrt(np.mean(err ** 2)) < 0.05 and err.max() < 0.1


@pytest.fixture(scope="module")
def series():
    g = np.random.default_rng(7)
    views, truth = [], []
    for i, (R, t) in enumerate(board_poses(BOARD, 12, rng=3)):
        rig = board_rig(BOARD, R, t, CONFIG, rng=g)
        cap = capture_board_pose(rig, n_steps=4)
        view = make_procam_view(f"pose {i}", cap["white"], cap["u"], cap["v"], BOARD, **DETECT)
        views.append(view)
        truth.append(_truth(R, t, rig.camera_model(), rig.projector_model(),
                            view.camera_corners))
    cal = calibrate_procam(views, BOARD, CONFIG.camera_size, CONFIG.projector_size,
                           camera_flags=_flags(), projector_flags=_flags())
    return views, truth, cal, rig.camera_model(), rig.projector_model()


@pytest.mark.slow
def test_projector_corners_are_true(series):
    views, truth, *_ = series
    err = np.concatenate([np.linalg.norm(v.projector_corners - tp, axis=1)
                          for v, (_, tp) in zip(views, truth, strict=True)])
    # camera corner noise (~0.02 px) scaled by the projector/camera pixel ratio
    # (2400 / 1417 = 1.7) plus the phase noise averaged over a 17 x 17 window
    assert np.all(np.isfinite(err)) and np.sqrt(np.mean(err ** 2)) < 0.06


@pytest.mark.slow
def test_virtual_calibration_recovers_the_rig(series):
    import cv2

    _, _, cal, cam, prj = series
    # The acceptance limits (f and baseline 0.1 %, rotation 0.02 deg).
    # Measured: camera f 0.016 %, projector f 0.008 %, baseline 0.001 %,
    # rotation 0.001 degrees; the RMS errors are the corner noise (~0.02-0.03 px).
    assert cal.camera.K[0, 0] == pytest.approx(cam.K[0, 0], rel=1e-3)
    assert cal.camera.K[1, 1] == pytest.approx(cam.K[1, 1], rel=1e-3)
    assert cal.projector.K[0, 0] == pytest.approx(prj.K[0, 0], rel=1e-3)
    assert np.linalg.norm(cal.stereo.T) == pytest.approx(np.linalg.norm(prj.t), rel=1e-3)
    dR = cal.stereo.R @ prj.R.T
    print(f"\nvirtual calibration: camera f {100 * (cal.camera.K[0, 0] / cam.K[0, 0] - 1):+.4f} %,"
          f" projector f {100 * (cal.projector.K[0, 0] / prj.K[0, 0] - 1):+.4f} %, baseline "
          f"{100 * (np.linalg.norm(cal.stereo.T) / np.linalg.norm(prj.t) - 1):+.4f} %, rotation "
          f"{np.rad2deg(np.linalg.norm(cv2.Rodrigues(dR)[0])):.4f} deg, RMS {cal.rms}")
    assert np.rad2deg(np.linalg.norm(cv2.Rodrigues(dR)[0])) < 0.02
    assert max(cal.rms.values()) < 0.05


@pytest.mark.slow
def test_virtual_calibration_checks_and_saves(series, tmp_path):
    views, _, cal, _, _ = series
    cam, prj = cal.models()
    chk = check_calibration(cam, prj, views, BOARD)
    # the calibration's own views triangulate where solvePnP puts them; with
    # 0.02 px corners over a 400 mm wide board this is ~1e-4, far below 0.5 %
    assert chk.ok and np.all(np.abs(chk.depth_ratio - 1) < 1e-3), chk.report()
    path = tmp_path / "virtual.yml"
    save_calibration(path, cal.to_calibration("virtual rig, 12 rendered boards"))
    back = load_calibration(path, camera_size=CONFIG.camera_size)
    assert np.allclose(back.projector.R, cal.stereo.R) and back.source.startswith("virtual")


def test_phase_map_not_covering_board_is_reported():
    R, t = board_poses(BOARD, 12, rng=0)[1]
    rig = board_rig(BOARD, R, t, CONFIG, rng=1)
    white = rig.render(np.ones(CONFIG.projector_size[::-1]))
    u = rig.ground_truth().projector_uv[..., 0].copy()
    v = rig.ground_truth().projector_uv[..., 1].copy()
    u[:, : CONFIG.camera_size[0] // 2 + 60] = np.nan  # the decode failed on the left part
    with pytest.raises(ValueError, match=r"pose 1: the decoded phase / Gray-code map covers "
                                         r"only \d+ of the 63 board corners"):
        make_procam_view("pose 1", white, u, v, BOARD, **DETECT)


def test_too_few_poses_is_reported():
    R, t = board_poses(BOARD, 12, rng=0)[1]
    rig = board_rig(BOARD, R, t, CONFIG, rng=1)
    gt = rig.ground_truth()
    view = make_procam_view("pose 1", rig.render(np.ones(CONFIG.projector_size[::-1])),
                            gt.projector_uv[..., 0], gt.projector_uv[..., 1], BOARD, **DETECT)
    with pytest.raises(ValueError, match="too few board poses .*: 2 \\(need at least 3"):
        calibrate_procam([view, view], BOARD, CONFIG.camera_size, CONFIG.projector_size)


@pytest.mark.slow
def test_cylinder_measured_with_the_board_calibration(series):
    """The thesis's 254 mm cylinder measured with the calibration from rendered boards."""
    from fringescan.devices.virtual import VirtualRig
    from fringescan.processing.analysis import fit_cylinder
    from fringescan.processing.geometry import triangulate

    _, _, cal, cam_true, prj_true = series
    rig = VirtualRig("cylinder", CONFIG, rng=11)
    cap = capture_board_pose(rig, n_steps=8)
    m = rig.ground_truth().mask
    cam, prj = cal.models()
    radii = {}
    for name, (c, p) in {"true": (cam_true, prj_true), "calibrated": (cam, prj)}.items():
        pts = triangulate(c, p, cap["u"], mask=m).points
        radii[name] = fit_cylinder(pts, axis_guess=np.array([0.0, 1.0, 0.0])).radius
    print(f"\ncylinder radius: true models {radii['true']:.4f} mm, board calibration "
          f"{radii['calibrated']:.4f} mm (127 mm)")
    # issue: radius within 0.05 % (0.064 mm) of 127 mm with the board calibration;
    # its f and baseline errors (~0.01-0.02 %) scale the cloud by about as much
    assert radii["calibrated"] == pytest.approx(127.0, rel=5e-4), radii
    assert radii["true"] == pytest.approx(127.0, rel=5e-4), radii


def test_cli_virtual_smoke(tmp_path, capsys):
    import argparse

    from fringescan.app.cli_calibrate import add_commands

    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers(dest="command"))
    out = tmp_path / "v.yml"
    args = ap.parse_args(["calibrate", "virtual", "--poses", "3", "--binning", "4",
                          "--output", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "baseline" in text and "rotation error" in text and out.is_file()
    args = ap.parse_args(["calibrate", "virtual", "--poses", "2"])
    assert args.func(args) == 2
    assert "--poses must lie in 3..100" in capsys.readouterr().err


def test_turntable_axis_from_board_views():
    from fringescan.processing.calibration import (
        board_poses_from_corners,
        estimate_turntable_axis,
    )

    # the board faces the camera 50 mm in front of the rig's axis (0, 0, 1100)
    R = np.eye(3)
    centre = np.array([(BOARD.pattern_size[0] - 1) / 2, (BOARD.pattern_size[1] - 1) / 2, 0.0])
    t = np.array([0.0, 0.0, 1050.0]) - BOARD.square_mm * centre
    rig = board_rig(BOARD, R, t, CONFIG, rng=4)
    angles = [-30.0, -15.0, 0.0, 15.0, 30.0]
    corners = []
    for a in angles:
        rig.set_turntable(a)
        det = detect_board(rig.render(np.ones(CONFIG.projector_size[::-1])), BOARD,
                           name=f"{a:g} deg", **DETECT)
        assert det.found, det.reason
        corners.append(det.corners)
    rv, tv = board_poses_from_corners(corners, BOARD, rig.camera_model())
    ax = estimate_turntable_axis(rv, tv, angles_deg=angles, board=BOARD)
    true_p = np.array(CONFIG.turntable_axis_point_mm)
    true_a = np.array(CONFIG.turntable_axis_direction)
    off = (ax.point - true_p) - np.dot(ax.point - true_p, true_a) * true_a
    err_deg = np.rad2deg(np.arccos(np.clip(ax.direction @ true_a, -1, 1)))
    print(f"\nturntable axis: direction error {err_deg:.4f} deg (std {ax.direction_std_deg:.4f}),"
          f" point {np.linalg.norm(off):.3f} mm off (std {ax.point_std_mm:.3f}), "
          f"residual {ax.residual_mm:.3f} mm, angles {ax.angles_deg.round(3).tolist()}")
    # ~0.02 px corners over a 270 mm board at 1.1 m give PnP poses good to
    # ~1e-5 rad and ~0.05 mm; the limits are 10x that
    assert err_deg < 0.05
    assert np.linalg.norm(off) < 0.5
    # the table angle is the board tilt, the weakest degree of freedom of PnP;
    # measured errors up to 0.033 degrees, 0.1 is 3x that
    assert np.allclose(ax.angles_deg, np.array(angles) + 30.0, atol=0.1)
    with pytest.raises(ValueError, match="at least 3 board poses"):
        estimate_turntable_axis(rv[:2], tv[:2])


@pytest.mark.slow
def test_acceptance_table_with_board_calibration(series):
    """VDI/VDE 2634-2 style characteristics for the rig calibrated from rendered boards."""
    from fringescan.devices.boards import ACCEPTANCE_LIMITS_MM, acceptance_test
    from fringescan.processing.uncertainty import acceptance_table

    _, _, cal, _, _ = series
    cam, prj = cal.models()
    rows = acceptance_test(cam, prj, CONFIG, rng=2)
    print("\n" + acceptance_table(rows))
    assert [r.name[:2] for r in rows] == ["PF", "PS", "SD", "SD", "SD", "F "]
    assert all(r.passed for r in rows), acceptance_table(rows)
    # the form ranges are noise, ~6-10 x the per-point sigma (~0.03-0.04 mm)
    assert 0.05 < rows[0].value_mm < ACCEPTANCE_LIMITS_MM["PF"]


def test_cli_acceptance_rejects_bad_limit(capsys):
    import argparse

    from fringescan.app.cli_calibrate import add_commands

    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["calibrate", "acceptance", "--limit-pf", "0"])
    assert args.func(args) == 2
    assert "--limit-pf must be > 0 mm" in capsys.readouterr().err


def test_corner_mapping_methods_agree_with_truth():
    """Local homography and direct interpolation on exact projector maps."""
    from fringescan.processing.calibration import (
        projector_corners_homography,
        projector_corners_interpolate,
    )

    R, t = board_poses(BOARD, 12, rng=0)[2]
    rig = board_rig(BOARD, R, t, CONFIG, rng=1)
    gt = rig.ground_truth()
    det = detect_board(rig.render(np.ones(CONFIG.projector_size[::-1])), BOARD, **DETECT)
    _, tp = _truth(R, t, rig.camera_model(), rig.projector_model(), det.corners)
    u, v = gt.projector_uv[..., 0], gt.projector_uv[..., 1]
    for pc in (projector_corners_homography(det.corners, u, v),
               projector_corners_interpolate(det.corners, u, v)):
        err = np.linalg.norm(pc - tp, axis=1)
        # exact maps: only the camera corner error (~0.02-0.03 px) scaled by the
        # projector/camera pixel ratio (~1.7) remains
        assert np.sqrt(np.mean(err ** 2)) < 0.1


def test_circle_grid_detected_at_true_centres():
    import cv2

    from fringescan.processing.calibration import Board

    board = Board((7, 5), 40.0, kind="circles")
    img = np.full((400, 480), 230, np.uint8)
    centres = board.object_points()[:, :2] + [60.0, 60.0]
    for x, y in centres:  # 16x supersampled discs (shift=4)
        cv2.circle(img, (int(round(x * 16)), int(round(y * 16))), 12 * 16, 20, -1,
                   lineType=cv2.LINE_AA, shift=4)
    det = detect_board(img, board)
    assert det.found, det.reason
    # anti-aliased discs: the blob centroid is within a few hundredths of a pixel
    assert np.abs(det.corners - centres).max() < 0.1


def test_charuco_partial_views_calibrate():
    """ChArUco images made by warping OpenCV's own board image with known poses."""
    import cv2

    from fringescan.processing.calibration import calibrate_camera_from_images

    board = Board((8, 5), 30.0, kind="charuco")
    ppm = 4.0  # board image pixels per mm
    sq = board.pattern_size[0] + 1, board.pattern_size[1] + 1
    art = board.charuco().generateImage((int(sq[0] * 30 * ppm), int(sq[1] * 30 * ppm)))
    K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
    S = np.diag([1 / ppm, 1 / ppm, 1.0])  # board-image px -> mm
    images = []
    for i, (rx, ry) in enumerate([(0.4, 0.0), (-0.4, 0.1), (0.1, 0.45), (0.0, -0.4),
                                  (0.3, 0.3), (0.0, 0.0)]):
        R = cv2.Rodrigues(np.array([rx, ry, 0.05 * i]))[0]
        t = np.array([-135.0, -90.0, 700.0]) + [20 * (i % 3) - 20, 10 * (i % 2), 0.0]
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        # render at 4x and average 4 x 4 blocks: the camera integrates over its pixels
        up = np.array([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]])  # centre of 4 x 4 blocks
        big = cv2.warpPerspective(art, up @ H, (2560, 1920), flags=cv2.INTER_LINEAR,
                                  borderValue=255)
        img = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA)
        if i == 5:
            img[:, :300] = 255  # a partial view: the left half of the board is cut off
        images.append(img)
    # the warped art has no lens distortion; with 6 views of a board filling the
    # central half of the image free k1..k3 trade off against f (k3 ~ -14), so
    # the model is held to a pinhole
    flags = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
             | cv2.CALIB_ZERO_TANGENT_DIST)
    cal, dets = calibrate_camera_from_images(images, board, flags=flags)
    assert all(d.found for d in dets)
    assert len(dets[5].ids) < board.n_points  # the partial view is used
    # 6 views of resampled 8-bit art: corners to ~0.07 px RMS; measured f error
    # 0.23 %, RMS 0.07 px; 0.5 % and 0.3 px allow for the resampling
    assert cal.K[0, 0] == pytest.approx(900.0, rel=5e-3)
    assert cal.rms < 0.3
