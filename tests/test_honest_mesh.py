"""Honest surfaces (issue 12, item 2): measured/filled flags, manifold hole filling, inner
shells, a watertight figure that agrees with trimesh, and area-uniform mesh comparison.

Every truth here is analytic: spheres, caps, planar polygons."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from fringescan.processing.meshing import (
    Mesh,
    compare_meshes,
    fill_holes,
    fill_holes_fan,
    filled_report,
    flag_filled,
    mesh_properties,
    poisson_mesh,
    remove_inner_shells,
    sample_surface,
    surface_distance,
)

R = 25.0  # mm


def _sphere(radius: float = R, resolution: int = 40) -> Mesh:
    return Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(radius, resolution))


def _trimesh_watertight(mesh: Mesh) -> bool:
    """The independent check of the issue: trimesh after merging vertices."""
    import trimesh

    return bool(trimesh.Trimesh(mesh.vertices, mesh.triangles, process=True).is_watertight)


def _non_manifold_edges(f: np.ndarray) -> int:
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, c = np.unique(e, axis=0, return_counts=True)
    return int(np.sum(c > 2))


def _cut_cap(mesh: Mesh, z0: float) -> Mesh:
    """The sphere without the triangles that have a vertex below z0 (a hole at the bottom)."""
    keep = ~np.any(mesh.vertices[mesh.triangles][:, :, 2] < z0, axis=1)
    return Mesh(mesh.vertices, mesh.triangles[keep])


def test_fill_holes_a_planar_loop_with_its_polygon_area():
    """The hole of a sphere cut along a latitude is a planar polygon (the vertices of one
    ring): every triangulation of it that adds no vertex has the polygon's area exactly, so
    the minimum-area fill must equal (n/2) r^2 sin(2 pi / n) (to float rounding), stay
    manifold and close the mesh by both our count and trimesh's."""
    s = _sphere(R, 20)
    z = np.unique(np.round(s.vertices[:, 2], 9))
    z0 = 0.5 * (z[1] + z[2])  # between the first and second rings above the south pole
    cut = _cut_cap(s, z0)
    assert not mesh_properties(cut)["watertight"]
    f, filled, left = fill_holes(cut.vertices, cut.triangles)
    out = Mesh(cut.vertices, f, triangle_filled=filled)
    ring = cut.vertices[np.unique(cut.triangles)]
    ring = ring[np.isclose(ring[:, 2], z[2])]
    n, r = len(ring), float(np.hypot(ring[0, 0], ring[0, 1]))
    area = filled_report(Mesh(out.vertices, f, triangle_filled=filled, vertex_filled=np.zeros(
        len(out.vertices), bool)))["filled_area_mm2"]
    assert left == [] and filled.sum() == n - 2
    assert area == pytest.approx(n / 2 * r**2 * np.sin(2 * np.pi / n), rel=1e-9)
    props = mesh_properties(out)
    assert props["watertight"] and props["non_manifold_edges"] == 0
    assert _trimesh_watertight(out)
    assert props["volume_mm3"] > 0  # wound with the loop's triangles (outwards)


def test_fill_holes_two_holes_touching_at_a_vertex_stay_manifold():
    """Two triangular holes that share one vertex b (two non-adjacent triangles of b's fan
    removed). The boundary walk can pass b twice; the minimum-area filler splits it into two
    simple loops and puts each triangle back (an edge count of two everywhere), where one
    fan around the whole walk puts four triangles on the spoke to b (non-manifold)."""
    s = _sphere(R, 20)
    v, f = s.vertices, s.triangles
    b = int(np.flatnonzero(np.abs(v[:, 2]) < 1e-9)[0])
    fan = np.flatnonzero(np.any(f == b, axis=1))
    t0 = fan[0]
    t1 = next(t for t in fan[1:] if len(set(f[t]) & set(f[t0])) == 1)  # shares only b
    holey = Mesh(v, np.delete(f, [t0, t1], axis=0))
    f2, filled, left = fill_holes(holey.vertices, holey.triangles)
    out = Mesh(holey.vertices, f2)
    assert left == [] and filled.sum() == 2
    assert _non_manifold_edges(f2) == 0 and mesh_properties(out)["watertight"]
    assert _trimesh_watertight(out)
    assert sorted(map(sorted, f2[filled].tolist())) == sorted(map(sorted, f[[t0, t1]].tolist()))


def test_fill_holes_leaves_a_large_hole_open_and_reports_it():
    s = _sphere(R, 40)
    cut = _cut_cap(s, -0.5 * R)
    f, filled, left = fill_holes(cut.vertices, cut.triangles, max_edges=10)
    assert not filled.any() and len(left) == 1
    assert left[0]["edges"] > 10 and "more than 10 edges" in left[0]["reason"]
    # the perimeter of the hole: the ring at the cut, 2 pi r within the chord deficit
    r = np.sqrt(R**2 - (0.5 * R) ** 2)
    assert left[0]["perimeter_mm"] == pytest.approx(2 * np.pi * r, rel=0.05)


def test_remove_inner_shells():
    """An inverted shell inside (negative volume) and an upright one enclosed by the outer
    sphere are removed, with their volumes; a second sphere beside the first is kept."""
    big, small = _sphere(R, 20), _sphere(5.0, 8)
    nb = len(big.vertices)
    inverted = Mesh(np.vstack([big.vertices, small.vertices]),
                    np.vstack([big.triangles, small.triangles[:, ::-1] + nb]))
    out, removed = remove_inner_shells(inverted)
    assert len(out.triangles) == len(big.triangles) and len(removed) == 1
    assert removed[0]["volume_mm3"] == pytest.approx(
        -mesh_properties(small)["volume_mm3"], rel=1e-9)
    enclosed = Mesh(inverted.vertices, np.vstack([big.triangles, small.triangles + nb]))
    out, removed = remove_inner_shells(enclosed)
    assert len(out.triangles) == len(big.triangles)
    assert removed[0]["reason"].startswith("enclosed by component 0")
    beside = Mesh(np.vstack([big.vertices, small.vertices + [3 * R, 0, 0]]),
                  enclosed.triangles)
    out, removed = remove_inner_shells(beside)
    assert removed == [] and len(out.triangles) == len(beside.triangles)


def test_watertight_agrees_with_trimesh():
    """Four meshes, our figure and trimesh's after merging vertices: a closed sphere; the same
    with one vertex duplicated (the surface is still closed once merged); with a hole; with a
    fin (a third triangle on an edge: non-manifold)."""
    s = _sphere(R, 12)
    dup_v = np.vstack([s.vertices, s.vertices[:1]])
    dup_f = s.triangles.copy()
    first = np.flatnonzero(np.any(dup_f == 0, axis=1))[0]
    dup_f[first][dup_f[first] == 0] = len(s.vertices)
    fin_v = np.vstack([s.vertices, [[0, 0, 2 * R]]])
    e = s.triangles[0]
    fin_f = np.vstack([s.triangles, [[e[0], e[1], len(s.vertices)]]])
    cases = {"closed": (s, True), "duplicated vertex": (Mesh(dup_v, dup_f), True),
             "hole": (Mesh(s.vertices, s.triangles[1:]), False),
             "fin": (Mesh(fin_v, fin_f), False)}
    for name, (m, want) in cases.items():
        props = mesh_properties(m)
        assert props["watertight"] is want, name
        assert _trimesh_watertight(m) is want, name
    assert mesh_properties(cases["fin"][0])["non_manifold_edges"] == 1


def test_flag_filled_against_an_exact_cap():
    """An exact sphere mesh, measured points only above z0 = -10 mm (dense: 0.3 mm apart).
    A point at polar angle phi beyond the measured edge phi0 lies 2 R sin(dphi / 2) from the
    nearest measured point, so with tolerance t the flagged area is the cap
    2 pi R^2 (1 + cos(phi0 + dphi_t)), dphi_t = 2 asin(t / 2R). Triangles straddling the limit
    are whole: the error is at most the limit circle's length times one edge length."""
    mesh = _sphere(R, 80)
    rng = np.random.default_rng(1)
    n = rng.normal(size=(200_000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = R * n[R * n[:, 2] > -10.0]
    tol = 1.0
    m = flag_filled(mesh, pts, tolerance_mm=tol)
    rep = filled_report(m)
    phi = np.arccos(-10.0 / R) + 2 * np.arcsin(tol / (2 * R))
    truth = 2 * np.pi * R**2 * (1 + np.cos(phi))
    edge = np.median(np.linalg.norm(mesh.vertices[mesh.triangles[:, 0]]
                                    - mesh.vertices[mesh.triangles[:, 1]], axis=1))
    assert abs(rep["filled_area_mm2"] - truth) <= 2 * np.pi * R * np.sin(phi) * edge
    # every vertex's distance is its distance to the nearest measured point (KD-tree)
    below = m.vertices[:, 2] < -12.0
    assert np.all(m.vertex_filled[below]) and not np.any(m.vertex_filled[m.vertices[:, 2] > -9])
    assert m.vertex_distance_mm.max() == pytest.approx(
        np.min(np.linalg.norm(pts - [0, 0, -R], axis=1)), abs=0.6)  # the pole vertex: ~0.5 mm


def test_poisson_mesh_flags_the_surface_it_invents():
    """Oriented samples of a sphere above z = -10 mm only: Poisson closes the bottom. The
    result must be watertight by both checks; the filled area is at least the least surface
    that spans the unseen boundary circle (radius a = sqrt(R^2 - 100)), the flat disk pi a^2,
    less the band within the tolerance t of the edge (2 pi a t); the measured area is the
    sphere's above the edge, 2 pi R (R + 10), within that band and the area between the
    facets and the sphere (the cell 0.43 mm on a 25 mm radius: < 2 %)."""
    rng = np.random.default_rng(0)
    n = rng.normal(size=(30_000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] > -10.0 / R]
    mesh, dens, rep = poisson_mesh(R * n, n, depth=7, return_report=True)
    props = mesh_properties(mesh)
    assert props["watertight"] and _trimesh_watertight(mesh)
    assert props["non_manifold_edges"] == 0 and rep["inner_shells_removed"] == []
    fr = filled_report(mesh)
    a = np.sqrt(R**2 - 10.0**2)
    band = 2 * np.pi * a * rep["tolerance_mm"]
    assert fr["filled_area_mm2"] >= np.pi * a**2 - band
    measured = props["area_mm2"] - fr["filled_area_mm2"]
    assert abs(measured - 2 * np.pi * R * (R + 10)) <= band + 0.02 * 2 * np.pi * R * (R + 10)
    # and the measured part is measured: vertices well above the edge are not flagged
    top = mesh.vertices[:, 2] > 0
    assert not mesh.vertex_filled[top].any()
    assert len(dens) == len(mesh.vertices)


def test_area_sampling_sees_a_flat_fan_that_vertices_hide():
    """A sphere whose bottom cap (below z = -15 mm) is replaced by a fan around one centre
    vertex: every vertex but the centre lies on the sphere, so the vertex figure is ~0, while
    area sampling finds the fan's departure from the sphere (up to the cap's sagitta,
    R - 15 = 10 mm). Both directions are reported; the reverse (sphere to mesh) sees it too."""
    s = _sphere(R, 60)
    cut = _cut_cap(s, -15.0)
    z_ring = cut.vertices[np.unique(cut.triangles), 2].min()  # the hole's edge, >= -15 mm
    v, f = fill_holes_fan(cut.vertices, cut.triangles)
    fan = Mesh(v, f)
    verts = compare_meshes(fan.vertices[:-1], s)  # the centre vertex is the only one off
    assert verts["p95_mm"] < 0.05
    r = surface_distance(fan, s, 40_000, rng=3)
    # the fan covers pi a^2 with a ~ sqrt(R^2 - 15^2) = 20 of the ~8000 mm^2 surface (~16 %):
    # a p95 of a few mm, and at most the cap's sagitta R - |z_ring| (+ the facets' 0.03 mm)
    assert r["mesh_to_reference"]["p95_mm"] > 1.0
    assert r["mesh_to_reference"]["max_mm"] <= R + z_ring + 0.05
    assert r["reference_to_mesh"]["max_mm"] > 5.0  # the sphere's pole is ~10 mm off the fan


def test_surface_distance_between_concentric_spheres():
    """Spheres of R and R + 0.5 mm: every distance is 0.5 mm in both directions, signed + from
    the outer to the inner (outside it) and - from the inner to the outer, within the facet
    sagitta R (1 - cos(pi / res)) of the 80-segment meshes (0.02 mm)."""
    inner, outer = _sphere(R, 80), _sphere(R + 0.5, 80)
    r = surface_distance(outer, inner, 5000, rng=0, within_mm=0.6)
    sag = (R + 0.5) * (1 - np.cos(np.pi / 80))
    assert r["mesh_to_reference"]["mean_mm"] == pytest.approx(0.5, abs=sag)
    assert r["reference_to_mesh"]["mean_mm"] == pytest.approx(-0.5, abs=sag)
    assert r["rms_mm"] == pytest.approx(0.5, abs=sag)
    assert r["mesh_to_reference"]["share_within"] == 1.0


def test_sample_surface_is_uniform_by_area():
    """Two triangles of area 1 and 3: a quarter of the samples on the first, within
    3 binomial sigmas sqrt(n p (1 - p)) / n = 0.004 at n = 40000."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [10, 0, 0], [13, 0, 0], [10, 2, 0]], float)
    m = Mesh(v, np.array([[0, 1, 2], [3, 4, 5]]))
    p = sample_surface(m, 40_000, rng=0)
    assert np.mean(p[:, 0] < 5) == pytest.approx(0.25, abs=3 * np.sqrt(0.25 * 0.75 / 40_000))
    with pytest.raises(ValueError, match="no triangles"):
        sample_surface(Mesh(v, np.zeros((0, 3), int)), 10)


def _cloud_session(root, bands, seed):
    """A point-cloud session (no calibration, no axis) of the rig's bunny in its own
    coordinates (up = -y) shifted to 300 mm in front of the sensor: one view per band
    (lo, hi) of the height -y, 8000 points sampled by area with their triangle normals,
    identity poses. Returns the height of the bunny."""
    from fringescan.devices.virtual import load_mesh

    root.mkdir()
    gt = load_mesh("bunny")
    gt.compute_triangle_normals()
    o3d.utility.random.seed(seed)
    pc = gt.sample_points_uniformly(number_of_points=60_000, use_triangle_normal=True)
    p, n = np.asarray(pc.points), np.asarray(pc.normals)
    h = -p[:, 1] - (-p[:, 1]).min()
    entries = []
    for i, (lo, hi) in enumerate(bands):
        k = np.flatnonzero((h >= lo * h.max()) & (h <= hi * h.max()))[:8000]
        v = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[k] + [0, 0, 300.0]))
        v.normals = o3d.utility.Vector3dVector(n[k])
        o3d.io.write_point_cloud(str(root / f"v{i}.ply"), v)
        entries.append({"index": i, "cloud": f"v{i}.ply", "pose": np.eye(4).tolist()})
    (root / "session.json").write_text(json.dumps(
        {"format": "fringescan-session", "version": 1, "calibration": None, "views": entries}))
    return float(h.max())


@pytest.mark.slow
def test_mesh_mostly_invented_is_refused_and_the_fallback_frame_is_stated(tmp_path, capsys):
    """Two views of a thin ring of the bunny (a tenth of its height at the middle) leave most
    of the closed surface invented (Poisson caps the ring's two open ends):
    `fringescan mesh` refuses with one line and exit 2, writing nothing. Two overlapping
    halves mesh; with no turntable axis the export states its fallback frame (view 0's -y up,
    through the measured centroid), warns on stderr, and in it the bunny stands on z = 0 (the
    lowest measured vertex, within the measured tolerance of a point) with its height along
    +Z (the sampled height, within the tolerance and half a 1.1 * 170 / 64 = 2.9 mm cell)."""
    from fringescan.app.cli import main

    bad = tmp_path / "bad"
    _cloud_session(bad, [(0.45, 0.55), (0.47, 0.57)], 1)
    assert main(["stitch", str(bad), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["mesh", str(bad), "--depth", "6"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: ") and err.count("\n") == 1
    assert "the views do not cover the object" in err and "nothing was written" in err
    assert not (bad / "model" / "mesh.ply").exists()

    good = tmp_path / "good"
    height = _cloud_session(good, [(0.0, 0.6), (0.4, 1.0)], 2)
    assert main(["stitch", str(good), "--quiet"]) == 0
    assert main(["mesh", str(good), "--depth", "6"]) == 0
    info = json.loads((good / "model" / "mesh.json").read_text())
    assert info["watertight"]
    capsys.readouterr()
    assert main(["export", str(good), "--format", "stl", "--output",
                 str(tmp_path / "g.stl")]) == 0
    cap = capsys.readouterr()
    assert "warning: no turntable axis is known" in cap.err
    side = json.loads((tmp_path / "g.stl.json").read_text())
    assert side["extra"]["frame"]["description"].startswith("fallback object frame")
    import trimesh

    v = trimesh.load(tmp_path / "g.stl").vertices
    tol = info["measured_tolerance_mm"]
    assert -tol <= v[:, 2].min() <= 1e-3
    assert v[:, 2].max() == pytest.approx(height, abs=tol + 1.5)
