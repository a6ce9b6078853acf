"""Edits of the fused clouds before meshing, as data: crop box, lasso eraser, plane cut.

A technician cleans a scan before it is meshed: keeps what is inside a box
around the sculpture, erases stray points (the turntable, a support, a hand)
with a lasso drawn on the screen, and removes the base plane the object stood
on. Each edit is a small record, kept in order in ``model/edits.json`` of the
session, so the window and the CLI (``fringescan mesh``) apply exactly the
same edits to the same points.

Frame: every edit is expressed in the **model frame** (view 0's camera frame,
mm) — the frame the registered views are fused in and the window draws them
in. Edits are applied, in order, as a keep mask: a point survives when every
edit keeps it.

Kinds (``"op"``):

``crop``
    An oriented box: ``center`` (3,), ``axes`` (3, 3; rows are the box's unit
    axes) and ``half_size`` (3,), mm. Points inside are kept
    (``"keep": "inside"``, the default) or removed (``"outside"``).
``erase``
    A lasso: a polygon in window pixels (``polygon_px`` (K, 2), origin at the
    top left, y down) with the camera that drew it: ``view_projection`` (4, 4),
    the renderer's combined view and projection matrix that maps model-frame
    points to normalised device coordinates, and ``size_px`` (width, height).
    Every point whose projection falls inside the polygon is removed, through
    the whole depth (as CloudCompare's segmentation tool does); points behind
    the camera are left alone.
``plane``
    A half space: ``normal`` (3,, unit, pointing into the object),
    ``offset`` (mm; the plane is ``n . x = offset``) and ``margin_mm``: points
    with ``n . x < offset + margin_mm`` are removed (the base plane and all
    below it).

Examples
--------
>>> pts = np.array([[0.0, 0, 0], [5, 0, 0], [50, 0, 0]])
>>> box = crop_box(center=[0, 0, 0], half_size=[10, 10, 10])
>>> apply_edits(pts, [box]).tolist()
[True, True, False]
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EDITS_FILE", "EditError", "apply_edits", "crop_box", "deviation",
           "edits_path", "fit_base_plane", "lasso", "load_edits", "plane_cut", "project_points",
           "sample_surface", "save_edits"]

EDITS_FILE = "edits.json"
_VERSION = 1


class EditError(ValueError):
    """An edit record that cannot be right (named by its index and key)."""


# ------------------------------------------------------------------ constructors
def crop_box(center: Any, half_size: Any, axes: Any = None, keep: str = "inside") -> dict:
    """A crop-box edit (model frame, mm); ``axes`` rows are the box axes (default: x, y, z).

    Examples
    --------
    >>> crop_box([0, 0, 1000], [50, 50, 50])["op"]
    'crop'
    """
    ax = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64).reshape(3, 3)
    return _checked({"op": "crop", "center": _vec(center), "axes": ax.tolist(),
                     "half_size": _vec(half_size), "keep": keep}, 0)


def lasso(polygon_px: Any, view_projection: Any, size_px: Any) -> dict:
    """A lasso-erase edit: the polygon in window pixels and the camera that drew it."""
    poly = np.asarray(polygon_px, dtype=np.float64).reshape(-1, 2)
    return _checked({"op": "erase", "polygon_px": poly.tolist(),
                     "view_projection": np.asarray(view_projection, dtype=np.float64)
                     .reshape(4, 4).tolist(),
                     "size_px": [int(size_px[0]), int(size_px[1])]}, 0)


def plane_cut(normal: Any, offset: float, margin_mm: float = 1.0) -> dict:
    """A plane-cut edit: remove ``n . x < offset + margin_mm`` (``n`` into the object)."""
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(n))
    if not norm > 0:
        raise EditError("plane normal is zero")
    return _checked({"op": "plane", "normal": (n / norm).tolist(), "offset": float(offset),
                     "margin_mm": float(margin_mm)}, 0)


def _vec(v: Any) -> list[float]:
    return np.asarray(v, dtype=np.float64).reshape(3).tolist()


def _checked(edit: Any, i: int) -> dict:
    """Validate one edit record; errors name the edit and the key."""
    where = f"edit {i}"
    if not isinstance(edit, dict):
        raise EditError(f"{where}: an edit is an object with an 'op', got {type(edit).__name__}")
    op = edit.get("op")
    need = {"crop": ("center", "axes", "half_size"),
            "erase": ("polygon_px", "view_projection", "size_px"),
            "plane": ("normal", "offset")}
    if op not in need:
        raise EditError(f"{where}: op must be one of crop, erase, plane; got {op!r}")
    for key in need[op]:
        if key not in edit:
            raise EditError(f"{where} ({op}): key {key!r} is missing")
    try:
        if op == "crop":
            hs = np.asarray(edit["half_size"], dtype=np.float64).reshape(3)
            ax = np.asarray(edit["axes"], dtype=np.float64).reshape(3, 3)
            np.asarray(edit["center"], dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(hs)) or np.any(hs <= 0):
                raise EditError(f"{where} (crop): half_size must be positive mm, got "
                                f"{hs.tolist()}")
            if not np.allclose(ax @ ax.T, np.eye(3), atol=1e-6):
                raise EditError(f"{where} (crop): axes must be orthonormal rows")
            if edit.get("keep", "inside") not in ("inside", "outside"):
                raise EditError(f"{where} (crop): keep must be 'inside' or 'outside', got "
                                f"{edit.get('keep')!r}")
        elif op == "erase":
            poly = np.asarray(edit["polygon_px"], dtype=np.float64).reshape(-1, 2)
            if len(poly) < 3:
                raise EditError(f"{where} (erase): a lasso needs at least 3 points, got "
                                f"{len(poly)}")
            np.asarray(edit["view_projection"], dtype=np.float64).reshape(4, 4)
            w, h = (int(x) for x in edit["size_px"])
            if w <= 0 or h <= 0:
                raise EditError(f"{where} (erase): size_px must be positive, got {[w, h]}")
        else:
            n = np.asarray(edit["normal"], dtype=np.float64).reshape(3)
            if not abs(np.linalg.norm(n) - 1.0) < 1e-6:
                raise EditError(f"{where} (plane): normal must be a unit vector")
            float(edit["offset"])
            float(edit.get("margin_mm", 1.0))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, EditError):
            raise
        raise EditError(f"{where} ({op}): {exc}") from None
    return edit


# ------------------------------------------------------------------ applying
def project_points(points: np.ndarray, view_projection: Any, size_px: Any
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Window pixels (x right, y down; origin top left) of model-frame points, and in-front mask.

    ``view_projection`` maps homogeneous model points to clip space (VTK's
    ``GetCompositeProjectionTransformMatrix(aspect, -1, 1)``, OpenGL's
    ``P @ V``); normalised device coordinates ``[-1, 1]`` become pixels.

    Examples
    --------
    >>> px, ok = project_points(np.array([[0.0, 0, 0]]), np.eye(4), (200, 100))
    >>> px.tolist(), ok.tolist()
    ([[100.0, 50.0]], [True])
    """
    M = np.asarray(view_projection, dtype=np.float64).reshape(4, 4)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    clip = p @ M[:3, :3].T + M[:3, 3]
    w = p @ M[3, :3] + M[3, 3]
    front = w > 1e-12
    wsafe = np.where(front, w, 1.0)
    ndc = clip[:, :2] / wsafe[:, None]
    W, H = float(size_px[0]), float(size_px[1])
    px = np.empty((len(p), 2))
    px[:, 0] = (ndc[:, 0] + 1.0) * 0.5 * W
    px[:, 1] = (1.0 - ndc[:, 1]) * 0.5 * H  # y down in the window
    return px, front


def _inside_polygon(px: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over points (loop over the polygon's edges)."""
    x, y = px[:, 0], px[:, 1]
    inside = np.zeros(len(px), dtype=bool)
    xj, yj = poly[-1]
    for xi, yi in poly:
        crosses = (yi > y) != (yj > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = (xj - xi) * (y - yi) / (yj - yi) + xi
        inside ^= crosses & (x < xint)
        xj, yj = xi, yi
    return inside


def apply_edits(points: np.ndarray, edits: list[dict] | None) -> np.ndarray:
    """The keep mask of ``points`` (model frame, mm) after ``edits`` in order.

    Examples
    --------
    >>> pts = np.array([[0.0, 0, -5], [0, 0, 0.5], [0, 0, 20]])
    >>> apply_edits(pts, [plane_cut([0, 0, 1], 0.0, margin_mm=1.0)]).tolist()
    [False, False, True]
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.ones(len(p), dtype=bool)
    for i, e in enumerate(edits or []):
        e = _checked(e, i)
        if e["op"] == "crop":
            ax = np.asarray(e["axes"], dtype=np.float64).reshape(3, 3)
            local = (p - np.asarray(e["center"], dtype=np.float64)) @ ax.T
            inside = np.all(np.abs(local) <= np.asarray(e["half_size"], dtype=np.float64),
                            axis=1)
            keep &= inside if e.get("keep", "inside") == "inside" else ~inside
        elif e["op"] == "erase":
            px, front = project_points(p, e["view_projection"], e["size_px"])
            poly = np.asarray(e["polygon_px"], dtype=np.float64).reshape(-1, 2)
            keep &= ~(front & _inside_polygon(px, poly))
        else:
            n = np.asarray(e["normal"], dtype=np.float64)
            keep &= p @ n >= float(e["offset"]) + float(e.get("margin_mm", 1.0))
    return keep


# ------------------------------------------------------------------ base plane
def fit_base_plane(points: np.ndarray, up: Any = None, *, threshold_mm: float = 1.0,
                   iterations: int = 500, seed: int = 0) -> tuple[np.ndarray, float, float]:
    """The plane the object stands on: RANSAC on the lowest points, normal into the object.

    Parameters
    ----------
    points : (M, 3) array, mm
    up : (3,) array, optional
        The object's up direction (the turntable axis). Without it, the
        direction of least spread of the points (the normal of a dominant
        plane) is tried both ways and the one with the object above is kept.
    threshold_mm : float
        Inlier distance of the RANSAC fit.

    Returns
    -------
    normal, offset, inlier_share
        ``normal . x = offset`` with ``normal`` pointing to the bulk of the
        points; the share of all points within ``threshold_mm`` of it.

    Raises
    ------
    EditError
        Fewer than 3 points, or no plane with at least 1 % of the points.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 3:
        raise EditError("base plane: fewer than 3 points")
    rng = np.random.default_rng(seed)
    if up is not None:
        u = np.asarray(up, dtype=np.float64).reshape(3)
        u = u / np.linalg.norm(u)
        h = p @ u
        # The base lies among the lowest points along the axis: sample from the lowest 20 %.
        cand = p[h <= np.quantile(h, 0.2)]
    else:
        cand = p
    best_n, best_d, best_count = None, 0.0, -1
    for _ in range(int(iterations)):
        a, b, c = cand[rng.choice(len(cand), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if up is not None and abs(n @ u) < np.cos(np.radians(30)):
            continue  # a base plane is across the axis, not along it
        d = n @ a
        count = int(np.count_nonzero(np.abs(p @ n - d) < threshold_mm))
        if count > best_count:
            best_n, best_d, best_count = n, d, count
    if best_n is None or best_count < 0.01 * len(p):
        raise EditError("base plane: no plane holds 1 % of the points; nothing to remove")
    inl = p[np.abs(p @ best_n - best_d) < threshold_mm]
    # least-squares refinement on the inliers, twice: the second time only within 3 robust
    # sigmas of the first fit, so the object's points just above the plane (where it stands
    # on it) do not pull the plane up
    for _ in range(2):
        c0 = inl.mean(axis=0)
        n = np.linalg.svd(inl - c0, full_matrices=False)[2][2]
        r = (inl - c0) @ n
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        inl = inl[np.abs(r) <= max(3.0 * sigma, 1e-9)]
    c0 = inl.mean(axis=0)
    n = np.linalg.svd(inl - c0, full_matrices=False)[2][2]
    inl = p[np.abs(p @ n - n @ c0) < threshold_mm]
    ref = u if up is not None else (p.mean(axis=0) - c0)
    if n @ ref < 0:
        n = -n
    return n, float(n @ c0), float(len(inl) / len(p))


# ------------------------------------------------------------------ deviation
def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, *, seed: int = 0
                   ) -> np.ndarray:
    """``n`` points uniformly by area on a triangle mesh (mm).

    Examples
    --------
    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]); t = np.array([[0, 1, 2]])
    >>> s = sample_surface(v, t, 1000)
    >>> bool(np.all(s[:, 0] + s[:, 1] <= 1 + 1e-12))
    True
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise EditError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    k = rng.choice(len(t), size=int(n), p=area / area.sum())
    r1, r2 = rng.random(int(n)), rng.random(int(n))
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * a[k] + (s * (1 - r2))[:, None] * b[k]
            + (s * r2)[:, None] * c[k])


def deviation(points: np.ndarray, ref_vertices: np.ndarray, ref_triangles: np.ndarray
              ) -> np.ndarray:
    """Signed distance (mm) of each point to a reference triangle mesh.

    Positive outside a closed reference (where its normals point), negative
    inside; for an open reference the sign follows the nearest face's normal.
    Open3D's ``RaycastingScene`` computes the exact point-to-triangle distance.

    Examples
    --------
    >>> v = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]]); t = np.array([[0, 1, 2]])
    >>> deviation(np.array([[1.0, 1, 2], [1, 1, -0.5]]), v, t).round(6).tolist()
    [2.0, -0.5]
    """
    import open3d as o3d

    v = np.asarray(ref_vertices, dtype=np.float32)
    t = np.asarray(ref_triangles, dtype=np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))
    q = o3d.core.Tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    ans = scene.compute_closest_points(q)
    closest = ans["points"].numpy().astype(np.float64)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    vv = v.astype(np.float64)
    fn = np.cross(vv[t[tri, 1]] - vv[t[tri, 0]], vv[t[tri, 2]] - vv[t[tri, 0]])
    d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - closest
    dist = np.linalg.norm(d, axis=1)
    sign = np.where(np.einsum("ij,ij->i", d, fn) < 0, -1.0, 1.0)
    return sign * dist


# ------------------------------------------------------------------ storage
def edits_path(session_path: str | os.PathLike) -> Path:
    """``model/edits.json`` of a session."""
    return Path(session_path) / "model" / EDITS_FILE


def load_edits(session_path: str | os.PathLike) -> list[dict]:
    """The session's edits in order (``[]`` when there are none); invalid ones are refused."""
    path = edits_path(session_path)
    if not path.is_file():
        return []
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise EditError(f"{path}: cannot read the edits ({exc}); fix or delete the file "
                        "to mesh without them") from None
    edits = doc.get("edits") if isinstance(doc, dict) else None
    if not isinstance(edits, list):
        raise EditError(f"{path}: expected an object with a list 'edits'")
    try:
        return [_checked(e, i) for i, e in enumerate(edits)]
    except EditError as exc:
        raise EditError(f"{path}: {exc}; fix or delete the file") from None


def save_edits(session_path: str | os.PathLike, edits: list[dict]) -> Path:
    """Write the edits (validated) to ``model/edits.json`` atomically; ``[]`` removes the file."""
    from fringescan.processing.session import atomic_write_text

    checked = [_checked(e, i) for i, e in enumerate(edits)]
    path = edits_path(session_path)
    if not checked:
        path.unlink(missing_ok=True)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"version": _VERSION, "frame": "model (view 0 camera frame)", "units": "mm",
           "edits": checked}
    atomic_write_text(path, json.dumps(doc, indent=1))
    return path
