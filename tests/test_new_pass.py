"""``fringescan scan S --new-pass``: a second turntable pass captured into the same session.

The virtual rig (a binned 320 x 256 camera, f = 2835 / 4 px: the full field of
view at a quarter of the pixels, ~1.5 mm per pixel at the object; the 14-frame
"demo" protocol) captures the bunny upright (4 views x 90 deg), then a new pass
with the object tilted by 60 deg about the x axis through the turntable axis
point (3 views x 120 deg). Truth: a view of the tilted pass at angle ``a``
sees ``X = T(a) M v`` (``M`` the tilt, :meth:`VirtualRig.set_object_tilt`), so
its pose into view 0's frame is ``T(0) M^-1 T(a)^-1`` (the same algebra as
tests/test_multipass.py, which builds the clouds by hand).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.devices.rig import save_rig_file, virtual_rig_spec
from fringescan.devices.virtual import RigConfig, VirtualRig

CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}
TILT_DEG = 60.0


def _scan(root, rig, *extra) -> int:
    return main(["scan", str(root), "--rig", str(rig), "--protocol", "demo", "--quiet", *extra])


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "rig.yml"
    save_rig_file(path, virtual_rig_spec("bunny", 0, CONFIG))
    return path


@pytest.fixture(scope="module")
def upright(rig_file, tmp_path_factory):
    """One captured pass of 2 views (fast; the slips are tested on copies of it)."""
    root = tmp_path_factory.mktemp("up") / "s"
    assert _scan(root, rig_file, "--views", "2", "--step-deg", "180") == 0
    return root


def _copy(src, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(src, dst)
    return dst


def _manifest(root) -> dict:
    return json.loads((root / "session.json").read_text())


# ------------------------------------------------------------------ manifest and resume
def test_new_pass_appends_a_ring_with_its_pass_and_tilt(upright, rig_file, tmp_path, capsys):
    """Indices and folders continue, every new view has pass 1, ``passes`` records the tilt."""
    root = _copy(upright, tmp_path)
    assert _scan(root, rig_file, "--new-pass", "--views", "3", "--step-deg", "120",
                 "--tilt-deg", str(TILT_DEG)) == 0
    out = capsys.readouterr().out
    assert "pass 1 of" in out and "tilted by 60 deg" in out
    m = _manifest(root)
    views = m["views"]
    assert [v["index"] for v in views] == [0, 1, 2, 3, 4]
    assert [v["folder"] for v in views] == [f"view_{i:03d}" for i in range(5)]
    assert [v.get("pass", 0) for v in views] == [0, 0, 1, 1, 1]
    assert [v["angle_deg"] for v in views[2:]] == [0.0, 120.0, 240.0]
    assert all(v["status"] == "captured" for v in views)
    assert m["passes"] == [{"pass": 1, "virtual_tilt_deg": TILT_DEG,
                            "note": "virtual rig: object tilted by 60 deg about its mount's "
                                    "axis"}]
    # A third pass gets number 2.
    assert _scan(root, rig_file, "--new-pass", "--views", "1", "--tilt-deg", "-90") == 0
    m = _manifest(root)
    assert m["views"][-1]["pass"] == 2 and m["views"][-1]["index"] == 5
    assert m["passes"][-1]["virtual_tilt_deg"] == -90.0


def test_tilted_frames_follow_the_mount_and_resume_renders_them_again(upright, rig_file,
                                                                       tmp_path):
    """The tilted pass's frames are of the tilted object; a resumed pass is bit-identical.

    The white frame of the tilted view at 0 deg differs from the upright view at
    0 deg (the object moved); deleting frames of the pass and resuming renders
    them again with the same mount and noise seed, so the files are equal.
    """
    from fringescan.processing.session import read_image

    root = _copy(upright, tmp_path)
    assert _scan(root, rig_file, "--new-pass", "--views", "2", "--step-deg", "180",
                 "--tilt-deg", str(TILT_DEG)) == 0
    m = _manifest(root)
    f0 = root / m["views"][0]["folder"] / m["views"][0]["frames"][0]["file"]
    new = m["views"][3]
    paths = [root / new["folder"] / f["file"] for f in new["frames"]]
    before = [read_image(p) for p in paths]
    assert not np.array_equal(read_image(f0), read_image(root / m["views"][2]["folder"]
                                                          / m["views"][2]["frames"][0]["file"]))
    for p in paths[5:]:
        p.unlink()
    # the pass is unfinished: a further pass is refused, naming --resume
    assert _scan(root, rig_file, "--new-pass", "--views", "1") == 2
    assert _scan(root, rig_file, "--resume") == 0
    after = [read_image(p) for p in paths]
    assert all(np.array_equal(a, b) for a, b in zip(before, after, strict=True))


def test_the_virtual_truth_follows_the_tilt():
    """``set_object_tilt``: the ground truth points are the upright ones turned by ``M``.

    A point of the object seen at angle 0 with the tilt lies at ``T(0) M v``; the
    truth of the tilted rig, mapped back by ``(T(0) M)^-1``, must be on the mesh
    (distance ~0: float32 ray casting, 1e-3 mm bound).
    """
    import open3d as o3d

    from fringescan.devices.virtual import load_mesh

    rig = VirtualRig("bunny", RigConfig(camera_size=(64, 52), camera_f_px=2835 / 20))
    rig.set_object_tilt(TILT_DEG)
    truth = rig.ground_truth()
    pts = truth.points[np.all(np.isfinite(truth.points), axis=-1)]
    back = (pts - rig.turntable_pose(0)[:3, 3]) @ rig.turntable_pose(0)[:3, :3]
    scene = o3d.t.geometry.RaycastingScene()
    mesh = load_mesh("bunny")
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(back.astype(np.float32))).numpy()
    assert len(pts) > 100 and d.max() < 1e-3
    upright = VirtualRig("bunny", RigConfig(camera_size=(64, 52), camera_f_px=2835 / 20))
    assert not np.array_equal(np.isfinite(upright.ground_truth().depth),
                              np.isfinite(truth.depth))
    # upright: the config (and so every existing description) is unchanged
    assert "object_tilt_deg" not in RigConfig().to_dict()
    assert RigConfig.from_dict({"object_tilt_deg": 30.0}).to_dict()["object_tilt_deg"] == 30.0


# ------------------------------------------------------------------ slips
def test_new_pass_slips_are_refused_by_name(upright, rig_file, tmp_path, capsys):
    root = _copy(upright, tmp_path)
    cases = [
        (["scan", str(tmp_path / "nothing"), "--new-pass"], "--new-pass adds a pass"),
        (["scan", str(root), "--new-pass", "--resume"], "--new-pass starts a new pass"),
        (["scan", str(root), "--tilt-deg", "30", "--resume"], "use it with --new-pass"),
        (["scan", str(root), "--new-pass", "--views", "0"], "--views must be at least 1"),
        (["scan", str(root), "--new-pass", "--tilt-deg", "200"], "within -180 .. 180"),
    ]
    for argv, text in cases:
        capsys.readouterr()
        assert main(argv + ["--quiet"]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("fringescan: error: ") and text in err, (argv, err)
    assert len(_manifest(root)["views"]) == 2  # nothing was planned by a refusal


def test_tilt_on_a_real_rig_is_refused(upright, tmp_path, capsys):
    """A session whose rig has no virtual scene: the tilt is done by hand, not by a flag."""
    root = _copy(upright, tmp_path)
    m = _manifest(root)
    m["device"]["rig"].pop("scene")
    (root / "session.json").write_text(json.dumps(m))
    assert main(["scan", str(root), "--new-pass", "--tilt-deg", "60", "--quiet"]) == 2
    assert "tilt or turn the object over by hand" in capsys.readouterr().err


# ------------------------------------------------------------------ end to end
def _truth_poses(views: list[dict]) -> list[np.ndarray]:
    rig = VirtualRig("plane", RigConfig(**{**CONFIG, "camera_size": (8, 8)}))
    T0 = rig.turntable_pose(0)
    out = []
    for v in views:
        rig.set_object_tilt(TILT_DEG if v.get("pass", 0) == 1 else 0.0)
        out.append(T0 @ np.linalg.inv(rig.turntable_pose(v["angle_deg"])))
    return out


def _mesh_filled_share(root, capsys) -> float:
    capsys.readouterr()
    assert main(["mesh", str(root), "--max-filled-share", "1"]) == 0
    out = capsys.readouterr().out
    assert "filled (not measured" in out
    return float(json.loads((root / "model" / "mesh.json").read_text())["filled_share"])


@pytest.mark.slow
def test_two_passes_process_stitch_and_mesh(rig_file, tmp_path, capsys):
    """4 x 90 deg upright + 3 x 120 deg tilted by 60 deg: all views merged, poses true.

    Pose bound: the issue's 0.5 deg and 1 mm per view (test_multipass reaches
    ~0.1 deg at the same binned camera with 2 mm voxels). The fused mesh of
    both passes has a smaller filled share than that of the upright pass alone:
    the top and the underside are measured by the tilted pass instead of filled.
    """
    from fringescan.processing.registration import pose_difference, transform_points

    root = tmp_path / "s"
    assert _scan(root, rig_file, "--views", "4", "--step-deg", "90") == 0
    assert main(["process", str(root), "--quiet"]) == 0
    one = tmp_path / "one"
    shutil.copytree(root, one)
    assert main(["stitch", str(one), "--quiet", "--voxel-mm", "2"]) == 0
    share_one = _mesh_filled_share(one, capsys)

    assert _scan(root, rig_file, "--new-pass", "--views", "3", "--step-deg", "120",
                 "--tilt-deg", str(TILT_DEG)) == 0
    assert main(["process", str(root), "--quiet"]) == 0
    assert main(["stitch", str(root), "--quiet", "--voxel-mm", "2"]) == 0
    reg = json.loads((root / "model" / "registration.json").read_text())
    m = _manifest(root)
    assert reg["views"] == list(range(7))
    assert all(d["merged"] for d in reg["diagnostics"]), reg["diagnostics"]
    truth = _truth_poses(m["views"])
    # a probe of points on the object around the axis point (the bunny is ~150 mm)
    probe = np.asarray([[0, 0, 1100], [80, 0, 1100], [0, -80, 1100],
                        [0, 80, 1100], [0, 0, 1180]], dtype=np.float64)
    deg, mm = [], []
    for T, Tt in zip(np.asarray(reg["poses"]), truth, strict=True):
        deg.append(pose_difference(Tt, T)[0])
        mm.append(np.abs(transform_points(T, probe) - transform_points(Tt, probe)).max())
    with capsys.disabled():
        print(f"\nnew pass: worst {max(deg):.3f} deg, {max(mm):.3f} mm; tilted pass "
              f"{np.round(deg[4:], 3).tolist()} deg")
    assert max(deg) <= 0.5 and max(mm) <= 1.0, (np.round(deg, 3), np.round(mm, 3))
    share_two = _mesh_filled_share(root, capsys)
    with capsys.disabled():
        print(f"filled share: one pass {share_one:.3f}, two passes {share_two:.3f}")
    assert share_two < share_one
