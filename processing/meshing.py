"""Fusion of registered views into one watertight triangle mesh, and mesh comparison.

Meshes are passed as :class:`Mesh` (plain arrays: vertices mm, triangles as
vertex indices, optional per-vertex normals and colours). open3d is imported
inside the functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Mesh",
    "blend_vertex_colors",
    "compare_meshes",
    "decimate_mesh",
    "fill_holes_fan",
    "fuse_views",
    "mesh_properties",
    "poisson_mesh",
    "smooth_mesh",
    "TexturedMesh",
    "texture_atlas",
]


@dataclass
class Mesh:
    """A triangle mesh as arrays.

    Attributes
    ----------
    vertices : (V, 3) float64
        Coordinates, mm.
    triangles : (F, 3) int64
        Vertex indices, counter-clockwise seen from outside.
    vertex_normals : (V, 3) float64 or None
    vertex_colors : (V, 3) float64 in [0, 1] or None
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.triangles = np.asarray(self.triangles, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"mesh vertices must be (V, 3) mm, got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"mesh triangles must be (F, 3) indices, got {self.triangles.shape}")
        if self.triangles.size and (self.triangles.min() < 0
                                    or self.triangles.max() >= len(self.vertices)):
            raise ValueError("mesh triangles index vertices that do not exist")
        for attr in ("vertex_normals", "vertex_colors"):
            v = getattr(self, attr)
            if v is not None:
                v = np.asarray(v, dtype=np.float64)
                if v.shape != self.vertices.shape:
                    raise ValueError(f"{attr} must be {self.vertices.shape}, got {v.shape}")
                setattr(self, attr, v)

    def to_open3d(self) -> Any:
        """An ``open3d.geometry.TriangleMesh`` copy."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        if self.vertex_normals is not None:
            m.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals)
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(np.clip(self.vertex_colors, 0, 1))
        return m

    @classmethod
    def from_open3d(cls, m: Any) -> Mesh:
        """From an ``open3d.geometry.TriangleMesh``."""
        return cls(np.asarray(m.vertices).copy(), np.asarray(m.triangles).copy(),
                   np.asarray(m.vertex_normals).copy() if m.has_vertex_normals() else None,
                   np.asarray(m.vertex_colors).copy() if m.has_vertex_colors() else None)


def fuse_views(clouds: Any, poses: np.ndarray, merged: Any = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Bring registered views into the object frame and concatenate them.

    Parameters
    ----------
    clouds : sequence of ViewCloud (see :mod:`fringescan.processing.registration`)
    poses : (n, 4, 4) float
        View -> object transforms.
    merged : (n,) bool, optional
        Views to use (e.g. ``[d["merged"] for d in result.diagnostics]``).

    Returns
    -------
    points : (M, 3) float64 mm
    normals : (M, 3) float64
        Rotated view normals; where a view has none they are estimated from
        its 16 nearest neighbours and oriented towards its camera.
    colors : (M, 3) float64 or None (None unless every used view has colours)

    Raises
    ------
    ValueError
        If the number of poses differs from the number of views or no view is used.

    Examples
    --------
    >>> from fringescan.processing.registration import ViewCloud
    >>> T = np.eye(4); T[0, 3] = 5
    >>> p, n, c = fuse_views([ViewCloud(np.zeros((2, 3)))], T[None])
    >>> p[:, 0].tolist(), n.shape
    ([5.0, 5.0], (2, 3))
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[0] != len(clouds):
        raise ValueError(f"need one (4, 4) pose per view: {len(clouds)} views, poses {poses.shape}")
    use = np.ones(len(clouds), bool) if merged is None else np.asarray(merged, bool)
    if not use.any():
        raise ValueError("no view is marked as merged; nothing to fuse")
    pts, nrm, col = [], [], []
    for v, T, u in zip(clouds, poses, use, strict=True):
        if not u:
            continue
        pts.append(v.points @ T[:3, :3].T + T[:3, 3])
        n = v.normals if v.normals is not None else _estimate_normals(v.points, v.viewpoint)
        nrm.append(n @ T[:3, :3].T)
        col.append(v.colors)
    normals = np.concatenate(nrm)
    colors = None if any(x is None for x in col) else np.concatenate(col)
    return np.concatenate(pts), normals, colors


def _estimate_normals(points: np.ndarray, viewpoint: Any) -> np.ndarray:
    import open3d as o3d

    if len(points) < 3:
        return np.tile([0.0, 0.0, -1.0], (len(points), 1))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    pc.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    return np.asarray(pc.normals).copy()


def fill_holes_fan(vertices: np.ndarray, triangles: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Close every boundary loop of a mesh with a fan around the loop's centroid.

    Parameters
    ----------
    vertices : (V, 3) float
    triangles : (F, 3) int

    Returns
    -------
    vertices : (V + L, 3) float64
        One centroid vertex added per loop.
    triangles : (F + B, 3) int64
        One triangle per boundary edge, wound opposite to the edge's triangle
        so the orientation stays consistent.

    Notes
    -----
    A boundary edge is a directed edge ``a -> b`` whose reverse belongs to no
    triangle; following ``a -> b -> ...`` visits each loop. Suited to the
    small, nearly planar holes left by density trimming and at the octree
    boundary; large non-planar holes get a coarse patch.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2]])
    >>> v2, f2 = fill_holes_fan(v, f)
    >>> mesh_properties(Mesh(v2, f2))["watertight"]
    True
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    present = set(map(tuple, directed.tolist()))
    boundary = [(a, b) for a, b in directed.tolist() if (b, a) not in present]
    if not boundary:
        return v, f
    nxt: dict[int, list[int]] = {}
    for a, b in boundary:
        nxt.setdefault(a, []).append(b)
    new_v, new_f = [v], [f]
    k = len(v)
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            b = outs.pop()
            if not outs:
                del nxt[cur]
            if b == start:
                break
            loop.append(b)
            cur = b
        if len(loop) < 3:
            continue
        idx = np.asarray(loop)
        new_v.append(v[idx].mean(axis=0, keepdims=True))
        a_, b_ = idx, np.roll(idx, -1)
        new_f.append(np.stack([b_, a_, np.full(len(idx), k)], axis=1))
        k += 1
    return np.concatenate(new_v), np.concatenate(new_f)


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None = None, *,
                 depth: int = 9, density_quantile: float = 0.0, scale: float = 1.1,
                 voxel_mm: float | None = None, fill_holes: bool = True,
                 n_threads: int = -1) -> tuple[Mesh, np.ndarray]:
    """Screened Poisson surface reconstruction with optional density trimming.

    Parameters
    ----------
    points, normals : (M, 3) float
        Oriented points in mm (normals pointing out of the object).
    colors : (M, 3) float in [0, 1], optional
        Interpolated onto the vertices.
    depth : int
        Octree depth: the cell is ``scale * extent / 2**depth`` (a 170 mm
        object at depth 9: 0.37 mm).
    density_quantile : float in [0, 1)
        Vertices whose density (number of samples supporting them) lies below
        this quantile are removed, with their triangles: the surface Poisson
        invents far from any sample (0: keep all).
    fill_holes : bool
        Close the holes left by trimming (and where the implicit surface met
        the octree's bounding cube) with fan triangulations, so the result is
        watertight.
    scale : float
        Bounding-cube enlargement of the octree.
    voxel_mm : float, optional
        Downsample the points to this voxel first (faster, evens the density
        where views overlap).
    n_threads : int
        Threads (-1: all).

    Returns
    -------
    mesh : Mesh
    densities : (V,) float64
        Per-vertex density of the kept vertices.

    Raises
    ------
    ValueError
        On mismatched shapes, fewer than 100 points, or parameters out of range.

    Notes
    -----
    Solves ``Laplace(chi) = div(V)`` for the indicator ``chi`` of the solid
    with the screening term that pins ``chi = 1/2`` at the samples (Kazhdan &
    Hoppe 2013) and extracts the iso-surface; the surface closes holes by
    construction (watertight when nothing is trimmed).

    References
    ----------
    M. Kazhdan, H. Hoppe, "Screened Poisson surface reconstruction", ACM TOG 32 (2013).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> n = rng.normal(size=(4000, 3)); n /= np.linalg.norm(n, axis=1, keepdims=True)
    >>> mesh, dens = poisson_mesh(20 * n, n, depth=6)
    >>> r = np.linalg.norm(mesh.vertices, axis=1)
    >>> bool(abs(r.mean() - 20) < 0.5), mesh_properties(mesh)["watertight"]
    (True, True)
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or nrm.shape != p.shape:
        raise ValueError(f"points and normals must both be (M, 3), got {p.shape} and {nrm.shape}")
    if p.shape[0] < 100:
        raise ValueError(f"Poisson reconstruction needs at least 100 points, got {p.shape[0]}")
    if not 0.0 <= density_quantile < 1.0:
        raise ValueError(f"density_quantile must lie in [0, 1), got {density_quantile}")
    if not 1 <= int(depth) <= 14:
        raise ValueError(f"depth must lie in 1..14, got {depth}")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    if colors is not None:
        c = np.asarray(colors, dtype=np.float64)
        if c.shape != p.shape:
            raise ValueError(f"colors must be {p.shape}, got {c.shape}")
        pc.colors = o3d.utility.Vector3dVector(np.clip(c, 0, 1))
    if voxel_mm:
        pc = pc.voxel_down_sample(float(voxel_mm))
        pc.normalize_normals()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        m, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=int(depth), scale=float(scale), linear_fit=False, n_threads=int(n_threads))
    dens = np.asarray(dens, dtype=np.float64)
    if density_quantile > 0:
        drop = dens < np.quantile(dens, density_quantile)
        m.remove_vertices_by_mask(drop)
        dens = dens[~drop]
    m.remove_degenerate_triangles()
    if fill_holes:
        v, f = fill_holes_fan(np.asarray(m.vertices), np.asarray(m.triangles))
        added = len(v) - len(m.vertices)
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                      o3d.utility.Vector3iVector(f.astype(np.int32)))
        dens = np.concatenate([dens, np.full(added, np.nan)])
    m.compute_vertex_normals()
    return Mesh.from_open3d(m), dens


def smooth_mesh(mesh: Mesh, iterations: int = 5, *, lam: float = 0.5, mu: float = -0.53) -> Mesh:
    """Taubin (lambda|mu) smoothing: removes high-frequency noise without shrinking.

    Parameters
    ----------
    mesh : Mesh
    iterations : int
        Pairs of (shrink, inflate) steps.
    lam, mu : float
        Step factors, ``0 < lam < -mu``; the pass band is ``k_PB = 1/lam + 1/mu``
        (0.11 for the defaults: features longer than ~9 edge lengths are kept).

    Returns
    -------
    Mesh
        Same connectivity, moved vertices, recomputed normals.

    Raises
    ------
    ValueError
        If ``iterations < 0`` or ``not 0 < lam < -mu``.

    Notes
    -----
    ``x <- x + lam L(x)`` then ``x <- x + mu L(x)`` with ``L`` the umbrella
    Laplacian (Taubin 1995).

    References
    ----------
    G. Taubin, "A signal processing approach to fair surface design", SIGGRAPH 1995.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> n = rng.normal(size=(4000, 3)); n /= np.linalg.norm(n, axis=1, keepdims=True)
    >>> m, _ = poisson_mesh(20 * n, n, depth=6)
    >>> s = smooth_mesh(m, 3)
    >>> s.vertices.shape == m.vertices.shape
    True
    """
    if int(iterations) < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if not 0 < lam < -mu:
        raise ValueError(f"Taubin smoothing needs 0 < lam < -mu, got lam={lam}, mu={mu}")
    m = mesh.to_open3d()
    m = m.filter_smooth_taubin(number_of_iterations=int(iterations), lambda_filter=float(lam),
                               mu=float(mu))
    m.compute_vertex_normals()
    out = Mesh.from_open3d(m)
    out.vertex_colors = mesh.vertex_colors
    return out


def decimate_mesh(mesh: Mesh, target_triangles: int) -> Mesh:
    """Quadric-error decimation to at most ``target_triangles`` triangles.

    Parameters
    ----------
    mesh : Mesh
    target_triangles : int
        Triangle budget (>= 4).

    Returns
    -------
    Mesh
        The mesh unchanged if it is already within budget.

    Raises
    ------
    ValueError
        If ``target_triangles < 4``.

    Notes
    -----
    Edge collapses ordered by the quadric error metric (Garland & Heckbert 1997).

    References
    ----------
    M. Garland, P. Heckbert, "Surface simplification using quadric error metrics",
    SIGGRAPH 1997.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> n = rng.normal(size=(4000, 3)); n /= np.linalg.norm(n, axis=1, keepdims=True)
    >>> m, _ = poisson_mesh(20 * n, n, depth=6)
    >>> len(decimate_mesh(m, 500).triangles) <= 500
    True
    """
    if int(target_triangles) < 4:
        raise ValueError(f"target_triangles must be >= 4, got {target_triangles}")
    if len(mesh.triangles) <= target_triangles:
        return mesh
    m = mesh.to_open3d().simplify_quadric_decimation(int(target_triangles))
    m.remove_unreferenced_vertices()
    m.compute_vertex_normals()
    return Mesh.from_open3d(m)


def mesh_properties(mesh: Mesh) -> dict:
    """Watertightness, volume (mm^3), area (mm^2) and counts of a mesh.

    Returns
    -------
    dict
        ``vertices``, ``triangles``, ``watertight`` (edge-manifold, every edge
        shared by exactly two triangles), ``closed`` (no boundary: every
        directed edge has its reverse; true also where two sheets pinch along
        an edge, which Poisson's marching cubes occasionally makes),
        ``non_manifold_edges``, ``area_mm2``, ``volume_mm3`` (signed
        divergence-theorem volume, meaningful when watertight; positive for
        outward triangles).

    Notes
    -----
    ``V = 1/6 sum (a x b) . c`` over the triangles ``(a, b, c)``.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> p = mesh_properties(Mesh(v, f))
    >>> p["watertight"], round(p["volume_mm3"], 6)
    (True, 0.166667)
    """
    v, f = mesh.vertices, mesh.triangles
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    vol = np.einsum("ij,ij->i", np.cross(a, b), c).sum() / 6.0
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    watertight = bool(len(f) > 0 and np.all(counts == 2))
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = max(int(len(v)), 1)
    fwd = np.sort(directed[:, 0] * n + directed[:, 1])
    rev = np.sort(directed[:, 1] * n + directed[:, 0])
    closed = bool(len(f) > 0 and np.array_equal(fwd, rev))
    return {"vertices": int(len(v)), "triangles": int(len(f)), "watertight": watertight,
            "closed": closed, "non_manifold_edges": int(np.sum(counts > 2)),
            "area_mm2": float(area), "volume_mm3": float(vol)}


def compare_meshes(vertices: np.ndarray, reference: Mesh, *, max_distance_mm: float | None = None
                   ) -> dict:
    """Signed distance of points (a model's vertices) to a reference mesh, with statistics.

    Parameters
    ----------
    vertices : (V, 3) float
        Points to compare (mm), e.g. a reconstructed mesh's vertices.
    reference : Mesh
        The reference surface (need not be watertight).
    max_distance_mm : float, optional
        Points farther than this from the reference are excluded from the
        statistics (the model covers more than the reference, e.g. a closed
        bottom); their count is reported.

    Returns
    -------
    dict
        ``distances_mm`` (V,) signed (positive outside, along the reference
        triangle's normal), ``rms_mm``, ``mean_mm``, ``p50_mm``, ``p95_mm``,
        ``p99_mm`` and ``max_mm`` of the absolute distance, ``n_used``, ``n_excluded``.

    Raises
    ------
    ValueError
        On a bad shape or an empty reference.

    Notes
    -----
    Closest point on the reference triangles (Open3D ``RaycastingScene``), as
    CloudCompare's cloud-to-mesh distance; the sign is that of
    ``(p - q) . n_q``.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    >>> ref = Mesh(v, np.array([[0, 1, 2]]))
    >>> r = compare_meshes(np.array([[1.0, 1, 0.5], [2, 2, -0.25]]), ref)
    >>> r["distances_mm"].round(6).tolist()
    [0.5, -0.25]
    """
    import open3d as o3d

    p = np.asarray(vertices, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) mm, got {p.shape}")
    if len(reference.triangles) == 0:
        raise ValueError("the reference mesh has no triangles")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(reference.to_open3d()))
    ans = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    q = ans["points"].numpy().astype(np.float64)
    nq = ans["primitive_normals"].numpy().astype(np.float64)
    diff = p - q
    dist = np.linalg.norm(diff, axis=1)
    sign = np.where(np.einsum("ij,ij->i", diff, nq) < 0, -1.0, 1.0)
    d = sign * dist
    use = np.ones(len(p), bool) if max_distance_mm is None else dist <= max_distance_mm
    a = dist[use]
    if a.size == 0:
        raise ValueError(f"no point lies within {max_distance_mm} mm of the reference")
    return {"distances_mm": d, "rms_mm": float(np.sqrt(np.mean(a**2))),
            "mean_mm": float(np.mean(d[use])), "p50_mm": float(np.percentile(a, 50)),
            "p95_mm": float(np.percentile(a, 95)), "p99_mm": float(np.percentile(a, 99)),
            "max_mm": float(a.max()), "n_used": int(use.sum()), "n_excluded": int((~use).sum())}


def blend_vertex_colors(vertices: np.ndarray, clouds: Any, poses: np.ndarray, *,
                        radius_mm: float = 1.5, merged: Any = None) -> np.ndarray:
    """Per-vertex colour blended across views, weighted by viewing angle and edge distance.

    Parameters
    ----------
    vertices : (V, 3) float
        Mesh vertices in the object frame, mm.
    clouds : sequence of ViewCloud with ``colors`` and ``normals``
        The views in their camera frames (camera centre at ``viewpoint``).
    poses : (n, 4, 4) float
        View -> object transforms.
    radius_mm : float
        A view contributes to a vertex when one of its points lies within this distance.
    merged : (n,) bool, optional
        Views to use.

    Returns
    -------
    (V, 3) float64 in [0, 1]
        NaN rows where no view sees the vertex.

    Raises
    ------
    ValueError
        If a used view has no colours or normals, or shapes disagree.

    Notes
    -----
    Weight of view ``k`` at a vertex: ``w = cos(theta) * edge``, with
    ``theta`` the angle between the point's normal and its ray to the camera
    (grazing points are darker and noisier) and ``edge`` a boundary measure: a
    point on the view's boundary has its 16 nearest neighbours on one side,
    so their centroid is shifted from it by about one spacing ``s``; the
    weight is ``0.05 + 0.95 (1 - min(1, shift / (2 s)))`` (the floor keeps a
    colour where only edges see a vertex). The colour is ``sum w c / sum w``
    over each view's nearest point.

    Examples
    --------
    >>> from fringescan.processing.registration import ViewCloud
    >>> x, y = np.meshgrid(np.arange(20.0), np.arange(20.0))
    >>> p = np.stack([x.ravel(), y.ravel(), np.full(400, 100.0)], 1)
    >>> n = np.tile([0, 0, -1.0], (400, 1)); c = np.full((400, 3), 0.5)
    >>> out = blend_vertex_colors(p[:3], [ViewCloud(p, n, c)], np.eye(4)[None])
    >>> out.round(3).tolist()[0]
    [0.5, 0.5, 0.5]
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[0] != len(clouds):
        raise ValueError(f"need one pose per view: {len(clouds)} views, poses {poses.shape}")
    use = np.ones(len(clouds), bool) if merged is None else np.asarray(merged, bool)
    acc = np.zeros((len(v), 3))
    wsum = np.zeros(len(v))
    for k, (view, T) in enumerate(zip(clouds, poses, strict=True)):
        if not use[k]:
            continue
        if view.colors is None or view.normals is None:
            raise ValueError(f"view '{view.name or k}' has no colours or normals to blend")
        tree = cKDTree(view.points)
        nd, nn = tree.query(view.points, k=17)
        spacing = np.median(nd[:, 1])
        # Boundary points have their neighbours on one side: the centroid shifts.
        shift = np.linalg.norm(view.points[nn[:, 1:]].mean(axis=1) - view.points, axis=1)
        # a floor keeps a colour where only a view's edge sees the vertex
        interior = 0.05 + 0.95 * (1.0 - np.clip(shift / (2.0 * spacing), 0.0, 1.0))
        ray = np.asarray(view.viewpoint, dtype=np.float64) - view.points
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        cos = np.abs(np.einsum("ij,ij->i", ray, view.normals))
        local = (v - T[:3, 3]) @ T[:3, :3]
        d, j = tree.query(local, distance_upper_bound=radius_mm)
        hit = np.isfinite(d)
        w = cos[j[hit]] * interior[j[hit]]
        acc[hit] += w[:, None] * view.colors[j[hit]]
        wsum[hit] += w
    out = np.full((len(v), 3), np.nan)
    ok = wsum > 0
    out[ok] = acc[ok] / wsum[ok, None]
    return out


@dataclass
class TexturedMesh:
    """A triangle mesh with a UV parametrisation and a colour texture.

    Attributes
    ----------
    vertices : (V', 3) float64
        Coordinates, mm; a vertex on a UV seam appears once per chart.
    triangles : (F, 3) int64
        Indices into ``vertices`` (same triangles and winding as the source mesh).
    uvs : (V', 2) float64 in [0, 1]
        Texture coordinates, OBJ/OpenGL convention: ``u`` to the right, ``v``
        up, ``(0, 0)`` the bottom-left corner of the image (glTF flips ``v``).
    image : (H, W, 3) uint8
        RGB texture.
    vertex_normals : (V', 3) float64
        Unit normals (those of the source vertex, identical across a seam).
    source_index : (V',) int64
        Vertex of the source :class:`Mesh` each vertex was copied from.
    method : {"uvatlas", "per_triangle"}
        The parametrisation used (see :func:`texture_atlas`).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    image: np.ndarray
    vertex_normals: np.ndarray
    source_index: np.ndarray
    method: str = "uvatlas"


def stretch_colours(colors: np.ndarray, *, white: float = 0.95,
                    quantile: float = 0.99) -> tuple[np.ndarray, float]:
    """Scale colours linearly so that their ``quantile`` becomes ``white``; ``(colours, gain)``.

    The fringe background that colours a scan is typically a third of the
    camera's full scale, so a model coloured by it looks dark. One gain for the
    whole model keeps every ratio between two surface points (the shading and
    the albedo contrast are untouched); only the brightest ``1 - quantile``
    clip at 1. NaN rows (unseen vertices) stay NaN. The gain is never below 1
    (a model already bright is left as it is) and is 1 when nothing is seen.

    >>> c, g = stretch_colours(np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]]), quantile=1.0)
    >>> round(g, 4), c[:, 0].round(4).tolist()
    (3.1667, [0.3167, 0.95])
    """
    if not 0.0 < white <= 1.0 or not 0.0 < quantile <= 1.0:
        raise ValueError(f"white and quantile must be in (0, 1], got {white}, {quantile}")
    c = np.asarray(colors, dtype=np.float64)
    seen = c[np.all(np.isfinite(c), axis=1)]
    top = float(np.quantile(seen.max(axis=1), quantile)) if len(seen) else 0.0
    gain = max(1.0, white / top) if top > 0 else 1.0
    return np.clip(c * gain, 0.0, 1.0), gain


def _per_triangle_uvs(n_tri: int, size: int, gutter: int) -> np.ndarray:
    """(3 n_tri, 2) corner UVs: two right triangles per square cell, apart by 2 gutters."""
    n = int(np.ceil(np.sqrt((n_tri + 1) // 2)))
    cell = size / n
    g = gutter + 0.5  # texel centres of a chart stay >= gutter px from the cell edge
    d = np.sqrt(2.0) * gutter  # the hypotenuses x + y = cell -/+ d lie 2 gutters apart
    leg = cell - 2 * g - d
    if leg < 2.0:
        need = int(np.ceil(n * (2 * g + d + 2.0)))
        raise ValueError(f"a {size} px texture is too small for {n_tri} separately charted "
                         f"triangles (legs of {leg:.1f} px); use at least {need} px or "
                         "decimate the mesh")
    k = np.arange(n_tri)
    cellk, half = k // 2, k % 2
    ox, oy = (cellk % n) * cell, (cellk // n) * cell
    lo = np.array([[g, g], [g + leg, g], [g, g + leg]])  # lower-left half
    hi = cell - lo  # upper-right half, point-mirrored
    corners = np.where(half[:, None, None] == 0, lo[None], hi[None])
    px = corners + np.stack([ox, oy], axis=1)[:, None, :]
    return (px / size).reshape(-1, 2)


def _vertex_normals(mesh: Mesh) -> np.ndarray:
    v, f = mesh.vertices, mesh.triangles
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    np.add.at(n, f.ravel(), np.repeat(fn, 3, axis=0))
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def _closest_barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                         c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of the point of triangle ``abc`` nearest to ``p`` (2D).

    Inside the triangle that is ``p`` itself; outside it is the nearest point of
    the nearest edge. (Clipping negative coordinates to 0 instead moves a point
    just outside a thin triangle far along it: at a sphere's pole, where 60
    slivers meet, that put texels 5 levels off the interpolated colour.)
    Degenerate triangles (zero area) fall back to their nearest edge."""
    e1, e2, ep = b - a, c - a, p - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > 1e-12
    safe = np.where(ok, det, 1.0)
    l1 = (ep[:, 0] * e2[:, 1] - ep[:, 1] * e2[:, 0]) / safe
    l2 = (e1[:, 0] * ep[:, 1] - e1[:, 1] * ep[:, 0]) / safe
    lam = np.column_stack([1.0 - l1 - l2, l1, l2])
    out = ~ok | (lam.min(axis=1) < 0.0)
    if np.any(out):
        q, corners = p[out], (a[out], b[out], c[out])
        best = np.full(len(q), np.inf)
        res = np.zeros((len(q), 3))
        for i, j in ((0, 1), (1, 2), (2, 0)):
            u, w = corners[i], corners[j]
            d = w - u
            dd = np.einsum("ij,ij->i", d, d)
            t = np.clip(np.einsum("ij,ij->i", q - u, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
            dist = np.linalg.norm(u + t[:, None] * d - q, axis=1)
            closer = dist < best
            best = np.where(closer, dist, best)
            res[closer] = 0.0
            res[closer, i] = 1.0 - t[closer]
            res[closer, j] = t[closer]
        lam[out] = res
    return lam


def texture_atlas(mesh: Mesh, *, size_px: int = 2048, gutter_px: int = 2,
                  method: str = "auto") -> TexturedMesh:
    """UV-unwrap a vertex-coloured mesh and bake its colours into a texture image.

    Parameters
    ----------
    mesh : Mesh
        With ``vertex_colors`` (V, 3) in [0, 1] (NaN rows, unseen vertices,
        become grey 0.5 as in the other writers).
    size_px : int
        Side of the square texture, pixels (16 to 16384).
    gutter_px : int
        Minimum gap between charts, pixels (>= 1); bilinear and mip-mapped
        sampling near a chart edge then reads the chart's own colour.
    method : {"auto", "uvatlas", "per_triangle"}
        ``"uvatlas"``: charts from UVAtlas (needs an edge- and vertex-manifold
        mesh); ``"per_triangle"``: every triangle its own chart, two per
        square cell (works on any mesh, but texels are spent on gutters and
        colour is continuous only through the gutter fill); ``"auto"``
        (default): UVAtlas where the mesh is manifold, else per triangle.

    Returns
    -------
    TexturedMesh
        Vertices split along the UV seams, per-vertex UVs in [0, 1] and the
        (size_px, size_px, 3) uint8 image.

    Raises
    ------
    ValueError
        If the mesh has no vertex colours or no triangles, on bad sizes, if
        ``method="uvatlas"`` and the mesh is not manifold, or if the texture
        is too small for the per-triangle charts.

    Notes
    -----
    Charts and UVs: UVAtlas (isochart partitioning and stretch-minimising
    parametrisation) through ``open3d.t.geometry.TriangleMesh.compute_uvatlas``;
    its optimisation is not bit-reproducible between runs (UVs differ by
    ~1e-3). The per-triangle fallback maps each triangle affinely onto half a
    cell; as the colour is linear on each triangle, the map's distortion does
    not change the baked colours.
    Baking: each triangle is rasterised into texel space
    (``cv2.fillConvexPoly``, 1/256 px sub-pixel precision) into a map of
    triangle ids; every covered texel centre ``p`` gets the barycentric
    interpolation ``c(p) = sum_i lambda_i(p) c_i`` of the corner colours
    (for a texel whose centre lies just outside the triangle that covers it,
    the colour of the triangle's nearest point, within 0.71 px), i.e. the
    same piecewise-linear colour field that vertex-colour rendering (Gouraud)
    shows. Every empty texel (gutter and background) then takes the colour of
    the nearest covered texel (Euclidean distance transform), so no sampling
    reads black. Texel
    ``(col, row)`` has its centre at ``u = (col + 0.5) / W``,
    ``v = 1 - (row + 0.5) / H``.

    References
    ----------
    .. [1] K. Zhou, J. Snyder, B. Guo, H.-Y. Shum, "Iso-charts: stretch-driven
       mesh parameterization using spectral analysis", SGP 2004.
    .. [2] Microsoft UVAtlas, https://github.com/microsoft/UVAtlas

    Examples
    --------
    >>> import open3d as o3d
    >>> s = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 10))
    >>> s.vertex_colors = np.full(s.vertices.shape, 0.25)
    >>> t = texture_atlas(s, size_px=64)
    >>> t.image.shape, int(t.image[32, 32, 0]), bool(0 <= t.uvs.min() <= t.uvs.max() <= 1)
    ((64, 64, 3), 64, True)
    """
    import cv2
    import open3d as o3d
    from scipy.ndimage import distance_transform_edt

    if mesh.vertex_colors is None:
        raise ValueError("texture_atlas needs a mesh with vertex colours (vertex_colors is "
                         "None); blend the views' colours first (blend_vertex_colors) or "
                         "export without a texture")
    if len(mesh.triangles) == 0:
        raise ValueError("the mesh has no triangles; nothing to texture")
    if not 16 <= int(size_px) <= 16384:
        raise ValueError(f"texture size must be 16 to 16384 px, got {size_px}")
    if int(gutter_px) < 1:
        raise ValueError(f"gutter must be at least 1 px, got {gutter_px}")
    if method not in ("auto", "uvatlas", "per_triangle"):
        raise ValueError(f"unknown texture method '{method}': use auto, uvatlas or per_triangle")
    size = int(size_px)
    colors = np.clip(np.nan_to_num(mesh.vertex_colors, nan=0.5), 0.0, 1.0)
    normals = mesh.vertex_normals if mesh.vertex_normals is not None else _vertex_normals(mesh)

    if method != "per_triangle":
        legacy = mesh.to_open3d()
        manifold = legacy.is_edge_manifold(allow_boundary_edges=True) and \
            legacy.is_vertex_manifold()
        if not manifold and method == "uvatlas":
            raise ValueError("UVAtlas needs a manifold mesh (no edge shared by more than two "
                             "triangles, no vertex joining separate fans); clean the mesh or "
                             "use method='per_triangle'")
        method = "uvatlas" if manifold else "per_triangle"
    # UVs per corner, then split vertices whose corners disagree in UV.
    if method == "uvatlas":
        tm = o3d.t.geometry.TriangleMesh(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.triangles.astype(np.int64)))
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Warning):
            tm.compute_uvatlas(size=size, gutter=float(gutter_px))
        corner_uv = tm.triangle.texture_uvs.numpy().astype(np.float64).reshape(-1, 2)
        corner_uv = np.clip(corner_uv, 0.0, 1.0)
        # open3d's v is taken as the image row direction (the baking below is ours, so this
        # is self-consistent); store the OBJ convention, v up.
        corner_uv[:, 1] = 1.0 - corner_uv[:, 1]
    else:
        corner_uv = _per_triangle_uvs(len(mesh.triangles), size, int(gutter_px))
        corner_uv[:, 1] = 1.0 - corner_uv[:, 1]
    corner_v = mesh.triangles.ravel()
    key = np.column_stack([corner_v, np.round(corner_uv * size * 256.0).astype(np.int64)])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    src = corner_v[first]
    uvs = corner_uv[first]
    tris = inverse.reshape(-1, 3)

    # Rasterise triangle ids into texel space.
    px = np.column_stack([uvs[:, 0] * size - 0.5, (1.0 - uvs[:, 1]) * size - 0.5])  # centres
    ids = np.full((size, size), -1, np.int32)
    fixed = np.round(px * 256.0).astype(np.int32)
    for k, t in enumerate(tris):
        cv2.fillConvexPoly(ids, fixed[t], int(k), lineType=cv2.LINE_8, shift=8)
    rows, cols = np.nonzero(ids >= 0)
    k = ids[rows, cols]
    p = np.column_stack([cols, rows]).astype(np.float64)
    lam = _closest_barycentric(p, px[tris[k, 0]], px[tris[k, 1]], px[tris[k, 2]])
    cc = colors[src[tris[k]]]  # (n, 3 corners, 3 channels)
    img = np.zeros((size, size, 3), np.float64)
    img[rows, cols] = np.einsum("nk,nkc->nc", lam, cc)
    # Fill the gutter and background from the nearest covered texel.
    _, (ri, ci) = distance_transform_edt(ids < 0, return_indices=True)
    img = img[ri, ci]
    image = np.round(img * 255.0).astype(np.uint8)
    return TexturedMesh(vertices=mesh.vertices[src].copy(), triangles=tris.astype(np.int64),
                        uvs=uvs, image=image, vertex_normals=np.asarray(normals)[src].copy(),
                        source_index=src.astype(np.int64), method=method)
