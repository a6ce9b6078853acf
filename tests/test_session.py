"""The session folder: calibration YAML, PLY, atomic frames, manifest validation."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from fringescan.processing.camera import PinholeModel, look_at
from fringescan.processing.session import (
    Calibration,
    Session,
    SessionError,
    load_calibration,
    read_ply,
    save_calibration,
    validate_manifest,
    write_ply,
)


def _calibration() -> Calibration:
    cam = PinholeModel(K=[[2835, 0, 639.5], [0, 2835, 511.5], [0, 0, 1]], size=(1280, 1024),
                       dist=[-0.05, 0.01, 1e-4, -2e-4, 0.0])
    R, t = look_at([600, 0, 0], [0, 0, 1100])
    prj = PinholeModel(K=[[2400, 0, 959.5], [0, 2400, 539.5], [0, 0, 1]], size=(1920, 1080),
                       dist=[0.02, 0, 0, 0, 0], R=R, t=t)
    return Calibration(cam, prj, np.array([0, 0, 1100.0]), np.array([0, -1.0, 0]),
                       rms={"camera": 0.12}, source="test")


def test_calibration_yaml_round_trip_is_readable_by_opencv(tmp_path):
    calib = _calibration()
    path = tmp_path / "calibration.yml"
    save_calibration(path, calib)
    # An independent reader: OpenCV's own FileStorage sees the same numbers.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), calib.camera.K)
    np.testing.assert_allclose(fs.getNode("R").mat(), calib.projector.R, atol=1e-15)
    np.testing.assert_allclose(fs.getNode("T").mat().ravel(), calib.projector.t, atol=1e-12)
    assert fs.getNode("software_version").string()
    fs.release()
    back = load_calibration(path, camera_size=(1280, 1024))
    np.testing.assert_allclose(back.projector.K, calib.projector.K)
    np.testing.assert_allclose(back.camera.dist, calib.camera.dist)
    np.testing.assert_allclose(back.turntable_axis_direction, [0, -1, 0])
    assert back.rms["camera"] == pytest.approx(0.12)


def test_calibration_errors_are_clear(tmp_path):
    path = tmp_path / "calibration.yml"
    save_calibration(path, _calibration())
    with pytest.raises(SessionError, match=r"1280x1024 camera .*but the frames are 640x480"):
        load_calibration(path, camera_size=(640, 480))
    with pytest.raises(SessionError, match="missing"):
        load_calibration(tmp_path / "nope.yml")
    bad = tmp_path / "bad.yml"
    fs = cv2.FileStorage(str(bad), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.eye(3))
    fs.release()
    with pytest.raises(SessionError, match=r"holds one camera \(camera_matrix\) but no projector"):
        load_calibration(bad)
    junk = tmp_path / "junk.yml"
    junk.write_text("this is not a calibration")
    with pytest.raises(SessionError):
        load_calibration(junk)


def test_ply_round_trip_and_open3d_reads_it(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-100, 100, (500, 3))
    nrm = rng.normal(size=(500, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    inten = rng.uniform(0, 1, 500)
    path = tmp_path / "c.ply"
    write_ply(path, pts, normals=nrm, scalars={"intensity": inten})
    back = read_ply(path)
    # float32 storage: relative precision 2**-24 ~ 6e-8, so 100 mm carries ~1e-5 mm.
    np.testing.assert_allclose(back["x"], pts[:, 0], atol=1e-5)
    np.testing.assert_allclose(back["intensity"], inten, atol=1e-7)
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(pc.points), pts, atol=1e-5)
    np.testing.assert_allclose(np.asarray(pc.normals), nrm, atol=1e-6)


def test_validate_manifest_names_every_problem():
    with pytest.raises(SessionError) as e:
        validate_manifest({"format": "other", "version": 99, "camera": {"width": 0},
                           "views": [{"index": 0, "folder": "v",
                                      "frames": [{"kind": "fringe", "file": "a.png",
                                                  "axis": "z", "period_px": -1}]}]})
    msg = str(e.value)
    for fragment in ("'format'", "newer", "camera.width", "camera.height", "axis", "period_px",
                     "shift_rad"):
        assert fragment in msg


def _hand_session(tmp_path, n_steps=4, period=32.0, size=(64, 48)):
    """A session written by hand, as a user of other hardware would (README example)."""
    root = tmp_path / "hand"
    (root / "view_000" / "frames").mkdir(parents=True)
    calib = _calibration()
    calib.camera = PinholeModel(K=[[100, 0, 31.5], [0, 100, 23.5], [0, 0, 1]], size=size)
    save_calibration(root / "calibration.yml", calib)
    frames = []
    u = np.arange(size[0])[None, :].repeat(size[1], 0)
    for k in range(n_steps):
        a = 2 * np.pi * k / n_steps
        img = (1000 + 800 * np.cos(2 * np.pi * u / period + a)).astype(np.uint16)
        name = f"frames/p{k}.png"
        cv2.imwrite(str(root / "view_000" / name), img)
        frames.append({"kind": "fringe", "file": name, "axis": "x", "period_px": period,
                       "shift_rad": a})
    manifest = {"format": "fringescan-session", "version": 1,
                "camera": {"width": size[0], "height": size[1], "bit_depth": 12},
                "views": [{"index": 0, "angle_deg": 0, "folder": "view_000", "frames": frames}]}
    (root / "session.json").write_text(json.dumps(manifest))
    return root


def test_hand_written_session_loads(tmp_path):
    root = _hand_session(tmp_path)
    s = Session.open(root)
    v = s.load_view(0)
    assert list(v.stacks) == [("x", 32.0)]
    assert v.stacks[("x", 32.0)].shape == (4, 48, 64)
    np.testing.assert_allclose(v.shifts[("x", 32.0)], np.arange(4) * np.pi / 2)
    assert s.calibration.camera.size == (64, 48)
    # The content hash changes when a frame is re-captured under the same name.
    h0 = v.content_hash
    img = cv2.imread(str(root / "view_000/frames/p0.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / "view_000/frames/p0.png"), img + 1)
    assert s.load_view(0).content_hash != h0


def test_missing_and_wrong_size_frames_are_named(tmp_path):
    root = _hand_session(tmp_path)
    (root / "view_000/frames/p2.png").unlink()
    s = Session.open(root)
    with pytest.raises(SessionError, match=r"1 frames missing \(p2.png\)"):
        s.load_view(0)
    root2 = _hand_session(tmp_path / "b")
    cv2.imwrite(str(root2 / "view_000/frames/p1.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(SessionError, match="10x10, the manifest says 64x48"):
        Session.open(root2).load_view(0)
    with pytest.raises(SessionError, match="not a fringescan session"):
        Session.open(tmp_path)
    with pytest.raises(SessionError, match="view 7 is not in this session"):
        Session.open(root2).load_view(7)


def test_write_frame_is_atomic_and_checks_size(tmp_path):
    root = _hand_session(tmp_path)
    s = Session.open(root)
    with pytest.raises(SessionError, match="64x48"):
        s.write_frame(0, 0, np.zeros((10, 10), np.uint16))
    with pytest.raises(SessionError, match="8/16-bit"):
        s.write_frame(0, 0, np.zeros((48, 64), np.float32))
    img = np.full((48, 64), 1234, np.uint16)
    p = s.write_frame(0, 0, img)
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), img)
    # No temporary files are left behind.
    assert not [f for f in p.parent.iterdir() if f.name.startswith(".")]
