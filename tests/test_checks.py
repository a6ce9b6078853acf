"""Session checks (processing/checks.py) and ``fringescan check``: every user slip of issue 10.

A clean session is rendered once on the virtual rig (the default geometry on a 4x binned
320 x 256 camera, the 'demo' protocol: white, black, 4 steps at 2048, 128 and 16 px), then
copied and corrupted the ways the issue lists; each copy must give the finding named, by
its frame file or key, and clean sessions of several objects and seeds none at all.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fringescan.processing.checks import (
    Finding,
    Report,
    check_calibration,
    check_frames,
    check_session,
    estimate_shifts,
)
from fringescan.processing.session import Session, read_image, write_image

# 4x binning of the default rig: the same field of view at a quarter of the resolution.
SIZE = (320, 256)
BITS = 14
# Demo frame order: 0 white, 1 black, 2-5 P2048, 6-9 P128, 10-13 P16.
P2048, P128, P16 = range(2, 6), range(6, 10), range(10, 14)


def make_session(root: Path, obj: str = "sphere", seed: int = 0, views: int = 1,
                 protocol: str = "demo") -> Session:
    from fringescan.app.cli import session_calibration
    from fringescan.devices.capture import capture_session
    from fringescan.devices.rig import build_rig, virtual_rig_spec
    from fringescan.processing.patterns import get_protocol

    protocol = get_protocol(protocol)
    cfg = {"camera_size": list(SIZE), "camera_f_px": 2835.0 * SIZE[0] / 1280,
           "projector_bits": protocol.bit_depth}
    rig = build_rig(virtual_rig_spec(obj, seed, cfg))
    with rig:
        s = Session.create(root, protocol=protocol, calibration=session_calibration(rig),
                           angles_deg=[30.0 * i for i in range(views)],
                           camera_bit_depth=rig.camera.bit_depth, device=rig.describe())
        capture_session(s, rig)
    return Session.open(root)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("clean") / "s"
    make_session(root)
    return root


@pytest.fixture
def copy(clean, tmp_path):
    def _copy() -> Session:
        dst = tmp_path / "s"
        shutil.copytree(clean, dst)
        return Session.open(dst)
    return _copy


def frame_file(s: Session, i: int, view: int = 0) -> Path:
    return s.frame_path(view, i)


def frame(s: Session, i: int) -> np.ndarray:
    return read_image(frame_file(s, i))


def edit_manifest(s: Session, fn) -> Session:
    fn(s.manifest)
    s.save_manifest()
    return Session.open(s.root)


def edit_calibration(s: Session, **keys) -> None:
    """Rewrite calibration.yml with some matrices replaced (raw, as a user's file would)."""
    path = s.root / "calibration.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    names = ("camera_matrix", "camera_distortion", "camera_size", "projector_matrix",
             "projector_distortion", "projector_size", "R", "T", "turntable_axis_point",
             "turntable_axis_direction")
    mats = {k: fs.getNode(k).mat() for k in names}
    fs.release()
    mats.update(keys)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in mats.items():
        fs.write(k, np.asarray(v, dtype=np.int32 if k.endswith("size") else np.float64))
    fs.release()


def calib_RT(s: Session) -> tuple[np.ndarray, np.ndarray]:
    fs = cv2.FileStorage(str(s.root / "calibration.yml"), cv2.FILE_STORAGE_READ)
    R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
    fs.release()
    return R, T


def findings(rep: Report, code: str) -> list[Finding]:
    return [f for f in rep.findings if f.code == code]


def only_error(rep: Report, code: str) -> Finding:
    """The report has errors, all with ``code``; returns the first."""
    assert not rep.ok, rep.text()
    codes = {f.code for f in rep.errors}
    assert codes == {code}, rep.text()
    return findings(rep, code)[0]


# --------------------------------------------------------------------------- clean sessions
def test_clean_session_has_no_findings(clean):
    rep = check_session(Session.open(clean))
    assert rep.ok and not rep.warnings, rep.text()
    assert "OK: no errors" in rep.text()
    m = rep.measured["view 0"]
    # 4 equal steps estimated from the images: within 0.02 rad of 0, pi/2, pi, 3 pi/2
    # (0.2 rad is the check's tolerance; the estimate's error here is ~0.005 rad).
    for key in ("x128", "x16"):
        est = np.array(m["shifts"][key]["estimated"])
        assert m["shifts"][key]["reliable"]
        assert np.max(np.abs(est - np.pi / 2 * np.arange(4))) < 0.02
    # the phase origins agree: offsets of a few mrad
    assert all(abs(c) < 0.05 for c in m["origin_rad"].values())


@pytest.mark.slow
@pytest.mark.parametrize("obj, seed", [("bunny", 1), ("plane", 2), ("cylinder", 3),
                                       ("sphere", 4)])
def test_no_false_alarms(tmp_path, obj, seed):
    rep = check_session(make_session(tmp_path / "s", obj, seed, views=2))
    assert rep.ok and not rep.warnings, rep.text()


@pytest.mark.slow
def test_thesis_protocol_no_false_alarm_and_a_period_typo(tmp_path):
    """146 frames: 16 steps at 2048, 512 ... 4 px. On the 320 x 256 camera the 8 and 4 px
    fringes are under 3 camera pixels (their wrapped phase runs backwards in space, while each
    pixel's temporal phase is right): the sign and period checks must not be fooled."""
    s = make_session(tmp_path / "s", "bunny", 7, protocol="thesis-sculpture")
    rep = check_session(s)
    assert rep.ok and not rep.warnings, rep.text()
    ratios = rep.measured["view 0"]["period_ratio"]
    assert all(abs(r - 1) < 0.01 for r in ratios.values()), ratios

    def edit(m):
        for f in m["views"][0]["frames"]:
            if f.get("period_px") == 64.0:
                f["period_px"] = 46.0
    f = only_error(check_session(edit_manifest(s, edit)), "period-ratio")
    assert "period_px 46 does not fit" in f.message and f.fix.endswith(" to 64"), f.line()


# --------------------------------------------------------------------------- frames
def test_one_8bit_frame_among_14bit(copy):
    s = copy()
    write_image(frame_file(s, 7), (frame(s, 7) >> 6).astype(np.uint8))
    f = only_error(check_session(s), "frame-8bit")
    assert f.where == "view_000/frames/0007_fringe_x_P128_s01.png" and f.view == 0
    assert "8-bit image among 13 16-bit frames" in f.message


def test_black_frame(copy):
    s = copy()
    rng = np.random.default_rng(5)
    black = frame(s, 1).astype(float)
    # a fresh black frame: the black level with its own read noise (not a byte copy)
    write_image(frame_file(s, 8), np.clip(black + rng.normal(0, 3, black.shape), 0, None)
                .astype(np.uint16))
    f = only_error(check_session(s), "frame-dark")
    assert f.where.endswith("0008_fringe_x_P128_s02.png") and "black" in f.message


def test_black_frame_in_the_coarse_period(copy):
    s = copy()
    shutil.copy(frame_file(s, 1), frame_file(s, 3))  # the black frame's bytes
    rep = check_session(s)
    f = only_error(rep, "frame-repeated")
    assert f.where.endswith("0003_fringe_x_P2048_s01.png") and "0001_black.png" in f.message


def test_frame_without_fringes(copy):
    s = copy()
    rng = np.random.default_rng(4)
    white = frame(s, 0).astype(float)
    # the projector stayed white for this frame: the white level with fresh shot noise
    noisy = white + rng.normal(0, 1, white.shape) * np.sqrt(white)
    write_image(frame_file(s, 12), np.clip(np.rint(noisy), 0, 2 ** BITS - 1).astype(np.uint16))
    f = only_error(check_session(s), "frame-no-signal")
    assert f.where.endswith("0012_fringe_x_P16_s02.png") and "shows no fringes" in f.message


def test_missing_frame(copy, capsys):
    from fringescan.app.cli_check import main_check

    s = copy()
    frame_file(s, 5).unlink()
    f = only_error(check_session(s), "view-incomplete")
    assert "0005_fringe_x_P2048_s03.png" in f.message and "--resume" in f.fix
    assert main_check([str(s.root)]) == 1


def test_repeated_frame(copy):
    s = copy()
    shutil.copy(frame_file(s, 11), frame_file(s, 12))
    f = only_error(check_session(s), "frame-repeated")
    assert f.where.endswith("0012_fringe_x_P16_s02.png")
    assert "identical to view_000/frames/0011_fringe_x_P16_s01.png" in f.message


def half_expose(s: Session, i: int) -> None:
    b = frame(s, 1).astype(float)
    write_image(frame_file(s, i), np.rint(b + (frame(s, i) - b) / 2).astype(np.uint16))


def test_half_exposed_frame(copy):
    s = copy()
    half_expose(s, 8)
    f = only_error(check_session(s), "frame-exposure")
    assert f.where.endswith("0008_fringe_x_P128_s02.png")
    # the gain is measured: 50 % of the others' level (to within 5 %: noise)
    pct = int(f.message.split(": ")[1].split(" %")[0])
    assert 45 <= pct <= 55, f.message


def test_half_exposed_frame_in_the_coarse_period(copy):
    """Over one fringe wider than the object an exposure change is told from a projector
    gamma only by its consequence: the next period no longer unwraps on it."""
    s = copy()
    half_expose(s, 4)
    rep = check_session(s)
    f = findings(rep, "frame-exposure")[0]
    assert f.level == "warning" and f.where.endswith("0004_fringe_x_P2048_s02.png")
    assert "gamma" in f.message
    assert not rep.ok, rep.text()


def test_all_frames_black(copy):
    s = copy()
    rng = np.random.default_rng(2)
    black = frame(s, 1).astype(float)
    for i in range(14):
        write_image(frame_file(s, i), np.clip(black + rng.normal(0, 3, black.shape), 0, None)
                    .astype(np.uint16))
    rep = check_session(s)
    assert "no-light" in rep.codes("error"), rep.text()
    assert findings(rep, "no-light")[0].where == "view_000/frames/0000_white.png"


def test_all_frames_saturated(copy):
    s = copy()
    top = 2 ** BITS - 1
    for i in range(14):
        write_image(frame_file(s, i), np.minimum(frame(s, i).astype(np.int64) * 4, top)
                    .astype(np.uint16))
    rep = check_session(s)
    sat = [f for f in findings(rep, "saturated") if f.level == "error"]
    assert sat and all(f"code {top}" in f.message for f in sat), rep.text()


def test_manifest_bit_depth_too_small(copy):
    s = edit_manifest(copy(), lambda m: m["camera"].update(bit_depth=8))
    f = only_error(check_session(s), "bit-depth-exceeded")
    assert f.where == "camera.bit_depth" and "set camera.bit_depth to 14" in f.fix


def test_manifest_bit_depth_too_large(copy):
    s = edit_manifest(copy(), lambda m: m["camera"].update(bit_depth=16))
    rep = check_session(s)
    assert rep.ok and [f.code for f in rep.warnings] == ["codes-low"], rep.text()
    assert "set camera.bit_depth to 14" in rep.warnings[0].fix


def test_8bit_data_declared_16bit(copy):
    s = copy()
    for i in range(14):
        write_image(frame_file(s, i), (frame(s, i) >> 6).astype(np.uint16))
    s = edit_manifest(s, lambda m: m["camera"].update(bit_depth=16))
    f = only_error(check_session(s), "codes-too-low")
    assert "set camera.bit_depth to 8" in f.fix


def test_12bit_codes_in_the_top_bits(copy):
    s = copy()
    for i in range(14):
        write_image(frame_file(s, i), ((frame(s, i) >> 2) << 4).astype(np.uint16))
    s = edit_manifest(s, lambda m: m["camera"].update(bit_depth=12))
    f = only_error(check_session(s), "bit-depth-top-bits")
    assert "12-bit codes stored in the top bits of 16" in f.message
    assert f.fix == "set camera.bit_depth to 16 or shift the frames right by 4"
    # declared 16, the same frames are fine: an info, no error
    s = edit_manifest(s, lambda m: m["camera"].update(bit_depth=16))
    rep = check_session(s)
    assert rep.ok and not rep.warnings and "bit-depth-top-bits" in rep.codes("info"), rep.text()


# --------------------------------------------------------------------------- shifts, periods
def _shifts(s, frames, fn):
    def edit(m):
        for i in frames:
            f = m["views"][0]["frames"][i]
            f["shift_rad"] = fn(f["shift_rad"])
    return edit_manifest(s, edit)


def test_shift_sign_flipped(copy):
    s = _shifts(copy(), P16, lambda a: -a)
    f = only_error(check_session(s), "shift-sign")
    assert f.where == "frames 0010, 0011, 0012, 0013"
    assert f.fix == "negate shift_rad of frames 0010, 0011, 0012, 0013"
    assert "period 16 px: the declared shifts run the other way" in f.message


def test_shift_sign_flipped_in_the_coarse_period(copy):
    # a coarse period's shifts are not determined by its images (one fringe over the
    # object), but the direction of its phase is
    s = _shifts(copy(), P2048, lambda a: -a)
    f = only_error(check_session(s), "shift-sign")
    assert f.fix == "negate shift_rad of frames 0002, 0003, 0004, 0005"


def test_shifts_in_degrees(copy):
    s = _shifts(copy(), range(2, 14), np.degrees)
    rep = check_session(s)
    f = only_error(rep, "shift-degrees")
    assert len(findings(rep, "shift-degrees")) == 3 and "by pi/180" in f.fix


def test_shifts_without_phase_origin(copy):
    # sine patterns declared as cosine ones: every true shift is the declared one + pi/2
    s = _shifts(copy(), range(2, 14), lambda a: a - np.pi / 2)
    f = only_error(check_session(s), "shift-origin")
    assert f.fix.startswith("add 1.57") and "0002" in f.fix and "0013" in f.fix, f.fix


def test_one_period_without_phase_origin(copy):
    """One finer period off: a warning (an uncorrected gamma looks the same), named, with the
    fix; a whole set without the origin (above) stays an error."""
    s = _shifts(copy(), P16, lambda a: a + 1.0)
    rep = check_session(s)
    f = [w for w in rep.warnings if w.code == "shift-origin"][0]
    assert "period 16 px" in f.message and f.fix.startswith("add -1.0"), f.line()
    assert "gamma" in f.message


def test_one_wrong_shift(copy):
    s = _shifts(copy(), [12], lambda a: a + 0.8)
    f = only_error(check_session(s), "shift-frame")
    assert f.where == "frames 0012" and "set shift_rad of frame 0012: 3.14" in f.fix, f.line()


def test_period_px_typo_in_one_frame(copy):
    def edit(m):
        m["views"][0]["frames"][7]["period_px"] = 129.0
    s = edit_manifest(copy(), edit)
    rep = check_session(s)
    f = only_error(rep, "period-group")
    assert f.where == "frames 0007" and "period_px 128" in f.fix


def test_period_px_typo_in_a_period(copy):
    def edit(m):
        for i in P128:
            m["views"][0]["frames"][i]["period_px"] = 218.0
    s = edit_manifest(copy(), edit)
    f = only_error(check_session(s), "period-ratio")
    assert f.where == "frames 0006, 0007, 0008, 0009" and f.fix.endswith("to 128"), f.line()


# --------------------------------------------------------------------------- calibration
def test_nan_in_calibration(copy):
    s = copy()
    R, T = calib_RT(s)
    edit_calibration(s, T=np.array([[np.nan], [0.0], [np.inf]]))
    f = only_error(check_session(s), "calibration-not-finite")
    assert f.where == "calibration.yml: T" and "NaN or inf (2 of 3 values)" in f.message


def test_identity_extrinsics(copy):
    s = copy()
    edit_calibration(s, R=np.eye(3), T=np.zeros((3, 1)))
    f = only_error(check_session(s), "calibration-no-extrinsics")
    assert "R = I and T = 0" in f.message


def test_T_in_metres(copy):
    s = copy()
    R, T = calib_RT(s)
    edit_calibration(s, T=T / 1000)
    f = only_error(check_session(s), "calibration-T-metres")
    assert f.where == "calibration.yml: T" and f.fix == "multiply T by 1000"


def test_R_T_inverted(copy):
    s = copy()
    R, T = calib_RT(s)
    edit_calibration(s, R=R.T, T=-R.T @ T)
    f = only_error(check_session(s), "calibration-RT-inverted")
    assert "replace R by R^T and T by -R^T T" in f.fix


def test_not_a_rotation(copy):
    s = copy()
    R, T = calib_RT(s)
    edit_calibration(s, R=R * 1.1)
    f = only_error(check_session(s), "calibration-not-rotation")
    assert f.where == "calibration.yml: R"


# --------------------------------------------------------------------------- pure functions
def test_estimate_shifts_recovers_random_shifts_and_sign():
    """Five random shifts of a tilted fringe with noise: back to within 0.01 rad.

    Noise 1 % of the amplitude over 4096 pixels: the estimate's standard error is about
    0.01 / sqrt(4096 / 2) = 2e-4 rad, so 0.01 rad is 50 sigma of slack for the fit bias.
    """
    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:64, 0:64].astype(float)
    phi = 2 * np.pi * (u + 0.3 * v) / 9.0
    alpha = np.concatenate([[0.0], np.sort(rng.uniform(0.5, 6.0, 4))])
    stack = 50 + 30 * np.cos(phi + alpha[:, None, None]) + rng.normal(0, 0.3, (5, 64, 64))
    est = estimate_shifts(stack, iterations=100)
    assert est.reliable and np.max(np.abs(est.shifts - alpha)) < 0.01
    # phase falling along u: the images alone cannot tell, the direction says which
    flipped = 50 + 30 * np.cos(-phi + alpha[:, None, None])
    est = estimate_shifts(flipped, iterations=100)
    assert np.max(np.abs(est.shifts - np.mod(-alpha, 2 * np.pi))) < 0.01
    with pytest.raises(ValueError, match="N >= 3"):
        estimate_shifts(stack[:2])


def test_estimate_shifts_flags_a_coarse_period_unreliable():
    u = np.arange(64.0)[None].repeat(16, axis=0)
    stack = 100 + 50 * np.cos(2 * np.pi * u / 2048 + 0.5 * np.pi * np.arange(4)[:, None, None])
    assert not estimate_shifts(stack).reliable


def test_check_frames_names_frames_of_other_depths():
    specs = [{"kind": "white", "file": "w.png"}, {"kind": "black", "file": "b.png"},
             {"kind": "fringe", "file": "f.png", "period_px": 16, "shift_rad": 0.0}]
    rng = np.random.default_rng(0)
    imgs = [rng.integers(12000, 13000, (16, 16)).astype(np.uint16),
            rng.integers(100, 200, (16, 16)).astype(np.uint16),
            rng.integers(0, 255, (16, 16)).astype(np.uint8)]
    out = check_frames(specs, imgs, bit_depth=14, view=3)
    assert [(f.code, f.where, f.view) for f in out] == [("frame-8bit", "f.png", 3)]
    with pytest.raises(ValueError, match="2 frame descriptions for 3 images"):
        check_frames(specs[:2], imgs, bit_depth=14)
    with pytest.raises(ValueError, match="level must be one of"):
        Finding("fatal", "x", "y", "z")


def test_check_calibration_on_a_model():
    from fringescan.processing.camera import PinholeModel, look_at
    from fringescan.processing.session import Calibration

    cam = PinholeModel.from_fov((64, 48), 100.0)
    R, t = look_at([600.0, 0, 0], [0, 0, 1100.0])
    ok = Calibration(cam, PinholeModel.from_fov((192, 108), 240.0, R=R, t=t))
    assert check_calibration(ok) == []
    metres = Calibration(cam, PinholeModel.from_fov((192, 108), 240.0, R=R, t=t / 1000))
    assert [f.code for f in check_calibration(metres)] == ["calibration-T-metres"]


# --------------------------------------------------------------------------- command line
def test_cli_check_clean_and_json(clean, capsys):
    from fringescan.app.cli_check import main_check

    assert main_check([str(clean)]) == 0
    out = capsys.readouterr().out
    assert "OK: no errors" in out
    assert main_check([str(clean), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] and doc["errors"] == 0 and doc["findings"] == []


def test_cli_check_reports_errors_exit_1(copy, capsys):
    from fringescan.app.cli_check import main_check

    s = _shifts(copy(), P16, lambda a: -a)
    assert main_check([str(s.root)]) == 1
    out = capsys.readouterr().out
    assert "view 0: 1 error, 0 warnings" in out
    assert "fix: negate shift_rad of frames 0010, 0011, 0012, 0013" in out
    assert main_check([str(s.root), "--views", "0", "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["findings"][0]["code"] == "shift-sign"


def test_cli_check_user_errors_exit_2(clean, tmp_path, capsys):
    from fringescan.app.cli_check import main_check

    assert main_check([str(tmp_path / "nothing")]) == 2
    assert capsys.readouterr().err.startswith("fringescan: error: no session folder at")
    assert main_check([str(clean), "--views", "5"]) == 2
    assert "view 5 is not in this session" in capsys.readouterr().err
    assert main_check([str(clean), "--views", "a,b"]) == 2
    assert "--views expects comma-separated view indices" in capsys.readouterr().err
