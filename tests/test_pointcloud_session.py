"""Sessions made of point clouds (another scanner's scans): manifest, normals, priors, passes.

The clouds are rendered here from the built-in bunny mesh (mm) with Open3D
ray casting from a pinhole sensor at the origin, so every view's true pose is
known: view ``i`` at turntable angle ``a`` sees ``X = R(axis, a) (M v) + c``
(the rig's convention, ``VirtualRig.turntable_pose``) with ``M`` the pass's
tilt of the object on the table, and its true pose into view 0's frame is
``T(0) M0 M^-1 T(a)^-1``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.registration import axis_rotation, pose_difference, transform_points
from fringescan.processing.session import SessionError, validate_manifest

AXIS_POINT = np.array([0.0, 0.0, 600.0])
AXIS_DIR = np.array([0.0, -1.0, 0.0])


def _turn(angle_deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_rotation(AXIS_DIR, angle_deg)
    T[:3, 3] = AXIS_POINT
    return T


def _tilt(deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_rotation([1.0, 0.0, 0.0], deg)
    return T


def render(angle_deg: float, tilt_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Points and (outward) normals the sensor at the origin sees, mm."""
    import open3d as o3d

    from fringescan.devices.virtual import load_mesh

    mesh = load_mesh("bunny")
    mesh.compute_triangle_normals()
    T = _turn(angle_deg) @ _tilt(tilt_deg)
    v = transform_points(T, np.asarray(mesh.vertices))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles).astype(np.uint32)))
    # 25 deg over 300 px at 600 mm: 0.9 mm per pixel, about the object's 230 mm
    rays = scene.create_rays_pinhole(fov_deg=25.0, center=AXIS_POINT.tolist(),
                                     eye=[0.0, 0.0, 0.0], up=[0.0, -1.0, 0.0],
                                     width_px=300, height_px=300)
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy().ravel()
    r = rays.numpy().reshape(-1, 6)
    n = (np.asarray(mesh.triangle_normals) @ T[:3, :3].T)[
        np.minimum(hit["primitive_ids"].numpy().ravel(), len(mesh.triangles) - 1)]
    d = r[:, 3:] / np.linalg.norm(r[:, 3:], axis=1, keepdims=True)
    keep = np.isfinite(t) & (np.abs(np.sum(n * d, axis=1)) > 0.2)  # no grazing hits
    p = r[keep, :3] + r[keep, 3:] * t[keep, None]
    n = n[keep]
    n[np.sum(n * p, axis=1) > 0] *= -1  # towards the sensor, whatever the winding
    return p.astype(np.float64), n.astype(np.float64)


def truth(angle_deg: float, tilt_deg: float = 0.0) -> np.ndarray:
    return _turn(0.0) @ np.linalg.inv(_turn(angle_deg) @ _tilt(tilt_deg))


def write_cloud(path: Path, points: np.ndarray, normals: np.ndarray | None = None,
                scale: float = 1.0) -> None:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points * scale))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(normals)
    o3d.io.write_point_cloud(str(path), pc)


def make_session(root: Path, views: list[dict], **extra) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    m = {"format": "fringescan-session", "version": 1, "calibration": None, "views": views,
         **extra}
    (root / "session.json").write_text(json.dumps(m, indent=1))
    return root


def _cli(argv: list[str]) -> int:
    from fringescan.app.cli import main

    return main(argv)


# --------------------------------------------------------------------------- the manifest
def test_manifest_accepts_clouds_null_angles_poses_and_passes():
    """No camera, no frames, no calibration; angle null; pose; pass; passes (doc example)."""
    pose = np.eye(4).tolist()
    validate_manifest({"format": "fringescan-session", "version": 1, "calibration": None,
                       "views": [{"index": 0, "cloud": "a.ply", "angle_deg": None},
                                 {"index": 1, "cloud": "b.ply", "pose": pose, "pass": 1,
                                  "cloud_units": "m", "sensor_origin": [0, 0, 1000]}],
                       "passes": [{"pass": 1, "axis": None},
                                  {"pass": 0, "axis_point": [0, 0, 600],
                                   "axis_direction": [0, -1, 0]}]})


def test_manifest_refuses_bad_cloud_views_by_name():
    bad_pose = np.eye(4)
    bad_pose[0, 0] = 2.0
    with pytest.raises(SessionError) as e:
        validate_manifest({"format": "fringescan-session", "version": 1, "calibration": None,
                           "views": [{"index": 0, "cloud": "a.ply", "pose": bad_pose.tolist()},
                                     {"index": 1, "cloud": "b.ply", "sensor_origin": [0, 0],
                                      "cloud_units": "furlong", "pass": -1},
                                     {"index": 2, "cloud": "c.ply", "frames": []}],
                           "passes": [{"pass": 1, "axis": "up"}, {"pass": 2,
                                                                  "axis_point": [0, 0, 1]}]})
    msg = str(e.value)
    assert "views[0].pose: expected a rigid transform" in msg
    assert "views[1].sensor_origin: expected 3 finite numbers" in msg
    assert "views[1].cloud_units: expected one of" in msg
    assert "views[1].pass: expected an integer >= 0" in msg
    assert "views[2].frames: a view with a cloud has no frames" in msg
    assert "passes[0].axis: expected null" in msg
    assert "passes[1]: give both axis_point and axis_direction" in msg


def test_frames_session_with_null_or_missing_angle_validates():
    frames = [{"kind": "white", "file": "w.png"}]
    validate_manifest({"format": "fringescan-session", "version": 1,
                       "camera": {"width": 8, "height": 8, "bit_depth": 8},
                       "views": [{"index": 0, "folder": "a", "frames": frames,
                                  "angle_deg": None},
                                 {"index": 1, "folder": "b", "frames": frames}]})


# --------------------------------------------------------------------------- refusals
def test_cloud_without_normals_or_sensor_origin_is_refused(tmp_path, capsys):
    p, _ = render(0.0)
    write_cloud(tmp_path / "a.ply", p)
    write_cloud(tmp_path / "b.ply", p)
    s = make_session(tmp_path, [{"index": 0, "cloud": "a.ply", "sensor_origin": [0, 0, 0]},
                                {"index": 1, "cloud": "b.ply"}])
    assert _cli(["stitch", str(s), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: view 1 (b.ply): the cloud has no normals")
    assert '"sensor_origin": [x, y, z]' in err and "Traceback" not in err


def test_flipped_normals_and_missing_file_are_refused(tmp_path, capsys):
    p, n = render(0.0)
    write_cloud(tmp_path / "a.ply", p, -n)
    s = make_session(tmp_path, [{"index": 0, "cloud": "a.ply", "sensor_origin": [0, 0, 0]},
                                {"index": 1, "cloud": "gone.ply"}])
    assert _cli(["stitch", str(s), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "view 0 (a.ply): 100% of the file's normals point away from its sensor_origin" in err
    (tmp_path / "a.ply").unlink()
    write_cloud(tmp_path / "a.ply", p, n)
    assert _cli(["stitch", str(s), "--quiet"]) == 2
    assert "view 1 (gone.ply): " in capsys.readouterr().err


# --------------------------------------------------------------------------- registration
@pytest.fixture(scope="module")
def cloud_session(tmp_path_factory):
    """Six turntable views (60 deg) with angles, one of them null; a tilted pass of two views;
    one view in metres without normals (estimated towards sensor_origin)."""
    root = tmp_path_factory.mktemp("clouds")
    spec = [(0.0, 0.0, 0), (60.0, 0.0, 0), (120.0, 0.0, 0), (180.0, 0.0, 0), (240.0, 0.0, 0),
            (300.0, 0.0, 0), (0.0, 60.0, 1), (180.0, 60.0, 1)]
    views, truths = [], []
    for i, (a, tilt, ps) in enumerate(spec):
        p, n = render(a, tilt)
        v: dict = {"index": i, "cloud": f"c{i}.ply", "angle_deg": a, "pass": ps}
        if i == 2:
            v["angle_deg"] = None  # off the turntable as far as the manifest knows
        if i == 4:  # another scanner's file: metres, no normals
            write_cloud(root / v["cloud"], p, None, scale=1e-3)
            v["cloud_units"] = "m"
            v["sensor_origin"] = [0.0, 0.0, 0.0]
        else:
            write_cloud(root / v["cloud"], p, n)
        views.append(v)
        truths.append(truth(a, tilt))
    make_session(root, views, passes=[{"pass": 0, "axis_point": AXIS_POINT.tolist(),
                                       "axis_direction": AXIS_DIR.tolist()}])
    return root, truths


@pytest.mark.slow
def test_cloud_session_stitches_with_passes_and_null_angle(cloud_session, capsys):
    """Every view within 0.5 deg and 1 mm of its true pose (the issue's per-view bound).

    Noise-free ray-cast samples at 0.9 mm: the pose error is limited by the 2 mm
    voxels (~0.1 deg), the bound is the issue's. Translation is measured where the
    object is: the largest displacement of the view's own points between the
    recovered and the true pose. ``passes`` gives pass 0 its axis and the session has no
    calibration, so pass 1 (tilted 60 deg) has none: its views are placed by global
    registration, as is view 2 (angle null).
    """
    from fringescan.processing.registration import read_session_views

    root, truths = cloud_session
    assert _cli(["stitch", str(root), "--quiet", "--voxel-mm", "2"]) == 0
    out = capsys.readouterr().out
    reg = json.loads((root / "model" / "registration.json").read_text())
    d = read_session_views(root)
    assert d["groups"] == ["pass 0", "pass 0", None, "pass 0", "pass 0", "pass 0", None, None]
    worst_deg, worst_mm = 0.0, 0.0
    for i, (T, Tt) in enumerate(zip(np.asarray(reg["poses"]), truths, strict=True)):
        pts = d["clouds"][i].points
        deg = pose_difference(Tt, T)[0]
        mm = np.abs(transform_points(T, pts) - transform_points(Tt, pts)).max()
        worst_deg, worst_mm = max(worst_deg, deg), max(worst_mm, mm)
        assert deg <= 0.5 and mm <= 1.0, (i, deg, mm, out)
    print(f"\ncloud session: worst {worst_deg:.3f} deg, {worst_mm:.3f} mm")
    assert all(x["merged"] for x in reg["diagnostics"])
    assert reg["diagnostics"][2]["initialisation"] == "global"
    assert "registered 8 of 8 views" in out


@pytest.mark.slow
def test_cloud_session_normals_estimated_outward(cloud_session):
    """The metres file without normals: normals estimated, turned towards the sensor."""
    from fringescan.processing.registration import read_session_views

    root, _ = cloud_session
    v = read_session_views(root)["clouds"][4]
    assert np.abs(v.points).max() > 100  # metres became mm
    facing = np.sum(v.normals * (np.zeros(3) - v.points), axis=1) > 0
    assert facing.mean() > 0.99  # all but the odd normal at a silhouette


@pytest.mark.slow
def test_views_that_fit_nowhere_fail_the_stitch_by_name(tmp_path, capsys):
    """Two clouds of different things: no pair passes, exit 2, each reason states its figure.

    The message must name the criterion that failed with the number that failed
    it (never "best fitness 0.06 < 0.05").
    """
    p, n = render(0.0)
    write_cloud(tmp_path / "a.ply", p, n)
    rng = np.random.default_rng(0)
    # a 300 x 300 mm rough plate 2 m away: nothing like the bunny
    q = np.c_[rng.uniform(-150, 150, (20000, 2)), 2000 + rng.normal(0, 3, 20000)]
    write_cloud(tmp_path / "b.ply", q, np.tile([0.0, 0.0, -1.0], (len(q), 1)))
    s = make_session(tmp_path, [{"index": 0, "cloud": "a.ply"}, {"index": 1, "cloud": "b.ply"}])
    assert _cli(["stitch", str(s), "--quiet", "--voxel-mm", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: no two views of")
    assert "view 0 overlaps no other view: its best alignment, with view 1, has " in err
    import re

    for got, need in re.findall(r"overlap (\d\.\d\d) < (\d\.\d+)", err):
        assert float(got) < float(need)
    for got, need in re.findall(r"RMS (\d+\.\d+) mm > (\d+\.?\d*) mm", err):
        assert float(got) > float(need)
    assert not (s / "model" / "registration.json").exists()


def test_process_and_check_refuse_a_cloud_session_by_name(tmp_path, capsys):
    """`process` and `check` have nothing to do on clouds: one line naming `stitch`, exit 2."""
    p, n = render(0.0)
    write_cloud(tmp_path / "a.ply", p, n)
    s = make_session(tmp_path, [{"index": 0, "cloud": "a.ply", "angle_deg": None}])
    assert _cli(["process", str(s), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: view 0 is a point cloud (a.ply)")
    assert "fringescan stitch" in err and "Traceback" not in err
    assert _cli(["check", str(s)]) == 2
    err = capsys.readouterr().err
    assert "has no camera entry (a session of point clouds)" in err


def test_process_skips_the_cloud_views_of_a_mixed_session(tmp_path, capsys):
    """A captured view among point clouds: the clouds are said and skipped, the view is read."""
    p, n = render(0.0)
    write_cloud(tmp_path / "a.ply", p, n)
    s = make_session(tmp_path, [{"index": 0, "cloud": "a.ply", "angle_deg": None},
                                {"index": 1, "angle_deg": 30.0, "folder": "view_001",
                                 "frames": [{"file": "0000_white.png", "kind": "white"}]}],
                     camera={"width": 64, "height": 48, "bit_depth": 8})
    _cli(["process", str(s), "--quiet"])
    out = capsys.readouterr()
    assert "views 0 are point clouds" in out.out and "Traceback" not in out.err
