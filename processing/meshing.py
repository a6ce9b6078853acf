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
    "decimate_components",
    "decimate_mesh",
    "fill_holes",
    "fill_holes_fan",
    "filled_report",
    "flag_filled",
    "measured_tolerance_mm",
    "mesh_components",
    "remove_inner_shells",
    "sample_surface",
    "surface_distance",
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
    vertex_distance_mm : (V,) float64 or None
        Distance of each vertex to the nearest measured point, mm
        (:func:`flag_filled`).
    vertex_filled : (V,) bool or None
        True where the vertex lies farther than the measured tolerance from
        every measured point (invented surface), False where it was measured.
    triangle_filled : (F,) bool or None
        True for triangles a hole filler made or whose centroid lies farther
        than the tolerance from every measured point.
    info : dict or None
        How the mesh was made (``model.mesh_record``: parameters, edits, hole
        report), carried from a graph's meshing node to the node that saves it.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    vertex_distance_mm: np.ndarray | None = None
    vertex_filled: np.ndarray | None = None
    triangle_filled: np.ndarray | None = None
    info: dict | None = None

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
        for attr, n, dt in (("vertex_distance_mm", len(self.vertices), np.float64),
                            ("vertex_filled", len(self.vertices), bool),
                            ("triangle_filled", len(self.triangles), bool)):
            v = getattr(self, attr)
            if v is not None:
                v = np.asarray(v, dtype=dt)
                if v.shape != (n,):
                    raise ValueError(f"{attr} must be ({n},), got {v.shape}")
                setattr(self, attr, v)

    @property
    def has_fill_flags(self) -> bool:
        """Whether the measured/filled flags are known (:func:`flag_filled`)."""
        return self.vertex_filled is not None and self.triangle_filled is not None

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
    boundary; large non-planar holes get a coarse patch of flat fans (few
    vertices, much area): :func:`fill_holes` (minimum-area, no new vertex) is
    what :func:`poisson_mesh` uses; this one is kept for comparison. Both walk
    the boundary with :func:`_boundary_loops`.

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
    loops = _boundary_loops(f)  # the same boundary walk as fill_holes
    if not loops:
        return v, f
    new_v, new_f = [v], [f]
    k = len(v)
    for loop in loops:
        idx = np.asarray(loop)
        new_v.append(v[idx].mean(axis=0, keepdims=True))
        a_, b_ = idx, np.roll(idx, -1)
        new_f.append(np.stack([b_, a_, np.full(len(idx), k)], axis=1))
        k += 1
    return np.concatenate(new_v), np.concatenate(new_f)


def _merged_faces(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Triangles re-indexed onto vertices merged at 1e-8 mm (trimesh's ``tol.merge``).

    A surface that meets itself at duplicated vertices is one surface for
    every reader that merges on import (trimesh, CAD systems), so edges are
    counted after this merge."""
    if len(vertices) == 0:
        return triangles
    key = np.round(np.asarray(vertices, np.float64), 8)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return inverse.ravel()[triangles]


def mesh_components(triangles: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """Connected component (0, 1, ...) of each triangle; triangles sharing a vertex connect.

    Examples
    --------
    >>> mesh_components(np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])).tolist()
    [0, 0, 1]
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(triangles, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0, np.int64)
    n = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    # number components by their first triangle, so the order is stable
    lab = labels[f[:, 0]]
    _, first, inv = np.unique(lab, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inv.ravel()].astype(np.int64)


def _signed_volumes(v: np.ndarray, f: np.ndarray, comp: np.ndarray, n: int) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", np.cross(a, b), c) / 6.0
    return np.bincount(comp, weights=vol, minlength=n)


def _boundary_loops(triangles: np.ndarray) -> list[list[int]]:
    """Simple boundary loops (directed edges without a reverse), split at repeated vertices."""
    f = triangles
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(f.max()) + 1 if len(f) else 1
    code = directed[:, 0] * n + directed[:, 1]
    rev = directed[:, 1] * n + directed[:, 0]
    bnd = directed[~np.isin(code, rev)]
    nxt: dict[int, list[int]] = {}
    for a, b in bnd.tolist():
        nxt.setdefault(a, []).append(b)
    loops = []
    while nxt:
        start = next(iter(nxt))
        walk = [start]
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
            walk.append(b)
            cur = b
        # a vertex visited twice (two holes touching at it) splits the walk into simple loops
        stack: list[int] = []
        where: dict[int, int] = {}
        for x in walk:
            if x in where:
                k = where[x]
                sub = stack[k:]
                if len(sub) >= 3:
                    loops.append(sub)
                for y in stack[k + 1:]:
                    where.pop(y, None)
                del stack[k + 1:]
            else:
                where[x] = len(stack)
                stack.append(x)
        if len(stack) >= 3:
            loops.append(stack)
    return loops


def _min_area_fill(pts: np.ndarray, forbidden: np.ndarray) -> np.ndarray | None:
    """Minimum-area triangulation of a closed polygon (Liepa 2003), by dynamic programming.

    ``pts`` (n, 3) the loop in order; ``forbidden`` (n, n) bool, chords that
    may not be used (edges the mesh already has: using one would give it a
    third triangle). Returns (n - 2, 3) local indices wound ``(i, k, j)`` with
    ``i < k < j`` along the loop, or None when every triangulation needs a
    forbidden chord."""
    n = len(pts)
    cost = np.full((n, n), np.inf)
    idx = np.arange(n - 1)
    cost[idx, idx + 1] = 0.0
    arg = np.full((n, n), -1, np.int64)
    for gap in range(2, n):
        i = np.arange(0, n - gap)
        j = i + gap
        k = i[:, None] + np.arange(1, gap)[None, :]  # (m, gap - 1)
        cr = np.cross(pts[k] - pts[i][:, None], pts[j][:, None] - pts[i][:, None])
        area = 0.5 * np.linalg.norm(cr, axis=2)
        tot = cost[i[:, None], k] + cost[k, j[:, None]] + area
        best = np.argmin(tot, axis=1)
        val = tot[np.arange(len(i)), best]
        # the closing chord (0, n-1) is a loop edge, not a chord
        bad = forbidden[i, j] & ~((i == 0) & (j == n - 1))
        val[bad] = np.inf
        cost[i, j] = val
        arg[i, j] = k[np.arange(len(i)), best]
    if not np.isfinite(cost[0, n - 1]):
        return None
    out = []
    todo = [(0, n - 1)]
    while todo:
        i, j = todo.pop()
        if j - i < 2:
            continue
        k = int(arg[i, j])
        out.append((i, k, j))
        todo += [(i, k), (k, j)]
    return np.asarray(out, dtype=np.int64)


def fill_holes(vertices: np.ndarray, triangles: np.ndarray, *, max_edges: int = 1000
               ) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Close boundary loops by minimum-area triangulations that keep the mesh manifold.

    Parameters
    ----------
    vertices : (V, 3) float
    triangles : (F, 3) int
    max_edges : int
        Loops with more boundary edges are left open (the dynamic programme
        costs ``n^3 / 6`` area evaluations: 0.17 billion at 1000 edges).

    Returns
    -------
    triangles : (F + B, 3) int64
        The input triangles followed by the new ones (no vertex is added).
    filled : (F + B,) bool
        True for the new triangles.
    open_loops : list of dict
        The loops left open: ``edges``, ``perimeter_mm`` and ``reason``.

    Notes
    -----
    Each loop (split where two holes touch at a vertex, so it is simple) is
    triangulated over its own vertices with the least total area (Liepa,
    "Filling holes in meshes", SGP 2003) and wound against the loop's
    triangles. A chord that is already a mesh edge is excluded: a third
    triangle on an edge is what made the former centroid fans non-manifold.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2]])
    >>> f2, filled, left = fill_holes(v, f)
    >>> f2[filled].tolist(), left, mesh_properties(Mesh(v, f2))["watertight"]
    ([[3, 1, 2]], [], True)
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    if len(f) == 0:
        return f, np.zeros(0, bool), []
    loops = _boundary_loops(f)
    if not loops:
        return f, np.zeros(len(f), bool), []
    und = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    nv = len(v)
    edge_set = np.unique(und[:, 0] * nv + und[:, 1])
    new, left = [], []
    for loop in loops:
        idx = np.asarray(loop, dtype=np.int64)
        n = len(idx)
        perim = float(np.linalg.norm(v[idx] - v[np.roll(idx, -1)], axis=1).sum())
        if n > max_edges:
            left.append({"edges": n, "perimeter_mm": perim,
                         "reason": f"more than {max_edges} edges"})
            continue
        a, b = np.minimum.outer(idx, idx), np.maximum.outer(idx, idx)
        forbidden = np.isin(a * nv + b, edge_set)
        tri = _min_area_fill(v[idx], forbidden)
        if tri is None:
            left.append({"edges": n, "perimeter_mm": perim,
                         "reason": "every triangulation reuses an existing edge"})
            continue
        # the loop runs along its triangles' edges a -> b; the fill must run b -> a
        new.append(idx[tri[:, ::-1]])
    if not new:
        return f, np.zeros(len(f), bool), left
    add = np.concatenate(new)
    return (np.concatenate([f, add]),
            np.concatenate([np.zeros(len(f), bool), np.ones(len(add), bool)]), left)


_fill_holes_dp = fill_holes  # poisson_mesh's ``fill_holes`` argument shadows the name


def remove_inner_shells(mesh: Mesh) -> tuple[Mesh, list[dict]]:
    """Remove components that are inside-out (negative volume) or enclosed by another component.

    A scanner sees only outer surfaces, so a shell inside the object (Poisson
    closes one where views disagree) or an inverted one cannot be measured
    surface; CAD would subtract it from the solid.

    Returns
    -------
    mesh : Mesh
        Without those components (unreferenced vertices dropped, attributes kept).
    removed : list of dict
        ``triangles``, ``volume_mm3`` and ``reason`` of each removed component.

    Examples
    --------
    >>> import open3d as o3d
    >>> big = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 10))
    >>> small = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(2.0, 6))
    >>> both = Mesh(np.vstack([big.vertices, small.vertices]),
    ...             np.vstack([big.triangles, small.triangles[:, ::-1] + len(big.vertices)]))
    >>> out, removed = remove_inner_shells(both)
    >>> len(out.triangles) == len(big.triangles), removed[0]["reason"]
    (True, 'inside-out (negative volume)')
    """
    keep, removed = _inner_shell_mask(mesh)
    if keep.all():
        return mesh, []
    return _subset(mesh, keep), removed


def _inner_shell_mask(mesh: Mesh) -> tuple[np.ndarray, list[dict]]:
    """(F,) triangles to keep and the description of the removed inner shells."""
    import open3d as o3d

    v, f = mesh.vertices, mesh.triangles
    if len(f) == 0:
        return np.ones(0, bool), []
    comp = mesh_components(f, len(v))
    n = int(comp.max()) + 1
    vol = _signed_volumes(v, f, comp, n)
    counts = np.bincount(comp, minlength=n)
    drop = np.zeros(n, bool)
    removed = []
    for c in range(n):
        if vol[c] < 0:
            drop[c] = True
            removed.append({"triangles": int(counts[c]), "volume_mm3": float(vol[c]),
                            "reason": "inside-out (negative volume)"})
    outer = [c for c in np.argsort(-vol) if not drop[c] and vol[c] > 0]
    if len(outer) > 1:
        for c in outer[1:]:
            pts = v[np.unique(f[comp == c])].astype(np.float32)
            for o in outer:
                if o == c or drop[o] or vol[o] <= vol[c]:
                    continue
                scene = o3d.t.geometry.RaycastingScene()
                sub = f[comp == o]
                scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                    o3d.core.Tensor(sub.astype(np.uint32)))
                occ = scene.compute_occupancy(o3d.core.Tensor(pts)).numpy()
                if occ.mean() > 0.99:  # every vertex inside (a ray-parity test, float32)
                    drop[c] = True
                    removed.append({"triangles": int(counts[c]), "volume_mm3": float(vol[c]),
                                    "reason": f"enclosed by component {int(o)}"})
                    break
    return ~drop[comp], removed


def _subset(mesh: Mesh, keep_tri: np.ndarray) -> Mesh:
    """The mesh restricted to some triangles, unreferenced vertices dropped, attributes kept."""
    f = mesh.triangles[keep_tri]
    used = np.unique(f)
    remap = np.full(len(mesh.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))

    def sel(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[used]

    return Mesh(mesh.vertices[used], remap[f], sel(mesh.vertex_normals), sel(mesh.vertex_colors),
                sel(mesh.vertex_distance_mm), sel(mesh.vertex_filled),
                None if mesh.triangle_filled is None else mesh.triangle_filled[keep_tri])


def measured_tolerance_mm(points: np.ndarray, cell_mm: float = 0.0) -> float:
    """Distance within which a surface point counts as measured: ``max(2 s99, cell)``.

    ``s99`` is the 99th percentile of the measured points' nearest-neighbour
    spacing. On a camera's grid of spacing ``s`` the farthest a surface point
    between samples lies from one is ``s / sqrt(2)``; in randomly scattered
    samples of density ``l`` the chance that a point has none within ``r``
    is ``exp(-l pi r^2)``, below 1e-8 at twice ``s99``. The reconstructed
    surface sits within half a Poisson cell of the samples, hence the cell.
    The middle of any hole wider than twice the tolerance is flagged.

    Examples
    --------
    >>> x, y = np.meshgrid(np.arange(10.0), np.arange(10.0))
    >>> measured_tolerance_mm(np.stack([x.ravel(), y.ravel(), 0 * x.ravel()], 1))
    2.0
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        raise ValueError("need at least two measured points to estimate their spacing")
    sub = p[:: max(1, len(p) // 20000)]  # the percentile needs no more than 20k samples
    d, _ = cKDTree(p).query(sub, k=2)
    return float(max(2.0 * np.percentile(d[:, 1], 99), cell_mm))


def flag_filled(mesh: Mesh, points: np.ndarray, *, tolerance_mm: float | None = None,
                filled_triangles: np.ndarray | None = None) -> Mesh:
    """Mark every vertex and triangle as measured or filled by its distance to measured points.

    Parameters
    ----------
    mesh : Mesh
    points : (M, 3) float
        The measured points (the fused views), same frame as ``mesh``, mm.
    tolerance_mm : float, optional
        Default :func:`measured_tolerance_mm` of ``points``.
    filled_triangles : (F,) bool, optional
        Triangles known to be invented (made by a hole filler); default the
        mesh's own ``triangle_filled``.

    Returns
    -------
    Mesh
        A copy with ``vertex_distance_mm`` (KD-tree distance to the nearest
        point), ``vertex_filled`` (distance > tolerance) and
        ``triangle_filled`` (made by a filler, or its centroid farther than
        the tolerance: a filler's triangles span holes between measured
        vertices).

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 0]], float)
    >>> m = flag_filled(Mesh(v, np.array([[0, 1, 2], [1, 3, 2]])), v[:3], tolerance_mm=0.5)
    >>> m.vertex_filled.tolist(), m.triangle_filled.tolist()
    ([False, False, False, True], [False, True])
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"measured points must be (M, 3) mm with M > 0, got {p.shape}")
    tol = measured_tolerance_mm(p) if tolerance_mm is None else float(tolerance_mm)
    tree = cKDTree(p)
    dv, _ = tree.query(mesh.vertices)
    f = mesh.triangles
    dc, _ = tree.query(mesh.vertices[f].mean(axis=1)) if len(f) else (np.zeros(0), None)
    known = mesh.triangle_filled if filled_triangles is None else np.asarray(filled_triangles,
                                                                             bool)
    tri = dc > tol
    if known is not None:
        tri = tri | known
    return Mesh(mesh.vertices, f, mesh.vertex_normals, mesh.vertex_colors, dv, dv > tol, tri)


def filled_report(mesh: Mesh) -> dict:
    """Filled area (mm^2) and share, and the vertex distance statistics of a flagged mesh.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    >>> m = Mesh(v, np.array([[0, 1, 2], [1, 3, 2]]), triangle_filled=[False, True],
    ...          vertex_filled=[False] * 4, vertex_distance_mm=[0.0] * 4)
    >>> r = filled_report(m); r["filled_area_mm2"], r["filled_share"]
    (0.5, 0.5)
    """
    v, f = mesh.vertices, mesh.triangles
    if mesh.triangle_filled is None or mesh.vertex_filled is None:
        return {"filled_known": False}
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                axis=1)
    total = float(area.sum())
    filled = float(area[mesh.triangle_filled].sum())
    d = mesh.vertex_distance_mm
    return {"filled_known": True, "filled_area_mm2": filled,
            "filled_share": filled / total if total > 0 else 0.0,
            "filled_triangles": int(mesh.triangle_filled.sum()),
            "filled_vertices": int(mesh.vertex_filled.sum()),
            "max_distance_to_measured_mm": None if d is None or not len(d) else float(d.max())}


def sample_surface(mesh: Mesh, n: int, *, rng: Any = 0) -> np.ndarray:
    """``n`` points uniformly distributed over the mesh's area, (n, 3) mm.

    A triangle is chosen with probability proportional to its area, then a
    point uniform on it (``sqrt`` of the first barycentric draw).

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> p = sample_surface(Mesh(v, np.array([[0, 1, 2]])), 100)
    >>> bool(np.all(p[:, :2].sum(axis=1) <= 1 + 1e-12)), p.shape
    (True, (100, 3))
    """
    g = np.random.default_rng(rng)
    v, f = mesh.vertices, mesh.triangles
    if len(f) == 0:
        raise ValueError("the mesh has no triangles to sample")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise ValueError("the mesh has zero area")
    t = g.choice(len(f), size=int(n), p=area / area.sum())
    r1, r2 = np.sqrt(g.random(int(n))), g.random(int(n))
    return ((1 - r1)[:, None] * a[t] + (r1 * (1 - r2))[:, None] * b[t]
            + (r1 * r2)[:, None] * c[t])


def _stats(d: np.ndarray) -> dict:
    a = np.abs(d)
    return {"rms_mm": float(np.sqrt(np.mean(a**2))), "mean_mm": float(np.mean(d)),
            "p50_mm": float(np.percentile(a, 50)), "p95_mm": float(np.percentile(a, 95)),
            "p99_mm": float(np.percentile(a, 99)), "max_mm": float(a.max())}


def surface_distance(mesh: Mesh, reference: Mesh, n: int = 100_000, *, rng: Any = 0,
                     max_distance_mm: float | None = None,
                     within_mm: float | None = None) -> dict:
    """Mesh-versus-reference distances by area-uniform sampling, in both directions.

    Parameters
    ----------
    mesh, reference : Mesh
    n : int
        Points sampled on each surface (:func:`sample_surface`).
    rng : seed or Generator
    max_distance_mm : float, optional
        Samples farther than this from the other surface are left out of the
        statistics (and counted), e.g. a closed bottom the reference lacks.
    within_mm : float, optional
        Also report the share of each surface's samples within this distance
        of the other (``coverage``).

    Returns
    -------
    dict
        ``mesh_to_reference`` and ``reference_to_mesh``, each with
        ``rms_mm``, ``mean_mm`` (signed), ``p50/p95/p99_mm``, ``max_mm``,
        ``n_used``, ``n_excluded`` (and ``share_within`` with ``within_mm``);
        ``rms_mm``: the RMS over both directions' used samples.

    Notes
    -----
    Vertex-based figures weight every vertex equally, so a flat fan of few
    vertices (a hole filler's) barely counts however large it is; sampling by
    area weights each square millimetre equally. The reverse direction
    catches what the mesh misses.

    Examples
    --------
    >>> import open3d as o3d
    >>> s = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 40))
    >>> big = Mesh(s.vertices * 1.01, s.triangles)
    >>> r = surface_distance(big, s, 2000)
    >>> bool(abs(r["mesh_to_reference"]["mean_mm"] - 0.1) < 0.01)
    True
    """
    out = {}
    pools = []
    for name, a, b in (("mesh_to_reference", mesh, reference),
                       ("reference_to_mesh", reference, mesh)):
        pts = sample_surface(a, n, rng=rng)
        d = compare_meshes(pts, b)["distances_mm"]
        use = np.ones(len(d), bool) if max_distance_mm is None else np.abs(d) <= max_distance_mm
        if not use.any():
            raise ValueError(f"no sample of {name.split('_to_')[0]} lies within "
                             f"{max_distance_mm} mm of the other surface")
        st = _stats(d[use])
        st.update(n_used=int(use.sum()), n_excluded=int((~use).sum()))
        if within_mm is not None:
            st["share_within"] = float(np.mean(np.abs(d) <= within_mm))
        out[name] = st
        pools.append(d[use])
    out["rms_mm"] = float(np.sqrt(np.mean(np.concatenate(pools) ** 2)))
    return out


def _repair_non_manifold(v: np.ndarray, f: np.ndarray, filled: np.ndarray,
                         max_edges: int) -> tuple[np.ndarray, np.ndarray, list[dict] | None]:
    """Remove the triangles on edges shared by more than two, then fill the holes left.

    The third value is None when nothing needed repair, else the loops left open."""
    left: list[dict] | None = None
    for _ in range(3):
        mf = _merged_faces(v, f)
        e = np.sort(np.concatenate([mf[:, [0, 1]], mf[:, [1, 2]], mf[:, [2, 0]]]), axis=1)
        _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        bad = (cnt[inv.ravel()] > 2).reshape(3, -1).T.any(axis=1)
        if not bad.any():
            break
        f, filled = f[~bad], filled[~bad]
        f, new, left = fill_holes(v, f, max_edges=max_edges)
        filled = np.concatenate([filled, np.ones(int(new.sum()), bool)])
    return f, filled, left


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None = None, *,
                 depth: int = 9, density_quantile: float = 0.0, scale: float = 1.1,
                 voxel_mm: float | None = None, fill_holes: bool = True,
                 max_hole_edges: int = 1000, n_threads: int = -1,
                 return_report: bool = False) -> Any:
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
        the octree's bounding cube) by minimum-area triangulations
        (:func:`fill_holes`), so the result is watertight; those triangles are
        flagged filled.
    max_hole_edges : int
        Holes with more boundary edges stay open (and are reported).
    scale : float
        Bounding-cube enlargement of the octree.
    voxel_mm : float, optional
        Downsample the points to this voxel first (faster, evens the density
        where views overlap).
    n_threads : int
        Threads (-1: all).
    return_report : bool
        Also return a report: ``holes_filled``, ``open_holes`` (those left
        open: edges, perimeter, reason), ``inner_shells_removed``,
        ``non_manifold_repaired`` and ``tolerance_mm`` of the flags.

    Returns
    -------
    mesh : Mesh
        With the measured/filled flags (:func:`flag_filled` against the input
        points): filler triangles and surface farther than the tolerance from
        every point are filled. Inside-out and enclosed shells removed.
    densities : (V,) float64
        Per-vertex density of the kept vertices.
    report : dict
        Only with ``return_report=True``.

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
    # remove_degenerate_triangles keeps the vertices, so ``dens`` still lines up
    v = np.asarray(m.vertices).copy()
    f = np.asarray(m.triangles).astype(np.int64)
    filled = np.zeros(len(f), bool)
    left: list[dict] = []
    if fill_holes and len(f):
        f, filled, left = _fill_holes_dp(v, f, max_edges=max_hole_edges)
    f, filled, again = _repair_non_manifold(v, f, filled, max_hole_edges)
    repaired = again is not None
    left = again if repaired else left
    n_filled = int(filled.sum())
    mesh = Mesh(v, f, triangle_filled=filled)
    keep, removed = _inner_shell_mask(mesh)
    if not keep.all():
        used = np.unique(f[keep])
        mesh, dens = _subset(mesh, keep), dens[used]
    else:
        used = np.unique(f)
        if len(used) < len(v):
            mesh, dens = _subset(mesh, np.ones(len(f), bool)), dens[used]
    mesh.vertex_normals = _vertex_normals(mesh)
    if m.has_vertex_colors():  # the filler adds no vertex, so every vertex has Poisson's colour
        mesh.vertex_colors = np.asarray(m.vertex_colors)[used]
    cell = float(scale) * float(np.max(p.max(axis=0) - p.min(axis=0))) / 2 ** int(depth)
    tol = measured_tolerance_mm(p, cell)
    mesh = flag_filled(mesh, p, tolerance_mm=tol)
    if not return_report:
        return mesh, dens
    report = {"holes_filled": n_filled, "open_holes": left, "inner_shells_removed": removed,
              "non_manifold_repaired": repaired, "tolerance_mm": tol, "cell_mm": cell}
    return mesh, dens, report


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
    # same connectivity; a vertex moves by a fraction of an edge, so its flag stands
    out.vertex_distance_mm, out.vertex_filled = mesh.vertex_distance_mm, mesh.vertex_filled
    out.triangle_filled = mesh.triangle_filled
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
    out = Mesh.from_open3d(m)
    if mesh.has_fill_flags:
        from scipy.spatial import cKDTree

        # collapses keep vertices near the surface they replace: each new vertex and
        # triangle takes the flag of the nearest old one (centroid to centroid)
        _, jv = cKDTree(mesh.vertices).query(out.vertices)
        old_c = mesh.vertices[mesh.triangles].mean(axis=1)
        _, jt = cKDTree(old_c).query(out.vertices[out.triangles].mean(axis=1))
        out.vertex_filled = mesh.vertex_filled[jv]
        if mesh.vertex_distance_mm is not None:
            out.vertex_distance_mm = mesh.vertex_distance_mm[jv]
        out.triangle_filled = mesh.triangle_filled[jt]
    return out


def decimate_components(mesh: Mesh, target_triangles: int) -> Mesh:
    """Decimate each connected component to its share of ``target_triangles``.

    A component keeps ``target * F_c / F`` triangles but at least
    ``min(F_c, 20)``, so a small part (a separate shell, a loose piece) is
    never collapsed away by a global budget.

    Examples
    --------
    >>> import open3d as o3d
    >>> a = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 20))
    >>> two = Mesh(np.vstack([a.vertices, a.vertices + 50]),
    ...            np.vstack([a.triangles, a.triangles + len(a.vertices)]))
    >>> out = decimate_components(two, 200)
    >>> mesh_properties(out)["components"], len(out.triangles) <= 200
    (2, True)
    """
    if int(target_triangles) < 4:
        raise ValueError(f"target_triangles must be >= 4, got {target_triangles}")
    f = mesh.triangles
    if len(f) <= target_triangles:
        return mesh
    comp = mesh_components(f, len(mesh.vertices))
    n = int(comp.max()) + 1
    if n == 1:
        return decimate_mesh(mesh, int(target_triangles))
    counts = np.bincount(comp, minlength=n)
    budget = np.maximum(np.floor(target_triangles * counts / len(f)).astype(int),
                        np.minimum(counts, 20))
    parts = [decimate_mesh(_subset(mesh, comp == c), int(max(4, budget[c]))) for c in range(n)]
    offs = np.cumsum([0] + [len(q.vertices) for q in parts[:-1]])

    def cat(attr: str) -> np.ndarray | None:
        vals = [getattr(q, attr) for q in parts]
        return None if any(x is None for x in vals) else np.concatenate(vals)

    return Mesh(np.concatenate([q.vertices for q in parts]),
                np.concatenate([q.triangles + o for q, o in zip(parts, offs, strict=True)]),
                cat("vertex_normals"), cat("vertex_colors"), cat("vertex_distance_mm"),
                cat("vertex_filled"), cat("triangle_filled"))


def mesh_properties(mesh: Mesh) -> dict:
    """Watertightness, volume (mm^3), area (mm^2) and counts of a mesh.

    Returns
    -------
    dict
        ``vertices``, ``triangles``, ``watertight`` (every edge shared by
        exactly two triangles once coincident vertices are merged at 1e-8 mm,
        as trimesh's ``is_watertight`` after ``process=True``), ``closed`` (no boundary: every
        directed edge has its reverse; true also where two sheets pinch along
        an edge, which Poisson's marching cubes occasionally makes),
        ``non_manifold_edges``, ``area_mm2``, ``volume_mm3`` (signed
        divergence-theorem volume, meaningful when watertight; positive for
        outward triangles), ``components`` (connected by shared vertices).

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
    mf = _merged_faces(v, f)
    edges = np.sort(np.concatenate([mf[:, [0, 1]], mf[:, [1, 2]], mf[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    watertight = bool(len(f) > 0 and np.all(counts == 2))
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = max(int(len(v)), 1)
    fwd = np.sort(directed[:, 0] * n + directed[:, 1])
    rev = np.sort(directed[:, 1] * n + directed[:, 0])
    closed = bool(len(f) > 0 and np.array_equal(fwd, rev))
    return {"vertices": int(len(v)), "triangles": int(len(f)), "watertight": watertight,
            "closed": closed, "non_manifold_edges": int(np.sum(counts > 2)),
            "area_mm2": float(area), "volume_mm3": float(vol),
            "components": int(mesh_components(f, len(v)).max()) + 1 if len(f) else 0}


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
