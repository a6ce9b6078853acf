"""All-pairs registration of the ten Stanford bunny scans, no axis, any order (issue 12).

The six turntable scans are the real Cyberware files of ``../shared/data``.
The four scans off the turntable circle (chin, ear_back, top2, top3) are used
from the same folder when present; the shared copy holds only the six, so
otherwise each is *rendered* from the reference mesh ``bun_zipper.ply`` at its
``bun.conf`` pose: orthographic rays along -z of the scan frame (the
Cyberware's viewing direction, as the real scans' normals show) at 0.56 mm
(the real scans' spacing), grazing hits beyond 75 degrees dropped (the real
scans lose them too) and 0.1 mm of seeded Gaussian range noise (the real
scans' RMS against bun_zipper is ~0.1-0.2 mm). So the four are truthful in
pose and partial in coverage, but smoother than real data; every message
prints which kind was used.

Poses compared as in ``test_registration_bunny.py``: relative to bun000,
against ``bun.conf`` (``p_world = R(q)^T p + t``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.registration import (
    ViewCloud,
    pose_difference,
    register_views,
    transform_points,
    turntable_poses,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
pytestmark = [pytest.mark.realdata, pytest.mark.slow]
TURNTABLE = ["bun000", "bun045", "bun090", "bun180", "bun270", "bun315"]
OFF_CIRCLE = ["chin", "ear_back", "top2", "top3"]
NAMES = TURNTABLE + OFF_CIRCLE  # the natural order of the issue
VOXEL_MM = 1.0  # about twice the 0.56 mm point spacing of the scans
VIEWPOINT = (0.0, 0.0, 1000.0)  # the Cyberware looks along -z of the scan frame


def _need() -> Path:
    path = DATA / "stanford_bunny"
    if not path.is_dir():
        pytest.skip(f"{path} is not here (real data lives in ../shared/data)")
    return path


def conf_poses(root: Path) -> dict[str, np.ndarray]:
    """Scan -> world transforms of bun.conf, mm."""
    from scipy.spatial.transform import Rotation

    out = {}
    for line in (root / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "bmesh":
            v = np.array(parts[2:], float)
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix().T
            T[:3, 3] = v[:3] * 1000.0
            out[parts[1].removesuffix(".ply")] = T
    return out


def render_scan(root: Path, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A range scan of bun_zipper seen from a scan frame with pose ``pose`` (mm)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(root / "reconstruction" / "bun_zipper.ply"))
    v = np.asarray(mesh.vertices) * 1000.0
    v = transform_points(np.linalg.inv(pose), v)  # world -> scan frame
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles).astype(np.uint32)))
    lo, hi = v.min(0) - 2, v.max(0) + 2
    xs, ys = np.arange(lo[0], hi[0], 0.56), np.arange(lo[1], hi[1], 0.56)
    gx, gy = np.meshgrid(xs, ys)
    rays = np.zeros((gx.size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = gx.ravel(), gy.ravel(), hi[2] + 100.0
    rays[:, 5] = -1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    nrm = hit["primitive_normals"].numpy()
    # grazing hits beyond 75 degrees are lost (either winding of the triangles)
    keep = np.isfinite(t) & (np.abs(nrm[:, 2]) > np.cos(np.radians(75.0)))
    p = rays[keep, :3].astype(np.float64)
    p[:, 2] -= t[keep] + rng.normal(0.0, 0.1, keep.sum())
    return p


def load_ten(root: Path) -> tuple[list[ViewCloud], dict[str, np.ndarray], list[str]]:
    import open3d as o3d

    conf = conf_poses(root)
    rng = np.random.default_rng(12)
    views, rendered = [], []
    for n in NAMES:
        f = root / f"{n}.ply"
        if f.is_file():
            pts = np.asarray(o3d.io.read_point_cloud(str(f)).points) * 1000.0
        else:
            pts = render_scan(root, conf[n], rng)
            rendered.append(n)
        views.append(ViewCloud(pts, name=n, viewpoint=VIEWPOINT))
    return views, conf, rendered


def pose_errors(names, poses, conf) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and translation (mm) of each pose relative to bun000 against bun.conf."""
    k0 = names.index("bun000")
    deg, mm = [], []
    for n, T in zip(names, poses, strict=True):
        truth = np.linalg.inv(conf["bun000"]) @ conf[n]
        got = np.linalg.inv(poses[k0]) @ T
        e = pose_difference(truth, got)
        deg.append(e[0])
        mm.append(e[1])
    return np.array(deg), np.array(mm)


@pytest.fixture(scope="module")
def ten():
    root = _need()
    views, conf, rendered = load_ten(root)
    return root, views, conf, rendered


@pytest.fixture(scope="module")
def natural(ten):
    _, views, _, _ = ten
    return register_views(views, None, voxel_mm=VOXEL_MM, rng=0)


def _report(label, names, res, conf, rendered):
    deg, mm = pose_errors(names, res.poses, conf)
    print(f"\n{label} (rendered from bun_zipper: {rendered or 'none'})")
    for n, d, e, x in zip(names, deg, mm, res.diagnostics, strict=True):
        print(f"  {n:9s} {d:6.3f} deg {e:6.3f} mm merged {x['merged']} "
              f"init {x['initialisation']} nb {x['neighbours']} warn {x['warnings']}"
              f"{' reason ' + x['reason'] if not x['merged'] else ''}")
    print(f"  edges {len(res.edges)}, rejected {len(res.rejected_edges)}: "
          f"{[r['reason'] for r in res.rejected_edges]}; largest cycle residual "
          f"{res.loop_closure_deg} deg {res.loop_closure_mm} mm")
    return deg, mm


def test_ten_scans_natural_order_no_axis(ten, natural):
    """All ten kept, every view within 0.5 deg and 1 mm of bun.conf relative to bun000.

    No prior at all: every pair is tried by FPFH + RANSAC and ICP, scored after
    refinement; bun.conf is itself a registration, so the bound is the
    issue's (the six-view test measures ~0.1-0.3 deg against it).
    """
    root, views, conf, rendered = ten
    deg, mm = _report("ten scans, natural order", NAMES, natural, conf, rendered)
    assert all(d["merged"] for d in natural.diagnostics), [
        d["reason"] for d in natural.diagnostics if not d["merged"]]
    assert deg.max() <= 0.5
    assert mm.max() <= 1.0
    # ear_back overlaps bun180 (79 % in the issue): the pair is found, not only neighbours
    # in the list order
    i_ear, i_180 = NAMES.index("ear_back"), NAMES.index("bun180")
    assert i_180 in natural.diagnostics[i_ear]["neighbours"]


def test_ten_scans_shuffled_order(ten):
    """A shuffled order: every view registered within 0.5 deg, or flagged by name."""
    root, views, conf, rendered = ten
    order = np.random.default_rng(5).permutation(len(NAMES))
    names = [NAMES[i] for i in order]
    res = register_views([views[i] for i in order], None, voxel_mm=VOXEL_MM, rng=1)
    deg, mm = _report("ten scans, shuffled", names, res, conf, rendered)
    for n, d, e, x in zip(names, deg, mm, res.diagnostics, strict=True):
        flagged = not x["merged"] or bool(x["warnings"])
        assert flagged or (d <= 0.5 and e <= 1.0), n
        assert flagged or d <= 2.0, n  # never merged > 2 deg wrong without a flag
    assert sum(x["merged"] for x in res.diagnostics) == 10


def test_duplicated_view_is_named_and_left_out(ten):
    """The 180-degree cloud also labelled 210 (the issue's case): a duplicate, named, left out.

    With turntable priors (axis through the origin along -y, the Stanford
    frame's: see ``test_registration_bunny.py``), the copy's prior is 30 deg
    from bun180's; ICP from it finds the identical points anyway.
    """
    root, views, conf, rendered = ten
    six = views[:6]
    copy = ViewCloud(six[3].points.copy(), name="bun210", viewpoint=VIEWPOINT)
    clouds = [*six, copy]
    angles = [0, 45, 90, 180, 270, 315, 210]
    prior = turntable_poses(angles, (0, 0, 0), (0, -1, 0))
    res = register_views(clouds, prior, voxel_mm=VOXEL_MM, max_pair_angle_deg=95.0, rng=0)
    d = res.diagnostics[6]
    print("\nduplicate:", d["reason"])
    assert d["merged"] is False and d["duplicate_of"] == 3
    assert "bun210 is a duplicate of bun180" in d["reason"]
    assert "30.0 deg away" in d["reason"]
    names = TURNTABLE + ["bun180"]
    deg, _ = pose_errors(names[:6], res.poses[:6], conf)
    assert all(x["merged"] for x in res.diagnostics[:6])
    assert deg.max() <= 0.5


def test_ten_scans_mesh_against_bun_zipper_by_area_both_ways(ten, natural):
    """The mesh of the ten registered scans within 0.5 mm RMS of bun_zipper above the base.

    Both surfaces are sampled uniformly by area (processing.meshing.surface_distance), both
    ways, above the base: the scans never saw the bunny's underside (bun_zipper is open
    there and Poisson closes it), so triangles within 5 mm of the lowest reference point are
    left out of both. 0.5 mm is the issue's target: the scans' own noise is 0.1-0.2 mm RMS
    and Poisson at depth 9 over the ~150 mm bunny has 0.3 mm cells. No density trimming:
    the belly between the feet, 5-6 mm above the lowest point, is seen only obliquely by the
    off-circle views, and `mesh`'s default 2 % trim cuts that sparse but measured surface
    away (ref -> mesh RMS 3.3 mm with it, 0.12 mm without; measured 2026-12-16); the
    filled flags, not the trim, say what was invented.
    """
    import open3d as o3d

    from fringescan.processing.meshing import Mesh, fuse_views, poisson_mesh, surface_distance

    root, views, conf, rendered = ten
    res = natural
    merged = [d["merged"] for d in res.diagnostics]
    pts, nrm, _ = fuse_views(views, res.poses, merged)
    mesh, _ = poisson_mesh(pts, nrm, depth=9, density_quantile=0.0, voxel_mm=0.5)
    k0 = NAMES.index("bun000")
    to_world = conf["bun000"] @ np.linalg.inv(res.poses[k0])
    ref = o3d.io.read_triangle_mesh(str(root / "reconstruction" / "bun_zipper.ply"))
    rv, rt = np.asarray(ref.vertices) * 1000.0, np.asarray(ref.triangles)
    mv = transform_points(to_world, mesh.vertices)
    base = rv[:, 1].min() + 5.0  # the bunny stands along +y in the Stanford frame

    def above(v, t):
        return Mesh(v, t[v[t].mean(axis=1)[:, 1] > base])

    r = surface_distance(above(mv, mesh.triangles), above(rv, rt), 200_000, rng=0)
    a, b = r["mesh_to_reference"], r["reference_to_mesh"]
    print(f"\nten-scan mesh vs bun_zipper above the base (rendered: {rendered or 'none'}): "
          f"mesh->ref RMS {a['rms_mm']:.3f} mm p95 {a['p95_mm']:.3f}; ref->mesh RMS "
          f"{b['rms_mm']:.3f} mm p95 {b['p95_mm']:.3f}; both {r['rms_mm']:.3f} mm")
    assert r["rms_mm"] < 0.5
    assert a["rms_mm"] < 0.5 and b["rms_mm"] < 0.5
