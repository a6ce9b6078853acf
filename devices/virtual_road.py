"""A moving road under a fixed fringe pattern: the thesis's single-frame road mode, virtually.

A road surface (a plane with bumps, two ruts, cracks across and a fine asphalt
roughness, all known analytically) translates along the direction of travel
under the virtual rig's camera and projector, which stay fixed; one fringe
pattern is projected and every camera frame is one single-frame measurement.
The rig's camera and projector models, shading, noise and ray casting are
those of :class:`fringescan.devices.virtual.VirtualRig` (imported, not
copied): the road is a mesh, and the "turntable pose" of that rig becomes a
translation along the road.

Frames come with their truth: the height above the reference plane per pixel
(``L - depth``, mm), the mask of lit pixels, and the travel since the first
frame (mm and image pixels), so the stream's heights and the mosaic's drift
can be checked against it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from fringescan.devices.virtual import GroundTruth, RigConfig, VirtualRig

__all__ = ["MPH_TO_MM_S", "RoadFrame", "RoadScene", "RoadSurface"]

#: One mile per hour in mm/s (1609.344 m / 3600 s).
MPH_TO_MM_S = 1609344.0 / 3600.0


@dataclass
class RoadSurface:
    """A road's height field ``h(x, y)`` (mm, towards the camera) in the road's own frame.

    ``x`` runs across the road (centre 0), ``y`` along it from 0 to ``length_mm``.

    Parameters
    ----------
    length_mm, width_mm : float
        Extent of the road (``y`` in ``[0, length]``, ``x`` in ``[-width/2, width/2]``).
    spacing_mm : float
        Grid step of the mesh (the surface is sampled there and linearly
        interpolated between, exactly as the mesh renders it).
    bumps : int
        Number of Gaussian bumps (heights 3-8 mm, sigma 25-50 mm) at random places.
    rut_depth_mm : float
        Depth of the two wheel ruts along the road (cosine profile 120 mm wide,
        at ``x = +-width/4``).
    cracks : int
        Number of cracks across the road (6 mm wide, 4 mm deep, meandering).
    roughness_mm : float
        RMS of the asphalt texture (smoothed noise, ~8 mm correlation length):
        what a mosaic registers on between the larger features.
    seed : int
        Seed of the feature positions and the texture.

    Examples
    --------
    >>> s = RoadSurface(length_mm=400, width_mm=200, bumps=0, cracks=0, roughness_mm=0,
    ...                 rut_depth_mm=0)
    >>> float(np.abs(s.height(np.array([0.0]), np.array([100.0]))).max())
    0.0
    """

    length_mm: float = 2000.0
    width_mm: float = 700.0
    spacing_mm: float = 2.0
    bumps: int = 6
    rut_depth_mm: float = 3.0
    cracks: int = 4
    roughness_mm: float = 0.4
    seed: int = 0
    _features: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("length_mm", "width_mm", "spacing_mm"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("rut_depth_mm", "roughness_mm"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        rng = np.random.default_rng(self.seed)
        L, W = float(self.length_mm), float(self.width_mm)
        self._features = {
            "bumps": [(rng.uniform(-0.4 * W, 0.4 * W), rng.uniform(0, L), rng.uniform(3, 8),
                       rng.uniform(25, 50)) for _ in range(int(self.bumps))],
            "cracks": [(rng.uniform(0.05 * L, 0.95 * L), rng.uniform(0, 2 * np.pi),
                        rng.uniform(20, 60)) for _ in range(int(self.cracks))],
        }
        if self.roughness_mm > 0:
            import cv2

            ny, nx = self.grid_shape
            noise = rng.standard_normal((ny, nx)).astype(np.float32)
            sigma = 4.0 / self.spacing_mm  # ~8 mm correlation length in grid steps
            smooth = cv2.GaussianBlur(noise, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
            smooth *= np.float32(self.roughness_mm / max(float(smooth.std()), 1e-12))
            self._features["texture"] = smooth.astype(np.float64)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(n_y, n_x)`` vertices of the mesh grid."""
        return (int(math.ceil(self.length_mm / self.spacing_mm)) + 1,
                int(math.ceil(self.width_mm / self.spacing_mm)) + 1)

    def _smooth_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h = np.zeros(np.broadcast(x, y).shape)
        for bx, by, bh, bs in self._features["bumps"]:
            h += bh * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * bs * bs))
        if self.rut_depth_mm > 0:
            for xc in (-0.25 * self.width_mm, 0.25 * self.width_mm):
                d = np.abs(x - xc)
                h -= np.where(d < 60.0, self.rut_depth_mm * 0.5 * (1 + np.cos(np.pi * d / 60.0)),
                              0.0)
        for cy, ph, amp in self._features["cracks"]:
            centre = cy + amp * np.sin(2 * np.pi * x / 300.0 + ph) * 0.3
            d = np.abs(y - centre)
            h -= np.where(d < 3.0, 4.0 * np.cos(np.pi * d / 6.0), 0.0)
        return h

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height (mm, towards the camera) at road coordinates ``(x, y)`` mm.

        The texture part is the grid's bilinear interpolation (the mesh renders it so).
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = self._smooth_height(x, y)
        tex = self._features.get("texture")
        if tex is not None:
            gx = np.clip((x + 0.5 * self.width_mm) / self.spacing_mm, 0, tex.shape[1] - 1.000001)
            gy = np.clip(y / self.spacing_mm, 0, tex.shape[0] - 1.000001)
            ix, iy = np.floor(gx).astype(int), np.floor(gy).astype(int)
            fx, fy = gx - ix, gy - iy
            h = h + ((1 - fy) * ((1 - fx) * tex[iy, ix] + fx * tex[iy, ix + 1])
                     + fy * ((1 - fx) * tex[iy + 1, ix] + fx * tex[iy + 1, ix + 1]))
        return h

    def mesh(self):
        """The road as an Open3D triangle mesh in mm: vertices ``(x, y, -h)``."""
        import open3d as o3d

        ny, nx = self.grid_shape
        xs = -0.5 * self.width_mm + self.spacing_mm * np.arange(nx)
        ys = self.spacing_mm * np.arange(ny)
        X, Y = np.meshgrid(xs, ys)
        Z = -self._smooth_height(X, Y)
        if "texture" in self._features:
            Z = Z - self._features["texture"]
        verts = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
        i = np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
        i = i.reshape(-1)
        tris = np.concatenate([np.stack([i, i + nx, i + 1], 1),
                               np.stack([i + 1, i + nx, i + nx + 1], 1)])
        return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                         o3d.utility.Vector3iVector(tris.astype(np.int32)))


class _TravellingRig(VirtualRig):
    """The virtual rig with the "turntable angle" read as the road's travel in mm.

    ``turntable_pose(s)`` is a translation: the road frame's origin sits at
    ``(0, -s - y0, L)``, so road ``y = s + y0`` is under the optical axis and the
    road moves towards the image top (-v) as ``s`` grows.
    """

    def __init__(self, mesh, config, *, y0_mm: float, albedo, rng) -> None:
        super().__init__(mesh, config, albedo=albedo, rng=rng)
        self._y0 = float(y0_mm)

    def turntable_pose(self, angle_deg: float) -> np.ndarray:
        s = float(angle_deg)
        if not np.isfinite(s):
            raise ValueError(f"travel must be finite, got {angle_deg!r}")
        T = np.eye(4)
        T[:3, 3] = (0.0, -s - self._y0, float(self.config.turntable_axis_point_mm[2]))
        return T


@dataclass
class RoadFrame:
    """One frame of the moving road and its truth.

    Attributes
    ----------
    index : int
    time_s : float
        ``index / fps``.
    image : (H, W) uint16
        The camera frame.
    height : (H, W) float64
        True height above the reference plane (mm), NaN where the pixel is not
        lit (shadow, off the road, outside the projector).
    travel_mm : float
        Distance travelled since frame 0.
    travel_px : float
        The same as an image shift (rows) of the reference plane, ``travel * f / L``.
    """

    index: int
    time_s: float
    image: np.ndarray
    height: np.ndarray
    travel_mm: float
    travel_px: float


class RoadScene:
    """A frame source: the road moving at a set speed under one fixed fringe pattern.

    Parameters
    ----------
    surface : RoadSurface, optional
        Default: a 2 m road with bumps, ruts and cracks.
    config : RigConfig, optional
        The virtual rig (default thesis geometry, 1280 x 1024). Small binned
        cameras (``camera_size=(320, 256), camera_f_px=2835 / 4``) are fast.
    speed_mph : float
        Speed of travel, default the thesis's 16.8 mph (7.51 m/s).
    fps : float
        Frame rate of the camera, default 60.
    period_px : float
        Fringe period on the projector (vertical fringes, axis "x"), default 32.
    albedo : float
        Road albedo (0.5: asphalt under a bright pattern).
    rng : int, optional
        Seed of the sensor noise.

    Raises
    ------
    ValueError
        On a non-positive speed, rate or period, or a road too short for one frame.

    Examples
    --------
    >>> cfg = RigConfig(camera_size=(64, 48), camera_f_px=2835.0 / 20)
    >>> road = RoadScene(RoadSurface(length_mm=1200, width_mm=700, spacing_mm=8,
    ...                              roughness_mm=0), cfg, rng=0)
    >>> f = road.frame(1)
    >>> f.image.shape, round(f.travel_mm, 1)
    ((48, 64), 125.2)
    """

    def __init__(self, surface: RoadSurface | None = None, config: RigConfig | None = None, *,
                 speed_mph: float = 16.8, fps: float = 60.0, period_px: float = 32.0,
                 albedo: float = 0.5, rng: int | None = 0) -> None:
        from fringescan.processing.patterns import fringe_patterns

        self.surface = RoadSurface() if surface is None else surface
        self.config = RigConfig() if config is None else config
        for name, v in (("speed_mph", speed_mph), ("fps", fps), ("period_px", period_px)):
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        self.speed_mm_s = float(speed_mph) * MPH_TO_MM_S
        self.fps = float(fps)
        self.period_px = float(period_px)
        self.L_mm = float(self.config.turntable_axis_point_mm[2])
        w, h = self.config.camera_size
        f = self.config.camera_f_px
        self.mm_per_px = self.L_mm / f
        # The road must cover the field (plus the projector's oblique view) at every frame.
        self._half_field = 0.5 * h * self.mm_per_px + 20.0
        if self.surface.length_mm < 2 * self._half_field + 1:
            raise ValueError(f"the road ({self.surface.length_mm:.0f} mm) is shorter than the "
                             f"camera's field along it ({2 * self._half_field:.0f} mm)")
        self.rig = _TravellingRig(self.surface.mesh(), self.config, y0_mm=self._half_field,
                                  albedo=albedo, rng=rng)
        wp, hp = self.config.projector_size
        self.pattern = fringe_patterns(self.period_px, 1, size=(wp, hp), axis="x")[0]
        self._flat: VirtualRig | None = None

    @property
    def max_frames(self) -> int:
        """Frames before the road runs out of the field."""
        travel = self.surface.length_mm - 2 * self._half_field
        return int(travel / (self.speed_mm_s / self.fps)) + 1

    @property
    def shift_px_per_frame(self) -> float:
        """True image shift (rows, towards -v) of the reference plane between frames."""
        return self.speed_mm_s / self.fps / self.mm_per_px

    def reference_plane_parameters(self) -> dict:
        """Eq. 2.5's ``L_mm``, ``D_mm``, ``f0_per_mm``, ``phase_sign`` of this rig and pattern."""
        return self.rig.reference_plane_parameters(self.period_px)

    def f0_map(self) -> np.ndarray:
        """Fringes per mm on the reference plane at each camera pixel, from the true models.

        Returns
        -------
        (H, W) float64
            ``|d u_p / d x| / period_px`` at the plane point each pixel sees.
        """
        cam, prj = self.rig.camera_model(), self.rig.projector_model()
        d = cam.rays(cam.pixel_grid())
        X = d * (self.L_mm / d[..., 2:3])
        dx = np.array([0.5, 0.0, 0.0])
        du = prj.project(X + dx)[..., 0] - prj.project(X - dx)[..., 0]
        return np.abs(du) / self.period_px

    def reference_frame(self, n_average: int = 8) -> np.ndarray:
        """The flat reference plane under the pattern, averaged over ``n_average`` frames.

        Returns
        -------
        (H, W) float64
            Mean camera codes (averaging divides the noise by sqrt(n)).
        """
        if int(n_average) < 1:
            raise ValueError(f"n_average must be >= 1, got {n_average!r}")
        if self._flat is None:
            import open3d as o3d

            half = 2.0 * self.surface.width_mm
            verts = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0],
                              [-half, half, 0]], dtype=np.float64)
            tris = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
            plane = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                              o3d.utility.Vector3iVector(tris))
            self._flat = VirtualRig(plane, self.config, albedo=0.5,
                                    rng=np.random.default_rng(12345))
        return np.mean([self._flat.render(self.pattern) for _ in range(int(n_average))], axis=0)

    def travel_at(self, index: int) -> float:
        """Travel (mm) at frame ``index``."""
        return index * self.speed_mm_s / self.fps

    def truth(self, index: int) -> GroundTruth:
        """The rig's :class:`~fringescan.devices.virtual.GroundTruth` at frame ``index``."""
        self.rig.set_turntable(self.travel_at(index))
        return self.rig.ground_truth()

    def frame(self, index: int) -> RoadFrame:
        """Render frame ``index`` (0-based) with its truth.

        Raises
        ------
        ValueError
            If the road has run out (``index >= max_frames``).
        """
        index = int(index)
        if not 0 <= index < self.max_frames:
            raise ValueError(f"frame {index} is past the end of the road: this "
                             f"{self.surface.length_mm:.0f} mm road gives {self.max_frames} "
                             "frames; make it longer (RoadSurface(length_mm=...))")
        s = self.travel_at(index)
        self.rig.set_turntable(s)
        truth = self.rig.ground_truth()
        image = self.rig.render(self.pattern)
        height = np.where(truth.mask, self.L_mm - truth.depth, np.nan)
        return RoadFrame(index, index / self.fps, image, height, s, s / self.mm_per_px)

    def frames(self, n: int | None = None) -> Iterator[RoadFrame]:
        """Frames ``0 .. n-1`` (default all the road gives)."""
        n = self.max_frames if n is None else min(int(n), self.max_frames)
        for i in range(n):
            yield self.frame(i)
