"""Tests for fringescan.processing.section against analytic sections of spheres, cylinders, boxes.

Tolerances come from the tessellation, never from tuning:

- Points of a triangle whose vertices ``a_i`` lie on a sphere of radius R (centre 0) obey
  ``|sum w_i a_i|^2 = R^2 - sum_{i<j} w_i w_j |a_i - a_j|^2`` (expand with
  ``a_i . a_j = R^2 - |a_i - a_j|^2 / 2``). A section endpoint lies on an edge (two weights
  ``w, 1 - w``), so ``R^2 - e^2 / 4 <= |p|^2 <= R^2`` with ``e`` the longest edge: the chord's
  sagitta. In the plane at distance ``d`` from the centre, ``rho^2 = |p|^2 - d^2``, hence
  ``r^2 - e^2 / 4 <= rho^2 <= r^2`` with ``r^2 = R^2 - d^2``.
- A UV sphere's quads are planar isosceles trapezoids, so the mesh is a convex polyhedron
  (asserted below). Its section is a convex polygon lying in the disk of radius r (every point
  is inside the sphere), so its perimeter is at most ``2 pi r``; it contains the section of the
  inscribed ball (radius ``h`` = the smallest distance from the centre to a face plane), so the
  perimeter is at least ``2 pi sqrt(h^2 - d^2)``.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.processing.section import (
    Section,
    cloud_section,
    merge_sections,
    mesh_section,
    plane_basis,
)

# Floating-point slack for quantities of ~50..130 mm computed in a handful of float64 operations.
EPS = 1e-9


def uv_sphere(radius: float, n_lon: int, n_lat: int, center=(0.0, 0.0, 0.0)):
    """A UV sphere with outward triangles: ``n_lat - 1`` rings of ``n_lon`` vertices and 2 poles."""
    phi = np.pi * np.arange(1, n_lat) / n_lat  # polar angle of the rings
    theta = 2 * np.pi * np.arange(n_lon) / n_lon
    ring = np.stack([np.sin(phi)[:, None] * np.cos(theta), np.sin(phi)[:, None] * np.sin(theta),
                     np.cos(phi)[:, None] * np.ones(n_lon)], axis=-1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]) * radius + np.asarray(center)
    south = len(v) - 1
    j = np.arange(n_lon)
    j1 = (j + 1) % n_lon
    faces = [np.stack([np.zeros(n_lon, int), 1 + j, 1 + j1], 1)]
    for k in range(n_lat - 2):
        a, b = 1 + k * n_lon, 1 + (k + 1) * n_lon
        faces += [np.stack([a + j, b + j, b + j1], 1), np.stack([a + j, b + j1, a + j1], 1)]
    last = 1 + (n_lat - 2) * n_lon
    faces.append(np.stack([np.full(n_lon, south), last + j1, last + j], 1))
    f = np.concatenate(faces)
    return v, f


def longest_edge(v, f) -> float:
    e = v[f] - v[np.roll(f, 1, axis=1)]
    return float(np.linalg.norm(e, axis=-1).max())


def face_planes(v, f):
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return nrm, np.einsum("ij,ij->i", nrm, v[f[:, 0]])


def box(lo, hi):
    """Axis-aligned box, outward triangles (as scripts/make_meshes.py builds it)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)])
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    f = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
    nrm, off = face_planes(c, f)
    centre = (lo + hi) / 2
    flip = np.einsum("ij,ij->i", nrm, c[f].mean(axis=1) - centre) < 0
    f[flip] = f[flip][:, ::-1]
    return c, f


def signed_area(uv):
    return 0.5 * float(np.sum(uv[:-1, 0] * uv[1:, 1] - uv[1:, 0] * uv[:-1, 1]))


# --- plane basis -----------------------------------------------------------------------------


@pytest.mark.parametrize("normal", [[0, 0, 1], [0, 0, -3], [1, 0, 0], [0, 1, 0], [0, -1e-5, 1],
                                    [0.3, -0.7, 0.2], [1e-4, 1, 1e-5]])
def test_plane_basis_is_orthonormal_and_deterministic(normal):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u, v = plane_basis(normal)
    for w in (u, v):
        assert abs(np.linalg.norm(w) - 1) < 1e-12 and abs(w @ n) < 1e-12
    assert abs(u @ v) < 1e-12
    # u x v = -n: the profile is seen looking along +n, u right and v up
    assert np.allclose(np.cross(u, v), -n, atol=1e-12)
    u2, v2 = plane_basis(list(normal))
    assert np.array_equal(u, u2) and np.array_equal(v, v2)


def test_plane_basis_up_direction():
    # default: -y is up (camera frame), so a z normal gives the camera's image axes
    u, v = plane_basis([0, 0, 1])
    assert u.tolist() == [1.0, 0.0, 0.0] and v.tolist() == [0.0, -1.0, 0.0]
    # along y, +z is up and x still right (the viewport's top view)
    u, v = plane_basis([0, 1, 0])
    assert np.allclose(u, [1, 0, 0]) and np.allclose(v, [0, 0, 1])
    # an explicit up is projected onto the plane
    u, v = plane_basis([1, 0, 0], up=[1, 0, 2])
    assert np.allclose(v, [0, 0, 1]) and np.allclose(u, [0, -1, 0])  # u = n x v
    with pytest.raises(ValueError, match="parallel"):
        plane_basis([0, 0, 1], up=[0, 0, -2])


# --- mesh sections: spheres ------------------------------------------------------------------


def test_uv_sphere_fixture_is_convex():
    # the perimeter bounds in the module docstring need a convex polyhedron
    v, f = uv_sphere(50.0, 48, 24)
    nrm, off = face_planes(v, f)
    assert np.all(nrm @ v.T - off[:, None] <= 1e-9)
    assert np.all(off > 0)  # outward: the centre is behind every face


@pytest.mark.parametrize("n_lon, n_lat", [(32, 16), (96, 48), (256, 128)])
@pytest.mark.parametrize("normal, d", [([0, 0, 1], 0.0), ([0, 0, 1], 17.3), ([1, 0, 0], -31.0),
                                       ([0.3, -0.5, 0.81], 25.0), ([0.2, 0.1, -1], 41.0)])
def test_sphere_section_is_a_circle_within_the_tessellation_bounds(n_lon, n_lat, normal, d):
    R = 50.0
    c = np.array([3.0, -7.0, 1100.0])
    v, f = uv_sphere(R, n_lon, n_lat, c)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    origin = c + d * n + 13.0 * plane_basis(n)[0]  # any point of the plane
    s = mesh_section(v, f, origin, normal)
    assert s.kind == "mesh" and s.n_segments > 0
    assert np.isfinite(s.segments).all() and np.isfinite(s.uv).all()
    r2 = R**2 - d**2
    e = longest_edge(v, f)
    # every endpoint lies on the plane and between the chord-sagitta bound and the circle
    assert np.abs((s.segments - origin) @ n).max() < EPS
    foot = c + d * n  # the circle's centre
    rho2 = np.sum((s.segments - foot) ** 2, axis=-1) - ((s.segments - foot) @ n) ** 2
    assert rho2.max() <= r2 + EPS and rho2.min() >= r2 - e**2 / 4 - EPS
    # the plane coordinates are those of the points (origin at `origin`)
    assert np.allclose(s.uv, s.to_plane(s.points), atol=1e-12)
    assert np.allclose(s.to_world(s.uv), s.points, atol=1e-9)
    # one closed, clockwise (in u, v) polyline, whose length brackets 2 pi r
    lines = s.polylines(plane=True)
    assert len(lines) == 1
    line = lines[0]
    assert np.array_equal(line[0], line[-1]) and len(line) == s.n_segments + 1 == s.n_points + 1
    assert signed_area(line) < 0
    nrm, off = face_planes(v, f)
    h = float((off - nrm @ c).min())  # inscribed ball radius
    L = s.length_mm()
    assert 2 * np.pi * np.sqrt(h**2 - d**2) - EPS <= L <= 2 * np.pi * np.sqrt(r2) + EPS
    assert L == pytest.approx(float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum()),
                              rel=1e-12)
    # extent: the polygon fits in the 2r square and covers the inscribed disk
    w, ht = s.extent_mm()
    assert 2 * np.sqrt(h**2 - d**2) - EPS <= min(w, ht) <= max(w, ht) <= 2 * np.sqrt(r2) + EPS


def test_sphere_section_length_converges_as_the_tessellation_refines():
    # the bracket of the previous test shrinks with the edge length; the error stays inside it
    R, d = 50.0, 20.0
    r = np.sqrt(R**2 - d**2)
    errors = []
    for n in (16, 64, 256):
        v, f = uv_sphere(R, 2 * n, n)
        n_hat = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
        s = mesh_section(v, f, d * n_hat, n_hat)
        errors.append(2 * np.pi * r - s.length_mm())
        nrm, off = face_planes(v, f)
        assert 0 <= errors[-1] <= 2 * np.pi * (r - np.sqrt(off.min() ** 2 - d**2)) + EPS
    assert errors[2] < errors[1] < errors[0] and errors[2] < 1e-2


def test_two_spheres_give_two_closed_polylines():
    v1, f1 = uv_sphere(30.0, 40, 20, (-50.0, 0, 0))
    v2, f2 = uv_sphere(20.0, 40, 20, (60.0, 5.0, 0))
    v, f = np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])
    s = mesh_section(v, f, [0, 0, 5.0], [0, 0, 1])
    lines = s.polylines()
    assert len(lines) == 2
    for line in lines:
        assert np.array_equal(line[0], line[-1])
    centres = sorted(float(line[:-1, 0].mean()) for line in lines)
    assert abs(centres[0] + 50) < 1.0 and abs(centres[1] - 60) < 1.0
    assert sum(len(line) - 1 for line in lines) == s.n_segments


def test_unwelded_mesh_chains_the_same():
    # an STL-like mesh: every triangle has its own copies of the vertices
    v, f = uv_sphere(50.0, 64, 32)
    vu, fu = v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3)
    n = np.array([0.2, -0.4, 1.0])
    a, b = mesh_section(v, f, [0, 0, 12.0], n), mesh_section(vu, fu, [0, 0, 12.0], n)
    assert b.n_segments == a.n_segments and b.n_points == a.n_points
    assert b.length_mm() == pytest.approx(a.length_mm(), rel=1e-12)
    lines = b.polylines()
    assert len(lines) == 1 and np.array_equal(lines[0][0], lines[0][-1])


# --- planes through vertices, edges and faces -----------------------------------------------


def test_plane_through_a_ring_of_vertices_gives_the_ring_exactly():
    R, n_lon, n_lat = 50.0, 36, 18
    v, f = uv_sphere(R, n_lon, n_lat)
    ring_z = R * np.cos(np.pi * np.arange(1, n_lat) / n_lat)
    for k in (8, 3, 14):  # the equator (z = 0 up to rounding) and two other latitudes
        z = ring_z[k]
        s = mesh_section(v, f, [0, 0, z], [0, 0, 1])
        ring = v[1 + k * n_lon: 1 + (k + 1) * n_lon]
        # the section is the ring polygon: its vertices, one segment per ring edge, no slivers
        assert s.n_segments == n_lon and s.n_points == n_lon
        assert np.isfinite(s.segments).all()
        assert {tuple(p) for p in s.points} == {tuple(p) for p in ring}
        chord = 2 * R * np.sin(np.pi * (k + 1) / n_lat) * np.sin(np.pi / n_lon)
        assert s.length_mm() == pytest.approx(n_lon * chord, rel=1e-12)
        lines = s.polylines()
        assert len(lines) == 1 and len(lines[0]) == n_lon + 1


def test_plane_through_a_rotated_ring_snaps_onto_its_vertices():
    # rotated, the ring's vertices miss the plane by rounding errors (~1e-14 mm) of either sign;
    # they count as on it, so the section is still the ring polygon, without slivers
    R, n_lon, n_lat, k = 50.0, 36, 18, 5
    v, f = uv_sphere(R, n_lon, n_lat)
    a, b = 0.7, -1.1
    Q = (np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
         @ np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]]))
    c = np.array([10.0, -20.0, 1100.0])
    vr = v @ Q.T + c
    z = R * np.cos(np.pi * (k + 1) / n_lat)
    s = mesh_section(vr, f, Q @ [0, 0, z] + c, Q @ [0, 0, 1.0])
    ring = vr[1 + k * n_lon: 1 + (k + 1) * n_lon]
    assert s.n_segments == n_lon and s.n_points == n_lon
    assert {tuple(p) for p in s.points.tolist()} == {tuple(p) for p in ring.tolist()}


def test_edge_in_the_plane_is_reported_once():
    # a tent: two triangles below z = 0 sharing the ridge A B, which lies in the plane; both
    # triangles report A B, the section keeps one copy (an open polyline of length 1)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, -1], [0.5, -1, -1]])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    s = mesh_section(v, f, [0, 0, 0], [0, 0, 1])
    assert s.n_segments == 1 and s.length_mm() == 1.0 and s.n_points == 2
    lines = s.polylines()
    assert len(lines) == 1 and sorted(lines[0].tolist()) == [[0, 0, 0], [1, 0, 0]]


def test_plane_through_a_vertex_only_touching_is_empty():
    # a tetrahedron whose apex (0, 0, 2) touches the plane z = 2: one point, no segment
    v = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]])
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    s = mesh_section(v, f, [0, 0, 2.0], [0, 0, 1])
    assert s.n_segments == 0 and s.n_points == 0 and s.length_mm() == 0.0
    assert s.extent_mm() == (0.0, 0.0) and s.polylines() == []
    # 1e-3 mm below the apex: a closed right triangle with legs of 1e-3 mm (the edges from the
    # apex fall 1 mm per mm)
    s = mesh_section(v, f, [0, 0, 2.0 - 1e-3], [0, 0, 1])
    assert s.n_segments == 3 and s.length_mm() == pytest.approx(1e-3 * (2 + np.sqrt(2)),
                                                                 rel=1e-9)


@pytest.mark.parametrize("z", [-10.0, 10.0, 0.0, 3.25])
def test_box_faces_in_the_plane_give_their_outline(z):
    # a 40 x 30 x 20 box: any plane z = const inside or on its faces cuts a 40 x 30 rectangle
    v, f = box([-20, -15, -10], [20, 15, 10])
    s = mesh_section(v, f, [0, 0, z], [0, 0, 1])
    assert s.length_mm() == pytest.approx(140.0, rel=1e-12)
    assert s.extent_mm() == pytest.approx((40.0, 30.0), rel=1e-12)
    lines = s.polylines()
    assert len(lines) == 1 and np.array_equal(lines[0][0], lines[0][-1])
    # the face triangles lying in the plane add no segments; the outline is 4 to 8 segments
    assert 4 <= s.n_segments <= 8
    seg = s.segments
    assert np.all(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1) > 1.0)


def test_plane_through_two_box_edges_gives_the_diagonal_rectangle():
    # x = y through the box [-a, a]^3 contains two vertical edges: rectangle 2a sqrt 2 x 2a
    a = 10.0
    v, f = box([-a] * 3, [a] * 3)
    s = mesh_section(v, f, [0, 0, 0], [1, -1, 0])
    assert s.length_mm() == pytest.approx(2 * (2 * a) + 2 * (2 * a * np.sqrt(2)), rel=1e-12)
    assert sorted(s.extent_mm()) == pytest.approx([2 * a, 2 * a * np.sqrt(2)], rel=1e-12)
    corners = {(-a, -a, -a), (-a, -a, a), (a, a, -a), (a, a, a)}
    assert corners <= {tuple(p) for p in s.points.tolist()}
    # besides the corners at most the centres of the top and bottom faces (a face diagonal
    # crossing the plane there)
    assert s.n_points <= 6
    assert len(s.polylines()) == 1


# --- the 254 mm cylinder of the virtual rig ---------------------------------------------------


def test_cylinder_cut_across_its_axis_gives_radius_127():
    pytest.importorskip("open3d")
    from fringescan.devices.virtual import load_mesh

    m = load_mesh("cylinder")  # axis along y, y in [-150, 150], 2048 side segments
    v, f = np.asarray(m.vertices), np.asarray(m.triangles)
    R, n = 127.0, 2048
    # Every section point lies on a side quad's horizontal chord between two adjacent vertical
    # edges: distance to the axis between the apothem R cos(pi/n) and R.
    lo = R * np.cos(np.pi / n)
    for origin, normal in [([0, 0, 0], [0, 1, 0]), ([5, 100, -3], [0, -1, 0]),
                           ([0, 20, 0], [0, np.cos(0.5), np.sin(0.5)])]:
        s = mesh_section(v, f, origin, normal)
        rho = np.hypot(s.segments[..., 0], s.segments[..., 2])
        assert lo - EPS <= rho.min() and rho.max() <= R + EPS
        lines = s.polylines()
        assert len(lines) == 1 and np.array_equal(lines[0][0], lines[0][-1])
    # across the axis the section is the inscribed 2048-gon: perimeter 2 n R sin(pi/n) exactly,
    # short of 2 pi R by 2 pi R (1 - sin(x)/x), x = pi/n (about 0.5 um)
    s = mesh_section(v, f, [0, 0, 0], [0, 1, 0])
    polygon = 2 * n * R * np.sin(np.pi / n)
    assert s.length_mm() == pytest.approx(polygon, rel=1e-12)
    x = np.pi / n
    assert 0 < 2 * np.pi * R - s.length_mm() <= 2 * np.pi * R * (1 - np.sin(x) / x) + EPS
    assert s.extent_mm() == pytest.approx((2 * R, 2 * R), abs=2 * (R - lo) + EPS)


# --- point clouds ------------------------------------------------------------------------------


def test_cloud_slab_section_of_points_on_a_sphere():
    rng = np.random.default_rng(7)
    R, M, d, t = 50.0, 200_000, 20.0, 1.0
    c = np.array([0.0, 0.0, 1100.0])
    x = rng.normal(size=(M, 3))
    pts = c + R * x / np.linalg.norm(x, axis=1, keepdims=True)
    n = np.array([0.3, -0.4, 0.866])
    n /= np.linalg.norm(n)
    origin = c + d * n
    s = cloud_section(pts, origin, n, t)
    assert s.kind == "cloud" and s.n_segments == 0 and s.length_mm() == 0.0
    # exactly the points of the slab, each moved onto the plane by its distance
    dist = (pts - origin) @ n
    assert np.array_equal(s.source_index, np.flatnonzero(np.abs(dist) <= t / 2))
    assert np.allclose(s.distance, dist[s.source_index], atol=1e-12)
    assert np.abs((s.points - origin) @ n).max() < EPS
    moved = np.linalg.norm(pts[s.source_index] - s.points, axis=1)
    assert moved.max() <= t / 2 + EPS
    # in-plane radius: a sphere point at height d + delta, |delta| <= t/2, has
    # rho^2 = R^2 - (d + delta)^2
    rho = np.linalg.norm(s.uv - s.to_plane(c + d * n), axis=1)
    assert rho.min() >= np.sqrt(R**2 - (d + t / 2) ** 2) - EPS
    assert rho.max() <= np.sqrt(R**2 - (d - t / 2) ** 2) + EPS
    # Archimedes: a slab of thickness t holds the fraction t / (2R) of uniform sphere points;
    # the count is binomial, checked within 5 standard deviations
    p = t / (2 * R)
    assert abs(s.n_points - M * p) < 5 * np.sqrt(M * p * (1 - p))


def test_cloud_section_ignores_nan_and_takes_organised_clouds():
    grid = np.full((4, 5, 3), np.nan)
    grid[1, 2] = [1.0, 2.0, 0.2]
    grid[3, 4] = [3.0, -1.0, -0.5]
    grid[0, 0] = [0.0, 0.0, 0.6]  # outside the 1 mm slab
    s = cloud_section(grid, [0, 0, 0], [0, 0, 1], 1.0)
    assert s.source_index.tolist() == [7, 19]
    assert s.points.tolist() == [[1.0, 2.0, 0.0], [3.0, -1.0, 0.0]]
    assert s.uv.tolist() == [[1.0, -2.0], [3.0, 1.0]]  # u = x, v = -y for a z normal
    assert s.extent_mm() == (2.0, 3.0) and s.polylines() == []


def test_nonfinite_vertices_skip_their_triangles():
    v, f = box([-1, -1, -1], [1, 1, 1])
    v = v.copy()
    v[0] = np.nan
    s = mesh_section(v, f, [0, 0, 0], [0, 0, 1])
    assert np.isfinite(s.segments).all() and 0 < s.n_segments < 8


def test_merge_sections_of_a_mesh_and_a_cloud():
    v, f = box([-20, -15, -10], [20, 15, 10])
    a = mesh_section(v, f, [0, 0, 1.0], [0, 0, 1])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, size=(1000, 3))
    b = cloud_section(pts, [0, 0, 1.0], [0, 0, 1], 2.0)
    m = merge_sections([a, b])
    assert m.kind == "mixed" and m.thickness_mm == 2.0
    assert m.n_points == a.n_points + b.n_points and m.n_segments == a.n_segments
    assert m.length_mm() == pytest.approx(140.0, rel=1e-12)  # the box's 40 x 30 outline
    assert m.uv.shape == (m.n_points, 2) and np.allclose(m.uv, m.to_plane(m.points))
    assert len(m.polylines()) == 1
    with pytest.raises(ValueError, match="one plane"):
        merge_sections([a, cloud_section(pts, [0, 0, 2.0], [0, 0, 1], 2.0)])
    with pytest.raises(ValueError, match="at least one"):
        merge_sections([])


# --- errors -------------------------------------------------------------------------------------


def test_errors_are_precise():
    v, f = box([-1, -1, -1], [1, 1, 1])
    with pytest.raises(ValueError, match="zero vector"):
        mesh_section(v, f, [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="normal must be a 3-vector"):
        mesh_section(v, f, [0, 0, 0], [0, 1])
    with pytest.raises(ValueError, match="normal must be finite"):
        plane_basis([np.nan, 0, 1])
    with pytest.raises(ValueError, match="origin must be a 3-vector"):
        cloud_section(v, [0, 0], [0, 0, 1], 1.0)
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\)"):
        mesh_section(v[:, :2], f, [0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match=r"triangles must have shape \(F, 3\)"):
        mesh_section(v, np.zeros((2, 4), int), [0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match="integer vertex indices"):
        mesh_section(v, f.astype(float), [0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match=r"indices must lie in 0\.\.7"):
        mesh_section(v, f + 1, [0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match=r"points must have shape \(M, 3\)"):
        cloud_section(np.zeros((5, 2)), [0, 0, 0], [0, 0, 1], 1.0)
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="thickness_mm must be finite and > 0"):
            cloud_section(v, [0, 0, 0], [0, 0, 1], bad)
    s = mesh_section(v, f, [0, 0, 0], [0, 0, 1])
    with pytest.raises(ValueError, match="tol_mm must be finite and > 0"):
        s.polylines(tol_mm=0.0)
    assert isinstance(s, Section)
    # an empty mesh is an empty section, not an error
    e = mesh_section(np.zeros((0, 3)), np.zeros((0, 3), int), [0, 0, 0], [0, 0, 1])
    assert e.n_segments == 0 and e.segments.shape == (0, 2, 3) and e.uv.shape == (0, 2)
