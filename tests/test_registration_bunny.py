"""Registration of the six Stanford bunny turntable scans against the poses of ``bun.conf``.

The scans are in metres and are converted to mm. Poses in ``bun.conf`` follow
``p_world = R(q)^T p + t`` (data README). The turntable axis: the Stanford scans
turn about the vertical y axis of their frame through the origin (the poses of
bun090/180/270 have translations under 0.5 mm); with the turntable convention
X_0 = R(axis, -a) (X - c) + c the names' angles match the poses for the axis
direction (0, -1, 0) (bun090's R(q)^T is +90 degrees about +y).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.registration import (
    ViewCloud,
    icp_pair,
    pose_difference,
    register_views,
    turntable_poses,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
pytestmark = [pytest.mark.realdata, pytest.mark.slow]
NAMES = ["bun000", "bun045", "bun090", "bun180", "bun270", "bun315"]
AXIS_POINT = (0.0, 0.0, 0.0)
AXIS_DIRECTION = (0.0, -1.0, 0.0)
VOXEL_MM = 1.0  # about twice the 0.56 mm point spacing of the scans


def _need() -> Path:
    path = DATA / "stanford_bunny"
    if not path.is_dir():
        pytest.skip(f"{path} is not here (real data lives in ../shared/data)")
    return path


def reference_poses(root: Path) -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    conf = {}
    for line in (root / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "bmesh":
            conf[parts[1].removesuffix(".ply")] = np.array(parts[2:], float)
    out = []
    for n in NAMES:
        v = conf[n]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix().T
        T[:3, 3] = v[:3] * 1000.0
        out.append(T)
    return out


def load_views(root: Path) -> list[ViewCloud]:
    import open3d as o3d

    # The Cyberware scanner looks along -z of the scan frame (from z > 0).
    return [ViewCloud(np.asarray(o3d.io.read_point_cloud(str(root / f"{n}.ply")).points) * 1000.0,
                      name=n, viewpoint=(0.0, 0.0, 1000.0)) for n in NAMES]


@pytest.fixture(scope="module")
def bunny():
    root = _need()
    views = load_views(root)
    prior = turntable_poses([int(n[3:]) for n in NAMES], AXIS_POINT, AXIS_DIRECTION)
    # 95 deg: two neighbours on each side at these 45-90 degree steps (the default
    # 65 deg does the same for 30-degree steps)
    result = register_views(views, prior, voxel_mm=VOXEL_MM, max_pair_angle_deg=95.0, rng=0)
    return root, views, prior, result


def relative(poses, i):
    return np.linalg.inv(poses[0]) @ poses[i]


def test_bunny_poses_match_bun_conf(bunny):
    """Median rotation error <= 0.2 deg, every view <= 0.5 deg and 1 mm (issue 4 bounds).

    Relative poses to bun000 are compared, since bun.conf is itself a registration.
    """
    root, _, _, result = bunny
    ref = reference_poses(root)
    errs = [pose_difference(relative(ref, i), relative(result.poses, i)) for i in range(1, 6)]
    deg = np.array([e[0] for e in errs])
    mm = np.array([e[1] for e in errs])
    print("\nbunny pose errors (deg):", deg.round(3).tolist(), "(mm):", mm.round(3).tolist(),
          f"loop closure {result.loop_closure_deg:.3f} deg {result.loop_closure_mm:.3f} mm")
    assert np.median(deg) <= 0.2
    assert deg.max() <= 0.5
    assert mm.max() <= 1.0
    assert all(d["merged"] for d in result.diagnostics)
    assert result.loop_closure_deg is not None


def test_bun045_prior_is_rejected_and_replaced(bunny):
    """bun045 is ~11 deg off its name: ICP from the prior lands in a wrong minimum.

    The check must fail for it (and pass for the views whose names are right
    within ~1.3 deg), global registration must replace it, and plain ICP from
    the prior must indeed be wrong by more than the 0.5 deg bound.
    """
    root, views, prior, result = bunny
    ref = reference_poses(root)
    d045 = result.diagnostics[1]
    assert d045["prior_ok"] is False
    assert d045["initialisation"] == "global"
    plain = icp_pair(views[1], views[0], relative(prior, 1), voxel_mm=VOXEL_MM)
    wrong_deg, _ = pose_difference(relative(ref, 1), plain.transformation)
    print(f"\nplain ICP from the 45 deg prior: error {wrong_deg:.2f} deg, fitness "
          f"{plain.fitness:.3f}, rmse {plain.inlier_rmse:.3f} mm; check: fitness "
          f"{d045['prior_fitness']:.3f}, rmse {d045['prior_rmse_mm']:.3f} mm")
    assert wrong_deg > 0.5
    # the views whose names are right pass the prior check with some neighbour
    for i in (2, 3, 4, 5):
        assert result.diagnostics[i]["prior_ok"] is True
    # and the 11 degrees are reported by name, not silently absorbed
    assert d045["prior_deviation_deg"] > 5.0
    assert any("bun045 was registered" in w for w in d045["warnings"])


def test_fused_bunny_mesh_against_bun_zipper(bunny):
    """The fused mesh of the six registered scans within 0.5 mm RMS of bun_zipper.ply (issue 4).

    Model vertices are compared to the reference triangles (CloudCompare's
    cloud-to-mesh direction). Poisson depth 8 over 1.1 x 155 mm: 0.67 mm cells.
    The density trimming removes the surface Poisson invents where no scan
    saw the bunny (its base); the holes it leaves are closed again, so the
    model is watertight. bun_zipper.ply has holes in the base itself, so
    vertices farther than 5 mm (7 cells) from it are left out of the RMS and
    counted (bounded to 1 % of the model).
    """
    import open3d as o3d

    from fringescan.processing.meshing import (
        Mesh,
        compare_meshes,
        fuse_views,
        mesh_properties,
        poisson_mesh,
    )

    root, views, _, result = bunny
    rel = np.stack([relative(result.poses, i) for i in range(6)])
    pts, nrm, _ = fuse_views(views, rel)
    mesh, _ = poisson_mesh(pts, nrm, depth=8, density_quantile=0.02)
    ref = Mesh.from_open3d(o3d.io.read_triangle_mesh(str(root / "reconstruction" /
                                                         "bun_zipper.ply")))
    ref.vertices *= 1000.0  # metres -> mm
    res = compare_meshes(mesh.vertices, ref, max_distance_mm=5.0)
    props = mesh_properties(mesh)
    print(f"\nbunny mesh: {props['triangles']} triangles, watertight {props['watertight']}, "
          f"RMS {res['rms_mm']:.3f} mm, p95 {res['p95_mm']:.3f} mm, "
          f"excluded {res['n_excluded']}")
    assert props["watertight"]
    assert res["rms_mm"] <= 0.5
    assert res["n_excluded"] <= 0.01 * len(mesh.vertices)
