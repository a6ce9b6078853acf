"""Plane sections of meshes and point clouds: the cross-section profile of a cutting plane.

A cutting plane is given by a point ``origin`` and a normal ``n`` (any length,
not zero); the signed distance of a point ``X`` is ``d = (X - origin) . n / |n|``.
A mesh is cut exactly: each triangle whose vertices lie on both sides of the
plane contributes one segment between the two points where its crossing edges
meet the plane (linear interpolation along the edge). A point cloud has no
surface to cut, so its section is the slab ``|d| <= thickness / 2`` projected
onto the plane.

Both return a :class:`Section`: the 3D points (and segments, for a mesh) and
their coordinates ``(u, v)`` in mm in the plane basis of :func:`plane_basis`,
with ``(0, 0)`` at ``origin``. :meth:`Section.polylines` chains the segments of
a mesh section into ordered polylines (closed ones end on their first point),
so the profile can be drawn as lines.

Everything is vectorised numpy: a 330k-triangle mesh is cut in about 10-20 ms;
only the chaining of the (few thousand) section segments loops in Python
(about 1 ms for a thousand).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Section", "cloud_section", "merge_sections", "mesh_section", "plane_basis"]

# Default up direction of the profile: -y is up in the camera frame (y points down), so a
# section parallel to the image plane reads as the camera sees it.
_DEFAULT_UP = np.array([0.0, -1.0, 0.0])
# When the normal is (nearly) along y, +z is up instead (the viewport's "top" view does the same).
_FALLBACK_UP = np.array([0.0, 0.0, 1.0])
# Vertices closer to the plane than this, relative to the coordinates' magnitude, count as on
# it: a plane put through a ring of vertices then passes through them, instead of cutting slivers.
_ON_PLANE_RTOL = 1e-12


def _vector3(value: object, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{what} must be a 3-vector, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def _unit_normal(normal: object) -> np.ndarray:
    n = _vector3(normal, "normal")
    length = float(np.linalg.norm(n))
    if length == 0.0:
        raise ValueError("normal must not be the zero vector")
    return n / length


def _points3(points: object, what: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"{what} must have shape (M, 3) (or (..., 3)), got {a.shape}")
    return a.reshape(-1, 3)


def plane_basis(normal: np.ndarray, up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two orthonormal vectors ``(u, v)`` spanning the plane of ``normal``.

    ``v`` is ``up`` projected onto the plane, ``u = n x v``: the profile is seen
    as when looking along ``+n`` with ``v`` up and ``u`` to the right (so
    ``u x v = -n``, as a screen's right x up points towards the viewer).

    Parameters
    ----------
    normal : (3,) array
        Plane normal, any non-zero length.
    up : (3,) array, optional
        The direction drawn upwards. Default ``-y`` (up in the camera frame,
        whose y points down), or ``+z`` when the normal is within 0.06 degrees
        of the y axis.

    Returns
    -------
    u, v : (3,) arrays
        Unit vectors, orthogonal to each other and to ``normal``.

    Raises
    ------
    ValueError
        If ``normal`` is zero or not a finite 3-vector, or ``up`` is parallel to it.

    Examples
    --------
    >>> u, v = plane_basis([0, 0, 1])
    >>> u.tolist(), v.tolist()
    ([1.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    >>> [w.round(12).tolist() for w in plane_basis([0, 2, 0])]
    [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    n = _unit_normal(normal)
    if up is None:
        v = _DEFAULT_UP - n * float(_DEFAULT_UP @ n)
        if np.linalg.norm(v) < 1e-3:
            v = _FALLBACK_UP - n * float(_FALLBACK_UP @ n)
    else:
        w = _vector3(up, "up")
        v = w - n * float(w @ n)
        if np.linalg.norm(v) <= 1e-9 * max(float(np.linalg.norm(w)), 1e-300):
            raise ValueError(f"up {w.tolist()} is parallel to the normal {n.tolist()}")
    v = v / np.linalg.norm(v)
    u = np.cross(n, v)
    return u / np.linalg.norm(u) + 0.0, v + 0.0  # + 0.0: no -0.0 components


@dataclass(frozen=True, eq=False)
class Section:
    """The section of a mesh or a point cloud by a plane, in 3D and in the plane's 2D basis.

    Attributes
    ----------
    kind : str
        ``"mesh"`` (segments of an exact cut) or ``"cloud"`` (a projected slab).
    origin, normal : (3,) arrays
        The plane: a point on it (mm) and its unit normal.
    u, v : (3,) arrays
        The plane basis (:func:`plane_basis`); 2D coordinates are ``(X - origin) . (u, v)``.
    points : (N, 3) array
        Section points on the plane, mm: the distinct segment endpoints of a mesh
        section, the projected slab points of a cloud section.
    uv : (N, 2) array
        ``points`` in the plane basis, mm.
    segments : (S, 2, 3) array
        Mesh section segments, mm (``(0, 2, 3)`` for a cloud).
    segments_uv : (S, 2, 2) array
        ``segments`` in the plane basis, mm.
    source_index : (S,) or (N,) int64 array
        The triangle of each segment (mesh) or the input point of each point (cloud).
    distance : (N,) array
        Signed distance of each cloud point from the plane before projection, mm
        (zeros for a mesh section).
    thickness_mm : float or None
        The slab thickness of a cloud section.
    """

    kind: str
    origin: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    v: np.ndarray
    points: np.ndarray
    uv: np.ndarray
    segments: np.ndarray
    segments_uv: np.ndarray
    source_index: np.ndarray
    distance: np.ndarray
    thickness_mm: float | None = None

    @property
    def n_points(self) -> int:
        """Number of section points (distinct segment endpoints for a mesh)."""
        return int(len(self.points))

    @property
    def n_segments(self) -> int:
        """Number of segments (0 for a cloud section)."""
        return int(len(self.segments))

    def to_plane(self, xyz: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` mm to plane coordinates ``(..., 2)`` mm (projecting them)."""
        d = np.asarray(xyz, dtype=np.float64) - self.origin
        return np.stack([d @ self.u, d @ self.v], axis=-1)

    def to_world(self, uv: np.ndarray) -> np.ndarray:
        """Plane coordinates ``(..., 2)`` mm to world points ``(..., 3)`` mm on the plane."""
        a = np.asarray(uv, dtype=np.float64)
        return self.origin + a[..., :1] * self.u + a[..., 1:2] * self.v

    def length_mm(self) -> float:
        """Total length of the mesh section's segments, mm (0 for a cloud section)."""
        if not len(self.segments):
            return 0.0
        return float(np.linalg.norm(self.segments[:, 1] - self.segments[:, 0], axis=1).sum())

    def bounds_uv(self) -> np.ndarray | None:
        """``[u_min, v_min, u_max, v_max]`` of the section points, mm; None when empty."""
        if not len(self.uv):
            return None
        return np.concatenate([self.uv.min(axis=0), self.uv.max(axis=0)])

    def extent_mm(self) -> tuple[float, float]:
        """Width (along ``u``) and height (along ``v``) of the section, mm; ``(0, 0)`` if empty."""
        b = self.bounds_uv()
        if b is None:
            return 0.0, 0.0
        return float(b[2] - b[0]), float(b[3] - b[1])

    def polylines(self, tol_mm: float | None = None, plane: bool = False) -> list[np.ndarray]:
        """Chain the segments into ordered polylines.

        Endpoints are joined when they fall into the same cell of a grid of
        ``tol_mm`` (their coordinates rounded to multiples of it). The endpoints
        that neighbouring triangles share are bit-identical (:func:`mesh_section`
        interpolates each edge from the same end), so the default tolerance only
        has to absorb duplicated vertices of an unwelded mesh. A chain stops at
        a branch point (a point shared by more than two segments) or at an open
        end; a closed chain ends on its first point.

        Parameters
        ----------
        tol_mm : float, optional
            Join tolerance, mm; default 1e-6 mm.
        plane : bool
            Return ``(K, 2)`` plane coordinates instead of ``(K, 3)`` world points.

        Returns
        -------
        list of (K, 3) or (K, 2) arrays
            In a deterministic order; empty for a cloud section.

        Raises
        ------
        ValueError
            If ``tol_mm`` is not finite and > 0.
        """
        tol = 1e-6 if tol_mm is None else float(tol_mm)
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol_mm must be finite and > 0, got {tol_mm!r}")
        if not len(self.segments):
            return []
        ends = self.segments.reshape(-1, 3)
        keys = np.round((ends - self.origin) / tol).astype(np.int64)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        node_xyz = ends[first]
        nodes = inverse.reshape(-1, 2)
        nodes = nodes[nodes[:, 0] != nodes[:, 1]]  # collapsed at this tolerance
        chains = _chain(nodes, len(node_xyz))
        coords = node_xyz if not plane else self.to_plane(node_xyz)
        return [coords[c] for c in chains]


def _chain(nodes: np.ndarray, n_nodes: int) -> list[np.ndarray]:
    """Walk the graph of segments ``nodes`` (S, 2) into node sequences (one per chain)."""
    n_seg = len(nodes)
    flat = nodes.ravel()
    degree = np.bincount(flat, minlength=n_nodes)
    order = np.argsort(flat, kind="stable")
    incident = (order // 2).tolist()  # segments around each node, grouped by node
    start = np.concatenate([[0], np.cumsum(degree)]).tolist()
    cursor = start[:-1].copy()
    used = [False] * n_seg
    a_list, b_list = nodes[:, 0].tolist(), nodes[:, 1].tolist()
    deg = degree.tolist()

    def next_segment(node: int) -> int:
        i, end = cursor[node], start[node + 1]
        while i < end and used[incident[i]]:
            i += 1
        cursor[node] = i
        return incident[i] if i < end else -1

    def walk(first: int) -> list[int]:
        path = [first]
        cur = first
        forward = True
        while True:
            s = next_segment(cur)
            if s < 0:
                break
            if len(path) == 1:
                forward = a_list[s] == cur
            used[s] = True
            cur = b_list[s] if a_list[s] == cur else a_list[s]
            path.append(cur)
            if deg[cur] != 2 or cur == first:
                break
        # Run the way the first segment points (the triangles' winding, where it is consistent).
        return path if forward else path[::-1]

    chains: list[np.ndarray] = []
    # Open ends and branch points first, so open chains are walked from one end.
    for node in np.flatnonzero(degree != 2).tolist():
        while next_segment(node) >= 0:
            chains.append(np.asarray(walk(node), dtype=np.int64))
    for s in range(n_seg):
        if not used[s]:
            chains.append(np.asarray(walk(a_list[s]), dtype=np.int64))
    return chains


def _make(kind: str, origin: np.ndarray, n: np.ndarray, up: np.ndarray | None,
          points: np.ndarray, segments: np.ndarray, source: np.ndarray,
          distance: np.ndarray, thickness: float | None = None) -> Section:
    u, v = plane_basis(n, up)
    rel = points - origin
    srel = segments - origin
    return Section(kind=kind, origin=origin, normal=n, u=u, v=v, points=points,
                   uv=np.stack([rel @ u, rel @ v], axis=-1),
                   segments=segments,
                   segments_uv=np.stack([srel @ u, srel @ v], axis=-1),
                   source_index=source.astype(np.int64), distance=distance,
                   thickness_mm=thickness)


def _cut(vertices: np.ndarray, triangles: np.ndarray, d: np.ndarray,
         above: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segments ``(S, 2, 3)`` and triangle indices of the triangles ``above`` splits."""
    # Column gathers of one byte per vertex: the whole-mesh pass is the costly part.
    a8 = above.view(np.uint8)
    t0, t1, t2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    count = a8[t0] + a8[t1] + a8[t2]
    crossing = (count == 1) | (count == 2)
    bad = ~np.isfinite(d)
    if bad.any():  # triangles touching a non-finite vertex are skipped
        crossing &= ~(bad[t0] | bad[t1] | bad[t2])
    hit = np.flatnonzero(crossing)
    if not len(hit):
        return np.zeros((0, 2, 3)), np.zeros(0, np.int64)
    tri, cnt = triangles[hit], count[hit]
    fa = above[tri]
    # The lone vertex: the one on its own side; both crossing edges start from it.
    lone = np.where(cnt == 1, np.argmax(fa, axis=1), np.argmin(fa, axis=1))
    rows = np.arange(len(hit))
    k0 = tri[rows, lone]
    k1 = tri[rows, (lone + 1) % 3]
    k2 = tri[rows, (lone + 2) % 3]

    def meet(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        # Interpolate from the vertex below to the one above, whichever triangle asks:
        # the two triangles of an edge then get the bit-identical point.
        lo = np.where(above[i], j, i)
        hi = np.where(above[i], i, j)
        dl, dh = d[lo][:, None], d[hi][:, None]
        p = vertices[lo] + dl / (dl - dh) * (vertices[hi] - vertices[lo])
        p = np.where(dh == 0.0, vertices[hi], p)
        return np.where(dl == 0.0, vertices[lo], p)

    a, b = meet(k0, k1), meet(k0, k2)
    # Keep the triangles' winding: for an outward-oriented closed mesh the profile then
    # runs one way round (clockwise in (u, v), the plane seen along +n).
    flip = (cnt == 2)[:, None]
    seg = np.stack([np.where(flip, b, a), np.where(flip, a, b)], axis=1)
    return seg + 0.0, hit  # + 0.0 turns -0.0 into 0.0 (endpoints are compared bytewise)


def mesh_section(vertices: np.ndarray, triangles: np.ndarray, origin: np.ndarray,
                 normal: np.ndarray, *, up: np.ndarray | None = None) -> Section:
    """Exact section of a triangle mesh by a plane: one segment per crossing triangle.

    Parameters
    ----------
    vertices : (V, 3) array
        Vertex positions, mm. Triangles touching a non-finite vertex are skipped.
    triangles : (F, 3) integer array
        Vertex indices.
    origin : (3,) array
        A point on the plane, mm; ``(0, 0)`` of the plane coordinates.
    normal : (3,) array
        Plane normal, any non-zero length.
    up : (3,) array, optional
        Passed to :func:`plane_basis`.

    Returns
    -------
    Section
        ``kind == "mesh"``; segments ``(S, 2, 3)`` mm, their triangle indices,
        and the distinct endpoints as ``points``.

    Raises
    ------
    ValueError
        On a zero or non-finite normal or origin, or shapes, dtypes or indices out of range.

    Notes
    -----
    With ``d_i`` the signed distance of vertex ``i``, an edge ``(i, j)`` with
    ``d_i < 0 <= d_j`` meets the plane at ``X_i + d_i / (d_i - d_j) (X_j - X_i)``.
    Vertices on the plane (within ``1e-12`` of the coordinates' magnitude) count as
    being on the positive side, as if the plane were shifted by an
    infinitesimal towards ``-n`` (a symbolic perturbation). The cut is then
    consistent: a plane through vertices passes through them exactly, an edge
    lying in the plane is returned once (by the triangle on the negative side),
    triangles lying in the plane add nothing, and the zero-length segments of
    triangles touching the plane in one vertex are dropped, as are duplicated
    segments. Where that finds nothing although vertices lie on the plane (it
    touches the mesh from the negative side, say a face lying in it), the cut is
    redone with the perturbation the other way, so a face in the plane gives
    its outline whichever side the mesh is on. A mesh touching the plane in a
    single point gives an empty section.

    Examples
    --------
    >>> v = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]])
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])  # a tetrahedron
    >>> s = mesh_section(v, f, origin=[0, 0, 1], normal=[0, 0, 1])
    >>> s.n_segments, s.n_points, round(s.length_mm(), 6)
    (3, 3, 3.414214)
    >>> [len(p) for p in s.polylines()]  # one closed triangle: 3 points + the first again
    [4]
    """
    verts = np.asarray(vertices, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {verts.shape}")
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must have shape (F, 3), got {tri.shape}")
    if tri.size and not np.issubdtype(tri.dtype, np.integer):
        raise ValueError(f"triangles must hold integer vertex indices, got dtype {tri.dtype}")
    tri = np.ascontiguousarray(tri, dtype=np.int64)
    if tri.size and (tri.min() < 0 or tri.max() >= len(verts)):
        raise ValueError(f"triangle indices must lie in 0..{len(verts) - 1}, "
                         f"got {int(tri.min())}..{int(tri.max())}")
    o = _vector3(origin, "origin")
    n = _unit_normal(normal)
    empty = _make("mesh", o, n, up, np.zeros((0, 3)), np.zeros((0, 2, 3)), np.zeros(0),
                  np.zeros(0))
    if not tri.size:
        return empty
    # einsum, not verts @ n: BLAS is several times slower on (V, 3) x (3,)
    d = np.einsum("ij,j->i", verts, n) - float(o @ n)
    finite = np.isfinite(d)
    if not finite.any():
        return empty
    # rounding errors of d scale with the coordinates' magnitude
    mag = float(np.abs(verts if finite.all() else verts[finite]).max())
    size = max(mag + float(np.abs(o).max()), 1.0)
    d[np.abs(d) <= _ON_PLANE_RTOL * size] = 0.0
    seg, hit = _cut(verts, tri, d, d >= 0.0)
    if not len(seg) and (d == 0.0).any():
        seg, hit = _cut(verts, tri, d, d > 0.0)
    if not len(seg):
        return empty
    points, inverse = np.unique(seg.reshape(-1, 3), axis=0, return_inverse=True)
    pairs = inverse.reshape(-1, 2)
    keep = pairs[:, 0] != pairs[:, 1]  # zero length: a triangle touching in one vertex
    pairs, seg, hit = pairs[keep], seg[keep], hit[keep]
    # Duplicates (an edge in the plane reported by two triangles), in their first order.
    _, first = np.unique(np.sort(pairs, axis=1), axis=0, return_index=True)
    first = np.sort(first)
    seg, hit = seg[first], hit[first]
    used = np.unique(pairs[first])
    return _make("mesh", o, n, up, points[used], seg, hit, np.zeros(len(used)))


def cloud_section(points: np.ndarray, origin: np.ndarray, normal: np.ndarray,
                  thickness_mm: float, *, up: np.ndarray | None = None) -> Section:
    """Section of a point cloud: the points of a slab around the plane, projected onto it.

    Parameters
    ----------
    points : (M, 3) array (or an organised (H, W, 3) cloud)
        Points, mm; NaN points are ignored.
    origin : (3,) array
        A point on the plane, mm.
    normal : (3,) array
        Plane normal, any non-zero length.
    thickness_mm : float
        Slab thickness: points with ``|d| <= thickness_mm / 2`` are kept.
    up : (3,) array, optional
        Passed to :func:`plane_basis`.

    Returns
    -------
    Section
        ``kind == "cloud"``; ``points`` projected (``X - d n``), ``source_index``
        the flat index of each kept input point, ``distance`` its ``d``.

    Raises
    ------
    ValueError
        On a zero normal, bad shapes, or a thickness that is not finite and > 0.

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0.4], [1, 2, -0.3], [5, 5, 2.0]])
    >>> s = cloud_section(pts, [0, 0, 0], [0, 0, 1], thickness_mm=1.0)
    >>> s.points.tolist(), s.source_index.tolist(), s.extent_mm()
    ([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]], [0, 1], (1.0, 2.0))
    """
    pts = _points3(points, "points")
    o = _vector3(origin, "origin")
    n = _unit_normal(normal)
    t = float(thickness_mm)
    if not (np.isfinite(t) and t > 0):
        raise ValueError(f"thickness_mm must be finite and > 0, got {thickness_mm!r}")
    d = np.einsum("ij,j->i", pts, n) - float(o @ n)
    with np.errstate(invalid="ignore"):
        keep = np.flatnonzero(np.abs(d) <= t / 2)  # NaN compares False
    dk = d[keep]
    proj = pts[keep] - dk[:, None] * n + 0.0
    return _make("cloud", o, n, up, proj, np.zeros((0, 2, 3)), keep, dk, t)


def merge_sections(sections: list[Section] | tuple[Section, ...]) -> Section:
    """One section of several parts cut by the same plane (a scene of meshes and clouds).

    Parameters
    ----------
    sections : sequence of Section
        At least one; all with the same plane and basis.

    Returns
    -------
    Section
        Points, segments and distances concatenated; ``kind`` is ``"mesh"`` or
        ``"cloud"`` when all parts are of that kind, else ``"mixed"``;
        ``source_index`` is concatenated too, so it indexes into each part's own
        input (keep the parts to tell them apart). A single part is returned as is.

    Raises
    ------
    ValueError
        If ``sections`` is empty or the planes differ.

    Examples
    --------
    >>> a = cloud_section(np.array([[0.0, 0, 0.1]]), [0, 0, 0], [0, 0, 1], 1.0)
    >>> b = cloud_section(np.array([[2.0, 0, -0.2]]), [0, 0, 0], [0, 0, 1], 1.0)
    >>> m = merge_sections([a, b])
    >>> m.kind, m.n_points, m.extent_mm()
    ('cloud', 2, (2.0, 0.0))
    """
    parts = list(sections)
    if not parts:
        raise ValueError("merge_sections needs at least one section")
    if len(parts) == 1:
        return parts[0]
    ref = parts[0]
    for p in parts[1:]:
        if not all(np.allclose(getattr(p, k), getattr(ref, k), rtol=0, atol=1e-9)
                   for k in ("origin", "normal", "u", "v")):
            raise ValueError("merge_sections needs sections of one plane and basis; got "
                             f"origin {p.origin.tolist()} normal {p.normal.tolist()} besides "
                             f"origin {ref.origin.tolist()} normal {ref.normal.tolist()}")
    kinds = {p.kind for p in parts}
    thick = {p.thickness_mm for p in parts if p.thickness_mm is not None}
    return Section(kind=kinds.pop() if len(kinds) == 1 else "mixed", origin=ref.origin,
                   normal=ref.normal, u=ref.u, v=ref.v,
                   points=np.concatenate([p.points for p in parts]),
                   uv=np.concatenate([p.uv for p in parts]),
                   segments=np.concatenate([p.segments for p in parts]),
                   segments_uv=np.concatenate([p.segments_uv for p in parts]),
                   source_index=np.concatenate([p.source_index for p in parts]),
                   distance=np.concatenate([p.distance for p in parts]),
                   thickness_mm=thick.pop() if len(thick) == 1 else None)
