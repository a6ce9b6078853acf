"""A virtual fringe-projection rig: a camera, a projector and a turntable around a mesh.

The rig renders what the camera would record when the projector shows a
pattern on a mesh (Open3D ray casting, a pinhole camera and projector, a
Lambertian surface, projector gamma and defocus, shot and read noise and
quantisation), and knows the exact answer (:class:`GroundTruth`): the surface
point, normal and projector coordinate behind every camera pixel. The
processing chain is tested against it.

The default :class:`RigConfig` follows the thesis's setup of section 6.1
(projector-to-object distance L ~ 1.1 m, baseline D ~ 0.6 m, 0.4 mm per camera
pixel, 14-bit camera, 1920 x 1080 DMD).

Frames (``docs/CONVENTIONS.md``): world = camera frame (x right, y down, z
forward, mm). A mesh is given in its *object frame*, whose origin sits on the
turntable axis; at turntable angle 0 the object frame is the world frame
translated to the axis point.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fringescan.devices.base import (
    Camera,
    DeviceError,
    DeviceTimeout,
    Projector,
    RigContext,
    Setting,
    Turntable,
)
from fringescan.processing.camera import PinholeModel, look_at

__all__ = [
    "RigConfig",
    "GroundTruth",
    "VirtualRig",
    "VirtualCamera",
    "VirtualProjector",
    "VirtualTurntable",
    "open_virtual_rig",
    "scene_from_settings",
    "scene_frame",
    "frame_seed",
    "DRIVERS",
    "load_mesh",
    "available_meshes",
    "checker_texture",
    "rotation_about_axis",
    "render_two_camera_session",
]

#: Shadow-ray tolerance: a point is shadowed when the projector's first hit on
#: the way to it is more than this much closer (mm); float32 ray casting at
#: ~1.3 m is accurate to ~1.3e3 * 1.2e-7 = 1.6e-4 mm, so 0.01 mm never
#: self-shadows a lit surface.
SHADOW_EPS_MM = 0.01



# --------------------------------------------------------------------------- config
@dataclass
class RigConfig:
    """Geometry, optics and sensor of the virtual rig (defaults: thesis section 6.1).

    Parameters
    ----------
    camera_size : (int, int)
        ``(width, height)`` px, default 1280 x 1024.
    camera_f_px : float
        Camera focal length fx = fy in px: 2835 px gives 1100 / 2835 = 0.39 mm
        per pixel at 1100 mm (thesis: 0.4031 mm/px at L = 1.14 m). The principal
        point is the image centre; the camera sits at the origin looking along +z.
    camera_bits : int
        ADC bits (14). The code is ``round(e * (2**bits - 1) / full_well_e)``.
    projector_size : (int, int)
        ``(width, height)`` px of the DMD, 1920 x 1080.
    projector_f_px : float
        Projector focal length in px. 2400 px puts the camera's whole field
        (corners at 950 ... 1250 mm depth) inside projector columns 450 ... 1573
        and rows 106 ... 973, i.e. with >= 100 px margin on every side, and
        spreads the 497 mm wide camera field at 1100 mm over ~840 projector
        columns (26 fringes of 32 px).
    projector_center_mm, projector_target_mm : (3,) floats
        Projector centre (600, 0, 0) (baseline D = 0.6 m) and the point its
        optical axis aims at, (0, 0, 1100) (:func:`look_at`, y down).
    projector_gamma : float
        ``I_out = I_in ** gamma`` per projector pixel (1.0: linear).
    projector_bits : int
        Gray levels of the projector, ``2**bits``; the pattern is rounded to
        them before display (8: direct gray-level coding of the thesis's DMD;
        use 16 to make the rounding negligible).
    defocus_px : float
        Standard deviation of the Gaussian defocus blur, projector pixels (0: sharp).
    ambient : float
        Uniform ambient irradiance as a fraction of the projector's full white.
    white_level : float
        Fraction of the full well that a full-white (1.0), albedo-1 surface
        facing the projector reaches at ``exposure_ms``, ambient excluded; with
        the default ambient the total is 0.8 * 1.02 = 81.6 % (no saturation).
    full_well_e, read_noise_e : float
        Full-well capacity and read noise (electrons, rms).
    shot_noise : bool
        Add photon shot noise (Gaussian approximation of Poisson, variance = mean).
    exposure_ms : float
        Exposure at which ``white_level`` holds; other exposures scale the
        signal linearly.
    turntable_axis_point_mm, turntable_axis_direction : (3,) floats
        The rotation axis: through (0, 0, 1100) along (0, -1, 0), i.e. vertical
        pointing up in the y-down frame.
    second_camera : dict, optional
        A second camera (binocular rig; None: one camera). Keys: ``center_mm``
        (its optical centre in the world = camera-1 frame, required),
        ``target_mm`` (the point it aims at, default the turntable axis point),
        ``f_px`` (default ``camera_f_px``) and ``size`` (default ``camera_size``);
        same sensor (bits, noise) as camera 1. Left out of :meth:`to_dict` when
        None, so one-camera rigs are described exactly as before.
    object_tilt_deg : float
        How the object is mounted on the turntable: turned by this angle about
        ``object_tilt_axis`` through the turntable axis point before the
        turntable turns it (a second pass with the sculpture tilted or laid on
        its side). 0 (default): upright, and left out of :meth:`to_dict`.
    object_tilt_axis : (3,) floats
        The horizontal tilt axis, default (1, 0, 0) (the camera's x axis at
        turntable angle 0); left out of :meth:`to_dict` while it is the default.

    Raises
    ------
    ValueError
        On a non-positive size, focal length, bit depth, exposure or full well,
        or a negative defocus, ambient or read noise.

    Examples
    --------
    >>> cfg = RigConfig()
    >>> RigConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> round(cfg.white_level * (1 + cfg.ambient), 3)
    0.816
    """

    camera_size: tuple[int, int] = (1280, 1024)
    camera_f_px: float = 2835.0
    camera_bits: int = 14
    projector_size: tuple[int, int] = (1920, 1080)
    projector_f_px: float = 2400.0
    projector_center_mm: tuple[float, float, float] = (600.0, 0.0, 0.0)
    projector_target_mm: tuple[float, float, float] = (0.0, 0.0, 1100.0)
    projector_gamma: float = 1.0
    projector_bits: int = 8
    defocus_px: float = 0.5
    ambient: float = 0.02
    white_level: float = 0.8
    full_well_e: float = 20000.0
    read_noise_e: float = 5.0
    shot_noise: bool = True
    exposure_ms: float = 10.0
    turntable_axis_point_mm: tuple[float, float, float] = (0.0, 0.0, 1100.0)
    turntable_axis_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    second_camera: dict | None = None
    object_tilt_deg: float = 0.0
    object_tilt_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("camera_size", "projector_size"):
            v = tuple(int(x) for x in getattr(self, name))
            if len(v) != 2 or min(v) <= 0:
                raise ValueError(f"{name} must be a positive (width, height), got {v}")
            setattr(self, name, v)
        for name in ("projector_center_mm", "projector_target_mm", "turntable_axis_point_mm",
                     "turntable_axis_direction", "object_tilt_axis"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 3 finite floats, got {v}")
            setattr(self, name, v)
        if np.linalg.norm(self.turntable_axis_direction) == 0:
            raise ValueError("turntable_axis_direction must be non-zero")
        if np.linalg.norm(self.object_tilt_axis) == 0:
            raise ValueError("object_tilt_axis must be non-zero, e.g. [1, 0, 0]")
        tilt = float(self.object_tilt_deg)
        if not np.isfinite(tilt) or abs(tilt) > 180:
            raise ValueError(f"object_tilt_deg must be finite, within -180 .. 180, got {tilt}")
        self.object_tilt_deg = tilt
        for name in ("camera_f_px", "projector_f_px", "projector_gamma", "full_well_e",
                     "exposure_ms", "white_level"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {v}")
            setattr(self, name, v)
        for name in ("defocus_px", "ambient", "read_noise_e"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
            setattr(self, name, v)
        for name in ("camera_bits", "projector_bits"):
            v = getattr(self, name)
            if int(v) != v or not 1 <= int(v) <= 16:
                raise ValueError(f"{name} must be an integer in 1..16, got {v}")
            setattr(self, name, int(v))
        self.shot_noise = bool(self.shot_noise)
        if self.second_camera is not None:
            self.second_camera = self._second_camera(self.second_camera)

    def _second_camera(self, d: Any) -> dict:
        if not isinstance(d, dict):
            raise ValueError("second_camera must be a mapping with center_mm (and optionally "
                             f"target_mm, f_px, size), got {type(d).__name__}")
        unknown = sorted(set(d) - {"center_mm", "target_mm", "f_px", "size"})
        if unknown:
            raise ValueError(f"second_camera: unknown keys {unknown} (known: center_mm, "
                             "target_mm, f_px, size)")
        if "center_mm" not in d:
            raise ValueError("second_camera needs center_mm, its optical centre in the camera-1 "
                             "frame (mm), e.g. [1200, 0, 0]")
        out = {}
        for k, default in (("center_mm", None), ("target_mm", self.turntable_axis_point_mm)):
            v = tuple(float(x) for x in (d[k] if k in d else default))
            if len(v) != 3 or not np.all(np.isfinite(v)):
                raise ValueError(f"second_camera.{k} must be 3 finite floats, got {v}")
            out[k] = v
        if np.linalg.norm(np.subtract(out["center_mm"], out["target_mm"])) == 0:
            raise ValueError("second_camera: center_mm and target_mm coincide")
        f = float(d.get("f_px", self.camera_f_px))
        if not np.isfinite(f) or f <= 0:
            raise ValueError(f"second_camera.f_px must be finite and > 0, got {f}")
        out["f_px"] = f
        size = tuple(int(x) for x in d.get("size", self.camera_size))
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"second_camera.size must be a positive (width, height), got {size}")
        out["size"] = size
        return out

    def to_dict(self) -> dict:
        """Plain-JSON form (lists for tuples); ``second_camera`` and the object mount
        (``object_tilt_deg``, ``object_tilt_axis``) only when they are not the defaults."""
        d = {k: (list(v) if isinstance(v, tuple) else v)
             for k, v in dataclasses.asdict(self).items()}
        # The mount keys appear only when used, so upright rigs are described as before.
        if d["object_tilt_deg"] == 0.0:
            del d["object_tilt_deg"]
        if tuple(d["object_tilt_axis"]) == (1.0, 0.0, 0.0):
            del d["object_tilt_axis"]
        if d["second_camera"] is None:
            del d["second_camera"]
        else:
            d["second_camera"] = {k: (list(v) if isinstance(v, tuple) else v)
                                  for k, v in d["second_camera"].items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RigConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown RigConfig keys: {sorted(unknown)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    @property
    def max_code(self) -> int:
        """Largest camera code, ``2**camera_bits - 1``."""
        return (1 << self.camera_bits) - 1


# --------------------------------------------------------------------------- meshes
def available_meshes() -> list[str]:
    """Names of the built-in meshes (``resources/meshes/*.ply``).

    Examples
    --------
    >>> {"plane", "sphere", "cylinder", "step_gauge", "bunny"} <= set(available_meshes())
    True
    """
    from fringescan.resources import resource_path

    folder = resource_path("meshes")
    return sorted(p.stem for p in folder.glob("*.ply"))


def load_mesh(name_or_path: str | pathlib.Path, *, scale: float | None = None):
    """Load a built-in mesh by name, or a mesh file, as an Open3D triangle mesh in mm.

    Parameters
    ----------
    name_or_path : str or path
        A name from :func:`available_meshes` (``"plane"``, ``"sphere"``,
        ``"cylinder"``, ``"step_gauge"``, ``"bunny"``) or a mesh file path
        (any format Open3D reads).
    scale : float, optional
        Multiply the vertices by this (e.g. 1000 for a file in metres). The
        built-in meshes are already in mm, in their object frame (origin on the
        turntable axis, centred vertically; see ``scripts/make_meshes.py``).

    Returns
    -------
    open3d.geometry.TriangleMesh

    Raises
    ------
    ValueError
        If the name is unknown and no such file exists, the file holds no
        triangles, or ``scale`` is not finite and > 0.

    Examples
    --------
    >>> m = load_mesh("cylinder")
    >>> np.asarray(m.get_max_bound()).round(3).tolist()
    [127.0, 150.0, 127.0]
    """
    import open3d as o3d

    from fringescan.resources import mesh_path

    p = mesh_path(str(name_or_path)) if str(name_or_path) in available_meshes() \
        else pathlib.Path(name_or_path)
    if not p.is_file():
        raise ValueError(f"no built-in mesh or file named {str(name_or_path)!r} "
                         f"(built-in: {available_meshes()})")
    mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0:
        raise ValueError(f"{p} holds no triangles")
    if scale is not None:
        s = float(scale)
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"scale must be finite and > 0, got {scale!r}")
        mesh.scale(s, center=np.zeros(3))
    return mesh


def checker_texture(period_mm: float = 20.0, low: float = 0.3, high: float = 0.9
                    ) -> Callable[[np.ndarray], np.ndarray]:
    """A procedural 3-D checkerboard albedo, a function of object-frame points.

    Parameters
    ----------
    period_mm : float
        Edge of one checker cell (mm, > 0).
    low, high : float
        Albedo of the two cell colours, in [0, 1].

    Returns
    -------
    callable
        ``f(points (n, 3) mm) -> (n,)`` albedo; it turns with the object.

    Examples
    --------
    >>> f = checker_texture(10.0, 0.2, 0.8)
    >>> f(np.array([[1.0, 1.0, 1.0], [11.0, 1.0, 1.0]])).tolist()
    [0.2, 0.8]
    """
    if not period_mm > 0:
        raise ValueError(f"period_mm must be > 0, got {period_mm}")
    if not (0 <= low <= 1 and 0 <= high <= 1):
        raise ValueError(f"low and high must lie in [0, 1], got {low}, {high}")

    def texture(points: np.ndarray) -> np.ndarray:
        cell = np.floor(np.asarray(points, dtype=np.float64) / period_mm).astype(np.int64)
        return np.where(cell.sum(axis=-1) % 2 == 0, low, high).astype(np.float64)

    return texture


def rotation_about_axis(direction: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` by ``angle_deg`` about ``direction`` (right-hand rule).

    Positive angles turn counter-clockwise seen from the tip of ``direction``;
    with the rig's axis (0, -1, 0) ("up") that is counter-clockwise seen from above.

    Examples
    --------
    >>> R = rotation_about_axis([0, -1, 0], 90)
    >>> (R @ [1.0, 0, 0]).round(12).tolist()
    [0.0, 0.0, 1.0]
    """
    a = np.asarray(direction, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = np.deg2rad(float(angle_deg))
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)


# --------------------------------------------------------------------------- truth
@dataclass
class GroundTruth:
    """What the camera sees at one turntable angle, exactly.

    Attributes
    ----------
    points : (H, W, 3) float64
        Surface point behind each camera pixel, camera (world) frame, mm; NaN
        where the ray misses the mesh.
    depth : (H, W) float64
        z of ``points`` (mm), NaN where no surface.
    normals : (H, W, 3) float64
        Unit normal of the hit triangle, turned to face the camera; NaN where
        no surface.
    projector_uv : (H, W, 2) float64
        Continuous projector pixel ``(u, v)`` of each surface point (pixel
        centres at integers), NaN where no surface.
    mask : (H, W) bool
        Surface hit AND lit by the projector (not shadowed, facing it) AND
        inside the projector image (``0 <= u <= W_p - 1``, ``0 <= v <= H_p - 1``).
    shadow : (H, W) bool
        Surface hit but not lit: occluded from the projector or facing away.
    albedo : (H, W) float64
        Surface albedo, NaN where no surface.
    """

    points: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    projector_uv: np.ndarray
    mask: np.ndarray
    shadow: np.ndarray
    albedo: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool: a surface is behind the pixel."""
        return np.isfinite(self.depth)


@dataclass
class _View:
    """Per-angle render state: the ground truth and the per-pixel sampling/shading."""

    truth: GroundTruth
    map_x: np.ndarray  # (H, W) float32 projector u to sample, -2 where no light arrives
    map_y: np.ndarray
    proj_e: np.ndarray  # (H, W) float32 electrons per unit projector intensity
    ambient_e: np.ndarray  # (H, W) float32 ambient electrons


# --------------------------------------------------------------------------- rig
class VirtualRig:
    """Renders camera images of a mesh lit by fringe patterns, and knows the truth.

    Parameters
    ----------
    mesh : str, path or open3d.geometry.TriangleMesh
        A built-in name (default ``"bunny"``), a file (mm), or a mesh in its
        object frame (mm, origin on the turntable axis).
    config : RigConfig, optional
    albedo : float or callable
        Constant albedo in [0, 1] (default 0.8), or a texture
        ``f(object-frame points (n, 3)) -> (n,)`` in [0, 1] (e.g.
        :func:`checker_texture`).
    rng : int or numpy.random.Generator, optional
        Seed or generator of the sensor noise.

    Notes
    -----
    Per camera pixel with a surface point X (object turned to the current
    angle), the recorded electrons are

    ``e = s * F * rho(X) * (cos(theta) * L(u_p, v_p) + ambient)``

    with ``s = exposure / config.exposure_ms``, ``F = full_well * white_level``,
    ``theta`` the angle between the normal and the direction to the projector
    (Lambert; 0 light when shadowed or facing away), ``L`` the pattern after
    rounding to ``projector_bits``, gamma ``I**gamma``, a Gaussian defocus blur
    (``cv2.GaussianBlur``, black outside the DMD) and bilinear sampling at the
    projector coordinate ``(u_p, v_p) = projector.project(X)`` (``cv2.remap``,
    exact float bilinear interpolation in OpenCV 5). No inverse-square fall-off
    is modelled. Noise: ``e + sqrt(e + read^2) N(0, 1)`` (the Gaussian
    approximation of Poisson shot noise, accurate for e >> 1, plus read
    noise), then clipping to [0, full_well] and rounding to
    ``round(e * (2**bits - 1) / full_well)``.

    The fringe intensity model is thesis Eq. 3.1 (``I = a + b cos(Omega + alpha)``);
    the camera and projector are pinholes (Eq. 5.10-5.13).

    Ray casting (camera rays and shadow rays) is done once per turntable angle
    and cached; rendering a pattern is then a blur, a remap and the noise.

    Examples
    --------
    >>> cfg = RigConfig(camera_size=(64, 48), camera_f_px=2835.0 / 20)
    >>> rig = VirtualRig("plane", cfg, rng=0)
    >>> img = rig.render(np.ones((1080, 1920)))
    >>> img.shape, img.dtype.name, int(img.max()) < cfg.max_code
    ((48, 64), 'uint16', True)
    """

    _CACHE_SIZE = 2

    def __init__(self, mesh: Any = "bunny", config: RigConfig | None = None, *,
                 albedo: float | Callable[[np.ndarray], np.ndarray] = 0.8,
                 rng: int | np.random.Generator | None = None) -> None:
        import open3d as o3d

        self.config = RigConfig() if config is None else config
        if not isinstance(self.config, RigConfig):
            raise ValueError(f"config must be a RigConfig, got {type(self.config).__name__}")
        if isinstance(mesh, o3d.geometry.TriangleMesh):
            legacy = o3d.geometry.TriangleMesh(mesh)
            self.mesh_name = "custom"
        else:
            legacy = load_mesh(mesh)
            self.mesh_name = str(mesh)
        if len(legacy.triangles) == 0:
            raise ValueError("mesh has no triangles")
        self._vertices = np.asarray(legacy.vertices, dtype=np.float64).copy()
        self._triangles = np.asarray(legacy.triangles, dtype=np.int64).copy()
        if callable(albedo):
            self._albedo: float | Callable = albedo
        else:
            a = float(albedo)
            if not 0 <= a <= 1:
                raise ValueError(f"albedo must lie in [0, 1], got {albedo}")
            self._albedo = a
        self.rng = np.random.default_rng(rng)
        # One scene in the object frame: rays are turned into it, not the mesh.
        self._scene = o3d.t.geometry.RaycastingScene()
        tmesh = o3d.t.geometry.TriangleMesh()
        tmesh.vertex.positions = o3d.core.Tensor(self._vertices.astype(np.float32))
        tmesh.triangle.indices = o3d.core.Tensor(self._triangles.astype(np.int32))
        self._scene.add_triangles(tmesh)
        self._camera = PinholeModel.from_fov(self.config.camera_size, self.config.camera_f_px)
        R, t = look_at(self.config.projector_center_mm, self.config.projector_target_mm)
        self._projector = PinholeModel.from_fov(self.config.projector_size,
                                                self.config.projector_f_px, R=R, t=t)
        self._cameras = [self._camera]
        sc = self.config.second_camera
        if sc is not None:
            R2, t2 = look_at(sc["center_mm"], sc["target_mm"])
            self._cameras.append(PinholeModel.from_fov(sc["size"], sc["f_px"], R=R2, t=t2))
        self._angle_deg = 0.0
        self._views: OrderedDict[tuple[float, int], _View] = OrderedDict()
        self._tilt_deg = self.config.object_tilt_deg
        self._tilt_axis = self.config.object_tilt_axis

    # --- models and poses -------------------------------------------------
    @property
    def n_cameras(self) -> int:
        """1, or 2 with ``config.second_camera``."""
        return len(self._cameras)

    def _camera_index(self, camera: int) -> int:
        if camera not in range(len(self._cameras)):
            raise ValueError(f"camera must be 0{' or 1' if len(self._cameras) > 1 else ''}, got "
                             f"{camera!r}" + ("" if len(self._cameras) > 1 else
                                              " (this rig has no second_camera)"))
        return int(camera)

    def camera_model(self, camera: int = 0) -> PinholeModel:
        """A camera's true calibration (a copy); camera 1's ``(R, t)`` maps camera 0 to it.

        Examples
        --------
        >>> cfg = RigConfig(camera_size=(8, 8), second_camera={"center_mm": [1200, 0, 0]})
        >>> VirtualRig("plane", cfg).camera_model(1).center.round(6).tolist()
        [1200.0, 0.0, 0.0]
        """
        return PinholeModel.from_dict(self._cameras[self._camera_index(camera)].to_dict())

    def projector_model(self) -> PinholeModel:
        """The projector's true calibration (a copy); ``(R, t)`` maps camera to projector."""
        return PinholeModel.from_dict(self._projector.to_dict())

    def reference_plane_parameters(self, period_px: float) -> dict:
        """Eq. 2.5 parameters of this rig for a reference plane at the turntable axis.

        Parameters
        ----------
        period_px : float
            Fringe period in projector pixels (axis "x").

        Returns
        -------
        dict
            ``L_mm`` (camera/projector baseline to the plane, along the camera
            axis), ``D_mm`` (baseline), ``f0_per_mm`` (fringes per mm on the plane,
            at the image centre, from the true projector model), ``phase_sign``
            ("-1": the projector sits on the camera's +x side, so the phase
            difference object - reference falls as the surface comes closer).

        Notes
        -----
        Thesis Eq. 2.5 assumes one fringe frequency ``f0`` over the plane; with
        the projector 28.6 degrees off axis the period on the plane changes by a
        few per cent across the field (perspective), which bounds the accuracy
        of the reference-plane method on this rig.
        """
        if not period_px > 0:
            raise ValueError(f"period_px must be > 0, got {period_px}")
        L = float(self.config.turntable_axis_point_mm[2])
        D = float(np.linalg.norm(self._projector.center - self._camera.center))
        # Projector columns along the plane's x at the image centre, by the true model.
        x = np.array([[-1.0, 0.0, L], [1.0, 0.0, L]])
        du = np.diff(self._projector.project(x)[:, 0])[0] / 2.0  # projector px per mm
        return {"L_mm": L, "D_mm": D, "f0_per_mm": abs(du) / float(period_px),
                "phase_sign": "-1" if self._projector.center[0] > 0 else "+1",
                "source": "virtual rig geometry (true parameters)"}

    @property
    def angle_deg(self) -> float:
        """Current turntable angle (degrees)."""
        return self._angle_deg

    @property
    def object_tilt_deg(self) -> float:
        """How far the object is tilted on its mount now (degrees; see :meth:`set_object_tilt`)."""
        return self._tilt_deg

    def set_object_tilt(self, tilt_deg: float, axis: Any = None) -> None:
        """Mount the object tilted by ``tilt_deg`` about ``axis`` (default: the config's).

        The tilt turns the object about a horizontal axis through the turntable
        axis point, before the turntable turns it: a second pass with the
        object laid over. :meth:`turntable_pose` and the ground truth follow.

        Examples
        --------
        >>> rig = VirtualRig("plane", RigConfig(camera_size=(8, 8)))
        >>> rig.set_object_tilt(90)
        >>> (rig.turntable_pose(0) @ [0, 0, 100.0, 1]).round(9).tolist()
        [0.0, -100.0, 1100.0, 1.0]
        """
        t = float(tilt_deg)
        if not np.isfinite(t) or abs(t) > 180:
            raise ValueError(f"tilt_deg must be finite, within -180 .. 180, got {tilt_deg!r}")
        a = self._tilt_axis if axis is None else tuple(float(x) for x in axis)
        if len(a) != 3 or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
            raise ValueError(f"the tilt axis must be 3 finite floats, not all 0, got {axis!r}")
        if (t, a) != (self._tilt_deg, self._tilt_axis):
            self._views.clear()  # the cached renders were of the other mount
        self._tilt_deg, self._tilt_axis = t, a

    def turntable_pose(self, angle_deg: float) -> np.ndarray:
        """Object-to-world transform ``(4, 4)`` at a turntable angle.

        ``X_world = R M X_object + c`` with ``R`` the rotation by ``angle_deg``
        about the axis direction (positive = counter-clockwise seen from above
        for the default axis (0, -1, 0)), ``M`` the object's mount tilt
        (identity when upright, :meth:`set_object_tilt`) and ``c`` the axis point.

        Examples
        --------
        >>> rig = VirtualRig("plane", RigConfig(camera_size=(8, 8)))
        >>> (rig.turntable_pose(90) @ [100.0, 0, 0, 1]).round(9).tolist()
        [0.0, 0.0, 1200.0, 1.0]
        """
        a = float(angle_deg)
        if not np.isfinite(a):
            raise ValueError(f"angle_deg must be finite, got {angle_deg!r}")
        T = np.eye(4)
        T[:3, :3] = rotation_about_axis(self.config.turntable_axis_direction, a)
        if self._tilt_deg != 0.0:  # upright stays bit-identical to the rig without a mount
            T[:3, :3] = T[:3, :3] @ rotation_about_axis(self._tilt_axis, self._tilt_deg)
        T[:3, 3] = self.config.turntable_axis_point_mm
        return T

    def set_turntable(self, angle_deg: float) -> None:
        """Turn the object to ``angle_deg`` (absolute, degrees; see :meth:`turntable_pose`)."""
        a = float(angle_deg)
        if not np.isfinite(a):
            raise ValueError(f"angle_deg must be finite, got {angle_deg!r}")
        self._angle_deg = a

    # --- geometry ---------------------------------------------------------
    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import open3d as o3d

        rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=-1)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        return ans["t_hit"].numpy(), ans["primitive_ids"].numpy()

    def _view(self, camera: int = 0) -> _View:
        key = (self._angle_deg, self._camera_index(camera))
        if key in self._views:
            self._views.move_to_end(key)
            return self._views[key]
        view = self._compute_view(*key)
        self._views[key] = view
        # each camera keeps as many angles cached as a one-camera rig did
        while len(self._views) > self._CACHE_SIZE * len(self._cameras):
            self._views.popitem(last=False)
        return view

    def _compute_view(self, angle_deg: float, camera: int = 0) -> _View:
        cfg = self.config
        pose = self.turntable_pose(angle_deg)
        Rt, c = pose[:3, :3], pose[:3, 3]
        model = self._cameras[camera]
        w, h = model.size
        dirs_w = model.rays(model.pixel_grid()).reshape(-1, 3)
        # World -> object frame: X_o = R^T (X_w - c); row vectors: (X_w - c) @ R.
        o_cam = (model.center - c) @ Rt
        d_o = dirs_w @ Rt
        t_hit, prim = self._cast(o_cam[None, :], d_o)
        hit = np.isfinite(t_hit)
        idx = np.flatnonzero(hit)
        V = self._vertices[self._triangles[prim[idx].astype(np.int64)]]  # (n, 3, 3) float64
        # Re-intersect the hit triangle's plane in float64 (open3d works in float32).
        n_o = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
        n_o /= np.linalg.norm(n_o, axis=1, keepdims=True)
        d = d_o[idx]
        t64 = np.einsum("ij,ij->i", n_o, V[:, 0] - o_cam) / np.einsum("ij,ij->i", n_o, d)
        X_o = o_cam + t64[:, None] * d
        flip = np.einsum("ij,ij->i", n_o, d) > 0
        n_o[flip] *= -1  # face the camera that looks at it
        X_w = X_o @ Rt.T + c
        n_w = n_o @ Rt.T

        # Lambert cosine and shadow rays from the projector centre.
        cp = self._projector.center
        to_p = cp - X_w
        dist = np.linalg.norm(to_p, axis=1)
        cos = np.einsum("ij,ij->i", n_w, to_p) / dist
        o_p = (cp - c) @ Rt
        t_p, _ = self._cast(o_p[None, :], (-to_p / dist[:, None]) @ Rt)
        occluded = t_p < dist - SHADOW_EPS_MM
        lit = (cos > 0) & ~occluded

        uv = self._projector.project(X_w)
        wp, hp = cfg.projector_size
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= wp - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= hp - 1))
        if callable(self._albedo):
            alb = np.asarray(self._albedo(X_o), dtype=np.float64).reshape(-1)
            if alb.shape != (len(idx),) or not np.all((alb >= 0) & (alb <= 1)):
                raise ValueError("albedo texture must return one value in [0, 1] per point")
        else:
            alb = np.full(len(idx), self._albedo)

        npix = w * h

        def full(values: np.ndarray, fill: float = np.nan) -> np.ndarray:
            out = np.full((npix,) + values.shape[1:], fill, dtype=values.dtype)
            out[idx] = values
            return out.reshape((h, w) + values.shape[1:])

        truth = GroundTruth(
            points=full(X_w), depth=full(X_w[:, 2]), normals=full(n_w), projector_uv=full(uv),
            mask=full(lit & inside, False), shadow=full(~lit, False), albedo=full(alb))
        F = cfg.full_well_e * cfg.white_level
        map_x = full(np.where(lit, uv[:, 0], -2.0).astype(np.float32), -2.0)
        map_y = full(np.where(lit, uv[:, 1], -2.0).astype(np.float32), -2.0)
        proj_e = full((F * alb * np.where(lit, cos, 0.0)).astype(np.float32), 0.0)
        ambient_e = full((F * alb * cfg.ambient).astype(np.float32), 0.0)
        return _View(truth, map_x, map_y, proj_e, ambient_e)

    def ground_truth(self, camera: int = 0) -> GroundTruth:
        """The :class:`GroundTruth` of a camera at the current angle (cached; do not modify).

        Camera 1's truth is on its own pixel grid, its points and normals in the
        world (camera-0) frame; its depth is z in that frame as well.
        """
        return self._view(camera).truth

    # --- rendering --------------------------------------------------------
    def projected_light(self, pattern: np.ndarray) -> np.ndarray:
        """The light leaving the projector for ``pattern``: rounding, gamma, defocus.

        Parameters
        ----------
        pattern : (H_p, W_p) array in [0, 1]

        Returns
        -------
        (H_p, W_p) float32
            Relative irradiance per projector pixel (1 = full white).

        Raises
        ------
        ValueError
            On a wrong shape or values outside [0, 1] or non-finite.
        """
        import cv2

        cfg = self.config
        p = np.asarray(pattern, dtype=np.float64)
        wp, hp = cfg.projector_size
        if p.shape != (hp, wp):
            raise ValueError(f"pattern must have shape (H_p, W_p) = {(hp, wp)}, got {p.shape}")
        if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
            raise ValueError("pattern values must be finite and lie in [0, 1]")
        levels = (1 << cfg.projector_bits) - 1
        p = np.round(p * levels) / levels
        if cfg.projector_gamma != 1.0:
            p = p ** cfg.projector_gamma
        p32 = p.astype(np.float32)
        if cfg.defocus_px > 0:
            p32 = cv2.GaussianBlur(p32, (0, 0), cfg.defocus_px, borderType=cv2.BORDER_CONSTANT)
        return p32

    def render(self, pattern: np.ndarray, *, exposure_ms: float | None = None,
               camera: int = 0) -> np.ndarray:
        """Camera image of the object lit by ``pattern`` at the current angle.

        Parameters
        ----------
        pattern : (H_p, W_p) array in [0, 1]
            Projector image (``config.projector_size`` reversed).
        exposure_ms : float, optional
            Exposure (> 0); the signal scales with ``exposure_ms / config.exposure_ms``.
        camera : int
            0, or 1 for ``config.second_camera`` (its own ray cast, same noise model).

        Returns
        -------
        (H, W) uint16
            Camera codes in ``[0, 2**camera_bits - 1]`` (saturated pixels clip).

        Raises
        ------
        ValueError
            On a wrong pattern shape or range, or a non-positive exposure.
        """
        import cv2

        cfg = self.config
        scale = 1.0 if exposure_ms is None else float(exposure_ms) / cfg.exposure_ms
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"exposure_ms must be finite and > 0, got {exposure_ms!r}")
        view = self._view(camera)
        light = self.projected_light(pattern)
        sampled = cv2.remap(light, view.map_x, view.map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        e = view.ambient_e + view.proj_e * sampled
        if scale != 1.0:
            e *= np.float32(scale)
        if cfg.shot_noise or cfg.read_noise_e > 0:
            var = np.float32(cfg.read_noise_e ** 2)
            if cfg.shot_noise:
                var = var + e
            e = e + np.sqrt(var) * self.rng.standard_normal(e.shape, dtype=np.float32)
        codes = np.clip(e, 0.0, cfg.full_well_e) * np.float32(cfg.max_code / cfg.full_well_e)
        return np.rint(codes).astype(np.uint16)

    def render_sequence(self, patterns: np.ndarray, *, exposure_ms: float | None = None,
                        camera: int = 0) -> np.ndarray:
        """Render a stack ``(n, H_p, W_p)`` of patterns into ``(n, H, W)`` uint16 (``camera``
        as :meth:`render`).

        Raises
        ------
        ValueError
            If ``patterns`` is not 3-D, or as :meth:`render`.
        """
        p = np.asarray(patterns)
        if p.ndim != 3:
            raise ValueError(f"patterns must be (n, H_p, W_p), got shape {p.shape}")
        return np.stack([self.render(q, exposure_ms=exposure_ms, camera=camera) for q in p])


# --------------------------------------------------------------------------- devices
def frame_seed(scene_seed: int, view: int | str, frame: int, rescans: int = 0) -> list[int]:
    """The noise seed of one frame of a capture: a resumed capture renders the same frames.

    ``view`` is a view index or ``"reference"``; a rescan is a new capture, so
    its count enters the seed (as ``fringescan scan`` always did).

    Examples
    --------
    >>> frame_seed(0, 2, 5), frame_seed(0, "reference", 1), frame_seed(3, 0, 0, rescans=1)
    ([0, 3, 5], [0, 0, 1], [3, 1, 0, 1])
    """
    key = [int(scene_seed), 0 if view == "reference" else int(view) + 1, int(frame)]
    return key + [int(rescans)] if rescans else key


def scene_from_settings(settings: dict | None) -> VirtualRig:
    """The virtual scene of a rig file's ``scene`` section.

    Keys: ``object`` (built-in mesh or a mesh file in mm, default ``bunny``),
    ``seed`` (noise seed, default 0), ``config`` (:class:`RigConfig` fields to
    change, e.g. ``projector_gamma``), ``albedo`` (0..1, default 0.8).

    Raises
    ------
    ValueError
        An unknown key, an unknown object or a bad configuration value.
    """
    d = dict(settings or {})
    unknown = sorted(set(d) - {"object", "seed", "config", "albedo"})
    if unknown:
        raise ValueError(f"scene: unknown keys {unknown} (known: object, seed, config, albedo)")
    obj = str(d.get("object", "bunny"))
    if obj not in available_meshes() and not pathlib.Path(obj).is_file():
        raise ValueError(f"scene: unknown object {obj!r}: use one of {available_meshes()} "
                         "or a mesh file (mm)")
    config = RigConfig.from_dict(dict(d.get("config") or {}))
    rig = VirtualRig(obj, config, albedo=float(d.get("albedo", 0.8)), rng=int(d.get("seed", 0)))
    rig.seed = int(d.get("seed", 0))
    return rig


def scene_frame(context: RigContext, exposure_ms: float) -> np.ndarray:
    """The image the rig's virtual scene shows its camera now, for camera emulators.

    The pattern is the one ``context.projector`` shows (black before any), the
    object stands at ``context.turntable``'s angle, and the noise is seeded by
    the ``frame_key`` the capture loop puts in the pattern's metadata (so a
    resumed or repeated capture is identical), else drawn afresh.

    Returns
    -------
    (H, W) uint16
        Codes of ``scene.config.camera_bits`` significant bits.

    Raises
    ------
    DeviceError
        When the rig has no scene, or the projector's resolution is not the scene's.
    """
    scene = context.scene
    if scene is None:
        raise DeviceError("this camera is an emulator fed by the rig's virtual scene, but the "
                          "rig file has no 'scene' section")
    proj, tt = context.projector, context.turntable
    if tt is not None:
        scene.set_turntable(float(tt.angle_deg))
    wp, hp = scene.config.projector_size
    pattern = None if proj is None or not proj.is_open else proj.current_pattern
    if pattern is None:
        pattern = np.zeros((hp, wp))
    elif pattern.shape != (hp, wp):
        raise DeviceError(f"the projector shows {pattern.shape[1]}x{pattern.shape[0]} patterns "
                          f"but the virtual scene's projector is {wp}x{hp}; set "
                          "scene.config.projector_size to the projector's resolution")
    key = (proj.current_metadata.get("frame_key") if proj is not None else None)
    if key is not None:
        scene.rng = np.random.default_rng(list(key))
    return scene.render(pattern, exposure_ms=exposure_ms)


def _detect_virtual(kind: str) -> list:
    from fringescan.devices.base import DetectedDevice

    return [DetectedDevice("virtual", f"the built-in virtual rig's {kind} (needs a rig file "
                                      "'scene' section)")]


def _scene_of(context: RigContext | None, driver: str) -> VirtualRig:
    scene = None if context is None else context.scene
    if scene is None:
        raise DeviceError(f"the virtual {driver} needs the rig file's 'scene' section "
                          "(object, seed) to know what it looks at")
    return scene


class VirtualProjector(Projector):
    """A :class:`Projector` that lights a :class:`VirtualRig`.

    With ``trigger_out`` it fires the camera of the same rig at each pattern, as
    a DMD's TRIG_OUT line does (for the capture loop's hardware-trigger mode).

    Examples
    --------
    >>> rig = VirtualRig("plane", RigConfig(camera_size=(8, 8)))
    >>> with VirtualProjector(rig) as proj:
    ...     proj.show(np.zeros((1080, 1920)), {"period_px": 32})
    ...     proj.current_metadata
    {'period_px': 32}
    """

    driver_name = "virtual"
    summary = "the virtual rig's projector (renders into the rig's scene)"
    settings = (
        Setting("latency_ms", "float", 0.0, range=(0.0, 10000.0), unit="ms",
                description="wait after each pattern before the camera is triggered"),
        Setting("trigger_out", "bool", False,
                description="fire the virtual camera at each pattern (hardware trigger)"),
    )

    def __init__(self, rig: VirtualRig, *, latency_ms: float = 0.0,
                 trigger_out: bool = False) -> None:
        super().__init__(rig.config.projector_size, rig.config.projector_bits)
        self.rig = rig
        self.latency_ms = float(latency_ms)
        self.trigger_out = bool(trigger_out)
        self.triggers = 0  # pulses sent on the trigger line

    @classmethod
    def from_settings(cls, settings, context):
        return cls(_scene_of(context, "projector"), **settings)

    @classmethod
    def detect(cls):
        return _detect_virtual("projector")

    def describe(self) -> dict:
        return {"driver": self.driver_name, "model": "virtual projector",
                "resolution": list(self.resolution), "bit_depth": self.bit_depth,
                "latency_ms": self.latency_ms, "trigger_out": self.trigger_out}

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _show(self, pattern: np.ndarray) -> None:
        if self.trigger_out:
            self.triggers += 1


class VirtualCamera(Camera):
    """A :class:`Camera` that renders the pattern a :class:`VirtualProjector` shows.

    With no projector, or before any pattern is shown, it records a black
    pattern (ambient light only). The exposure scales the signal linearly
    relative to ``rig.config.exposure_ms``. In ``"hardware"`` trigger mode a
    frame exists only for a pulse of the projector's trigger line (one frame
    per pattern); a grab without one times out, as a real camera would.
    """

    driver_name = "virtual"
    summary = "the virtual rig's camera (ray-traced scene, shot and read noise)"
    settings = (
        Setting("exposure_ms", "float", None, range=(0.001, 100000.0), unit="ms",
                description="exposure (default: the scene's, 10 ms = 82 % of full well "
                            "on white)"),
        Setting("trigger", "choice", "software", choices=("software", "hardware"),
                description="software: a frame per grab; hardware: a frame per projector "
                            "trigger pulse"),
    )

    def __init__(self, rig: VirtualRig, projector: VirtualProjector | None = None, *,
                 exposure_ms: float | None = None, trigger: str = "software") -> None:
        super().__init__(rig.config.camera_size, rig.config.camera_bits,
                         exposure_ms=rig.config.exposure_ms if exposure_ms is None
                         else exposure_ms, trigger_mode=trigger)
        self.rig = rig
        self.projector = projector
        self._seen_triggers = 0
        self.context: RigContext | None = None

    @classmethod
    def detect(cls):
        return _detect_virtual("camera")

    @classmethod
    def from_settings(cls, settings, context):
        proj = context.projector if isinstance(context.projector, VirtualProjector) else None
        cam = cls(_scene_of(context, "camera"), proj, **settings)
        cam.context = context
        return cam

    def describe(self) -> dict:
        return {"driver": self.driver_name, "model": "virtual camera",
                "resolution": list(self.resolution), "bit_depth": self.bit_depth,
                "exposure_ms": self.exposure_ms, "trigger": self.trigger_mode}

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _current(self) -> np.ndarray | None:
        p = self.projector
        return None if p is None or not p.is_open else p.current_pattern

    def _grab_image(self) -> np.ndarray:
        if self.trigger_mode == "hardware":
            fired = 0 if self.projector is None else self.projector.triggers
            if fired <= self._seen_triggers:
                raise DeviceTimeout(f"virtual camera: no trigger pulse within {self.timeout_s:g} "
                                    "s (is the projector's trigger_out on?)")
            self._seen_triggers = fired
        if self.context is not None and self.context.scene is self.rig:
            return scene_frame(self.context, self.exposure_ms)
        pattern = self._current()
        if pattern is None:
            w, h = self.rig.config.projector_size
            pattern = np.zeros((h, w))
        return self.rig.render(pattern, exposure_ms=self.exposure_ms)

    def _frame_metadata(self) -> dict:
        p = self.projector
        shown = p is not None and self._current() is not None
        return {"pattern": p.current_metadata if shown else {},
                "turntable_deg": self.rig.angle_deg, "virtual": True}


class VirtualTurntable(Turntable):
    """A :class:`Turntable` that turns the object of a :class:`VirtualRig`."""

    driver_name = "virtual"
    summary = "the virtual rig's turntable (turns the scene's object)"
    settings = (
        Setting("settle_ms", "float", 0.0, range=(0.0, 60000.0), unit="ms",
                description="wait after each move before capturing"),
    )

    def __init__(self, rig: VirtualRig, *, settle_ms: float = 0.0) -> None:
        super().__init__(rig.config.turntable_axis_point_mm, rig.config.turntable_axis_direction)
        self.rig = rig
        self.settle_ms = float(settle_ms)
        self._angle_deg = rig.angle_deg

    @classmethod
    def from_settings(cls, settings, context):
        return cls(_scene_of(context, "turntable"), **settings)

    @classmethod
    def detect(cls):
        return _detect_virtual("turntable")

    def describe(self) -> dict:
        return {"driver": self.driver_name, "model": "virtual turntable",
                "settle_ms": self.settle_ms}

    @property
    def is_virtual(self) -> bool:
        return True

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _rotate_to(self, angle_deg: float) -> None:
        self.rig.set_turntable(angle_deg)


#: The virtual rig's drivers (the ``virtual`` entry point of ``fringescan.devices``).
DRIVERS = [VirtualCamera, VirtualProjector, VirtualTurntable]


def open_virtual_rig(mesh: Any = "bunny", config: RigConfig | None = None,
                     rng: int | np.random.Generator | None = None
                     ) -> tuple[VirtualCamera, VirtualProjector, VirtualTurntable]:
    """Build a :class:`VirtualRig` and its three devices, opened.

    Parameters
    ----------
    mesh, config, rng
        As :class:`VirtualRig` (albedo 0.8).

    Returns
    -------
    camera, projector, turntable
        Wired to one rig (``camera.rig``); close them when done.

    Examples
    --------
    >>> cfg = RigConfig(camera_size=(32, 24), camera_f_px=2835.0 / 40)
    >>> cam, proj, tt = open_virtual_rig("sphere", cfg, rng=1)
    >>> proj.show(np.ones((1080, 1920)), {"kind": "white"})
    >>> tt.rotate_to(30.0)
    >>> f = cam.grab()
    >>> f.image.shape, f.metadata["pattern"], f.metadata["turntable_deg"]
    ((24, 32), {'kind': 'white'}, 30.0)
    """
    rig = VirtualRig(mesh, config, rng=rng)
    projector = VirtualProjector(rig)
    camera = VirtualCamera(rig, projector)
    turntable = VirtualTurntable(rig)
    for dev in (camera, projector, turntable):
        dev.open()
    return camera, projector, turntable


def render_two_camera_session(rig: VirtualRig, root: str | pathlib.Path, protocol, *,
                              angles_deg=(0.0,), seed: int = 0, exist_ok: bool = False):
    """Render a two-camera session of ``rig`` (which needs ``config.second_camera``).

    The calibration written is the rig's true one (both cameras and the
    projector); each frame's noise is seeded by :func:`frame_seed` plus the
    camera index, so the two cameras' noise is independent and a re-render is
    identical.

    Returns
    -------
    fringescan.processing.session.Session

    Raises
    ------
    ValueError
        When the rig has one camera.
    """
    from fringescan.processing.calibration_io import TwoCameraCalibration
    from fringescan.processing.stereo import create_two_camera_session, write_two_camera_frame

    if rig.n_cameras < 2:
        raise ValueError("the virtual rig has one camera: set RigConfig.second_camera "
                         "(e.g. {'center_mm': [1200, 0, 0]}) for a two-camera session")
    cal = TwoCameraCalibration(rig.camera_model(0), rig.camera_model(1), rig.projector_model(),
                               source="virtual rig (true models)")
    device = {"kind": "virtual-rig", "object": rig.mesh_name, "seed": int(seed),
              "config": rig.config.to_dict()}
    session = create_two_camera_session(root, protocol=protocol, calibration=cal,
                                        angles_deg=list(angles_deg),
                                        camera_bit_depth=rig.config.camera_bits, device=device,
                                        exist_ok=exist_ok)
    specs = protocol.frames()
    n = len(specs)
    frames = session.views[0]["frames"]
    index = {(int(f["camera"]), k % n): k for k, f in enumerate(frames)}
    for v in session.view_indices:
        rig.set_turntable(float(session.views[v]["angle_deg"]))
        for i, spec in enumerate(specs):
            pattern = protocol.pattern(spec, rig.config.projector_size)  # once for both
            for cam in (0, 1):
                rig.rng = np.random.default_rng(frame_seed(seed, v, i) + [cam])
                write_two_camera_frame(session, v, index[cam, i], rig.render(pattern, camera=cam))
        session.mark_view_complete(v)
    return session
