"""Views placed by hand (no turntable prior): global registration seeds the refinement."""

from __future__ import annotations

import numpy as np

from fringescan.devices.virtual import load_mesh
from fringescan.processing.registration import (
    ViewCloud,
    axis_rotation,
    pose_difference,
    register_views,
)


def test_two_hand_placed_views_register_from_identity_priors():
    """Two partial views of the bunny related by a 40 degree turn about a tilted axis and a
    60 mm shift, started from identity: the prior check fails, FPFH + RANSAC finds the pose
    and ICP refines it. Noise-free samples of the same surface: the pose error is limited by
    the 1 mm voxel sampling, ~0.1 deg; bound 0.5 deg and 1 mm as the issue's per-view limit.
    """
    mesh = load_mesh("bunny")
    mesh.compute_triangle_normals()
    v = np.asarray(mesh.vertices)
    tri = np.asarray(mesh.triangles)
    tn = np.asarray(mesh.triangle_normals)
    # 60k points sampled uniformly by area with a seeded generator (deterministic)
    rng = np.random.default_rng(0)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]],
                                         v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    k = rng.choice(len(tri), 60000, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(60000)), rng.random(60000)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, v[tri[k]])
    nrm = tn[k]
    a_dir = np.array([0.0, 0.0, -1.0])  # view A looks along +z: keeps points facing -z
    view_a = (nrm @ a_dir) > 0.2
    R = axis_rotation([0.3, -1.0, 0.2], 40.0)
    b_dir = R @ a_dir
    view_b = (nrm @ b_dir) > 0.2
    shift = np.array([60.0, -10.0, 25.0])
    # view B's points in its own frame: X_b = R^T (X - shift)... the truth maps B -> A frame
    xb = (pts[view_b] - shift) @ R
    nb = nrm[view_b] @ R
    clouds = [ViewCloud(pts[view_a], nrm[view_a], name="A"), ViewCloud(xb, nb, name="B")]
    prior = np.repeat(np.eye(4)[None], 2, axis=0)
    res = register_views(clouds, prior, voxel_mm=1.0, rng=0)
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = R, shift
    deg, mm = pose_difference(res.poses[1], truth)
    assert res.diagnostics[1]["initialisation"] == "global"
    assert deg < 0.5 and mm < 1.0, (deg, mm)
