"""Speed of the measurement core beside its open peers, on the same 1280x1024 inputs.

Not a test: it prints a table. Run with ``make bench`` or
``python benchmarks/bench_core.py [--repeat N]``.

Peers: scikit-image's ``unwrap_phase`` (spatial), OpenCV's
``phase_unwrapping.HistogramPhaseUnwrapping`` (spatial) and OpenCV's
``structured_light.SinusoidalPattern`` phase maps (3-step PSP and FTP). For
each unwrapper the fraction of valid pixels unwrapped correctly (equal to the
truth up to one global 2*pi*k) is printed beside the time.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

H, W = 1024, 1280


class Timing(float):
    """Median wall time in ms (the float value), with the best run as ``.best``."""

    best: float


def timeit(fn, repeat: int) -> Timing:
    """Median and best wall time of ``fn()`` in milliseconds (after one warm-up call).

    This machine is a shared VM whose speed drifts by up to ~1.5x between minutes, so
    both are printed: the best run is what the code can do, the median what it did.
    """
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    t = Timing(1000.0 * float(np.median(times)))
    t.best = 1000.0 * float(np.min(times))
    return t


def scene(rng: np.random.Generator) -> np.ndarray:
    """A smooth object: projector column map of a tilted plane with two bumps (px)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    bumps = 40 * np.exp(-((u - 500) ** 2 + (v - 400) ** 2) / (2 * 120.0**2))
    bumps += 25 * np.exp(-((u - 900) ** 2 + (v - 700) ** 2) / (2 * 80.0**2))
    return 200 + 1.2 * u + 0.05 * v + bumps


def fringes(u_p: np.ndarray, period: float, n: int, rng, b=0.4, a=0.5, sigma=0.005) -> np.ndarray:
    k = np.arange(n)[:, None, None]
    img = a + b * np.cos(2 * np.pi * u_p[None] / period + 2 * np.pi * k / n)
    return img + rng.normal(0, sigma, img.shape)


def correct_fraction(unwrapped: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Fraction of masked pixels equal to the truth up to the most common 2*pi*k."""
    d = (unwrapped - truth)[mask]
    d = d[np.isfinite(d)]
    if d.size == 0:
        return 0.0
    k = np.round(d / (2 * np.pi))
    vals, counts = np.unique(k, return_counts=True)
    k0 = vals[np.argmax(counts)]
    ok = np.abs(d - 2 * np.pi * k0) < np.pi / 2
    return float(ok.sum()) / float(mask.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed repetitions (median)")
    args = ap.parse_args()
    import cv2
    import skimage
    from skimage.restoration import unwrap_phase

    from fringescan.processing.phase import phase_fft, phase_from_equal_steps, phase_from_shifts
    from fringescan.processing.unwrap import (
        unwrap_floodfill,
        unwrap_quality_guided,
        unwrap_temporal,
    )

    rng = np.random.default_rng(0)
    u_p = scene(rng)
    rows = []
    print(f"fringescan core benchmark, {W}x{H}, {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}, numpy {np.__version__}, "
          f"OpenCV {cv2.__version__}, scikit-image {skimage.__version__}")

    # --- phase -------------------------------------------------------------------------
    for n in (4, 8, 16):
        imgs = fringes(u_p, 32, n, rng)
        rows.append((f"{n}-step phase (closed form, Eq. 3.20)",
                     timeit(lambda imgs=imgs: phase_from_equal_steps(imgs), args.repeat), ""))
    shifts = np.array([0.0, 1.4, 3.3, 4.6])
    imgs_ls = 0.5 + 0.4 * np.cos(2 * np.pi * u_p[None] / 32 + shifts[:, None, None])
    rows.append(("4-step least squares, unequal shifts (Eq. 3.18)",
                 timeit(lambda: phase_from_shifts(imgs_ls, shifts), args.repeat), ""))
    one = fringes(u_p, 16, 1, rng)[0]
    rows.append(("FFT phase, one frame at 16 px (Takeda)",
                 timeit(lambda: phase_fft(one), args.repeat), ""))

    # OpenCV structured_light on its own 3-step PSP patterns of the same size.
    params = cv2.structured_light.SinusoidalPattern.Params()
    params.width, params.height, params.nbrOfPeriods = W, H, W // 32
    params.methodId = cv2.structured_light.PSP
    sp = cv2.structured_light.SinusoidalPattern_create(params)
    _, cv_pats = sp.generate()
    rows.append(("  peer: OpenCV SinusoidalPattern PSP phase map (3 frames)",
                 timeit(lambda: sp.computePhaseMap(cv_pats), args.repeat), ""))
    params.methodId = cv2.structured_light.FTP
    sp_ftp = cv2.structured_light.SinusoidalPattern_create(params)
    _, cv_pats_ftp = sp_ftp.generate()
    # OpenCV's FTP analyses the first image but segfaults when given only one (5.1.0),
    # so it gets its generated list, as its own sample does.
    rows.append(("  peer: OpenCV SinusoidalPattern FTP phase map (1 frame analysed)",
                 timeit(lambda: sp_ftp.computePhaseMap(cv_pats_ftp), args.repeat), ""))

    # --- temporal unwrapping --------------------------------------------------------------
    periods = (2048, 512, 256, 128, 64, 32, 16, 8, 4)
    wrapped = [phase_from_equal_steps(fringes(u_p, p, 16, rng)).wrapped_phase for p in periods]
    truth4 = 2 * np.pi * u_p / 4
    res = unwrap_temporal(wrapped, periods, extent_px=1920)
    ok_t = float(np.mean(np.abs(res.unwrapped_phase - truth4) < np.pi))
    rows.append(("temporal unwrapping, 8 periods 512..4 px + 2048 px (Eq. 3.24)",
                 timeit(lambda: unwrap_temporal(wrapped, periods, extent_px=1920), args.repeat),
                 f"correct {ok_t:.5f}"))

    # --- spatial unwrapping ----------------------------------------------------------------
    truth = 2 * np.pi * u_p / 64
    noisy = truth + rng.normal(0, 0.15, truth.shape)
    wrapped_s = np.angle(np.exp(1j * noisy))
    mask = np.ones_like(truth, bool)
    ff = unwrap_floodfill(wrapped_s)
    rows.append(("spatial flood fill (thesis 3.4.1)",
                 timeit(lambda: unwrap_floodfill(wrapped_s), args.repeat),
                 f"correct {correct_fraction(ff.unwrapped_phase, truth, mask):.5f}"))
    qg = unwrap_quality_guided(wrapped_s)
    rows.append(("spatial quality-guided (reliability-sorted edges)",
                 timeit(lambda: unwrap_quality_guided(wrapped_s), max(1, args.repeat // 2)),
                 f"correct {correct_fraction(qg, truth, mask):.5f}"))
    sk = unwrap_phase(wrapped_s)
    rows.append(("  peer: scikit-image unwrap_phase",
                 timeit(lambda: unwrap_phase(wrapped_s), max(1, args.repeat // 2)),
                 f"correct {correct_fraction(sk, truth, mask):.5f}"))
    hp = cv2.phase_unwrapping.HistogramPhaseUnwrapping.Params()
    hp.width, hp.height = W, H
    hu = cv2.phase_unwrapping.HistogramPhaseUnwrapping_create(hp)
    w32 = wrapped_s.astype(np.float32)
    cvu = hu.unwrapPhaseMap(w32)
    rows.append(("  peer: OpenCV HistogramPhaseUnwrapping",
                 timeit(lambda: hu.unwrapPhaseMap(w32), args.repeat),
                 f"correct {correct_fraction(cvu.astype(np.float64), truth, mask):.5f}"))

    width = max(len(r[0]) for r in rows)
    print(f"{'operation'.ljust(width)}  {'median ms':>9}  {'best ms':>8}  notes")
    for name, ms, note in rows:
        print(f"{name.ljust(width)}  {ms:9.1f}  {ms.best:8.1f}  {note}")
    print()
    kernels_at_the_floor(rng, u_p, args.repeat)


def copy_floor(nbytes: int, repeat: int) -> Timing:
    """Time ``np.copyto`` needs to move ``nbytes`` (half read, half written), in ms.

    A kernel that reads R and writes W bytes cannot beat the memory system's copy
    of (R + W) / 2 bytes: that is its floor. Measured with the kernel, in the same
    run, because this shared machine's bandwidth drifts.
    """
    n = max(1, nbytes // 16)
    src, dst = np.ones(n), np.empty(n)
    return timeit(lambda: np.copyto(dst, src), repeat)


def kernels_at_the_floor(rng: np.random.Generator, u_p: np.ndarray, repeat: int) -> None:
    """Each kernel of a view beside its floor and its peer, with its accuracy."""
    import cv2

    from fringescan.processing.camera import PinholeModel, look_at
    from fringescan.processing.geometry import (
        discontinuity_mask,
        organized_normals,
        triangulate,
    )
    from fringescan.processing.phase import (
        phase_fit_residual,
        phase_from_equal_steps,
        phase_from_shifts,
        validity_mask,
    )
    from fringescan.processing.unwrap import unwrap_temporal

    px = H * W
    f8 = 8 * px
    rows = []  # (name, kernel Timing, floor ms, floor how, peer name, peer Timing, accuracy)
    # Why a kernel stays above 2x its floor, printed beside it when it does (by row name).
    why = {}

    def wrap_err(a, b):
        return float(np.nanmax(np.abs(np.angle(np.exp(1j * (a - b))))))

    for n in (4, 16):
        stack = fringes(u_p, 32, n, rng) * 16383.0  # counts of a 14-bit camera, float64
        alpha = 2 * np.pi * np.arange(n) / n
        ref = np.arctan2(-np.tensordot(np.sin(alpha), stack, 1),
                         np.tensordot(np.cos(alpha), stack, 1))
        err = wrap_err(phase_from_equal_steps(stack).wrapped_phase, ref)
        t = timeit(lambda s=stack: phase_from_equal_steps(s), repeat)
        rows.append((f"{n}-step phase + modulation + background", t,
                     copy_floor((n + 3) * f8, repeat), f"read {n} maps, write 3",
                     "np.arctan2 alone", timeit(lambda a=ref: np.arctan2(a, a), repeat),
                     f"{err:.1e} rad"))
        res = phase_from_equal_steps(stack)
        rows.append((f"{n}-step fit residual (quality figure)",
                     timeit(lambda s=stack, r=res, a=alpha: phase_fit_residual(s, r, a), repeat),
                     copy_floor((n + 4) * f8, repeat), f"read {n} + 3 maps, write 1",
                     "", None, ""))
        why[f"{n}-step fit residual (quality figure)"] = (
            "one polynomial sine and cosine per pixel (vectorised, ~40 flops): compute, "
            "not memory, at few frames")
        if n == 16:
            sat = 16383.0
            rows.append(("16-step validity mask (modulation, saturation)",
                         timeit(lambda s=stack, r=res, m=sat: validity_mask(
                             s, r.modulation, min_modulation=300.0, saturation_level=m),
                             repeat),
                         copy_floor((n + 1) * f8 + px, repeat), "read 16 + 1 maps, write bool",
                         "", None, ""))
    shifts = np.array([0.0, 1.4, 3.3, 4.6])
    ls = 8000 + 5000 * np.cos(2 * np.pi * u_p[None] / 32 + shifts[:, None, None])
    rows.append(("4-step least squares, unequal shifts", timeit(
        lambda: phase_from_shifts(ls, shifts), repeat), copy_floor(7 * f8, repeat),
        "read 4 maps, write 3", "", None,
        f"{wrap_err(phase_from_shifts(ls, shifts).wrapped_phase, 2 * np.pi * u_p / 32):.1e} rad"))
    why["4-step least squares, unequal shifts"] = (
        "float64 frames (the test stack) are read at 8 bytes a pixel and the weights applied "
        "per frame; uint16 camera frames read a quarter of it")
    s32 = (ls[1] - ls[0]).astype(np.float32)
    c32 = (ls[2] - ls[0]).astype(np.float32)
    cv_err = float(np.abs(np.angle(np.exp(1j * (cv2.phase(c32, s32).astype(np.float64)
                                                 - np.arctan2(s32.astype(np.float64),
                                                              c32.astype(np.float64)))))).max())
    rows.append(("  peer: cv2.phase alone, float32 in and out", timeit(
        lambda: cv2.phase(c32, s32), repeat), copy_floor(3 * 4 * px, repeat),
        "read 2, write 1 float32", "", None, f"{cv_err:.1e} rad"))

    periods = (2048, 512, 256, 128, 64, 32, 16, 8, 4)
    wrapped = [np.angle(np.exp(2j * np.pi * u_p / p)) for p in periods]
    rows.append(("temporal unwrapping, 9 maps", timeit(
        lambda: unwrap_temporal(wrapped, periods, extent_px=1920), repeat),
        copy_floor(9 * f8 + px + f8 + 4 * px + px, repeat), "read 9 maps + mask, write 3",
        "", None, ""))

    cam = PinholeModel.from_fov((W, H), fx=2835.0)
    cam.dist = np.array([-0.05, 0.01, 1e-4, -2e-4, 0.0])
    r_, t_ = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((1920, 1080), fx=3400.0, R=r_, t=t_)
    d = cam.rays(cam.pixel_grid())
    wall = d * (1100.0 / d[..., 2:])
    coord = prj.project(wall)[..., 0]
    tri = triangulate(cam, prj, coord)
    err_mm = float(np.nanmax(np.abs(tri.points - wall)))
    rows.append(("triangulation (ray / projector plane)", timeit(
        lambda: triangulate(cam, prj, coord), repeat),
        copy_floor(f8 + 3 * f8 + 3 * f8 + px, repeat), "read coord + rays, write xyz + valid",
        "", None, f"{err_mm:.1e} mm"))
    pts = tri.points
    rows.append(("normals (organised central differences)", timeit(
        lambda: organized_normals(pts), repeat), copy_floor(6 * f8, repeat),
        "read xyz, write xyz", "Open3D KNN-30 normals", _open3d_normals(pts), ""))
    why["normals (organised central differences)"] = (
        "compute: a square root and a division per pixel, and the (x, y, z) rows "
        "de-interleaved for the vector units")
    from fringescan.processing._kernels import neighbour_distances_kernel

    dh, dv = np.empty((H, W - 1)), np.empty((H - 1, W))
    neighbour_distances_kernel(pts, dh, dv)
    all_d = np.concatenate([dh.ravel(), dv.ravel()])
    med = timeit(lambda: all_d.copy().partition(all_d.size // 2), repeat)
    why["cleaning (jump filter + grazing, with normals)"] = (
        f"{med.best:.1f} ms of it is the default jump's median of 2.6M neighbour distances (one "
        "single-thread partition in geometry.py), plus the normals")
    rows.append(("cleaning (jump filter + grazing, with normals)", timeit(
        lambda: discontinuity_mask(pts), repeat),
        copy_floor(3 * f8 * 3 + 2 * f8 + 3 * f8 + px, repeat),
        "3 reads of xyz, 2 distance maps, normals, bool", "", None, ""))

    print("kernels at 1280 x 1024 beside their floor (np.copyto of the bytes they must move, "
          "measured in the same run) and a peer")
    width = max(len(r[0]) for r in rows)
    print(f"{'kernel'.ljust(width)}  {'best ms':>8}  {'floor ms':>8}  {'x floor':>7}  "
          f"accuracy vs float64 numpy  | floor = ... | peer: best ms")
    for name, t, floor, how, peer, tpeer, acc in rows:
        peer_txt = f"{peer}: {tpeer.best:.1f} ms ({tpeer.best / t.best:.1f}x ours)" if tpeer else ""
        ratio = t.best / floor.best
        note = f" | above 2x: {why[name]}" if ratio > 2.0 and name in why else ""
        print(f"{name.ljust(width)}  {t.best:8.1f}  {floor.best:8.1f}  "
              f"{ratio:7.2f}  {acc:<26} | {how} | {peer_txt}{note}")


def _open3d_normals(points: np.ndarray) -> Timing | None:
    """Open3D's KD-tree normals of the same cloud (one run: it takes seconds)."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    ok = np.all(np.isfinite(points), axis=-1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[ok]))
    return timeit(lambda: pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30)), 1)


if __name__ == "__main__":
    main()
