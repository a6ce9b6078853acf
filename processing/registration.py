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
    "evaluate_pair",
    "global_register_pair",
    "icp_pair",
    "pose_difference",
    "read_session_views",
    "register_views",
    "transform_points",
    "turntable_poses",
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
        View -> object frame of the reference view (view 0 unless told otherwise).
    prior_poses : (n, 4, 4) float
        The turntable (or given) priors.
    diagnostics : list of dict
        Per view: ``name``, ``prior_ok`` (the check of the prior passed),
        ``initialisation`` (``"prior"``, ``"global"``, ``"reference"`` or
        ``"none"``), ``prior_fitness``, ``prior_rmse_mm`` (ICP from the prior
        against the previous view), ``correction_deg``/``correction_mm`` (final
        pose against the prior), ``residual_mm`` (inlier RMSE against the
        overlapping views under the final poses), ``fitness`` (best overlap),
        ``neighbours``, ``merged`` (False: overlaps no view, left out),
        ``rescan`` (flagged) and ``reason``.
    edges : list of dict
        Pose-graph edges: ``source``, ``target``, ``fitness``, ``rmse_mm``, ``loop``.
    loop_closure_deg, loop_closure_mm : float or None
        Rotation and translation of the chained pairwise transforms around the
        ring of views (last back to first), before the global optimisation;
        None when the ring is not closed.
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

    def to_dict(self) -> dict:
        """Plain-JSON form (poses as nested lists)."""
        return {"poses": self.poses.tolist(), "prior_poses": self.prior_poses.tolist(),
                "diagnostics": self.diagnostics, "edges": self.edges,
                "loop_closure_deg": self.loop_closure_deg,
                "loop_closure_mm": self.loop_closure_mm, "parameters": self.parameters}


def _check_poses(prior_poses: Any, n: int) -> np.ndarray:
    P = np.asarray(prior_poses, dtype=np.float64)
    if P.shape != (n, 4, 4):
        raise ValueError(f"prior_poses must be ({n}, 4, 4) for {n} views, got {P.shape}")
    for i, T in enumerate(P):
        if not np.all(np.isfinite(T)) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3),
                                                        atol=1e-6):
            raise ValueError(f"prior pose of view {i} is not a finite rigid transform")
    return P


def register_views(clouds: Any, prior_poses: Any, *, voxel_mm: float = 1.0,
                   global_voxel_mm: float | None = None, min_fitness: float = 0.3,
                   min_overlap: float = 0.05,
                   max_rmse_voxels: float = 0.75, max_pair_angle_deg: float = 65.0,
                   method: str = "point_to_plane", rescan_factor: float = 3.0,
                   closed_loop: bool | None = None,
                   rng: int | np.random.Generator | None = 0,
                   progress: Progress | None = None) -> RegistrationResult:
    """Register views from prior poses: checked ICP, global fallback, pose-graph optimisation.

    Parameters
    ----------
    clouds : sequence of ViewCloud, dict (``points``, ``normals``, ``colors``, ``name``) or (N, 3)
        The views in turntable order, mm, each in its own camera frame.
    prior_poses : (n, 4, 4) float
        Initial view -> object transforms, e.g. :func:`turntable_poses`.
        View 0 is the reference (its pose stays as given).
    voxel_mm : float
        Sampling for ICP, mm (about the point spacing or a little more).
    global_voxel_mm : float, optional
        Sampling for FPFH + RANSAC (default ``2.5 * voxel_mm``).
    min_fitness : float
        Least overlap (fraction of a view's points within the finest
        correspondence distance ``1.5 * voxel_mm`` of its neighbour) for a
        prior to pass its check without a global registration being tried.
    min_overlap : float
        Least overlap for two views to count as overlapping at all (pose-graph
        edges, neighbours); a view below it with every other view is flagged
        and left out. 0.05: a wrong alignment of two disjoint surfaces
        still finds the odd point within 1.5 voxels, a 90-degree turntable
        step of a compact object shares 15-25 %.
    max_rmse_voxels : float
        Largest inlier RMSE, in voxels, of an accepted alignment. Points
        within ``d = 1.5`` voxels whose residuals were uniform in ``[0, d]``
        would give ``d / sqrt(3) = 0.87`` voxels; a converged alignment of
        surfaces sampled at one voxel leaves the sampling offset of about
        ``1 / sqrt(12) = 0.29`` voxels per axis (~0.5 voxels in 3D), so 0.6
        separates the two.
    max_pair_angle_deg : float
        Pairs of views further apart (angle between their pose rotations) are
        not tried as pose-graph edges, except consecutive views and the last
        with the first (the ring). 65: at 30-degree steps every view is tied
        to two neighbours on each side.
    method : {"point_to_plane", "colored"}
        ICP variant (see :func:`icp_pair`).
    rescan_factor : float
        A view whose residual exceeds ``rescan_factor`` times the median
        residual of all views is flagged for rescanning.
    closed_loop : bool, optional
        Whether the last view meets the first (default: decided from the
        overlap of the last view with the first under the poses).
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
    The check of a prior: ICP of view ``i`` onto view ``i - 1`` from the
    relative prior ``P_{i-1}^-1 P_i``; it passes when the fitness is at least
    ``min_fitness`` and the inlier RMSE at most ``max_rmse_voxels * voxel_mm``.
    A prior far from the truth lets ICP settle in a local minimum where only
    part of the surfaces coincide: low fitness and high RMSE. Then FPFH +
    RANSAC (:func:`global_register_pair`) replaces the prior; the better of
    the two alignments (fitness, then RMSE) is kept. Pose graph: nodes are the
    poses, edges every overlapping pair (odometry between consecutive views,
    loop-closure edges between others), optimised with Levenberg-Marquardt
    (Open3D ``global_optimization``, edge prune threshold 0.25, reference node
    0); the edges are re-estimated from the optimised poses and the graph
    optimised once more.

    References
    ----------
    S. Choi, Q.-Y. Zhou, V. Koltun, "Robust reconstruction of indoor scenes",
    CVPR 2015 (pose graph with loop closures).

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
    P = _check_poses(prior_poses, n)
    gvox = float(global_voxel_mm or 2.5 * voxel_mm)
    max_rmse = float(max_rmse_voxels) * voxel_mm
    d_fine = 1.5 * voxel_mm
    gen = np.random.default_rng(rng)
    steps = 3 * n + 2

    def tick(k: float, msg: str) -> None:
        check_cancelled(progress)
        if progress is not None:
            progress.update(min(k / steps, 1.0), msg)

    pcs, gpcs, feats = [], [], []
    for i, v in enumerate(views):
        tick(i / 2, f"preparing view {v.name}")
        if v.points.shape[0] < 30:
            raise ValueError(f"view '{v.name}' has only {v.points.shape[0]} valid points; "
                             "at least 30 are needed (rescan it or drop it)")
        pc = _o3d_cloud(v, voxel_mm)
        pcs.append(pc)
        gpcs.append(None)
        feats.append(None)

    def global_cloud(i: int) -> tuple[Any, Any]:
        if gpcs[i] is None:
            g = _o3d_cloud(views[i], gvox)
            gpcs[i], feats[i] = g, _fpfh(g, gvox)
        return gpcs[i], feats[i]

    def ok(r: PairResult) -> bool:
        return r.fitness >= min_fitness and r.inlier_rmse <= max_rmse

    poses = P.copy()
    diag: list[dict] = [dict(name=views[0].name, prior_ok=True, initialisation="reference",
                             prior_fitness=None, prior_rmse_mm=None)]
    merged = np.ones(n, bool)
    odometry: dict[tuple[int, int], PairResult] = {}
    for i in range(1, n):
        tick(n / 2 + i, f"aligning view {views[i].name}")
        j = i - 1
        while j > 0 and not merged[j]:
            j -= 1
        init = np.linalg.inv(poses[j]) @ P[i]
        r = icp_pair(pcs[i], pcs[j], init, voxel_mm=voxel_mm, method=method)
        d = dict(name=views[i].name, prior_ok=ok(r), initialisation="prior",
                 prior_fitness=r.fitness, prior_rmse_mm=r.inlier_rmse)
        if not ok(r):
            gs, fs = global_cloud(i)
            gt, ft = global_cloud(j)
            G = global_register_pair(gs, gt, voxel_mm=gvox, rng=gen, source_features=fs,
                                     target_features=ft)
            rg = icp_pair(pcs[i], pcs[j], G, voxel_mm=voxel_mm, method=method)
            rg.method = "global+" + rg.method
            if (rg.fitness, -rg.inlier_rmse) > (r.fitness, -r.inlier_rmse):
                r = rg
                d["initialisation"] = "global"
        if r.fitness < min_overlap or r.inlier_rmse > max_rmse:
            merged[i] = False
            d["initialisation"] = "none"
            poses[i] = P[i]
        else:
            poses[i] = poses[j] @ r.transformation
            odometry[(i, j)] = r
        diag.append(d)

    # ring closure and pose-graph edges over all overlapping pairs
    edges: list[dict] = []
    pair_results: dict[tuple[int, int], PairResult] = {}
    idx = [i for i in range(n) if merged[i]]

    def rot_angle(a: int, b: int) -> float:
        return pose_difference(poses[a], poses[b])[0]

    ring_pairs = {(idx[k], idx[k + 1]) for k in range(len(idx) - 1)}
    ring_pairs.add((idx[0], idx[-1]))

    def build_edges(scales: tuple[float, ...]) -> None:
        pair_results.clear()
        for a_k, a in enumerate(idx):
            for b in idx[a_k + 1:]:
                if (a, b) not in ring_pairs and rot_angle(a, b) > max_pair_angle_deg:
                    continue
                init = np.linalg.inv(poses[a]) @ poses[b]
                f, _ = evaluate_pair(pcs[b], pcs[a], init, 2 * d_fine)
                if f < 0.5 * min_overlap:
                    continue
                r = icp_pair(pcs[b], pcs[a], init, voxel_mm=voxel_mm, scales=scales,
                             method=method)
                if r.fitness >= min_overlap and r.inlier_rmse <= max_rmse:
                    pair_results[(b, a)] = r

    loop_deg = loop_mm = None
    tick(2 * n, "pose graph")
    build_edges((2.0, 1.0))
    last = idx[-1]
    ring = closed_loop if closed_loop is not None else (last, idx[0]) in pair_results
    if ring and (last, idx[0]) in pair_results and len(idx) > 2:
        chain = np.eye(4)
        for k in range(1, len(idx)):
            chain = chain @ odometry[(idx[k], idx[k - 1])].transformation
        closure = chain @ np.linalg.inv(pair_results[(last, idx[0])].transformation)
        loop_deg, loop_mm = pose_difference(np.eye(4), closure)

    for _round in range(2):
        graph = reg.PoseGraph()
        node_of = {}
        for k, i in enumerate(idx):
            node_of[i] = k
            graph.nodes.append(reg.PoseGraphNode(poses[i]))
        for (b, a), r in pair_results.items():
            consecutive = idx.index(b) - idx.index(a) == 1
            graph.edges.append(reg.PoseGraphEdge(node_of[b], node_of[a], r.transformation,
                                                 r.information, uncertain=not consecutive))
        option = reg.GlobalOptimizationOption(max_correspondence_distance=d_fine,
                                              edge_prune_threshold=0.25,
                                              preference_loop_closure=1.0, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        ref = np.asarray(graph.nodes[0].pose)
        fix = P[idx[0]] @ np.linalg.inv(ref)
        for k, i in enumerate(idx):
            poses[i] = fix @ np.asarray(graph.nodes[k].pose)
        if _round == 0:
            tick(2.5 * n, "refining pose-graph edges")
            build_edges((1.0,))

    for (b, a), r in pair_results.items():
        edges.append(dict(source=b, target=a, fitness=r.fitness, rmse_mm=r.inlier_rmse,
                          loop=idx.index(b) - idx.index(a) != 1))

    tick(3 * n, "diagnostics")
    residuals = []
    for i in range(n):
        d = diag[i]
        d["correction_deg"], d["correction_mm"] = pose_difference(P[i], poses[i])
        nb, fits, rms = [], [], []
        for j in range(n):
            if j == i or not merged[j]:
                continue
            if (min(i, j), max(i, j)) not in ring_pairs and rot_angle(i, j) > max_pair_angle_deg:
                continue
            f, e = evaluate_pair(pcs[i], pcs[j], np.linalg.inv(poses[j]) @ poses[i], d_fine)
            if f >= min_overlap:
                nb.append(j)
                fits.append(f)
                rms.append(e)
        d["neighbours"] = nb
        d["fitness"] = float(max(fits)) if fits else 0.0
        d["residual_mm"] = float(np.sqrt(np.mean(np.square(rms)))) if rms else None
        d["merged"] = bool(merged[i] and nb)
        merged[i] = d["merged"]
        d["rescan"] = False
        d["reason"] = ""
        if not d["merged"]:
            d["rescan"] = True
            d["reason"] = (f"overlaps no other view (best fitness {d['fitness']:.2f} < "
                           f"{min_overlap}); left out of the model")
        elif d["residual_mm"] is not None:
            residuals.append(d["residual_mm"])
    med = float(np.median(residuals)) if residuals else 0.0
    for d in diag:
        if d["merged"] and d["residual_mm"] is not None and med > 0 \
                and d["residual_mm"] > rescan_factor * med:
            d["rescan"] = True
            d["reason"] = (f"residual {d['residual_mm']:.3f} mm is over {rescan_factor:g} x "
                           f"the median {med:.3f} mm")
    params = dict(voxel_mm=voxel_mm, global_voxel_mm=gvox, min_fitness=min_fitness,
                  min_overlap=min_overlap,
                  max_rmse_voxels=max_rmse_voxels, max_pair_angle_deg=max_pair_angle_deg,
                  method=method, rescan_factor=rescan_factor)
    tick(steps, "done")
    return RegistrationResult(poses, P, diag, edges, loop_deg, loop_mm, params)


# --------------------------------------------------------------------------- reader
def read_session_views(session: Any) -> dict:
    """Read every view's ``results/points.ply`` of a session (reader; file I/O).

    Parameters
    ----------
    session : fringescan.processing.session.Session or path
        A session processed by ``fringescan process``.

    Returns
    -------
    dict
        ``clouds`` (list of :class:`ViewCloud`, camera frames, mm; colour =
        fringe background / camera full scale, grey), ``angles_deg``,
        ``views`` (indices), ``axis_point`` and ``axis_direction`` (None when
        the calibration has no turntable axis), ``session_path``.

    Raises
    ------
    FileNotFoundError
        Naming the views without a point cloud (and the command that makes them).
    """
    from pathlib import Path

    from fringescan.processing.session import Session, read_ply

    if not isinstance(session, Session):
        session = Session.open(session)
    clouds, angles, indices, missing = [], [], [], []
    full_scale = float(2 ** int(session.camera_bit_depth) - 1)
    for v in session.views:
        path = Path(session.results_dir(v["index"])) / "points.ply"
        if not path.is_file():
            missing.append(str(v["index"]))
            continue
        ply = read_ply(path)
        pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)
        nrm = (np.stack([ply["nx"], ply["ny"], ply["nz"]], axis=1).astype(np.float64)
               if "nx" in ply else None)
        col = None
        if "intensity" in ply:
            g = np.clip(ply["intensity"].astype(np.float64) / full_scale, 0.0, 1.0)
            col = np.repeat(g[:, None], 3, axis=1)
        clouds.append(ViewCloud(pts, nrm, col, name=f"view {v['index']}"))
        angles.append(float(v["angle_deg"]))
        indices.append(int(v["index"]))
    if missing:
        raise FileNotFoundError(
            f"views {', '.join(missing)} have no results/points.ply; run "
            f"`fringescan process {session.root}` first")
    calib = session.calibration
    ap, ad = calib.turntable_axis_point, calib.turntable_axis_direction
    return {"clouds": clouds, "angles_deg": angles, "views": indices,
            "axis_point": None if ap is None else np.asarray(ap, dtype=np.float64),
            "axis_direction": None if ad is None else np.asarray(ad, dtype=np.float64),
            "session_path": str(session.root)}
