"""Registration of virtual-rig turntable views against the rig's true poses.

Fast tests use synthetic clouds; the slow one renders 12 views x 30 degrees of
the bunny with the demo protocol (binned camera 640 x 512, f = 2835 / 2 px, so
the same field of view at half the pixels) and computes each view's cloud with
the measurement core, as ``fringescan process`` does.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig, load_mesh
from fringescan.processing.geometry import (
    discontinuity_mask,
    organized_normals,
    projector_from_phase,
    triangulate,
)
from fringescan.processing.meshing import (
    Mesh,
    compare_meshes,
    fuse_views,
    mesh_properties,
    poisson_mesh,
)
from fringescan.processing.patterns import get_protocol
from fringescan.processing.phase import phase_from_equal_steps
from fringescan.processing.progress import Cancelled
from fringescan.processing.registration import (
    ViewCloud,
    axis_rotation,
    pose_difference,
    register_views,
    transform_points,
    turntable_poses,
)
from fringescan.processing.unwrap import unwrap_temporal

ANGLES = np.arange(12) * 30.0


def test_turntable_prior_inverts_the_rig_pose():
    """X_0 = R(-a)(X - c) + c is T(0) T(a)^-1 of VirtualRig.turntable_pose (exact to 1e-12)."""
    cfg = RigConfig(camera_size=(8, 8))
    rig = VirtualRig("plane", cfg)
    P = turntable_poses(ANGLES, cfg.turntable_axis_point_mm, cfg.turntable_axis_direction)
    for a, T in zip(ANGLES, P, strict=True):
        truth = rig.turntable_pose(0) @ np.linalg.inv(rig.turntable_pose(a))
        assert np.abs(T - truth).max() < 1e-12


def _blob(rng, n=20000):
    """A bumpy closed surface (mm) and its outward normals (numerical)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 40 + 6 * np.sin(3 * d[:, 0]) * np.cos(2 * d[:, 1]) + 4 * d[:, 2] ** 2
    return d * r[:, None]


def _synthetic_views(rng):
    obj = _blob(rng)
    c = np.array([0.0, 0.0, 500.0])
    views = []
    for a in (0.0, 60.0, 120.0):
        R = axis_rotation([0, -1, 0], a)
        x = obj @ R.T + c  # the object turned by a, seen from the camera at the origin
        keep = x[:, 2] < c[2]  # the half facing the camera
        views.append(ViewCloud(x[keep], name=f"{a:g}"))
    return views, c


def test_non_overlapping_view_is_flagged_not_merged():
    """A fourth 'view' of a different object 1 m away overlaps nothing: flagged, left out."""
    rng = np.random.default_rng(0)
    views, c = _synthetic_views(rng)
    stray = ViewCloud(rng.uniform(-50, 50, (3000, 3)) * [1, 1, 0.01] + [0, 0, 1500], name="stray")
    P = turntable_poses([0, 60, 120, 180], c, [0, -1, 0])
    res = register_views(views + [stray], P, voxel_mm=2.0)
    d = res.diagnostics[3]
    assert d["merged"] is False and d["rescan"] is True
    assert "overlaps no other view" in d["reason"]
    assert all(x["merged"] for x in res.diagnostics[:3])
    with pytest.raises(ValueError, match="no view is marked as merged"):
        fuse_views(views + [stray], res.poses, merged=[False] * 4)


def test_registration_reports_progress_and_cancels():
    rng = np.random.default_rng(1)
    views, c = _synthetic_views(rng)
    P = turntable_poses([0, 60, 120], c, [0, -1, 0])

    class Stub:
        def __init__(self, stop_after):
            self.calls, self.stop_after = [], stop_after

        def update(self, fraction, message=""):
            self.calls.append((fraction, message))

        def cancelled(self):
            return len(self.calls) >= self.stop_after

    ok = Stub(10**6)
    register_views(views, P, voxel_mm=2.0, progress=ok)
    fr = [f for f, _ in ok.calls]
    assert fr == sorted(fr) and fr[-1] == 1.0
    with pytest.raises(Cancelled):
        register_views(views, P, voxel_mm=2.0, progress=Stub(2))


def test_bad_input_messages():
    with pytest.raises(ValueError, match="at least two views"):
        register_views([np.zeros((100, 3))], np.eye(4)[None])
    with pytest.raises(ValueError, match=r"prior_poses must be \(2, 4, 4\)"):
        register_views([np.zeros((100, 3))] * 2, np.eye(4)[None])
    with pytest.raises(ValueError, match="view 'b': points must be"):
        ViewCloud(np.zeros((5, 2)), name="b")


# --------------------------------------------------------------------------- the virtual rig
def view_cloud(rig: VirtualRig, protocol, angle: float) -> ViewCloud:
    """One view's cloud by the measurement core (phase, temporal unwrap, triangulation)."""
    rig.set_turntable(angle)
    size = rig.projector_model().size
    stacks: dict[float, list[np.ndarray]] = {}
    for spec in protocol.frames():
        if spec.kind == "fringe":
            img = rig.render(protocol.pattern(spec, size=size)).astype(np.float64)
            stacks.setdefault(spec.period_px, []).append(img)
    periods = list(protocol.periods_px)
    phases = [phase_from_equal_steps(np.stack(stacks[p])) for p in periods]
    # 2 % of full scale: the default modulation threshold of the built-in graph
    mask = phases[-1].modulation > 0.02 * rig.config.max_code
    un = unwrap_temporal([r.wrapped_phase for r in phases], periods, extent_px=1920, mask=mask)
    tri = triangulate(rig.camera_model(), rig.projector_model(),
                      projector_from_phase(un.unwrapped_phase, periods[-1]), mask=mask)
    normals = organized_normals(tri.points)
    keep = tri.valid & discontinuity_mask(tri.points) & np.all(np.isfinite(normals), axis=-1)
    grey = np.clip(phases[-1].background[keep] / rig.config.max_code, 0, 1)
    return ViewCloud(tri.points[keep], normals[keep], np.repeat(grey[:, None], 3, axis=1),
                     name=f"{angle:g} deg")


@pytest.fixture(scope="module")
def virtual_scan():
    cfg = RigConfig(camera_size=(640, 512), camera_f_px=2835 / 2)
    rig = VirtualRig("bunny", cfg, rng=0)
    views = [view_cloud(rig, get_protocol("demo"), a) for a in ANGLES]
    prior = turntable_poses(ANGLES, cfg.turntable_axis_point_mm, cfg.turntable_axis_direction)
    result = register_views(views, prior, voxel_mm=1.0, rng=0)
    truth = [rig.turntable_pose(0) @ np.linalg.inv(rig.turntable_pose(a)) for a in ANGLES]
    return cfg, views, result, truth


@pytest.mark.slow
def test_virtual_rig_poses_within_bounds(virtual_scan):
    """Every pose within 0.05 deg and 0.1 mm of the truth (issue 4).

    The translation error is measured where the object is, as the largest
    displacement of the view's own points between the recovered and the true
    pose (the translation part of T_true^-1 T alone would mix in the rotation
    error times the 1100 mm from the camera to the object).
    """
    cfg, views, result, truth = virtual_scan
    deg, mm = [], []
    for v, T, Tt in zip(views, result.poses, truth, strict=True):
        deg.append(pose_difference(Tt, T)[0])
        mm.append(np.abs(transform_points(T, v.points) - transform_points(Tt, v.points)).max())
    print(f"\nvirtual rig: worst {max(deg):.4f} deg, {max(mm):.4f} mm; loop closure "
          f"{result.loop_closure_deg:.4f} deg, {result.loop_closure_mm:.4f} mm; "
          f"{len(result.edges)} edges; residuals "
          f"{[round(d['residual_mm'], 3) for d in result.diagnostics]}")
    assert max(deg) <= 0.05
    assert max(mm) <= 0.1
    assert result.loop_closure_deg is not None
    assert not any(d["rescan"] for d in result.diagnostics)


@pytest.mark.slow
def test_virtual_rig_mesh_against_ground_truth(virtual_scan):
    """The fused mesh against the rig's true mesh: watertight, RMS and 95th percentile.

    Bounds: the clouds' noise is ~0.05 mm per point and the Poisson cell is
    1.1 * 170 mm / 2**8 = 0.73 mm (a sample-weighted iso-surface lies within a
    fraction of a cell), so 0.3 mm RMS and 0.6 mm at the 95th percentile; the
    surface Poisson closes where no camera sees (under the bunny) is excluded by
    the density trimming and by a 3 mm cut (4 cells), whose count is reported.
    """
    cfg, views, result, truth = virtual_scan
    pts, nrm, col = fuse_views(views, result.poses, [d["merged"] for d in result.diagnostics])
    mesh, _ = poisson_mesh(pts, nrm, col, depth=8, density_quantile=0.02, voxel_mm=0.5)
    gt = load_mesh("bunny")
    ref = Mesh(np.asarray(gt.vertices) + np.asarray(cfg.turntable_axis_point_mm),
               np.asarray(gt.triangles))
    res = compare_meshes(mesh.vertices, ref, max_distance_mm=3.0)
    props = mesh_properties(mesh)
    print(f"\nvirtual mesh: {props['triangles']} triangles, watertight {props['watertight']}, "
          f"RMS {res['rms_mm']:.3f} mm, p95 {res['p95_mm']:.3f} mm, excluded "
          f"{res['n_excluded']} of {len(mesh.vertices)}")
    assert props["watertight"]
    assert res["rms_mm"] <= 0.3
    assert res["p95_mm"] <= 0.6
    assert res["n_excluded"] <= 0.02 * len(mesh.vertices)


def test_nodes_register_mesh_and_export(tmp_path):
    """The node adapters chain: views -> registration -> mesh -> STL (read back by trimesh)."""
    import trimesh

    from fringescan.plugins.stitching_nodes import (
        ExportMeshNode,
        PoissonMeshNode,
        RegisterViewsNode,
    )

    rng = np.random.default_rng(2)
    views, c = _synthetic_views(rng)
    d = {"clouds": views, "angles_deg": [0.0, 60.0, 120.0], "axis_point": c,
         "axis_direction": np.array([0.0, -1.0, 0.0])}
    reg = RegisterViewsNode().run({"views": d}, {**RegisterViewsNode.defaults(),
                                                 "voxel_mm": 2.0}, None)["registration"]
    truth = turntable_poses(d["angles_deg"], c, d["axis_direction"])
    for T, Tt in zip(reg.poses, truth, strict=True):
        # a plumbing check, not an accuracy one (that is the rig test): the blob's
        # bumps are smooth over the 2 mm voxels, which 1 deg (0.7 mm at the 40 mm
        # radius, a third of a voxel) bounds
        assert pose_difference(Tt, T)[0] < 1.0
    mesh = PoissonMeshNode().run({"views": d, "registration": reg},
                                 {**PoissonMeshNode.defaults(), "depth": 6,
                                  "voxel_mm": 1.0}, None)["mesh"]
    # closed (no boundary edge); the strict watertight check is the rig test's
    assert mesh_properties(mesh)["closed"]
    out = ExportMeshNode().run({"mesh": mesh}, {**ExportMeshNode.defaults(),
                                                "path": str(tmp_path / "m.stl")}, None)
    assert len(trimesh.load(out["path"]).faces) == len(mesh.triangles)
    assert (tmp_path / "m.stl.json").is_file()


@pytest.mark.slow
def test_virtual_rig_mesh_covers_the_visible_surface(virtual_scan):
    """Every surface point some view saw lies on the fused mesh (issue 4: "covering the
    object's visible surface").

    The union of the rig's ground-truth points over the views, brought to the object frame
    of view 0 by the true poses, sampled every 4th pixel; the distance of each to the
    mesh must be below 1 mm (the Poisson cell is 0.73 mm, see above) for 99 % of them
    (silhouette pixels at grazing angles, dropped by the discontinuity filter before
    fusion, may leave thin unmeasured rims).
    """
    import open3d as o3d

    cfg, views, result, truth = virtual_scan
    pts, nrm, col = fuse_views(views, result.poses, [d["merged"] for d in result.diagnostics])
    mesh, _ = poisson_mesh(pts, nrm, col, depth=8, density_quantile=0.02, voxel_mm=0.5)
    rig = VirtualRig("bunny", cfg)
    seen = []
    for a, Tt in zip(ANGLES, truth, strict=True):
        rig.set_turntable(a)
        gt = rig.ground_truth()
        p = gt.points[::4, ::4][gt.mask[::4, ::4]]
        seen.append(transform_points(Tt, p))
    seen = np.concatenate(seen)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(seen.astype(np.float32))).numpy()
    covered = float(np.mean(d < 1.0))
    print(f"\nvirtual mesh coverage: {covered:.4f} of {len(seen)} seen surface points within "
          f"1 mm (median distance {np.median(d):.3f} mm)")
    assert covered >= 0.99
