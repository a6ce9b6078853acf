"""Registration of turntable views: priors from the axis, ICP, global registration, pose graph.

Each view is a point cloud in its own camera frame (mm). A pose is a ``(4, 4)``
transform ``T`` mapping a view's points into the object frame of the first
view, ``X_0 = R X + t`` (``T @ [X, 1]``). The turntable prior of a view at
angle ``a`` (positive = counter-clockwise seen from the tip of the axis
direction; with the rig's axis (0, -1, 0), "up" in the y-down camera frame,
that is counter-clockwise seen from above) is ``X_0 = R(axis, -a) (X - c) + c``
(the inverse of :meth:`fringescan.devices.virtual.VirtualRig.turntable_pose`).

The pipeline (:func:`register_views`):

1. every view is voxel-downsampled, given normals (estimated and oriented
   towards its camera where none are given) and FPFH features;
2. each view is aligned to the previous one by point-to-plane ICP started
   from the turntable prior; the result is *checked* (overlap fitness and
   inlier RMSE against the neighbour); where the check fails the prior is
   replaced by a global registration (FPFH + RANSAC) followed by ICP;
3. all pairs of views that overlap under those poses get an ICP edge (the
   loop closure from the last view back to the first among them) and the
   pose graph is optimised (Open3D ``global_optimization``, Levenberg-Marquardt)
   so that error does not accumulate around the circle;
4. per view diagnostics: residual against the neighbours, the loop-closure
   error of the chained pairwise transforms, views to rescan and views that
   overlap no other view (flagged and left out of the merge).

open3d is imported inside the functions (the processing layer must import
without it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fringescan.processing.progress import Progress, check_cancelled

__all__ = [
    "PairResult",
    "RegistrationResult",
    "ViewCloud",
    "axis_rotation",
    "check_cycles",
    "evaluate_pair",
    "global_register_pair",
    "icp_pair",
    "pose_difference",
    "read_session_views",
    "register_views",
    "transform_points",
    "turntable_poses",
    "view_cloud_from_ply",
]


# --------------------------------------------------------------------------- small helpers
def axis_rotation(direction: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` by ``angle_deg`` about ``direction`` (right-hand rule).

    Parameters
    ----------
    direction : (3,) float
        Axis direction (any length > 0).
    angle_deg : float
        Rotation angle, degrees; positive turns counter-clockwise seen from
        the tip of ``direction``.

    Returns
    -------
    (3, 3) float64

    Raises
    ------
    ValueError
        If the direction is not a finite non-zero 3-vector.

    Notes
    -----
    Rodrigues' formula ``R = I + sin(th) K + (1 - cos(th)) K^2``, ``K = [a]_x``;
    the same as :func:`fringescan.devices.virtual.rotation_about_axis`.

    Examples
    --------
    >>> (axis_rotation([0, -1, 0], 90) @ [1.0, 0, 0]).round(12).tolist()
    [0.0, 0.0, 1.0]
    """
    a = np.asarray(direction, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise ValueError("the axis direction must be a finite non-zero 3-vector, "
                         f"got {direction!r}")
    a = a / np.linalg.norm(a)
    th = np.deg2rad(float(angle_deg))
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def turntable_poses(angles_deg: Any, axis_point: Any, axis_direction: Any) -> np.ndarray:
    """Prior poses ``(n, 4, 4)`` of turntable views: view frame -> object frame at angle 0.

    Parameters
    ----------
    angles_deg : (n,) float
        Turntable angle of each view, degrees (positive = counter-clockwise
        seen from the tip of ``axis_direction``).
    axis_point : (3,) float
        A point of the turntable axis in the camera frame, mm.
    axis_direction : (3,) float
        Direction of the axis in the camera frame (the rig's: (0, -1, 0), up).

    Returns
    -------
    (n, 4, 4) float64
        ``T_i`` with ``X_0 = T_i [X_i, 1]``.

    Raises
    ------
    ValueError
        On non-finite angles or a bad axis.

    Notes
    -----
    ``X_0 = R(axis, -a) (X - c) + c``: the object turned by ``a`` is turned back.

    Examples
    --------
    >>> T = turntable_poses([0, 90], [0, 0, 1100], [0, -1, 0])
    >>> (T[1] @ [0.0, 0, 1200, 1]).round(9).tolist()
    [100.0, 0.0, 1100.0, 1.0]
    """
    a = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"turntable angles must be finite, got {a.tolist()}")
    c = np.asarray(axis_point, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"the axis point must be a finite 3-vector (mm), got {axis_point!r}")
    out = np.tile(np.eye(4), (a.size, 1, 1))
    for i, ang in enumerate(a):
        R = axis_rotation(axis_direction, -ang)
        out[i, :3, :3] = R
        out[i, :3, 3] = c - R @ c
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` rigid transform to ``(N, 3)`` points.

    Examples
    --------
    >>> T = np.eye(4); T[:3, 3] = [1, 2, 3]
    >>> transform_points(T, np.zeros((1, 3))).tolist()
    [[1.0, 2.0, 3.0]]
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Rotation angle (degrees) and translation (same unit as ``t``) of ``T_a^-1 T_b``.

    Parameters
    ----------
    T_a, T_b : (4, 4) float
        Rigid transforms.

    Returns
    -------
    angle_deg, translation : float

    Notes
    -----
    ``angle = arccos((trace(R) - 1) / 2)``, clipped for round-off.

    Examples
    --------
    >>> T = np.eye(4); T[:3, :3] = axis_rotation([0, 0, 1], 2.0); T[0, 3] = 0.5
    >>> [round(v, 9) for v in pose_difference(np.eye(4), T)]
    [2.0, 0.5]
    """
    D = np.linalg.inv(np.asarray(T_a, dtype=np.float64)) @ np.asarray(T_b, dtype=np.float64)
    c = np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(D[:3, 3]))


# --------------------------------------------------------------------------- clouds
@dataclass
class ViewCloud:
    """One view's points in its camera frame.

    Parameters
    ----------
    points : (N, 3) float
        Coordinates, mm (NaN rows are dropped).
    normals : (N, 3) float or None
        Unit normals; estimated (oriented towards ``viewpoint``) where None.
    colors : (N, 3) float in [0, 1] or None
        Per-point colour (e.g. the fringe background, grey); used by coloured ICP.
    name : str
        Shown in messages and diagnostics.
    viewpoint : (3,) float
        The camera centre in this view's frame (origin for fringescan views).
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    name: str = ""
    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        where = f"view '{self.name}'" if self.name else "a view"
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"{where}: points must be (N, 3) mm, got shape {p.shape}")
        keep = np.all(np.isfinite(p), axis=1)
        for attr in ("normals", "colors"):
            v = getattr(self, attr)
            if v is not None:
                v = np.asarray(v, dtype=np.float64)
                if v.shape != p.shape:
                    raise ValueError(f"{where}: {attr} must have the shape of points {p.shape}, "
                                     f"got {v.shape}")
                keep &= np.all(np.isfinite(v), axis=1)
                setattr(self, attr, v)
        self.points = p[keep]
        if self.normals is not None:
            self.normals = self.normals[keep]
        if self.colors is not None:
            self.colors = np.clip(self.colors[keep], 0.0, 1.0)


def view_cloud_from_ply(ply: dict, full_scale: float, name: str = "") -> ViewCloud:
    """A view's PLY (``session.read_ply``: x, y, z, optional nx, ny, nz and intensity) as a
    :class:`ViewCloud`, the intensity as grey colours over ``full_scale`` camera codes."""
    pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)
    nrm = (np.stack([ply["nx"], ply["ny"], ply["nz"]], axis=1).astype(np.float64)
           if "nx" in ply else None)
    col = None
    if "intensity" in ply:
        g = np.clip(ply["intensity"].astype(np.float64) / float(full_scale), 0.0, 1.0)
        col = np.repeat(g[:, None], 3, axis=1)
    return ViewCloud(pts, nrm, col, name=name)


def _label(name: str) -> str:
    """A view's name in a sentence: "view 3" for "3" and for "view 3" alike.

    Examples
    --------
    >>> _label("3"), _label("view 3"), _label("bun045")
    ('view 3', 'view 3', 'bun045')
    """
    return f"view {name}" if str(name).isdigit() else str(name)


def _as_views(clouds: Any) -> list[ViewCloud]:
    views = []
    for i, c in enumerate(clouds):
        if isinstance(c, ViewCloud):
            v = c
        elif isinstance(c, dict):
            v = ViewCloud(c["points"], c.get("normals"), c.get("colors"), str(c.get("name", i)))
        else:
            v = ViewCloud(np.asarray(c), name=str(i))
        if not v.name:
            v.name = str(i)
        views.append(v)
    return views


def _o3d_cloud(view: ViewCloud, voxel_mm: float | None) -> Any:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(view.points))
    if view.normals is not None:
        pc.normals = o3d.utility.Vector3dVector(view.normals)
    if view.colors is not None:
        pc.colors = o3d.utility.Vector3dVector(view.colors)
    if voxel_mm:
        pc = pc.voxel_down_sample(voxel_mm)
    if not pc.has_normals():
        search = (o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel_mm, max_nn=30)
                  if voxel_mm else o3d.geometry.KDTreeSearchParamKNN(16))
        pc.estimate_normals(search)
        pc.orient_normals_towards_camera_location(np.asarray(view.viewpoint, dtype=np.float64))
    else:
        pc.normalize_normals()
    return pc


def _fpfh(pc: Any, voxel_mm: float) -> Any:
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_mm, max_nn=100))


@dataclass
class PairResult:
    """Outcome of aligning a source view to a target view.

    Attributes
    ----------
    transformation : (4, 4) float
        Maps source points into the target frame.
    fitness : float
        Fraction of source points with a target point within the correspondence distance.
    inlier_rmse : float
        RMS distance of those correspondences, mm.
    information : (6, 6) float
        Information matrix of the alignment (for the pose graph).
    method : str
        ``"icp"``, ``"colored-icp"``, ``"global+icp"`` or ``"none"``.
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    information: np.ndarray
    method: str = "icp"


def _to_o3d(view: ViewCloud | Any, voxel_mm: float | None) -> Any:
    if isinstance(view, ViewCloud):
        return _o3d_cloud(view, voxel_mm)
    if isinstance(view, np.ndarray):
        return _o3d_cloud(ViewCloud(view), voxel_mm)
    return view


def evaluate_pair(source: Any, target: Any, transformation: np.ndarray,
                  max_distance_mm: float) -> tuple[float, float]:
    """Overlap fitness and inlier RMSE (mm) of ``source`` moved onto ``target``.

    Parameters
    ----------
    source, target : ViewCloud, (N, 3) array or open3d PointCloud
    transformation : (4, 4) float
        Source -> target.
    max_distance_mm : float
        Correspondence distance.

    Returns
    -------
    fitness, inlier_rmse : float

    Examples
    --------
    >>> p = np.random.default_rng(0).uniform(0, 10, (500, 3))
    >>> f, r = evaluate_pair(p, p, np.eye(4), 0.5)
    >>> round(f, 3), round(r, 6)
    (1.0, 0.0)
    """
    import open3d as o3d

    s, t = _to_o3d(source, None), _to_o3d(target, None)
    ev = o3d.pipelines.registration.evaluate_registration(
        s, t, float(max_distance_mm), np.asarray(transformation, dtype=np.float64))
    return float(ev.fitness), float(ev.inlier_rmse)


def icp_pair(source: Any, target: Any, init: np.ndarray, *, voxel_mm: float = 1.0,
             scales: tuple[float, ...] = (4.0, 2.0, 1.0), method: str = "point_to_plane",
             max_iterations: int = 40) -> PairResult:
    """Multi-scale ICP of ``source`` onto ``target`` started from ``init``.

    Parameters
    ----------
    source, target : ViewCloud, (N, 3) array or open3d PointCloud (with normals)
        Points in mm. ViewCloud/arrays are downsampled at ``voxel_mm``.
    init : (4, 4) float
        Initial source -> target transform.
    voxel_mm : float
        Sampling of the clouds, mm; the correspondence distance at each
        stage is ``scale * 1.5 * voxel_mm``.
    scales : tuple of float
        Coarse -> fine multipliers of the correspondence distance.
    method : {"point_to_plane", "colored"}
        Point-to-plane ICP (Chen & Medioni), or coloured ICP (Park et al.)
        where both clouds carry colours (falls back to point-to-plane otherwise).
    max_iterations : int
        Per stage.

    Returns
    -------
    PairResult
        Fitness and RMSE at the finest correspondence distance.

    Raises
    ------
    ValueError
        On an unknown method, non-positive voxel size or too few points.

    Notes
    -----
    Point-to-plane ICP minimises ``sum ((R p + t - q) . n_q)^2`` over closest
    pairs within the distance; the information matrix is Open3D's
    ``get_information_matrix_from_point_clouds`` at the finest distance.

    References
    ----------
    Y. Chen, G. Medioni, "Object modelling by registration of multiple range
    images", Image Vis. Comput. 10 (1992). J. Park, Q.-Y. Zhou, V. Koltun,
    "Colored point cloud registration revisited", ICCV 2017.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> x, y = rng.uniform(-20, 20, (2, 3000))
    >>> p = np.stack([x, y, 0.02 * (x**2 - y**2) + 3 * np.sin(x / 5)], 1)
    >>> T = np.eye(4); T[:3, 3] = [0.5, -0.3, 0.2]
    >>> r = icp_pair(p, transform_points(T, p), np.eye(4), voxel_mm=1.0)
    >>> bool(np.abs(r.transformation[:3, 3] - [0.5, -0.3, 0.2]).max() < 0.01)
    True
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if method not in ("point_to_plane", "colored"):
        raise ValueError(f"method must be 'point_to_plane' or 'colored', got {method!r}")
    if not voxel_mm > 0:
        raise ValueError(f"voxel_mm must be > 0, got {voxel_mm}")
    s, t = _to_o3d(source, voxel_mm), _to_o3d(target, voxel_mm)
    if len(s.points) < 10 or len(t.points) < 10:
        raise ValueError(f"ICP needs at least 10 points per cloud, got {len(s.points)} and "
                         f"{len(t.points)}")
    T = np.asarray(init, dtype=np.float64).copy()
    used = "icp"
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                      max_iteration=int(max_iterations))
    for sc in scales:
        d = float(sc) * 1.5 * voxel_mm
        if method == "colored" and s.has_colors() and t.has_colors():
            res = reg.registration_colored_icp(
                s, t, d, T, reg.TransformationEstimationForColoredICP(lambda_geometric=0.968),
                crit)
            used = "colored-icp"
        else:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d / 2.0))
            res = reg.registration_icp(s, t, d, T, est, crit)
        T = np.asarray(res.transformation).copy()
    d = float(scales[-1]) * 1.5 * voxel_mm
    ev = reg.evaluate_registration(s, t, d, T)
    info = np.asarray(reg.get_information_matrix_from_point_clouds(s, t, d, T))
    return PairResult(T, float(ev.fitness), float(ev.inlier_rmse), info, used)


def global_register_pair(source: Any, target: Any, *, voxel_mm: float = 2.0,
                         rng: int | np.random.Generator | None = 0,
                         max_iterations: int = 400000, confidence: float = 0.9999,
                         source_features: Any = None, target_features: Any = None) -> np.ndarray:
    """Global registration (FPFH features + RANSAC), no initial pose needed.

    Parameters
    ----------
    source, target : ViewCloud, (N, 3) array or open3d PointCloud (with normals)
        Points in mm; downsampled at ``voxel_mm``.
    voxel_mm : float
        Feature scale: normals within 3 voxels, FPFH within 5 voxels.
    rng : int, Generator or None
        Seeds Open3D's RANSAC sampler (reproducible results).
    max_iterations, confidence : int, float
        RANSAC stopping criteria.
    source_features, target_features : open3d Feature, optional
        Precomputed FPFH of the (already downsampled) clouds.

    Returns
    -------
    (4, 4) float64
        Coarse source -> target transform; refine it with :func:`icp_pair`.

    Notes
    -----
    Mutual nearest neighbours in FPFH space; RANSAC on 3-point samples with
    edge-length (0.9) and distance (1.5 voxels) checkers, point-to-point
    estimation.

    References
    ----------
    R. B. Rusu, N. Blodow, M. Beetz, "Fast point feature histograms (FPFH) for
    3D registration", ICRA 2009.

    Examples
    --------
    >>> rng = np.random.default_rng(2)
    >>> x, y = rng.uniform(-30, 30, (2, 6000))
    >>> p = np.stack([x, y, 8 * np.sin(x / 7) * np.cos(y / 9)], 1)
    >>> T = np.eye(4); T[:3, :3] = axis_rotation([0, 0, 1], 40); T[:3, 3] = [5, 0, 2]
    >>> G = global_register_pair(p, transform_points(T, p), voxel_mm=1.5, rng=0)
    >>> pose_difference(G, T)[0] < 5
    True
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    seed = int(np.random.default_rng(rng).integers(0, 2**31 - 1))
    o3d.utility.random.seed(seed)
    s, t = _to_o3d(source, voxel_mm), _to_o3d(target, voxel_mm)
    fs = source_features if source_features is not None else _fpfh(s, voxel_mm)
    ft = target_features if target_features is not None else _fpfh(t, voxel_mm)
    d = 1.5 * voxel_mm
    res = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    return np.asarray(res.transformation).copy()


# --------------------------------------------------------------------------- multi-view
@dataclass
class RegistrationResult:
    """Poses and diagnostics of a multi-view registration.

    Attributes
    ----------
    poses : (n, 4, 4) float
        View -> object frame of the reference view (view 0 unless it could
        not be placed).
    prior_poses : (n, 4, 4) float
        The priors (identity where a view had none).
    diagnostics : list of dict
        Per view: ``name``, ``group`` (the prior group, e.g. a pass; None:
        no prior), ``prior_ok`` (ICP from the prior against a view of its
        group passed its check; None: no prior), ``initialisation`` (how the
        alignment that placed it started: ``"prior"``, ``"global"``,
        ``"reference"`` or ``"none"``), ``prior_fitness``, ``prior_rmse_mm``,
        ``correction_deg``/``correction_mm`` (final pose against the prior;
        None unless its prior is in the reference view's group),
        ``prior_deviation_deg`` (final pose against the prior, relative to
        the group's anchor: the placed member most others agree with), ``residual_mm`` (inlier RMSE
        against the neighbours under the final poses), ``fitness`` (best
        overlap), ``neighbours`` (views it shares a kept edge with),
        ``verified`` (one of its edges lies on a consistent cycle),
        ``duplicate_of`` (a view index or None), ``merged`` (False: left
        out of the model), ``warnings`` (list of str), ``rescan`` (flagged)
        and ``reason`` (the first problem, in words naming the view).
    edges : list of dict
        Kept pose-graph edges: ``source``, ``target``, ``fitness``,
        ``rmse_mm``, ``loop`` (not in the spanning tree), ``initialisation``.
    rejected_edges : list of dict
        Alignments that passed the overlap test but contradicted the cycles
        they lie on (``source``, ``target``, ``reason``).
    loop_closure_deg, loop_closure_mm : float or None
        The largest residual of a cycle of kept edges before the global
        optimisation (rotation; RMS displacement of the cycle's view); None
        when the graph has no cycle.
    parameters : dict
        The parameters used (for provenance).
    """

    poses: np.ndarray
    prior_poses: np.ndarray
    diagnostics: list[dict] = field(default_factory=list)
    edges: list[dict] = field(default_factory=list)
    loop_closure_deg: float | None = None
    loop_closure_mm: float | None = None
    parameters: dict = field(default_factory=dict)
    rejected_edges: list[dict] = field(default_factory=list)

    @property
    def flagged(self) -> list[str]:
        """Names of the views left out or carrying a warning."""
        return [d["name"] for d in self.diagnostics if not d["merged"] or d["warnings"]]

    def to_dict(self) -> dict:
        """Plain-JSON form (poses as nested lists)."""
        return {"poses": self.poses.tolist(), "prior_poses": self.prior_poses.tolist(),
                "diagnostics": self.diagnostics, "edges": self.edges,
                "rejected_edges": self.rejected_edges,
                "loop_closure_deg": self.loop_closure_deg,
                "loop_closure_mm": self.loop_closure_mm, "parameters": self.parameters}


def _check_priors(prior_poses: Any, n: int) -> list[np.ndarray | None]:
    if prior_poses is None:
        return [None] * n
    if isinstance(prior_poses, np.ndarray) or not isinstance(prior_poses, (list, tuple)):
        P = np.asarray(prior_poses, dtype=np.float64)
        if P.shape != (n, 4, 4):
            raise ValueError(f"prior_poses must be ({n}, 4, 4) for {n} views, got {P.shape}")
        items: list = list(P)
    else:
        if len(prior_poses) != n:
            raise ValueError(f"prior_poses must be ({n}, 4, 4) for {n} views, got "
                             f"{len(prior_poses)} entries")
        items = list(prior_poses)
    out: list[np.ndarray | None] = []
    for i, T in enumerate(items):
        if T is None:
            out.append(None)
            continue
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(
                T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or np.linalg.det(T[:3, :3]) < 0:
            raise ValueError(f"prior pose of view {i} is not a finite rigid (4, 4) transform")
        out.append(T)
    return out


def _residual(E: np.ndarray, T_s: np.ndarray, T_t: np.ndarray,
              pts: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and RMS displacement (mm) of the source's points round a cycle."""
    D = np.linalg.inv(E) @ np.linalg.inv(T_t) @ T_s
    deg = pose_difference(np.eye(4), D)[0]
    mm = float(np.sqrt(np.mean(np.sum((transform_points(D, pts) - pts) ** 2, axis=1))))
    return deg, mm


def _spanning_forest(n: int, edges: list[dict]) -> list[int]:
    """Kruskal's maximum spanning forest by overlap; returns edge positions."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    chosen = []
    for k in sorted(range(len(edges)), key=lambda k: (-edges[k]["overlap"], edges[k]["rmse"])):
        a, b = find(edges[k]["s"]), find(edges[k]["t"])
        if a != b:
            parent[a] = b
            chosen.append(k)
    return chosen


def _tree_poses(n: int, ref: int, edges: list[dict], tree: list[int]
                ) -> tuple[dict[int, np.ndarray], dict[int, tuple[int, int]]]:
    """Poses (view -> ref frame) of ref's component, and each view's (parent, edge)."""
    adj: dict[int, list[int]] = {i: [] for i in range(n)}
    for k in tree:
        adj[edges[k]["s"]].append(k)
        adj[edges[k]["t"]].append(k)
    poses = {ref: np.eye(4)}
    up: dict[int, tuple[int, int]] = {}
    stack = [ref]
    while stack:
        u = stack.pop()
        for k in adj[u]:
            e = edges[k]
            w = e["t"] if e["s"] == u else e["s"]
            if w in poses:
                continue
            # X_t = E X_s: T_s = T_t E, T_t = T_s E^-1
            poses[w] = poses[u] @ (e["E"] if w == e["s"] else np.linalg.inv(e["E"]))
            up[w] = (u, k)
            stack.append(w)
    return poses, up


def _tree_path(a: int, b: int, up: dict[int, tuple[int, int]]) -> list[int]:
    """Edge positions on the tree path between views a and b."""
    def chain(x: int) -> list[tuple[int, int]]:
        out = [(x, -1)]
        while x in up:
            x, k = up[x][0], up[x][1]
            out.append((x, k))
        return out

    ca, cb = chain(a), chain(b)
    nodes_b = {x: i for i, (x, _) in enumerate(cb)}
    path = []
    for i, (x, _) in enumerate(ca):
        if x in nodes_b:
            path += [k for _, k in ca[1:i + 1]]
            path += [k for _, k in cb[1:nodes_b[x] + 1]]
            return path
    return path


def _shown_beyond(x: float, limit: float, digits: int) -> str:
    """``x`` with enough decimals that it reads on the right side of ``limit``.

    Examples
    --------
    >>> _shown_beyond(0.0499, 0.05, 2), _shown_beyond(0.02, 0.05, 2)
    ('0.0499', '0.02')
    """
    for d in range(digits, 10):
        text = f"{x:.{d}f}"
        if (float(text) < limit) == (x < limit) and float(text) != limit:
            return text
    return repr(x)


def check_cycles(edges: list[dict], points: list[np.ndarray], names: list[str], *,
                 tolerance_deg: float = 2.0, tolerance_mm: float = 3.0) -> dict:
    """Reject the pairwise alignments that contradict the cycles of the view graph.

    Parameters
    ----------
    edges : list of dict
        Alignments ``s -> t``: ``s``, ``t`` (view positions), ``E`` ((4, 4),
        ``X_t = E X_s``), ``overlap`` (the spanning tree prefers high ones),
        ``rmse`` (mm) and optionally ``init`` (``"prior"``: ICP from a prior
        that passed its check).
    points : list of (N_i, 3) float
        A sample of each view's points (mm): the displacement residual of a
        cycle is the RMS motion of the first view's points round it.
    names : list of str
        View names for the messages.
    tolerance_deg, tolerance_mm : float
        Largest rotation and RMS displacement of a consistent cycle.

    Returns
    -------
    dict
        ``edges`` (the kept ones), ``rejected`` (``source``, ``target``,
        ``fitness``, ``rmse_mm``, ``reason``), ``reference`` (the first view
        of the largest connected group), ``poses`` (view -> reference frame
        of every view connected to it, from the spanning tree), ``parent``
        (view -> (parent view, edge position)), ``tree`` (positions of the
        tree edges), ``in_cycle`` (positions of edges on some cycle),
        ``loop_deg`` / ``loop_mm`` (largest residual of a kept cycle; None
        without cycles).

    Notes
    -----
    A maximum spanning forest by overlap gives poses; every other edge closes
    one cycle with the tree path between its views, and its residual is the
    composition ``E^-1 T_t^-1 T_s``. A wrong edge shows in every cycle through
    it, so the edge with the largest share of inconsistent cycles (then the
    most of them, then one not confirmed by a prior, i.e. ``init`` other than
    ``"prior"``, then the least overlap) is rejected and the forest rebuilt,
    until every cycle closes. An edge on no cycle cannot be checked (see
    ``in_cycle``).

    Examples
    --------
    Three views in a triangle, one alignment turned 30 degrees: with a fourth
    view closing more cycles through the triangle, the wrong edge is the one
    that fails them all.

    >>> T = [np.eye(4) for _ in range(4)]
    >>> for i, a in enumerate((0, 40, 80, 120)):
    ...     T[i][:3, :3] = axis_rotation([0, 1, 0], a)
    >>> rel = lambda s, t: np.linalg.inv(T[t]) @ T[s]
    >>> bad = np.eye(4); bad[:3, :3] = axis_rotation([0, 1, 0], 30)
    >>> edges = [dict(s=s, t=t, E=rel(s, t), overlap=0.5, rmse=0.3)
    ...          for s, t in [(1, 0), (2, 1), (2, 0), (3, 2), (3, 1), (3, 0)]]
    >>> edges[2]["E"] = bad @ edges[2]["E"]; edges[2]["overlap"] = 0.9
    >>> pts = [np.random.default_rng(0).uniform(-50, 50, (100, 3))] * 4
    >>> r = check_cycles(edges, pts, ["a", "b", "c", "d"])
    >>> [(x["source"], x["target"]) for x in r["rejected"]], len(r["edges"])
    ([(2, 0)], 5)
    """
    edges = list(edges)
    n = len(points)
    rejected: list[dict] = []
    while True:
        tree = _spanning_forest(n, edges)
        # the reference: the first view of the largest group of connected views
        size = {i: len(_tree_poses(n, i, edges, tree)[0]) for i in range(n)}
        ref = min(range(n), key=lambda i: (-size[i], i))
        tpose, up = _tree_poses(n, ref, edges, tree)
        in_tree = set(tree)
        cycles = []  # (edge k, path, consistent, deg, mm)
        for k, e in enumerate(edges):
            if k in in_tree or e["s"] not in tpose or e["t"] not in tpose:
                continue
            deg, mm = _residual(e["E"], tpose[e["s"]], tpose[e["t"]], points[e["s"]])
            path = _tree_path(e["s"], e["t"], up)
            cycles.append((k, path, deg <= tolerance_deg and mm <= tolerance_mm, deg, mm))
        if all(c[2] for c in cycles):
            break
        n_bad: dict[int, int] = {}
        n_all: dict[int, int] = {}
        worst: dict[int, float] = {}
        for k, path, ok_, deg, _ in cycles:
            for m in [k, *path]:
                n_all[m] = n_all.get(m, 0) + 1
                if not ok_:
                    n_bad[m] = n_bad.get(m, 0) + 1
                    worst[m] = max(worst.get(m, 0.0), deg)
        # ties (a cycle alone cannot say which of its edges is wrong): reject a global
        # match before an alignment that its turntable prior confirmed, then the least overlap
        k_out = max(n_bad, key=lambda m: (n_bad[m] / n_all[m], n_bad[m],
                                          edges[m].get("init") != "prior",
                                          -edges[m]["overlap"]))
        e = edges.pop(k_out)
        rejected.append(dict(
            source=e["s"], target=e["t"], fitness=e["overlap"], rmse_mm=e["rmse"],
            reason=(f"the alignment of {names[e['s']]} with {names[e['t']]} "
                    f"(overlap {e['overlap']:.2f}, {e['rmse']:.3f} mm RMS) contradicts "
                    f"{n_bad[k_out]} of the {n_all[k_out]} cycles through it (residual up to "
                    f"{worst[k_out]:.1f} deg)")))
    in_cycle: set[int] = set()
    for k, path, *_ in cycles:
        in_cycle.update([k, *path])
    return dict(edges=edges, rejected=rejected, reference=ref, poses=tpose, parent=up,
                tree=in_tree, in_cycle=in_cycle,
                loop_deg=max((c[3] for c in cycles), default=None),
                loop_mm=max((c[4] for c in cycles), default=None))


def register_views(clouds: Any, prior_poses: Any = None, *, groups: Any = None,
                   voxel_mm: float = 1.0, global_voxel_mm: float | None = None,
                   min_fitness: float = 0.3, min_overlap: float = 0.05,
                   max_rmse_voxels: float = 0.75, max_pair_angle_deg: float = 65.0,
                   cycle_tolerance_deg: float = 2.0, cycle_tolerance_voxels: float = 3.0,
                   prior_tolerance_deg: float = 5.0,
                   method: str = "point_to_plane", rescan_factor: float = 3.0,
                   rng: int | np.random.Generator | None = 0,
                   progress: Progress | None = None) -> RegistrationResult:
    """Register views: candidate pairs among all views, cycle-checked pose graph, flags.

    Parameters
    ----------
    clouds : sequence of ViewCloud, dict (``points``, ``normals``, ``colors``, ``name``) or (N, 3)
        The views, mm, each in its own camera frame, in any order.
    prior_poses : (n, 4, 4) float, list of (4, 4) or None, or None
        Initial view -> object transforms (e.g. :func:`turntable_poses`), None
        for a view without any (and None: no view has one). A prior only
        relates views of the same group.
    groups : sequence of hashable, optional
        The prior group of each view (a turntable pass: the object stood the
        same way on the table, so the turntable angles relate its views; or
        "pose" for views with given poses). Default: one group for all views
        with a prior. Views of different groups, and views without a prior,
        are related by global registration (FPFH + RANSAC) only.
    voxel_mm : float
        Sampling for ICP, mm (about the point spacing or a little more).
    global_voxel_mm : float, optional
        Sampling for FPFH + RANSAC (default ``2.5 * voxel_mm``).
    min_fitness : float
        Least overlap for ICP from a prior to pass its check without a global
        registration being tried.
    min_overlap : float
        Least overlap (the larger of the two fractions of points within the
        finest correspondence distance ``1.5 * voxel_mm`` of the other view,
        after ICP) of an accepted pair. 0.05: a wrong alignment of two
        disjoint surfaces still finds the odd point, a 90-degree turntable
        step of a compact object shares 15-25 %.
    max_rmse_voxels : float
        Largest inlier RMSE, in voxels, of an accepted pair. Residuals uniform
        in ``[0, 1.5]`` voxels give ``1.5 / sqrt(3) = 0.87``; a converged
        alignment of surfaces sampled at one voxel leaves ~0.5, so 0.75
        separates the two.
    max_pair_angle_deg : float
        Two views of one group whose priors are further apart than this are
        only tried from the prior (no global registration: their priors say
        they barely meet), and only where they overlap under it.
    cycle_tolerance_deg, cycle_tolerance_voxels : float
        Largest residual of a consistent cycle: rotation, and RMS displacement
        of the view's points in voxels. A few ICP edges of ~0.1 deg each stay
        well inside 2 deg; a wrong edge (a symmetric false match, a mislabelled
        view) is off by tens of degrees.
    prior_tolerance_deg : float
        A view placed further than this from where its prior puts it (relative
        to the first placed view of its group) is warned about by name.
    method : {"point_to_plane", "colored"}
        ICP variant (see :func:`icp_pair`).
    rescan_factor : float
        A view whose residual exceeds ``rescan_factor`` times the median
        residual of all views is flagged for rescanning.
    rng : int, Generator or None
        Seeds the RANSAC of the global registration.
    progress : Progress, optional
        ``update(fraction, message)`` / ``cancelled()``.

    Returns
    -------
    RegistrationResult

    Raises
    ------
    ValueError
        On fewer than two views, mismatched priors or bad parameters.
    fringescan.processing.progress.Cancelled
        If ``progress.cancelled()`` becomes true.

    Notes
    -----
    1. *Candidate pairs*, every pair of views: from the relative prior
       ``P_a^-1 P_b`` where both views have one in the same group (ICP,
       checked: fitness >= ``min_fitness`` and RMSE within bounds), otherwise
       or where that check fails FPFH + RANSAC at ``global_voxel_mm``, ICP at
       that scale, then ICP at ``voxel_mm``. The pair is scored after the
       refinement (overlap and RMSE at ``1.5 * voxel_mm``), never at the prior.
    2. *Duplicates*: a pair that coincides to under 0.1 voxel RMS on 90 % of
       its points at a relative pose under 0.5 deg and one voxel is the same
       scan twice; the later view is left out, named, with its prior's
       disagreement when it has one.
    3. *Consistency*: a maximum spanning forest by overlap gives poses; every
       other edge closes one cycle, whose residual (composition of the
       relative transforms around it) must be within the tolerances. A wrong
       edge shows in every cycle through it: the edge with the largest share
       of inconsistent cycles (then the most, then the least overlap) is
       rejected and the forest rebuilt, until every cycle closes.
    4. *Pose graph* over the kept edges (tree edges as odometry, the others
       as loop closures; Open3D ``global_optimization``, Levenberg-Marquardt,
       reference node the reference view); the edges are re-estimated from
       the optimised poses by ICP and the graph optimised once more.
    5. *Diagnostics*: each view's residual and neighbours; warnings for a
       view whose pose rests on one unchecked alignment, or lies more than
       ``prior_tolerance_deg`` from its prior; views not connected to the
       reference view (or duplicates) are left out with the reason.

    References
    ----------
    S. Choi, Q.-Y. Zhou, V. Koltun, "Robust reconstruction of indoor scenes",
    CVPR 2015 (pose graph with loop closures). C. Zach, M. Klopschitz,
    M. Pollefeys, "Disambiguating visual relations using loop constraints",
    CVPR 2010 (cycle consistency).

    Examples
    --------
    >>> rng = np.random.default_rng(3)
    >>> x, y = rng.uniform(-30, 30, (2, 8000))
    >>> obj = np.stack([x, y, 8 * np.sin(x / 7) * np.cos(y / 9)], 1)
    >>> T = np.eye(4); T[:3, :3] = axis_rotation([0, 0, 1], 3); T[:3, 3] = [1, 0, 0]
    >>> views = [obj[:5000], transform_points(np.linalg.inv(T), obj[3000:])]
    >>> r = register_views(views, np.stack([np.eye(4), np.eye(4)]), voxel_mm=1.0)
    >>> [round(v, 2) for v in pose_difference(r.poses[1], T)]
    [0.0, 0.0]
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    views = _as_views(clouds)
    n = len(views)
    if n < 2:
        raise ValueError(f"registration needs at least two views, got {n}")
    if not voxel_mm > 0:
        raise ValueError(f"voxel_mm must be > 0, got {voxel_mm}")
    if not 0 < min_fitness <= 1 or not 0 < min_overlap <= min_fitness:
        raise ValueError(f"need 0 < min_overlap <= min_fitness <= 1, got min_overlap="
                         f"{min_overlap}, min_fitness={min_fitness}")
    priors = _check_priors(prior_poses, n)
    if groups is None:
        grp: list[Any] = [0 if p is not None else None for p in priors]
    else:
        grp = list(groups)
        if len(grp) != n:
            raise ValueError(f"groups must name one group per view ({n}), got {len(grp)}")
        grp = [g if p is not None else None for g, p in zip(grp, priors, strict=True)]
    gvox = float(global_voxel_mm or 2.5 * voxel_mm)
    max_rmse = float(max_rmse_voxels) * voxel_mm
    d_fine = 1.5 * voxel_mm
    tol_mm = float(cycle_tolerance_voxels) * voxel_mm
    gen = np.random.default_rng(rng)
    n_pairs = n * (n - 1) // 2
    steps = n + n_pairs + 4.0
    done = [0.0]

    def tick(msg: str, k: float = 1.0) -> None:
        check_cancelled(progress)
        done[0] += k
        if progress is not None:
            progress.update(min(done[0] / steps, 1.0), msg)

    pcs, gpcs, feats = [], [None] * n, [None] * n
    for v in views:
        tick(f"preparing {_label(v.name)}")
        if v.points.shape[0] < 30:
            raise ValueError(f"view '{v.name}' has only {v.points.shape[0]} valid points; "
                             "at least 30 are needed (rescan it or drop it)")
        pcs.append(_o3d_cloud(v, voxel_mm))

    def global_cloud(i: int) -> tuple[Any, Any]:
        if gpcs[i] is None:
            g = _o3d_cloud(views[i], gvox)
            gpcs[i], feats[i] = g, _fpfh(g, gvox)
        return gpcs[i], feats[i]

    def score(s: int, t: int, E: np.ndarray) -> tuple[float, float]:
        f_st, rmse = evaluate_pair(pcs[s], pcs[t], E, d_fine)
        f_ts, _ = evaluate_pair(pcs[t], pcs[s], np.linalg.inv(E), d_fine)
        return max(f_st, f_ts), rmse

    # ---- 1. candidate pairs (source b -> target a)
    attempts: dict[tuple[int, int], dict] = {}
    prior_check: dict[int, tuple[float, float, bool]] = {}
    global_tried: set[tuple[int, int]] = set()

    def global_attempt(a: int, b: int) -> tuple | None:
        global_tried.add((a, b))
        gs, fs = global_cloud(b)
        gt, ft = global_cloud(a)
        G = global_register_pair(gs, gt, voxel_mm=gvox, rng=gen, source_features=fs,
                                 target_features=ft, max_iterations=100000, confidence=0.999)
        rc = icp_pair(gs, gt, G, voxel_mm=gvox, scales=(2.0, 1.0), method=method)
        # screen at the coarse scale: a RANSAC pose that overlaps nothing is not worth a
        # fine ICP (most pairs of a ring never meet)
        if rc.fitness >= min_overlap and rc.inlier_rmse <= max_rmse_voxels * gvox:
            r = icp_pair(pcs[b], pcs[a], rc.transformation, voxel_mm=voxel_mm,
                         scales=(2.0, 1.0), method=method)
            ov, rm = score(b, a, r.transformation)
            return (ov, rm, r, "global")
        return (rc.fitness, rc.inlier_rmse * voxel_mm / gvox, rc, "global")

    def record(a: int, b: int, best: tuple) -> None:
        ov, rm, r, init_kind = best
        new = dict(s=b, t=a, E=r.transformation, overlap=ov, rmse=rm, fitness=r.fitness,
                   information=r.information, init=init_kind,
                   accepted=ov >= min_overlap and rm <= max_rmse)
        old = attempts.get((a, b))
        if old is None or (new["accepted"], ov, -rm) > (old["accepted"], old["overlap"],
                                                         -old["rmse"]):
            attempts[(a, b)] = new

    for a in range(n):
        for b in range(a + 1, n):
            tick(f"aligning {_label(views[b].name)} with {_label(views[a].name)}")
            if grp[a] is not None and grp[a] == grp[b]:
                init = np.linalg.inv(priors[a]) @ priors[b]
                far = pose_difference(priors[a], priors[b])[0] > max_pair_angle_deg
                if far:
                    f0, _ = evaluate_pair(global_cloud(b)[0], global_cloud(a)[0], init,
                                          2.0 * gvox)
                    if f0 < 0.5 * min_overlap:
                        continue  # the priors say these two barely meet
                r = icp_pair(pcs[b], pcs[a], init, voxel_mm=voxel_mm, method=method)
                ov, rm = score(b, a, r.transformation)
                passed = r.fitness >= min_fitness and r.inlier_rmse <= max_rmse
                for v_ in (a, b):
                    old = prior_check.get(v_)
                    if old is None or (r.fitness, -r.inlier_rmse) > (old[0], -old[1]):
                        prior_check[v_] = (r.fitness, r.inlier_rmse, passed)
                record(a, b, (ov, rm, r, "prior"))
                if passed or far:
                    continue
            record(a, b, global_attempt(a, b))
    # A view with fewer than two accepted pairs is on no cycle: its priors may be wrong
    # (a mislabelled angle hides its true neighbours as "far"), so try it globally with
    # every view not tried that way yet.
    for i in range(n):
        degree = sum(e["accepted"] and i in (e["s"], e["t"]) for e in attempts.values())
        if degree >= 2:
            continue
        for j in range(n):
            pair = (min(i, j), max(i, j))
            if j != i and pair not in global_tried:
                check_cancelled(progress)
                record(*pair, global_attempt(*pair))

    # ---- 2. duplicates
    duplicate_of: dict[int, int] = {}
    attempts_l = list(attempts.values())
    for e in attempts_l:
        if not e["accepted"] or e["s"] in duplicate_of or e["t"] in duplicate_of:
            continue
        deg, mm = pose_difference(np.eye(4), e["E"])
        if e["rmse"] <= 0.1 * voxel_mm and e["overlap"] >= 0.9 and deg <= 0.5 \
                and mm <= voxel_mm:
            duplicate_of[e["s"]] = e["t"]
    edges = [e for e in attempts_l if e["accepted"] and e["s"] not in duplicate_of
             and e["t"] not in duplicate_of]

    # ---- 3. consistency of the cycles
    sample = [np.asarray(global_cloud(i)[0].points) for i in range(n)]
    cc = check_cycles(edges, sample, [v.name for v in views],
                      tolerance_deg=cycle_tolerance_deg, tolerance_mm=tol_mm)
    edges, rejected, ref = cc["edges"], cc["rejected"], cc["reference"]
    tpose, up, in_tree, in_cycle = cc["poses"], cc["parent"], cc["tree"], cc["in_cycle"]
    loop_deg, loop_mm = cc["loop_deg"], cc["loop_mm"]

    # ---- 4. pose graph
    tick("pose graph")
    placed = sorted(tpose)
    node_of = {i: k for k, i in enumerate(placed)}
    kept = [k for k, e in enumerate(edges) if e["s"] in tpose and e["t"] in tpose]
    poses_g = {i: tpose[i].copy() for i in placed}
    for rnd in range(2):
        if len(placed) < 2:
            break
        graph = reg.PoseGraph()
        for i in placed:
            graph.nodes.append(reg.PoseGraphNode(poses_g[i]))
        for k in kept:
            e = edges[k]
            graph.edges.append(reg.PoseGraphEdge(node_of[e["s"]], node_of[e["t"]], e["E"],
                                                 e["information"], uncertain=k not in in_tree))
        option = reg.GlobalOptimizationOption(max_correspondence_distance=d_fine,
                                              edge_prune_threshold=0.25,
                                              preference_loop_closure=1.0,
                                              reference_node=node_of[ref])
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        fix = np.linalg.inv(np.asarray(graph.nodes[node_of[ref]].pose))
        for i in placed:
            poses_g[i] = fix @ np.asarray(graph.nodes[node_of[i]].pose)
        if rnd == 0:
            tick("refining pose-graph edges")
            for k in kept:
                e = edges[k]
                init = np.linalg.inv(poses_g[e["t"]]) @ poses_g[e["s"]]
                r = icp_pair(pcs[e["s"]], pcs[e["t"]], init, voxel_mm=voxel_mm, scales=(1.0,),
                             method=method)
                if r.fitness > 0 and r.inlier_rmse <= max_rmse:
                    e["E"], e["information"] = r.transformation, r.information

    # frame: the reference view keeps its prior (identity without one)
    P = np.stack([p if p is not None else np.eye(4) for p in priors])
    poses = P.copy()
    for i in placed:
        poses[i] = P[ref] @ poses_g[i]

    # ---- 5. diagnostics
    tick("diagnostics")
    nbrs: dict[int, set[int]] = {i: set() for i in range(n)}
    for k in kept:
        nbrs[edges[k]["s"]].add(edges[k]["t"])
        nbrs[edges[k]["t"]].add(edges[k]["s"])
    # Each group's anchor: the placed member that most others agree with (so one
    # mislabelled view is the one warned about, not every other view of its pass).
    members: dict[Any, list[int]] = {}
    for i in placed:
        if grp[i] is not None and i not in duplicate_of:
            members.setdefault(grp[i], []).append(i)

    def deviation(g0: int, i: int) -> float:
        return pose_difference(np.linalg.inv(P[g0]) @ P[i],
                               np.linalg.inv(poses[g0]) @ poses[i])[0]

    first_of_group: dict[Any, int] = {
        g: min(m, key=lambda a: (sum(deviation(a, i) > prior_tolerance_deg for i in m), a))
        for g, m in members.items()}
    diag: list[dict] = []
    residuals = []
    crit = (f"accepted: overlap >= {min_overlap:g} and RMS <= {max_rmse:.3g} mm")
    for i, v in enumerate(views):
        pc = prior_check.get(i)
        d: dict[str, Any] = dict(
            name=v.name, group=grp[i], prior_ok=None if pc is None else bool(pc[2]),
            prior_fitness=None if pc is None else pc[0],
            prior_rmse_mm=None if pc is None else pc[1], duplicate_of=duplicate_of.get(i),
            warnings=[], prior_deviation_deg=None)
        if i == ref and len(tpose) > 1:
            d["initialisation"] = "reference"
        elif i in up:
            d["initialisation"] = edges[up[i][1]]["init"]
        else:
            d["initialisation"] = "none"
        # against the prior only where the prior shares the reference's frame
        if grp[i] is not None and grp[i] == grp[ref]:
            d["correction_deg"], d["correction_mm"] = pose_difference(P[i], poses[i])
        else:
            d["correction_deg"] = d["correction_mm"] = None
        merged = i in tpose and i not in duplicate_of and len(tpose) > 1
        nb = sorted(nbrs[i])
        fits, rms = [], []
        for j in nb:
            f, e_ = evaluate_pair(pcs[i], pcs[j], np.linalg.inv(poses[j]) @ poses[i], d_fine)
            fits.append(f)
            rms.append(e_)
        d["neighbours"] = nb
        d["fitness"] = float(max(fits)) if fits else 0.0
        d["residual_mm"] = float(np.sqrt(np.mean(np.square(rms)))) if rms else None
        d["verified"] = any(k in in_cycle for k in kept if i in (edges[k]["s"], edges[k]["t"]))
        d["reason"] = ""
        if i in duplicate_of:
            j = duplicate_of[i]
            e = next(x for x in attempts_l if {x["s"], x["t"]} == {i, j})
            msg = (f"{v.name} is a duplicate of {views[j].name}: the same points (overlap "
                   f"{e['overlap']:.2f} at {e['rmse']:.3f} mm RMS, relative pose "
                   f"{pose_difference(np.eye(4), e['E'])[0]:.2f} deg)")
            if grp[i] is not None and grp[i] == grp[j]:
                msg += (f", although its prior puts it "
                        f"{pose_difference(P[i], P[j])[0]:.1f} deg away")
            d["reason"] = msg + "; left out of the model"
        elif not merged:
            mine = [e for e in attempts_l if i in (e["s"], e["t"])]
            good = [e for e in mine if e["accepted"]]
            if good:
                others = sorted({e["s"] if e["t"] == i else e["t"] for e in good})
                if any(e["s"] in tpose or e["t"] in tpose for e in good):
                    d["reason"] = (f"every alignment of {v.name} contradicts the other views "
                                   "(rejected by the cycle check); left out of the model")
                else:
                    d["reason"] = (f"{v.name} aligns only with "
                                   f"{', '.join(views[j].name for j in others)}, which do not "
                                   f"connect to the reference {views[ref].name}; left out of "
                                   "the model")
            elif mine:
                e = max(mine, key=lambda x: (x["overlap"], -x["rmse"]))
                j = e["t"] if e["s"] == i else e["s"]
                why = (f"overlap {_shown_beyond(e['overlap'], min_overlap, 2)} < "
                       f"{min_overlap:g}" if e["overlap"] < min_overlap else
                       f"RMS {_shown_beyond(e['rmse'], max_rmse, 3)} mm > {max_rmse:.3g} mm")
                d["reason"] = (f"{v.name} overlaps no other view: its best alignment, with "
                               f"{views[j].name}, has {why} ({crit}); left out of the model")
            else:
                d["reason"] = (f"{v.name} overlaps no other view (no alignment found); left "
                               "out of the model")
        else:
            g0 = first_of_group.get(grp[i])
            if g0 is not None and g0 != i:
                dev = deviation(g0, i)
                d["prior_deviation_deg"] = dev
                if dev > prior_tolerance_deg:
                    d["warnings"].append(
                        f"{v.name} was registered {dev:.1f} deg away from where its prior "
                        f"(turntable angle or pose) puts it relative to {views[g0].name}; "
                        "check its angle in the manifest")
            if not d["verified"] and nb:
                d["warnings"].append(
                    f"{v.name}'s pose rests on one alignment (with "
                    f"{', '.join(views[j].name for j in nb)}) that no cycle of views checks")
        d["merged"] = merged
        d["rescan"] = not merged
        if merged and d["residual_mm"] is not None:
            residuals.append(d["residual_mm"])
        diag.append(d)
    med = float(np.median(residuals)) if residuals else 0.0
    for d in diag:
        if d["merged"] and d["residual_mm"] is not None and med > 0 \
                and d["residual_mm"] > rescan_factor * med:
            d["rescan"] = True
            d["warnings"].append(f"residual {d['residual_mm']:.3f} mm is over "
                                 f"{rescan_factor:g} x the median {med:.3f} mm")
        if d["merged"] and d["warnings"] and not d["reason"]:
            d["reason"] = d["warnings"][0]
    out_edges = [dict(source=edges[k]["s"], target=edges[k]["t"], fitness=edges[k]["overlap"],
                      rmse_mm=edges[k]["rmse"], loop=k not in in_tree,
                      initialisation=edges[k]["init"]) for k in kept]
    params = dict(voxel_mm=voxel_mm, global_voxel_mm=gvox, min_fitness=min_fitness,
                  min_overlap=min_overlap, max_rmse_voxels=max_rmse_voxels,
                  max_pair_angle_deg=max_pair_angle_deg,
                  cycle_tolerance_deg=cycle_tolerance_deg,
                  cycle_tolerance_voxels=cycle_tolerance_voxels,
                  prior_tolerance_deg=prior_tolerance_deg, method=method,
                  rescan_factor=rescan_factor, reference=ref)
    done[0] = steps - 1
    tick("done")
    return RegistrationResult(poses, P, diag, out_edges, loop_deg, loop_mm, params, rejected)


# --------------------------------------------------------------------------- reader
def _pass_axes(manifest: dict, calib_axis: tuple[Any, Any] | None) -> dict[int, Any]:
    """Turntable axis of each pass listed in ``passes`` (None: the pass has no axis)."""
    out: dict[int, Any] = {}
    for p in manifest.get("passes") or []:
        if p.get("axis_point") is not None:
            out[int(p["pass"])] = (np.asarray(p["axis_point"], dtype=np.float64),
                                   np.asarray(p["axis_direction"], dtype=np.float64))
        elif "axis" in p:  # "axis": null
            out[int(p["pass"])] = None
        else:
            out[int(p["pass"])] = calib_axis
    return out


def _read_cloud_view(session: Any, v: dict) -> ViewCloud:
    """A view given as a point-cloud file (another scanner's), in mm, with oriented normals."""
    import open3d as o3d

    from fringescan.processing.session import CLOUD_UNITS, SessionError

    where = f"view {v['index']} ({v['cloud']})"
    path = session.cloud_path(v["index"])
    if not path.is_file():
        raise FileNotFoundError(f"{where}: {path} does not exist; fix the view's \"cloud\" in "
                                f"{session.root / 'session.json'} (paths are relative to the "
                                "session folder)")
    pc = o3d.io.read_point_cloud(str(path))
    if len(pc.points) == 0:
        raise SessionError(f"{where}: no points could be read from {path} (a PLY, PCD, XYZ "
                           "or PTS file with vertices is needed)")
    scale = CLOUD_UNITS[v.get("cloud_units", "mm")]
    pts = np.asarray(pc.points, dtype=np.float64) * scale
    origin = v.get("sensor_origin")
    origin = None if origin is None else np.asarray(origin, dtype=np.float64)
    if pc.has_normals():
        nrm = np.asarray(pc.normals, dtype=np.float64)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        if origin is not None:
            away = float(np.mean(np.sum(nrm * (origin - pts), axis=1) < 0))
            if away > 0.5:
                raise SessionError(
                    f"{where}: {away:.0%} of the file's normals point away from its "
                    f"sensor_origin {origin.tolist()} mm; the normals are flipped or the "
                    "sensor_origin is wrong (it is the scanner's position in the cloud's "
                    "frame, mm): fix sensor_origin, or remove the normals from the file so "
                    "they are estimated and oriented towards it")
    elif origin is None:
        raise SessionError(
            f"{where}: the cloud has no normals and the view gives no sensor_origin, so "
            "there is no way to tell the outside of the surface from the inside; add "
            "\"sensor_origin\": [x, y, z] (the scanner's position in the cloud's frame, mm) "
            "to this view in session.json, or save the cloud with normals")
    else:
        # 16 neighbours: a plane fit over ~4 point spacings, steady at the scans' noise
        pc.points = o3d.utility.Vector3dVector(pts)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        pc.orient_normals_towards_camera_location(origin)
        nrm = np.asarray(pc.normals, dtype=np.float64)
    col = np.asarray(pc.colors, dtype=np.float64) if pc.has_colors() else None
    vp = (0.0, 0.0, 0.0) if origin is None else tuple(float(x) for x in origin)
    return ViewCloud(pts, nrm, col, name=f"view {v['index']}", viewpoint=vp)


def read_session_views(session: Any) -> dict:
    """Read every view's cloud of a session and the priors it declares (reader; file I/O).

    Parameters
    ----------
    session : fringescan.processing.session.Session or path
        A session processed by ``fringescan process``, or a session of point
        clouds (views with ``"cloud"``).

    Returns
    -------
    dict
        ``clouds`` (list of :class:`ViewCloud`, each view's frame, mm; colour =
        fringe background / camera full scale, grey), ``angles_deg`` (None
        where a view has none), ``views`` (indices), ``passes`` (each view's
        pass), ``priors`` (per view a ``(4, 4)`` prior or None) and
        ``groups`` (the prior group of each view: ``"pass N"`` for turntable
        priors, ``"pose"`` for given poses, None), ``axis_point`` and
        ``axis_direction`` (the calibration's turntable axis, None when there
        is none), ``session_path``.

    Raises
    ------
    FileNotFoundError
        Naming the views without a point cloud (and the command that makes them).
    fringescan.processing.session.SessionError
        A cloud without normals and without ``sensor_origin`` (naming the
        view and the fix), or one whose normals point away from it.

    Notes
    -----
    Priors: a view with ``pose`` uses it (group ``"pose"``: given poses relate
    to each other); otherwise a view with ``angle_deg`` whose pass has a
    turntable axis gets :func:`turntable_poses` of that axis (group
    ``"pass N"``: the angles relate the views of one pass only, since the
    object was set down differently for each pass). A pass uses the
    calibration's axis unless ``passes`` gives it its own or ``"axis": null``.
    """
    from pathlib import Path

    from fringescan.processing.session import CALIBRATION, Session, read_ply

    if not isinstance(session, Session):
        session = Session.open(session)
    clouds, angles, indices, passes, poses, missing = [], [], [], [], [], []
    for v in session.views:
        if "cloud" in v:
            clouds.append(_read_cloud_view(session, v))
        else:
            path = Path(session.results_dir(v["index"])) / "points.ply"
            if not path.is_file():
                missing.append(str(v["index"]))
                continue
            full_scale = float(2 ** int(session.camera_bit_depth) - 1)
            clouds.append(view_cloud_from_ply(read_ply(path), full_scale,
                                              name=f"view {v['index']}"))
        a = v.get("angle_deg")
        angles.append(None if a is None else float(a))
        indices.append(int(v["index"]))
        passes.append(int(v.get("pass", 0)))
        poses.append(None if v.get("pose") is None else np.asarray(v["pose"], dtype=np.float64))
    if missing:
        raise FileNotFoundError(
            f"views {', '.join(missing)} have no results/points.ply; run "
            f"`fringescan process {session.root}` first")
    ap = ad = None
    cal = session.manifest.get("calibration", CALIBRATION)
    needs_axis = any(p is None and a is not None for p, a in zip(poses, angles, strict=True))
    if needs_axis and cal is not None and (
            (session.root / cal).is_file()
            or not all("cloud" in v for v in session.views)):
        calib = session.calibration
        ap, ad = calib.turntable_axis_point, calib.turntable_axis_direction
    calib_axis = None if ap is None or ad is None else (np.asarray(ap, dtype=np.float64),
                                                        np.asarray(ad, dtype=np.float64))
    axes = _pass_axes(session.manifest, calib_axis)
    priors: list[np.ndarray | None] = []
    groups: list[str | None] = []
    for a, p, T in zip(angles, passes, poses, strict=True):
        axis = axes.get(p, calib_axis)
        if T is not None:
            priors.append(T)
            groups.append("pose")
        elif a is not None and axis is not None:
            priors.append(turntable_poses([a], axis[0], axis[1])[0])
            groups.append(f"pass {p}")
        else:
            priors.append(None)
            groups.append(None)
    return {"clouds": clouds, "angles_deg": angles, "views": indices, "passes": passes,
            "priors": priors, "groups": groups,
            "axis_point": None if ap is None else np.asarray(ap, dtype=np.float64),
            "axis_direction": None if ad is None else np.asarray(ad, dtype=np.float64),
            "session_path": str(session.root)}
