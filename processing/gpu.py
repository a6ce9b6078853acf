"""Phase, unwrapping and triangulation written once against an array module: numpy or CuPy.

:func:`array_backend` picks the module at run time (``"cpu"``: numpy,
``"gpu"``: CuPy on a CUDA device, ``"auto"``: CuPy when it works, else numpy);
the :class:`ArrayBackend` then runs the same code on either: N-step phase for
any shifts (least squares, Eq. 3.18), temporal unwrapping (Eq. 3.24), the
single-frame FFT phase (:class:`fringescan.processing.ftp.FTPPlan`, whose
per-frame code takes the array module too)
and ray-plane triangulation. Inputs may be numpy or device arrays; results
stay on the backend's device (``backend.to_numpy`` brings them back), so a
chain of steps never crosses the bus in between.

CuPy is optional: without it, ``"gpu"`` is refused by name with the install
line, and ``"auto"`` says it fell back (``ArrayBackend.note``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["ArrayBackend", "array_backend", "gpu_available"]


def gpu_available() -> tuple[bool, str]:
    """Whether CuPy and a CUDA device can be used, and why not.

    Examples
    --------
    >>> ok, why = gpu_available()
    >>> isinstance(ok, bool) and isinstance(why, str)
    True
    """
    try:
        import cupy
    except Exception as exc:  # ImportError, or a CUDA library that fails to load
        return False, (f"CuPy is not importable ({type(exc).__name__}: {exc}); install it for "
                       "your CUDA version, e.g. pip install cupy-cuda12x")
    try:
        n = int(cupy.cuda.runtime.getDeviceCount())
    except Exception as exc:
        return False, f"CuPy finds no usable CUDA device ({exc}); check the driver (nvidia-smi)"
    if n < 1:
        return False, "CuPy finds no CUDA device"
    return True, f"CuPy {cupy.__version__}, {n} CUDA device(s)"


def array_backend(backend: str = "auto") -> ArrayBackend:
    """The array backend named ``backend``: ``"cpu"``, ``"gpu"`` or ``"auto"``.

    Raises
    ------
    ValueError
        For another name, or ``"gpu"`` without CuPy or a CUDA device (the
        message says what is missing and how to install it).

    Examples
    --------
    >>> array_backend("cpu").name
    'cpu'
    """
    if backend not in ("cpu", "gpu", "auto"):
        raise ValueError(f"backend must be 'cpu', 'gpu' or 'auto', got {backend!r}")
    if backend == "cpu":
        return ArrayBackend(np, "cpu")
    ok, why = gpu_available()
    if ok:
        import cupy

        return ArrayBackend(cupy, "gpu", why)
    if backend == "gpu":
        raise ValueError(f"backend 'gpu' is not available: {why}; or use backend 'cpu'")
    return ArrayBackend(np, "cpu", f"auto: using the CPU, {why}")


class ArrayBackend:
    """One implementation of the heavy steps over an array module ``xp``.

    Parameters
    ----------
    xp : module
        ``numpy`` or ``cupy``.
    name : str
        ``"cpu"`` or ``"gpu"``.
    note : str
        Why this backend was chosen (shown to users by ``--backend auto``).
    """

    def __init__(self, xp: Any, name: str, note: str = "") -> None:
        self.xp = xp
        self.name = name
        self.note = note

    # --- transfers ---------------------------------------------------------------------------
    def asarray(self, a: Any, dtype: Any = None) -> Any:
        """``a`` on this backend's device."""
        return self.xp.asarray(a, dtype=dtype)

    def to_numpy(self, a: Any) -> np.ndarray:
        """``a`` back in host memory as numpy."""
        if self.xp is np:
            return np.asarray(a)
        return self.xp.asnumpy(a)

    # --- phase -------------------------------------------------------------------------------
    def phase_from_shifts(self, images: Any, shifts: Any) -> tuple[Any, Any, Any]:
        """Least-squares wrapped phase, modulation and background for any known shifts.

        Parameters
        ----------
        images : (N, H, W) array
            ``I_k = a + b cos(Omega + alpha_k)``, N >= 3.
        shifts : (N,) array
            ``alpha_k`` in radians; at least three distinct modulo 2 pi.

        Returns
        -------
        (wrapped_phase, modulation, background)
            float32 ``(H, W)`` maps on the backend's device.

        Raises
        ------
        ValueError
            On fewer than 3 frames, a shift count that does not match, or
            shifts that do not determine the phase (singular normal matrix).

        Notes
        -----
        Eq. 3.18: ``I_k = a + C cos(alpha_k) - S sin(alpha_k)`` with ``C = b cos
        Omega``, ``S = b sin Omega`` solved per pixel by the 3 x 3 normal
        equations, whose inverse depends only on the shifts: it is formed once on
        the host in float64 and applied as one ``(3, N) x (N, H*W)`` product.

        Examples
        --------
        >>> be = array_backend("cpu")
        >>> al = np.array([0.0, 1.0, 2.5, 4.0])
        >>> imgs = 0.5 + 0.3 * np.cos(0.8 + al)[:, None, None] * np.ones((4, 2, 3))
        >>> ph, b, a = be.phase_from_shifts(imgs, al)
        >>> round(float(ph[0, 0]), 5), round(float(b[0, 0]), 5), round(float(a[1, 2]), 5)
        (0.8, 0.3, 0.5)
        """
        xp = self.xp
        al = np.asarray(shifts, dtype=np.float64).ravel()
        imgs = xp.asarray(images)
        if imgs.ndim != 3 or imgs.shape[0] < 3:
            raise ValueError(f"images must be (N >= 3, H, W), got shape {tuple(imgs.shape)}")
        if al.size != imgs.shape[0]:
            raise ValueError(f"got {imgs.shape[0]} frames but {al.size} shifts")
        M = np.stack([np.ones_like(al), np.cos(al), -np.sin(al)], axis=1)  # (N, 3)
        G = M.T @ M
        if np.linalg.cond(G) > 1e8:
            raise ValueError(f"the shifts {np.round(al, 4).tolist()} rad do not determine the "
                             "phase (fewer than three distinct values modulo 2 pi)")
        W = np.linalg.solve(G, M.T).astype(np.float32)  # (3, N)
        n, h, w = imgs.shape
        flat = imgs.reshape(n, h * w).astype(xp.float32, copy=False)
        a, c, s = xp.asarray(W) @ flat
        phase = xp.arctan2(s, c).reshape(h, w)
        mod = xp.sqrt(c * c + s * s).reshape(h, w)
        return phase, mod, a.reshape(h, w)

    def ftp_analytic(self, image: Any, carrier: tuple[float, float], *, order: int = 4
                     ) -> Any:
        """Analytic lobe ``b/2 exp(i Omega)`` of one frame, on the device (Eq. 3.5-3.9).

        The planned row-FFT method of :class:`fringescan.processing.ftp.FTPPlan`
        (the same code: the plan is built once on the host and its arrays copied
        to the device once), in float32.

        Examples
        --------
        >>> u = np.arange(128)
        >>> img = np.tile(1 + 0.5 * np.cos(2 * np.pi * u / 8 + 0.3), (16, 1))
        >>> c = array_backend("cpu").ftp_analytic(img, (1 / 8, 0.0))
        >>> round(float(np.angle(c[0, 64] * np.exp(-2j * np.pi * 64 / 8))), 4)
        0.3
        """
        from fringescan.processing.ftp import ftp_plan

        shape = tuple(int(s) for s in image.shape)
        if len(shape) != 2:
            raise ValueError(f"image must be (H, W), got shape {shape}")
        return ftp_plan(shape, carrier, order=order).analytic(image, xp=self.xp)

    # --- unwrapping --------------------------------------------------------------------------
    def unwrap_temporal(self, wrapped: Any, periods_px: Any, *, extent_px: float | None = None
                        ) -> Any:
        """Absolute phase of the finest period by hierarchical temporal unwrapping (Eq. 3.24).

        Parameters
        ----------
        wrapped : (n, H, W) array or sequence of (H, W)
            Wrapped phases, coarsest first.
        periods_px : (n,) floats
            Strictly decreasing periods; the coarsest must be ``>= extent_px``.
        extent_px : float, optional
            Projector extent along the fringes (default the coarsest period).

        Returns
        -------
        (H, W) float64 absolute phase of the finest period, on the device.

        Raises
        ------
        ValueError
            As :func:`fringescan.processing.unwrap.unwrap_temporal`.

        Notes
        -----
        ``Phi_0 = mod(phi_0 + delta, 2 pi) - delta`` with ``delta = pi (1 - E/P0)``,
        then ``k_i = round((Phi_{i-1} P_{i-1}/P_i - phi_i) / (2 pi))``,
        ``Phi_i = phi_i + 2 pi k_i``: the CPU function's recurrence (its
        ambiguity flags are not computed here).

        Examples
        --------
        >>> u = np.arange(1920.0)[None, :]
        >>> periods = [2048.0, 256.0, 16.0]
        >>> maps = [np.angle(np.exp(2j * np.pi * u / p)) for p in periods]
        >>> phi = array_backend("cpu").unwrap_temporal(maps, periods, extent_px=1920)
        >>> bool(np.allclose(phi, 2 * np.pi * u / 16))
        True
        """
        xp = self.xp
        periods = np.asarray(periods_px, dtype=np.float64).ravel()
        maps = [xp.asarray(m, dtype=xp.float64) for m in wrapped]
        if len(maps) != periods.size or periods.size == 0:
            raise ValueError(f"got {len(maps)} wrapped phase maps but {periods.size} periods")
        if np.any(periods <= 0) or np.any(np.diff(periods) >= 0):
            raise ValueError(f"periods_px must be positive and strictly decreasing, got "
                             f"{periods.tolist()}")
        extent = periods[0] if extent_px is None else float(extent_px)
        if periods[0] < extent:
            raise ValueError(f"the coarsest period {periods[0]:g} px holds "
                             f"{extent / periods[0]:.3g} fringes over {extent:g} px: its phase is "
                             f"not absolute; add a period >= {extent:g} px")
        two_pi = 2.0 * math.pi
        delta = math.pi * (1.0 - extent / periods[0])
        phi = xp.mod(maps[0] + delta, two_pi) - delta
        for i in range(1, len(maps)):
            ratio = periods[i - 1] / periods[i]
            k = xp.rint((phi * ratio - maps[i]) / two_pi)
            phi = maps[i] + two_pi * k
        return phi

    # --- triangulation -----------------------------------------------------------------------
    def triangulate(self, camera: Any, projector: Any, projector_coord: Any) -> Any:
        """Organised points ``(H, W, 3)`` (mm) from a projector-column map, ray-plane.

        Parameters
        ----------
        camera, projector : fringescan.processing.camera.PinholeModel
            The camera (world frame) and the projector (``X_p = R X + t``); the
            projector must have no lens distortion (each column is then a plane).
        projector_coord : (H, W) array
            Projector column per camera pixel, NaN invalid.

        Returns
        -------
        (H, W, 3) float64 on the device, NaN where invalid or parallel.

        Raises
        ------
        ValueError
            On a map whose shape is not the camera's, or a distorted projector.

        Notes
        -----
        The camera rays (undistorted, :meth:`PinholeModel.rays`) depend only on
        the camera and are computed on the host once per call. The plane of
        projector column ``u`` is ``(P_0 - u P_2) . (X, 1) = 0`` with ``P = K [R | t]``;
        a ray ``X = c + s d`` meets it at ``s = -(p . c + p_3) / (p . d)``.
        """
        xp = self.xp
        w, h = camera.size
        if tuple(projector_coord.shape) != (h, w):
            raise ValueError(f"projector_coord must have the camera's shape {(h, w)}, got "
                             f"{tuple(projector_coord.shape)}")
        if np.any(np.asarray(projector.dist) != 0):
            raise ValueError("the array backend's triangulation needs an undistorted projector "
                             "model; use fringescan.processing.geometry.triangulate")
        P = np.asarray(projector.K) @ np.hstack([np.asarray(projector.R),
                                                  np.asarray(projector.t).reshape(3, 1)])
        d = xp.asarray(camera.rays(camera.pixel_grid()))  # (H, W, 3)
        c = np.asarray(camera.center, dtype=np.float64)
        u = xp.asarray(projector_coord, dtype=xp.float64)
        p = xp.asarray(P[0])[None, None, :] - u[..., None] * xp.asarray(P[2])[None, None, :]
        num = -(p[..., :3] @ xp.asarray(c) + p[..., 3])
        den = xp.sum(p[..., :3] * d, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = num / den
        s = xp.where((den == 0) | (s <= 0), xp.nan, s)
        return xp.asarray(c)[None, None, :] + s[..., None] * d
