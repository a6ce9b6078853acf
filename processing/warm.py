"""Compile the measurement kernels once, into numba's on-disk cache, before the first scan.

The kernels (:mod:`fringescan.processing._kernels`) are compiled by numba the
first time each is called with a given combination of argument types, and kept in
``__pycache__`` beside the module (``cache=True``). Compiling holds Python's GIL:
done inside the window's first capture or graph run, it froze the window for
140-300 ms at a time on a fresh install (``benchmarks/bench_gui_stall.py`` with
the caches emptied), and it adds seconds to the first measurement. This module
calls every public function that runs a kernel, on tiny inputs of the types the
production path passes (camera frames as uint8, uint16, float32 or float64;
float64 maps and clouds; bool masks), so each compiled variant is on disk
before a user needs it. ``scripts/setup.sh`` runs it; so can anyone:

    python -m fringescan.processing.warm

It takes about a minute with an empty cache and well under a second with a full
one. A kernel whose source changed is compiled again (numba keys its cache on the
source file).
"""

from __future__ import annotations

import time

import numpy as np

#: Camera frame types the phase kernels are compiled for.
FRAME_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)


def _frames(n: int, dtype: np.dtype, shape: tuple[int, int] = (16, 24)) -> np.ndarray:
    h, w = shape
    u = np.arange(w)[None, None, :] + 0.3 * np.arange(h)[None, :, None]
    k = np.arange(n)[:, None, None]
    full = 200.0 if np.dtype(dtype).itemsize == 1 else 4000.0
    return (full * (0.5 + 0.4 * np.cos(2 * np.pi * u / 8 + 2 * np.pi * k / n))).astype(dtype)


def compile_kernels() -> dict[str, float]:
    """Run every kernel once on tiny inputs; returns seconds spent per group.

    Returns
    -------
    dict of str to float
        ``{"phase": s, "unwrap": s, "cloud": s}``: wall time of each group (the
        compile time with an empty cache, the cache load with a full one).
    """
    from fringescan.processing.camera import PinholeModel, look_at
    from fringescan.processing.geometry import (
        discontinuity_mask,
        finite_median,
        organized_normals,
        triangulate,
    )
    from fringescan.processing.phase import (
        clipped_pixels,
        phase_fit_residual,
        phase_from_equal_steps,
        phase_from_shifts,
        validity_mask,
    )
    from fringescan.processing.unwrap import unwrap_temporal

    spent: dict[str, float] = {}
    t = time.perf_counter()
    for dtype in FRAME_DTYPES:
        for n in (3, 4, 8):
            stack = _frames(n, dtype)
            res = phase_from_equal_steps(stack)
            phase_fit_residual(stack, res, 2 * np.pi * np.arange(n) / n)
            hi = float(stack.max())
            validity_mask(stack, res.modulation, min_modulation=1.0, saturation_level=hi,
                          dark_level=1)
            validity_mask(stack, res.modulation, min_modulation=1.0)
            clipped_pixels(stack, hi)
            clipped_pixels(stack, hi, 0)
        phase_from_shifts(_frames(4, dtype), np.array([0.0, 1.4, 3.3, 4.6]))
    spent["phase"] = time.perf_counter() - t

    t = time.perf_counter()
    h, w = 16, 24
    u_p = np.arange(w)[None, :] * 40.0 + np.zeros((h, 1))
    periods = (1024, 128, 16)
    wrapped = [np.angle(np.exp(2j * np.pi * u_p / p)) for p in periods]
    unwrap_temporal(wrapped, periods, extent_px=1000)
    unwrap_temporal(wrapped, periods, extent_px=1000, eps=0.05,
                    mask=np.ones((h, w), dtype=bool))
    spent["unwrap"] = time.perf_counter() - t

    t = time.perf_counter()
    cam = PinholeModel.from_fov((w, h), fx=30.0)
    r_, t_ = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((64, 32), fx=40.0, R=r_, t=t_)
    d = cam.rays(cam.pixel_grid())
    wall = d * (1100.0 / d[..., 2:])
    coord = np.ascontiguousarray(prj.project(wall)[..., 0])
    pts = triangulate(cam, prj, coord).points
    organized_normals(pts)
    discontinuity_mask(pts)
    discontinuity_mask(pts, max_jump_mm=5.0)
    finite_median(np.linspace(0.0, 1.0, 301))
    spent["cloud"] = time.perf_counter() - t
    return spent


def main() -> None:
    """Compile (or load) the kernels and say how long it took."""
    t = time.perf_counter()
    spent = compile_kernels()
    parts = ", ".join(f"{k} {v:.1f} s" for k, v in spent.items())
    print(f"kernels compiled into numba's cache in {time.perf_counter() - t:.1f} s ({parts})")


if __name__ == "__main__":
    main()
