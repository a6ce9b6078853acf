"""The pinhole model shared by cameras and projectors (a projector is an inverse camera).

Conventions (see ``docs/CONVENTIONS.md``): the world frame is the camera
frame (x right, y down, z forward, millimetres); a device maps world points
into its own frame by ``X_dev = R @ X_world + t``; distortion is OpenCV's
``k1 k2 p1 p2 k3``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _as_rotation(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3,):
        import cv2

        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    if R.shape != (3, 3):
        raise ValueError(f"R must be a 3x3 rotation matrix or a Rodrigues vector, got {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("R is not a proper rotation matrix (R R^T != I or det < 0)")
    return R


@dataclass
class PinholeModel:
    """A pinhole camera or projector with OpenCV distortion and extrinsics.

    Parameters
    ----------
    K : (3, 3) array
        Intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    size : (int, int)
        ``(width, height)`` in pixels.
    dist : (5,) array, optional
        OpenCV distortion ``k1, k2, p1, p2, k3`` (zeros by default).
    R, t : (3, 3) array and (3,) array, optional
        World-to-device transform, ``X_dev = R @ X_world + t`` (t in mm).

    Notes
    -----
    The projection is the pinhole model of thesis Eq. 5.10-5.13,
    ``s [u v 1]^T = K [R t] X_w``, with radial/tangential distortion applied to
    the normalised coordinates as ``cv2.projectPoints`` does.

    Examples
    --------
    >>> cam = PinholeModel(K=[[1000, 0, 320], [0, 1000, 240], [0, 0, 1]], size=(640, 480))
    >>> cam.project([0.0, 0.0, 1000.0]).round(6).tolist()
    [320.0, 240.0]
    >>> d = cam.rays([320.0, 240.0]); d.round(6).tolist()
    [0.0, 0.0, 1.0]
    """

    K: np.ndarray
    size: tuple[int, int]
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got {self.K.shape}")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError("focal lengths fx, fy must be positive")
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size < 5:
            d = np.concatenate([d, np.zeros(5 - d.size)])
        if d.size != 5:
            raise ValueError(f"dist must hold 5 OpenCV coefficients k1 k2 p1 p2 k3, got {d.size}")
        self.dist = d
        self.R = _as_rotation(self.R)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise ValueError(f"size must be positive (width, height), got {self.size}")
        self.size = (w, h)

    # --- frames -----------------------------------------------------------
    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def center(self) -> np.ndarray:
        """Optical centre in the world frame, ``-R^T t`` (mm)."""
        return -self.R.T @ self.t

    def to_device(self, X: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` into the device frame."""
        X = np.asarray(X, dtype=np.float64)
        return X @ self.R.T + self.t

    def to_world(self, X: np.ndarray) -> np.ndarray:
        """Device-frame points ``(..., 3)`` into the world frame."""
        X = np.asarray(X, dtype=np.float64)
        return (X - self.t) @ self.R

    # --- distortion -------------------------------------------------------
    def distort_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Apply OpenCV distortion to normalised coordinates ``(..., 2)``."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalized(self, xd: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Invert :meth:`distort_normalized` by fixed-point iteration (as OpenCV)."""
        xd = np.asarray(xd, dtype=np.float64)
        if not np.any(self.dist):
            return xd.copy()
        k1, k2, p1, p2, k3 = self.dist
        x = xd[..., 0].copy()
        y = xd[..., 1].copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xd[..., 0] - dx) / radial
            y = (xd[..., 1] - dy) / radial
        return np.stack([x, y], axis=-1)

    def pixel_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` to undistorted normalised coordinates ``(..., 2)``."""
        uv = np.asarray(uv, dtype=np.float64)
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        yd = (uv[..., 1] - cy) / fy
        xd = (uv[..., 0] - cx - s * yd) / fx
        return self.undistort_normalized(np.stack([xd, yd], axis=-1))

    def normalized_to_pixel(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates to distorted pixels."""
        xd = self.distort_normalized(np.asarray(xn, dtype=np.float64))
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        return np.stack([fx * xd[..., 0] + s * xd[..., 1] + cx, fy * xd[..., 1] + cy], axis=-1)

    # --- projection and rays ---------------------------------------------
    def project(self, X: np.ndarray) -> np.ndarray:
        """Project world points ``(..., 3)`` (mm) to pixels ``(..., 2)``.

        Points behind the device (z <= 0 in its frame) give NaN.
        """
        Xd = self.to_device(X)
        z = Xd[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xd[..., :2] / z[..., None]
        uv = self.normalized_to_pixel(xn)
        uv[z <= 0] = np.nan
        return uv

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit ray directions ``(..., 3)`` in the world frame through pixels ``uv``."""
        xn = self.pixel_to_normalized(uv)
        d = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.R  # device -> world rotation is R^T: d_w = R^T d, i.e. d @ R

    def pixel_grid(self) -> np.ndarray:
        """Pixel-centre coordinates ``(H, W, 2)`` as ``(u, v)``."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([u, v], axis=-1)

    # --- serialisation ----------------------------------------------------
    def to_dict(self) -> dict:
        """Plain-JSON form (lists of floats)."""
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "size": list(self.size),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PinholeModel:
        """Inverse of :meth:`to_dict`."""
        return cls(K=d["K"], size=tuple(d["size"]), dist=d.get("dist", np.zeros(5)),
                   R=d.get("R", np.eye(3)), t=d.get("t", np.zeros(3)))

    @classmethod
    def from_fov(cls, size: tuple[int, int], fx: float, fy: float | None = None,
                 R: np.ndarray | None = None, t: np.ndarray | None = None,
                 principal: tuple[float, float] | None = None) -> PinholeModel:
        """A model with square pixels and the principal point at the image centre."""
        w, h = size
        cx, cy = principal if principal is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
        fy = fx if fy is None else fy
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        return cls(K=K, size=size, R=np.eye(3) if R is None else R,
                   t=np.zeros(3) if t is None else t)


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)
            ) -> tuple[np.ndarray, np.ndarray]:
    """World-to-device ``(R, t)`` for a device at ``center`` looking at ``target``.

    The device's z axis points at the target, its y axis is as close to ``-up``
    as possible (image rows grow downwards).

    Examples
    --------
    >>> R, t = look_at([0, 0, 0], [0, 0, 1000])
    >>> np.allclose(R, np.eye(3)) and np.allclose(t, 0)
    True
    """
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    down = -np.asarray(up, dtype=np.float64)
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: device axes in world coordinates
    return R, -R @ c
