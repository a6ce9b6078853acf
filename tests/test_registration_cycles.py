"""The consistency check of the view graph (cycle residuals) and wrong priors, on known poses.

Fast: ``check_cycles`` gets exact relative transforms of a ring of views plus
wrong ones, so which edge is wrong is known; ``register_views`` gets six
half-views of the bunny with one view's turntable angle wrong by 150 degrees
(a mislabelled view).
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.processing.registration import (
    ViewCloud,
    axis_rotation,
    check_cycles,
    pose_difference,
    register_views,
    turntable_poses,
)


def _ring(n=6, step=40.0, noise_deg=0.05, rng=None):
    """Poses of n views on a turntable, all pairs within 100 deg as edges with ICP-like noise."""
    rng = np.random.default_rng(rng)
    T = []
    for i in range(n):
        M = np.eye(4)
        M[:3, :3] = axis_rotation([0, -1, 0], -step * i)
        M[:3, 3] = [0, 0, 600] - M[:3, :3] @ [0, 0, 600]
        T.append(M)
    edges = []
    for t in range(n):
        for s in range(t + 1, n):
            if pose_difference(T[s], T[t])[0] > 100:
                continue
            N = np.eye(4)
            N[:3, :3] = axis_rotation(rng.normal(size=3), noise_deg)
            edges.append(dict(s=s, t=t, E=N @ np.linalg.inv(T[t]) @ T[s], overlap=0.5,
                              rmse=0.3))
    pts = [np.random.default_rng(i).uniform(-50, 50, (200, 3)) + [0, 0, 600] for i in range(n)]
    return T, edges, pts


def _wrong(E, deg):
    W = np.eye(4)
    W[:3, :3] = axis_rotation([0, 1, 0.3], deg)
    return W @ E


@pytest.mark.parametrize("overlap", [0.95, 0.05])  # in the spanning tree, or closing a cycle
def test_a_wrong_edge_is_rejected_wherever_it_sits(overlap):
    """One edge turned 30 deg: rejected (named, with the cycles it fails), poses exact.

    The noise of 0.05 deg per edge sums to well under the 2 deg tolerance round a cycle
    of <= 4 edges; the wrong edge is 30 deg off in every cycle through it.
    """
    T, edges, pts = _ring(rng=0)
    k = next(i for i, e in enumerate(edges) if (e["s"], e["t"]) == (2, 1))
    edges[k]["E"] = _wrong(edges[k]["E"], 30.0)
    edges[k]["overlap"] = overlap
    r = check_cycles(edges, pts, [f"v{i}" for i in range(6)])
    assert [(x["source"], x["target"]) for x in r["rejected"]] == [(2, 1)]
    assert r["rejected"][0]["reason"].startswith("the alignment of v2 with v1")
    assert "contradicts" in r["rejected"][0]["reason"]
    assert len(r["edges"]) == len(edges) - 1
    for i in range(6):
        truth = np.linalg.inv(T[r["reference"]]) @ T[i]
        assert pose_difference(truth, r["poses"][i])[0] < 0.5
    assert r["loop_deg"] < 2.0


def test_two_wrong_edges_and_a_bridge():
    """Two wrong edges both go; a view hanging on one edge is placed but not on any cycle.

    30-degree steps, so every view has three edges or more: a view with two edges, one
    wrong, sits on one cycle that cannot say which of the two is wrong (either may go;
    the view then rests on one unchecked edge, which register_views warns about).
    """
    T, edges, pts = _ring(step=30.0, rng=1)
    for pair, deg in (((3, 2), 25.0), ((5, 3), -40.0)):
        k = next(i for i, e in enumerate(edges) if (e["s"], e["t"]) == pair)
        edges[k]["E"] = _wrong(edges[k]["E"], deg)
    # a seventh view tied to view 0 alone
    E = np.eye(4)
    E[:3, 3] = [5.0, 0, 0]
    edges.append(dict(s=6, t=0, E=E, overlap=0.4, rmse=0.3))
    pts.append(pts[0])
    r = check_cycles(edges, pts, [f"v{i}" for i in range(7)])
    assert sorted((x["source"], x["target"]) for x in r["rejected"]) == [(3, 2), (5, 3)]
    bridge = next(k for k, e in enumerate(r["edges"]) if e["s"] == 6)
    assert bridge in r["tree"] and bridge not in r["in_cycle"]
    assert 6 in r["poses"]


def _bunny_views(angles):
    """Half-views of the bunny (points facing the camera at the origin) on a turntable, mm."""
    from fringescan.devices.virtual import load_mesh

    mesh = load_mesh("bunny")
    mesh.compute_triangle_normals()
    v, tri = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    tn = np.asarray(mesh.triangle_normals)
    rng = np.random.default_rng(0)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]],
                                         v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    k = rng.choice(len(tri), 60000, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(60000)), rng.random(60000)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, v[tri[k]])
    c = np.array([0.0, 0.0, 600.0])
    views = []
    for a in angles:
        R = axis_rotation([0, -1, 0], a)
        x, n = pts @ R.T + c, tn[k] @ R.T
        facing = np.sum(n * x, axis=1) < -0.2 * np.linalg.norm(x, axis=1)
        views.append(ViewCloud(x[facing], n[facing], name=f"view {a:g}"))
    return views, c


@pytest.mark.slow
def test_a_mislabelled_view_is_placed_right_and_named():
    """View 2 is really at 120 deg but labelled 270: placed within 0.5 deg, warned by name.

    Its prior puts it 150 deg from the truth, so its true neighbours look "far"
    by prior; it ends with fewer than two pairs, is tried globally with every
    view, and the cycle check keeps the consistent alignments. Noise-free
    samples at 2 mm voxels: ~0.1 deg (test_registration_global.py); bound the
    issue's 0.5 deg.
    """
    true_angles = [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    views, c = _bunny_views(true_angles)
    labels = list(true_angles)
    labels[2] = 270.0
    res = register_views(views, turntable_poses(labels, c, [0, -1, 0]), voxel_mm=2.0)
    truth = turntable_poses(true_angles, c, [0, -1, 0])
    errs = [pose_difference(t, p)[0] for t, p in zip(truth, res.poses, strict=True)]
    d = res.diagnostics[2]
    print(f"\nmislabelled: errors {np.round(errs, 3).tolist()}, view 2: {d['warnings']}, "
          f"rejected {[r['reason'] for r in res.rejected_edges]}")
    for e, x in zip(errs, res.diagnostics, strict=True):
        # never merged more than 2 deg wrong without a flag
        assert e <= 2.0 or not x["merged"] or x["warnings"]
    assert d["merged"] and errs[2] <= 0.5
    assert any(w.startswith("view 120 was registered 150.") for w in d["warnings"])
    assert "view 120" in res.flagged
