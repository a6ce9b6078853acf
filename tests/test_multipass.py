"""Two turntable passes in one session: 12 x 30 deg upright, 6 x 60 deg tilted by 60 deg.

The virtual rig renders the bunny upright (pass 0) and, for pass 1, the same
bunny tilted by 60 degrees about the camera's x axis through the object
origin (a pre-transformed mesh, ``VirtualRig(mesh=...)``: what a person does
when they lay the sculpture on its side). Each view's cloud is computed by
the measurement core (four-step phase, temporal unwrapping, triangulation)
on a binned 320 x 256 camera (f = 2835 / 4 px: the full field of view at a
quarter of the pixels, ~1.5 mm per pixel at the object) for speed. The views
are written as a point-cloud session whose ``passes`` give both passes the
rig's turntable axis (the table is the same; only the object moved), then
``fringescan stitch`` and ``mesh_session`` run on it.

Truth: a pass-1 view at angle ``a`` sees ``X = T(a) M v`` (``M`` the tilt), so
its pose into view 0's frame is ``T(0) M^-1 T(a)^-1``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig, load_mesh
from fringescan.processing.registration import (
    ViewCloud,
    axis_rotation,
    pose_difference,
    register_views,
    transform_points,
    turntable_poses,
)

pytestmark = pytest.mark.slow
UPRIGHT = np.arange(12) * 30.0
TILTED = np.arange(6) * 60.0
TILT_DEG = 60.0
CFG = RigConfig(camera_size=(320, 256), camera_f_px=2835 / 4)
VOXEL_MM = 2.0  # about the 1.5 mm point spacing of the binned camera, a little more


def _tilt() -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = axis_rotation([1.0, 0.0, 0.0], TILT_DEG)
    return M


def view_cloud(rig: VirtualRig, protocol, angle: float, name: str) -> ViewCloud:
    """One view's cloud by the measurement core (as ``fringescan process`` computes it)."""
    from fringescan.processing.geometry import (
        discontinuity_mask,
        organized_normals,
        projector_from_phase,
        triangulate,
    )
    from fringescan.processing.phase import phase_from_equal_steps
    from fringescan.processing.unwrap import unwrap_temporal

    rig.set_turntable(angle)
    size = rig.projector_model().size
    stacks: dict[float, list[np.ndarray]] = {}
    for spec in protocol.frames():
        if spec.kind == "fringe":
            img = rig.render(protocol.pattern(spec, size=size)).astype(np.float64)
            stacks.setdefault(spec.period_px, []).append(img)
    periods = list(protocol.periods_px)
    phases = [phase_from_equal_steps(np.stack(stacks[p])) for p in periods]
    mask = phases[-1].modulation > 0.02 * rig.config.max_code  # the built-in graph's 2 %
    un = unwrap_temporal([r.wrapped_phase for r in phases], periods, extent_px=1920, mask=mask)
    tri = triangulate(rig.camera_model(), rig.projector_model(),
                      projector_from_phase(un.unwrapped_phase, periods[-1]), mask=mask)
    normals = organized_normals(tri.points)
    keep = tri.valid & discontinuity_mask(tri.points) & np.all(np.isfinite(normals), axis=-1)
    return ViewCloud(tri.points[keep], normals[keep], name=name)


@pytest.fixture(scope="module")
def two_passes():
    import open3d as o3d

    from fringescan.processing.patterns import get_protocol

    protocol = get_protocol("demo")
    upright = VirtualRig("bunny", CFG, rng=0)
    tilted_mesh = o3d.geometry.TriangleMesh(load_mesh("bunny"))
    tilted_mesh.transform(_tilt())
    tilted = VirtualRig(tilted_mesh, CFG, rng=1)
    views = [view_cloud(upright, protocol, a, f"upright {a:g}") for a in UPRIGHT]
    views += [view_cloud(tilted, protocol, a, f"tilted {a:g}") for a in TILTED]
    T0 = upright.turntable_pose(0)
    truth = [T0 @ np.linalg.inv(upright.turntable_pose(a)) for a in UPRIGHT]
    truth += [T0 @ np.linalg.inv(_tilt()) @ np.linalg.inv(tilted.turntable_pose(a))
              for a in TILTED]
    return views, truth


def _area_sample(v: np.ndarray, tri: np.ndarray, n: int) -> np.ndarray:
    """Points uniform by area on a triangle mesh (seeded: the figure is reproducible)."""
    rng = np.random.default_rng(0)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]],
                                         v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    k = rng.choice(len(tri), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, v[tri[k]])


def _errors(views, poses, truth):
    """Rotation (deg) and the largest displacement of each view's points (mm)."""
    deg, mm = [], []
    for v, T, Tt in zip(views, poses, truth, strict=True):
        deg.append(pose_difference(Tt, T)[0])
        mm.append(np.abs(transform_points(T, v.points) - transform_points(Tt, v.points)).max())
    return np.array(deg), np.array(mm)


def test_two_pass_registration_recovers_the_tilted_pass(two_passes):
    """Both passes within 0.5 deg and 1 mm of the truth; the tilted pass placed globally.

    The priors relate views of one pass only (group "pass 0" / "pass 1"): the
    tilted pass reaches the upright one through FPFH + RANSAC and ICP, and the
    pose graph refines both jointly. Bound: the issue's per-view 0.5 deg /
    1 mm; at 2 mm voxels a converged ICP pair is good to ~0.1 deg, and the
    figures are printed.
    """
    views, truth = two_passes
    axis = (CFG.turntable_axis_point_mm, CFG.turntable_axis_direction)
    prior = np.concatenate([turntable_poses(UPRIGHT, *axis), turntable_poses(TILTED, *axis)])
    groups = ["pass 0"] * len(UPRIGHT) + ["pass 1"] * len(TILTED)
    res = register_views(views, prior, groups=groups, voxel_mm=VOXEL_MM, rng=0)
    deg, mm = _errors(views, res.poses, truth)
    print(f"\ntwo passes: upright worst {deg[:12].max():.3f} deg {mm[:12].max():.3f} mm; "
          f"tilted worst {deg[12:].max():.3f} deg {mm[12:].max():.3f} mm (mean "
          f"{deg[12:].mean():.3f} deg); edges {len(res.edges)}, cross-pass "
          f"{sum((e['source'] >= 12) != (e['target'] >= 12) for e in res.edges)}, rejected "
          f"{len(res.rejected_edges)}; flagged {res.flagged}")
    assert all(d["merged"] for d in res.diagnostics)
    assert deg.max() <= 0.5 and mm.max() <= 1.0
    # the tilted pass is not related to the upright one by any prior
    assert any((e["source"] >= 12) != (e["target"] >= 12) and e["initialisation"] == "global"
               for e in res.edges)


def test_two_pass_session_stitch_and_mesh(two_passes, tmp_path, capsys):
    """The same views as a point-cloud session with two passes: stitch, mesh, coverage.

    Registration through the session path: every pose within 0.5 deg and 1 mm.
    The fused mesh (``mesh_session``) is measured against the true surface
    sampled uniformly by area (200k points, seeded): the issue's target, at
    least 98 % of it within 0.5 mm, and the filled area reported. (The rest is
    surface no view saw: deep folds, grazing rims.)
    """
    import open3d as o3d

    from fringescan.app.cli import main
    from fringescan.processing.model import mesh_session

    views, truth = two_passes
    root = tmp_path / "s"
    root.mkdir()
    entries = []
    for i, v in enumerate(views):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v.points))
        pc.normals = o3d.utility.Vector3dVector(v.normals)
        o3d.io.write_point_cloud(str(root / f"view_{i:02d}.ply"), pc)
        up = i < len(UPRIGHT)
        entries.append({"index": i, "cloud": f"view_{i:02d}.ply", "sensor_origin": [0, 0, 0],
                        "angle_deg": float(UPRIGHT[i] if up else TILTED[i - 12]),
                        "pass": 0 if up else 1})
    axis = {"axis_point": list(CFG.turntable_axis_point_mm),
            "axis_direction": list(CFG.turntable_axis_direction)}
    (root / "session.json").write_text(json.dumps(
        {"format": "fringescan-session", "version": 1, "calibration": None, "views": entries,
         "passes": [{"pass": 0, **axis}, {"pass": 1, **axis}]}))
    assert main(["stitch", str(root), "--quiet", "--voxel-mm", str(VOXEL_MM)]) == 0
    reg = json.loads((root / "model" / "registration.json").read_text())
    deg, mm = _errors(views, np.asarray(reg["poses"]), truth)
    assert deg.max() <= 0.5 and mm.max() <= 1.0, (deg.round(3), mm.round(3))
    assert reg["groups"] == ["pass 0"] * 12 + ["pass 1"] * 6
    props = mesh_session(root, depth=8)
    mesh = o3d.io.read_triangle_mesh(str(root / "model" / "mesh.ply"))
    gt = o3d.geometry.TriangleMesh(load_mesh("bunny"))
    gt.translate(np.asarray(CFG.turntable_axis_point_mm, dtype=np.float64))  # view 0's frame
    sample = _area_sample(np.asarray(gt.vertices), np.asarray(gt.triangles), 200000)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(sample.astype(np.float32))).numpy()
    within05, within1 = float(np.mean(d < 0.5)), float(np.mean(d < 1.0))
    print(f"\ntwo-pass mesh: {props['triangles']} triangles, watertight {props['watertight']}; "
          f"true surface within 0.5 mm: {within05:.4f}, within 1 mm: {within1:.4f}, "
          f"median {np.median(d):.3f} mm, p99 {np.quantile(d, 0.99):.3f} mm; filled area "
          f"{props.get('filled_area_mm2', 'not reported')} mm^2")
    assert within05 >= 0.98
    assert props.get("filled_area_mm2") is not None
