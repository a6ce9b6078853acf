"""Calibration captures with a rig and the projector-latency measurement.

Truth: OpenCV's own ``GrayCodePattern`` (the sequence must be its images, in
its order), the virtual scene's true camera and projector (a capture through
the rig, calibrated by ``calibrate procam``, must recover them), and a known
light delay (a projector wrapper that lights the scene 80 ms after it reports
the pattern on screen).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.devices.boards import board_poses, board_rig
from fringescan.devices.calibration_capture import (
    CalibrationPlan,
    DelayedProjector,
    capture_calibration,
    finished_poses,
    measure_latency,
)
from fringescan.devices.rig import build_rig, save_rig_file, virtual_rig_spec
from fringescan.processing.calibration import Board
from fringescan.processing.progress import Cancelled
from fringescan.processing.session import load_calibration, read_image

BOARD = Board((9, 7), 30.0)
#: The field of view of the default rig, binned 2x (as tests/test_calibration_virtual.py).
BINNED = {"camera_size": [640, 512], "camera_f_px": 1417.5}
#: Binned 4x: the board's squares are still ~25 px, enough to find and map it.
SMALL = {"camera_size": [320, 256], "camera_f_px": 2835.0 / 4}


def _rig(config=SMALL, obj="plane"):
    return build_rig(virtual_rig_spec(obj, seed=0, config=config))


def _place(rig, scene):
    """Put ``scene`` in front of every virtual device (a person moving the board)."""
    for dev in rig.devices():
        dev.rig = scene


# --------------------------------------------------------------------------- the sequence
def test_sequence_is_opencv_graycodepattern():
    import cv2

    if not hasattr(cv2, "structured_light"):
        pytest.skip("this OpenCV build has no structured_light module (opencv-contrib)")
    for w, h in ((1920, 1080), (100, 37)):
        plan = CalibrationPlan((w, h))
        ok, pats = cv2.structured_light.GrayCodePattern.create(w, h).generate()
        assert len(plan.steps) == len(pats) + 2
        for step, ref in zip(plan.steps, pats, strict=False):
            assert np.array_equal(np.asarray(plan.pattern(step) * 255, np.uint8), ref), step.name
        assert [s.kind for s in plan.steps[-2:]] == ["white", "black"]


def test_sequence_decodes_to_every_projector_pixel():
    plan = CalibrationPlan((100, 37))  # not powers of two: codes beyond the edge exist
    stack = 200 * np.stack([plan.pattern(s) for s in plan.steps]) + 10
    dec = plan.decode(stack)
    assert dec.valid.all()
    assert np.array_equal(dec.u, np.broadcast_to(np.arange(100.0), (37, 100)))
    assert np.array_equal(dec.v, np.broadcast_to(np.arange(37.0)[:, None], (37, 100)))
    names = [s.name for s in plan.steps]
    assert names == sorted(names)  # file-name order is the sequence order


# --------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_capture_then_procam_recovers_the_virtual_rig(tmp_path, capsys):
    import cv2

    from fringescan.app.cli import main

    rig_file = tmp_path / "rig.yml"
    save_rig_file(rig_file, virtual_rig_spec("plane", seed=0, config=BINNED))
    out = tmp_path / "cal"
    assert main(["calibrate", "capture", "--rig", str(rig_file), str(out), "--poses", "5"]) == 0
    text = capsys.readouterr().out
    assert text.count("board found") == 5 and "next: fringescan calibrate procam" in text
    folders = sorted(out.glob("pose_*"))
    assert [f.name for f in folders] == [f"pose_{i:03d}" for i in range(5)]
    files = sorted(folders[0].iterdir())
    assert len(files) == 46 and files[-2].name == "0044_white.png"
    assert read_image(files[0]).dtype == np.uint16  # the 14-bit camera's codes, as given
    manifest = json.loads((out / "capture.json").read_text())
    assert manifest["projector"] == [1920, 1080] and len(manifest["poses"]) == 5
    assert manifest["sequence"]["n_col_bits"] == 11 and manifest["poses"]["pose_004"]["corners"]

    cal_file = tmp_path / "rig-calibration.yml"
    assert main(["calibrate", "procam", *map(str, folders), "--board", "9x7", "--square-mm",
                 "30", "--projector", "1920x1080", "--output", str(cal_file)]) == 0
    cal = load_calibration(cal_file)
    truth = build_rig(virtual_rig_spec("plane", config=BINNED)).scene
    cam, prj = truth.camera_model(), truth.projector_model()
    # Tolerances from tests/test_calibration_virtual.py (0.1 % and 0.02 deg for 12 poses of
    # phase maps, projector corners ~0.025 px) scaled to this capture: Gray code decodes whole
    # projector pixels (quantisation sigma 0.29 px, the local homography averages it to
    # ~0.07 px RMS at the corners, ~3x) from 5 poses instead of 12 (sqrt(12 / 5) = 1.5x), with
    # procam's default free distortion: 0.1 % x 4.5 = 0.5 %, 0.02 deg x 4.5 = 0.1 deg.
    # Measured: camera f 0.03 %, projector f 0.19 %, baseline 0.14 %, rotation 0.036 deg.
    assert cal.camera.K[0, 0] == pytest.approx(cam.K[0, 0], rel=5e-3)
    assert cal.camera.K[1, 1] == pytest.approx(cam.K[1, 1], rel=5e-3)
    assert cal.projector.K[0, 0] == pytest.approx(prj.K[0, 0], rel=5e-3)
    assert np.linalg.norm(cal.projector.t) == pytest.approx(np.linalg.norm(prj.t), rel=5e-3)
    dR = cal.projector.R @ prj.R.T
    assert np.rad2deg(np.linalg.norm(cv2.Rodrigues(dR)[0])) < 0.1


# --------------------------------------------------------------------------- refusals
def test_missing_rig_file_is_refused(tmp_path, capsys):
    from fringescan.app.cli import main

    assert main(["calibrate", "capture", "--rig", str(tmp_path / "nope.yml"),
                 str(tmp_path / "out")]) == 2
    assert "rig file not found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_pose_without_board_is_reported_and_retaken(tmp_path):
    """A real rig (no scene): the user is asked, a pose without the board is refused at its
    white frame, the same pose is asked for again, and the retake is kept."""
    rig = _rig()
    rig.context.scene = None  # the loop sees a real rig: it asks and never places the board
    empty = rig.camera.rig  # a bare plane: no board in view
    R, t = board_poses(BOARD, 3, rng=0)[0]
    board_scene = board_rig(BOARD, R, t, empty.config, rng=1)
    asked, events = [], []

    def ask(message):
        asked.append(message)
        if len(asked) == 2:
            _place(rig, board_scene)  # the user puts the board in front of the rig this time
        return len(asked) < 3

    rep = capture_calibration(rig, tmp_path / "c", board=BOARD, n_poses=3, ask=ask,
                              on_pose=lambda e, i, m: events.append((e, i, m)))
    assert asked[0] == asked[1] == "Place the board in pose 1 of 3, then press Enter; q to " \
                                   "finish:"
    assert asked[2].startswith("Place the board in pose 2 of 3")
    assert events[0][:2] == ("rejected", 0)
    assert events[0][2].startswith("board not found in pose 1 of 3 (pose_000): retake it (no 9 x "
                                   "7 inner-corner chessboard found")
    assert events[1][:2] == ("captured", 0)
    assert rep.poses == [0] and rep.rejected == [0] and rep.stopped == "finished by the user"
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["capture.json", "pose_000"]


def test_emulated_pose_without_board_is_skipped(tmp_path):
    rig = _rig()
    poses = board_poses(BOARD, 2, rng=0)
    # half the board outside the image: the white frame is lit, but no board is found
    away = (poses[0][0], poses[0][1] + np.array([350.0, 0, 0]))
    events = []
    rep = capture_calibration(rig, tmp_path / "c", board=BOARD, n_poses=2, poses=[away, poses[1]],
                              on_pose=lambda e, i, m: events.append((e, i)))
    assert events == [("rejected", 0), ("captured", 1)] and rep.poses == [1]
    assert not list((tmp_path / "c").glob("*.partial"))
    assert rig.scene.mesh_name == "plane"  # the rig's own scene is back


def test_interrupted_capture_keeps_whole_poses_and_resumes(tmp_path):
    out = tmp_path / "c"

    class StopInPose2:
        def __init__(self):
            self.n = 0

        def update(self, fraction, message=""):
            self.n += 1

        def cancelled(self):
            return self.n > 46 + 10  # ten frames into the second pose

    with pytest.raises(Cancelled):
        capture_calibration(_rig(), out, board=BOARD, n_poses=3, progress=StopInPose2())
    assert finished_poses(out) == [0] and not list(out.glob("*.partial"))
    with pytest.raises(ValueError, match="already holds a calibration capture: pass --resume"):
        capture_calibration(_rig(), out, board=BOARD, n_poses=3)
    with pytest.raises(ValueError, match="captured with board"):
        capture_calibration(_rig(), out, board=Board((8, 6), 30.0), n_poses=3, resume=True)
    first = (out / "pose_000" / "0044_white.png").stat().st_mtime_ns
    rep = capture_calibration(_rig(), out, board=BOARD, n_poses=3, resume=True)
    assert rep.kept == [0] and rep.captured == [1, 2] and finished_poses(out) == [0, 1, 2]
    assert (out / "pose_000" / "0044_white.png").stat().st_mtime_ns == first
    manifest = json.loads((out / "capture.json").read_text())
    assert sorted(manifest["poses"]) == ["pose_000", "pose_001", "pose_002"]


# --------------------------------------------------------------------------- latency
TINY = {"camera_size": [160, 128], "camera_f_px": 2835.0 / 8}


def test_latency_of_the_virtual_rig_is_zero():
    res = measure_latency(_rig(TINY), repeats=3, timeout_s=0.3)
    # the scene renders the pattern shown now: every repeat's first frame is bright
    assert res.median_ms < res.frame_ms and res.suggested_latency_ms == 0.0
    assert res.white_level > 10 * res.black_level and res.lit_pixels > 0.5 * 160 * 128


def test_latency_finds_a_known_80_ms_delay():
    rig = _rig(TINY)
    delayed = DelayedProjector(rig.projector, 80.0)
    rig.projector = rig.context.projector = delayed
    res = measure_latency(rig, repeats=5, timeout_s=0.5)
    print(f"\n80 ms delay measured: {res.summary()}; repeats {np.round(res.latencies_ms, 1)}")
    # The first bright frame starts after the light and at most one frame later.
    assert abs(res.median_ms - 80.0) <= res.frame_ms
    assert res.suggested_latency_ms >= 80.0


def test_latency_command_prints_the_suggestion(tmp_path, capsys):
    from fringescan.app.cli import main

    rig_file = tmp_path / "rig.json"
    save_rig_file(rig_file, virtual_rig_spec("plane", config=TINY))
    assert main(["calibrate", "latency", "--rig", str(rig_file), "--repeats", "2",
                 "--timeout-s", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "repeat 2:" in out and "suggested rig file setting: projector latency_ms: 0" in out


def test_latency_without_light_is_refused():
    rig = _rig(TINY)
    rig.camera.rig = board_rig(BOARD, np.eye(3), [5000.0, 0, 1100.0], rig.scene.config)
    rig.context.scene = None  # the camera looks at nothing the projector lights
    with pytest.raises(Exception, match="sees no difference between the projector's black and "
                                        "white"):
        measure_latency(rig, repeats=1, timeout_s=0.1)
