"""Speed of the measurement core beside its open peers, on the same 1280x1024 inputs.

Not a test: it prints two tables. Run with ``make bench`` or
``python benchmarks/bench_core.py [--repeat N] [--kernels-only]``.

The second table puts each per-pixel kernel of a view beside its floor. A floor
is derived, not measured per kernel: the bytes the kernel must read and write
per pixel, counted with the dtypes the production path gives and takes (uint16
camera frames in, float64 maps between the nodes, bool masks), times the pixel
count, divided by the machine's sustained copy bandwidth. That bandwidth is
measured once per run: the best of at least 10 copies of 8x the last-level cache
(256 MiB here), by ``np.copyto`` and by a parallel numba copy, the faster kept
(``copy_bandwidth``), so a floor is a real lower bound for moving those bytes
through memory and does not move with what the cache happens to hold (the
former same-run ``np.copyto`` of each kernel's own 10-100 MB did, by 2x). Each
row gives the best and the median time, both ratios, the bytes counted, the
largest difference from plain float64 numpy, and a peer where one exists.
The load average is printed: this is a shared 2-core machine.

Peers: scikit-image's ``unwrap_phase`` (spatial), OpenCV's
``phase_unwrapping.HistogramPhaseUnwrapping`` (spatial) and OpenCV's
``structured_light.SinusoidalPattern`` phase maps (3-step PSP and FTP). For
each unwrapper the fraction of valid pixels unwrapped correctly (equal to the
truth up to one global 2*pi*k) is printed beside the time.
"""

from __future__ import annotations

import argparse
import glob
import os
import platform
import time
from typing import NamedTuple

import numpy as np

H, W = 1024, 1280


class Timing(float):
    """Median wall time in ms (the float value), with the best run as ``.best``."""

    best: float


_FLUSH: np.ndarray | None = None


def flush_caches() -> None:
    """Read 2x the last-level cache, so a timed kernel finds none of its data cached.

    Read, not written: a written buffer leaves the cache full of dirty lines, and
    the timed kernel would then pay for writing back up to 32 MB that are not its
    own (triangulation came out 1.3x slower so); clean lines are dropped for free.
    """
    global _FLUSH
    if _FLUSH is None:
        _FLUSH = np.ones(2 * last_level_cache_bytes() // 8)
    float(_FLUSH.sum())


def timeit(fn, repeat: int, cold: bool = False) -> Timing:
    """Median and best wall time of ``fn()`` in milliseconds (after one warm-up call).

    This machine is a shared VM whose speed drifts by up to ~1.5x between minutes, so
    both are printed: the best run is what the code can do, the median what it did.
    ``cold``: the caches are flushed before each run (not timed), as the memory floor
    assumes: a 10 MB input left in the 32 MB cache by the previous run would otherwise
    be read faster than memory allows (cv2.phase came out at 0.84x its floor so).
    """
    fn()
    times = []
    for _ in range(repeat):
        if cold:
            flush_caches()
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
    ap.add_argument("--kernels-only", action="store_true",
                    help="only the kernels beside their floors (skips the spatial unwrappers)")
    args = ap.parse_args()
    if args.kernels_only:
        kernels_at_the_floor(np.random.default_rng(0), scene(np.random.default_rng(0)),
                             max(args.repeat, 10))
        return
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


def last_level_cache_bytes() -> int:
    """Size of the largest CPU cache (bytes) from sysfs; 32 MiB where it cannot be read."""
    sizes = []
    for f in glob.glob("/sys/devices/system/cpu/cpu0/cache/index*/size"):
        txt = open(f).read().strip()
        mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(txt[-1:], 1)
        sizes.append(int(txt.rstrip("KMG")) * mult)
    return max(sizes) if sizes else 32 << 20


class Bandwidth(NamedTuple):
    """The machine's sustained copy bandwidth (bytes read + written per second)."""

    bytes_per_s: float
    how: str


def copy_bandwidth(repeat: int) -> Bandwidth:
    """Sustained memory bandwidth: the best of many copies of 8x the last-level cache.

    A copy of ``n`` bytes reads ``n`` and writes ``n``; the bandwidth is ``2n / t`` for
    the fastest of ``max(30, repeat)`` runs of three copies: ``np.copyto`` (one thread,
    memcpy: non-temporal stores, no read-for-ownership), ``np.copyto`` of one slice per
    core on threads, and a numba ``prange`` copy. The largest figure is kept, so the
    floors below are lower bounds: a kernel cannot move its bytes to or from memory
    faster than this. Measured per run, not per kernel (before and after the kernels,
    the larger kept): a same-run copy of the kernel's own 10-100 MB partly fits in the
    32 MB cache, which is why the former per-kernel floors moved by 2x between runs.
    """
    from numba import njit, prange

    @njit(parallel=True, nogil=True)
    def par_copy(src, dst):  # pragma: no cover - compiled
        n = src.shape[0]
        for b in prange(64):
            for i in range(b * n // 64, (b + 1) * n // 64):
                dst[i] = src[i]

    from concurrent.futures import ThreadPoolExecutor

    llc = last_level_cache_bytes()
    n = max(8 * llc, 256 << 20) // 8
    src, dst = np.ones(n), np.empty(n)
    par_copy(src, dst)
    runs = max(30, repeat)
    workers = os.cpu_count() or 1
    pool = ThreadPoolExecutor(workers)
    cuts = np.linspace(0, n, workers + 1).astype(int)

    def threaded_copyto():  # numpy releases the GIL while it copies
        list(pool.map(lambda i: np.copyto(dst[cuts[i]:cuts[i + 1]], src[cuts[i]:cuts[i + 1]]),
                      range(workers)))

    best = {}
    for name, fn in (("np.copyto", lambda: np.copyto(dst, src)),
                     (f"np.copyto on {workers} threads", threaded_copyto),
                     ("numba prange copy", lambda: par_copy(src, dst))):
        best[name] = timeit(fn, runs).best / 1000.0
    pool.shutdown()
    name = min(best, key=best.get)
    bw = 2.0 * src.nbytes / best[name]
    return Bandwidth(bw, f"best of {runs} copies of {src.nbytes >> 20} MiB "
                         f"(8x the {llc >> 20} MiB last-level cache) by {name}: "
                         f"{bw / 1e9:.1f} GB/s read + written")


def floor_ms(bytes_per_px: float, bw: Bandwidth, px: int = H * W) -> float:
    """Time (ms) to move ``bytes_per_px`` per pixel at the sustained copy bandwidth."""
    return 1000.0 * bytes_per_px * px / bw.bytes_per_s


def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "n/a"


def _reference_normals(p: np.ndarray) -> np.ndarray:
    """Central-difference normals in plain float64 numpy (``np.cross``), towards the origin."""
    n = np.full(p.shape, np.nan)
    c = np.cross(p[1:-1, 2:] - p[1:-1, :-2], p[2:, 1:-1] - p[:-2, 1:-1])
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(norm > 0, c / norm, np.nan)
    c[np.einsum("ijk,ijk->ij", c, -p[1:-1, 1:-1]) < 0] *= -1.0
    n[1:-1, 1:-1] = c
    return n


def _reference_keep(p: np.ndarray, max_angle_deg: float = 80.0) -> tuple[np.ndarray, float]:
    """``discontinuity_mask``'s default in plain float64 numpy, and its median distance."""
    dh = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=-1)
    dv = np.linalg.norm(p[1:] - p[:-1], axis=-1)
    d = np.concatenate([dh[np.isfinite(dh)], dv[np.isfinite(dv)]])
    med = float(np.median(d))
    with np.errstate(invalid="ignore"):
        jh, jv = dh > 5 * med, dv > 5 * med
    jump = np.zeros(p.shape[:2], bool)
    jump[:, 1:] |= jh
    jump[:, :-1] |= jh
    jump[1:] |= jv
    jump[:-1] |= jv
    n = _reference_normals(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_a = np.einsum("ijk,ijk->ij", n, -p) / np.linalg.norm(p, axis=-1)
    finite = np.all(np.isfinite(p), axis=-1)
    return finite & ~jump & ~(cos_a < np.cos(np.deg2rad(max_angle_deg))), med


def kernels_at_the_floor(rng: np.random.Generator, u_p: np.ndarray, repeat: int) -> None:
    """Each kernel of a view beside its memory floor and its peer, with its accuracy.

    Inputs are what the production path gives each kernel: uint16 camera frames (a
    14-bit camera) for the phase kernels, float64 maps between the nodes (the phase
    kernels write float64 phase, modulation and background; unwrapping reads float64
    wrapped phases; triangulation reads a float64 projector coordinate and the cached
    float64 camera rays and writes float64 points). Each floor is the bytes the
    kernel must read plus write (counted per pixel below, with those dtypes) divided
    by the sustained copy bandwidth of :func:`copy_bandwidth`. Accuracy is the
    largest difference from the same quantity computed in plain float64 numpy.
    """
    import cv2

    from fringescan.processing._kernels import neighbour_distances_kernel
    from fringescan.processing.camera import PinholeModel, look_at
    from fringescan.processing.geometry import (
        discontinuity_mask,
        finite_median,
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

    load0 = loadavg()
    bw = copy_bandwidth(repeat)
    # (name, Timing, bytes per pixel, how the bytes are counted, peer name, peer Timing, accuracy)
    rows = []

    def wrap_err(a, b):
        return float(np.nanmax(np.abs(np.angle(np.exp(1j * (a - b))))))

    full = 16383.0  # a 14-bit camera in uint16
    for n in (4, 16):
        stack = np.clip(np.rint(fringes(u_p, 32, n, rng) * full), 0, full).astype(np.uint16)
        alpha = 2 * np.pi * np.arange(n) / n
        s64 = stack.astype(np.float64)
        num = -np.tensordot(np.sin(alpha), s64, 1)
        den = np.tensordot(np.cos(alpha), s64, 1)
        ref = np.arctan2(num, den)
        res = phase_from_equal_steps(stack)
        err = wrap_err(res.wrapped_phase, ref)
        t = timeit(lambda s=stack: phase_from_equal_steps(s), repeat, cold=True)
        rows.append((f"{n}-step phase + modulation + background", t, 2 * n + 3 * 8,
                     f"read {n} uint16 frames, write 3 float64 maps",
                     "np.arctan2 alone (float64)",
                     timeit(lambda a=num, b=den: np.arctan2(a, b), repeat, cold=True),
                     f"phase {err:.1e} rad"))
        model = (res.background[None] + res.modulation[None]
                 * np.cos(res.wrapped_phase[None] + alpha[:, None, None]))
        rss_ref = ((s64 - model) ** 2).sum(0)
        rss = phase_fit_residual(stack, res, alpha)
        rel = float(np.max(np.abs(rss - rss_ref)) / np.max(rss_ref))
        rows.append((f"{n}-step fit residual (quality figure)",
                     timeit(lambda s=stack, r=res, a=alpha: phase_fit_residual(s, r, a),
                            repeat, cold=True),
                     2 * n + 4 * 8, f"read {n} uint16 frames + 3 float64 maps, write 1",
                     "", None, f"{rel:.1e} of max"))
        if n == 16:
            kw = dict(min_modulation=0.1 * full, saturation_level=full - 1, dark_level=1)
            mask = validity_mask(stack, res.modulation, **kw)
            ref_mask = ((res.modulation >= kw["min_modulation"])
                        & ~(stack >= kw["saturation_level"]).any(0)
                        & ~(stack <= kw["dark_level"]).any(0))
            rows.append(("16-step validity mask (modulation, clipping)",
                         timeit(lambda s=stack, r=res, kw=kw: validity_mask(s, r.modulation, **kw),
                                repeat, cold=True),
                         2 * n + 8 + 1, "read 16 uint16 frames + modulation, write bool",
                         "", None, f"{int((mask != ref_mask).sum())} pixels differ"))
    shifts = np.array([0.0, 1.4, 3.3, 4.6])
    ls = np.rint(8000 + 5000 * np.cos(2 * np.pi * u_p[None] / 32 + shifts[:, None, None]))
    ls = ls.astype(np.uint16)
    design = np.column_stack([np.ones(4), np.cos(shifts), np.sin(shifts)])
    sol = np.linalg.lstsq(design, ls.reshape(4, -1).astype(np.float64), rcond=None)[0]
    ref_ls = np.arctan2(-sol[2], sol[1]).reshape(H, W)
    rows.append(("4-step least squares, unequal shifts", timeit(
        lambda: phase_from_shifts(ls, shifts), repeat, cold=True), 2 * 4 + 3 * 8,
        "read 4 uint16 frames, write 3 float64 maps", "", None,
        f"phase {wrap_err(phase_from_shifts(ls, shifts).wrapped_phase, ref_ls):.1e} rad"))
    s32 = (ls[1].astype(np.float32) - ls[0])
    c32 = (ls[2].astype(np.float32) - ls[0])
    cv_err = wrap_err(cv2.phase(c32, s32).astype(np.float64),
                      np.arctan2(s32.astype(np.float64), c32.astype(np.float64)))
    rows.append(("  peer: cv2.phase alone, float32 in and out", timeit(
        lambda: cv2.phase(c32, s32), repeat, cold=True), 3 * 4, "read 2, write 1 float32", "", None,
        f"phase {cv_err:.1e} rad"))

    periods = (2048, 512, 256, 128, 64, 32, 16, 8, 4)
    wrapped = [np.angle(np.exp(2j * np.pi * u_p / p)) for p in periods]
    un = unwrap_temporal(wrapped, periods, extent_px=1920).unwrapped_phase
    rows.append(("temporal unwrapping, 9 maps", timeit(
        lambda: unwrap_temporal(wrapped, periods, extent_px=1920), repeat, cold=True),
        9 * 8 + 1 + 8 + 4 + 1,
        "read 9 float64 maps + bool mask, write float64 phase, int32 order, bool flag",
        "", None, f"{float(np.max(np.abs(un - 2 * np.pi * u_p / 4))):.1e} rad vs truth"))

    cam = PinholeModel.from_fov((W, H), fx=2835.0)
    cam.dist = np.array([-0.05, 0.01, 1e-4, -2e-4, 0.0])
    r_, t_ = look_at(np.array([600.0, 0, 0]), np.array([0, 0, 1100.0]))
    prj = PinholeModel.from_fov((1920, 1080), fx=3400.0, R=r_, t=t_)
    d = cam.rays(cam.pixel_grid())
    wall = d * (1100.0 / d[..., 2:])
    # contiguous, as projector_from_phase writes it (a strided [..., 0] view would add a
    # 0.8 ms copy that the production path never makes)
    coord = np.ascontiguousarray(prj.project(wall)[..., 0])
    tri = triangulate(cam, prj, coord)
    err_mm = float(np.nanmax(np.abs(tri.points - wall)))
    rows.append(("triangulation (ray / projector plane)", timeit(
        lambda: triangulate(cam, prj, coord), repeat, cold=True), 8 + 3 * 8 + 3 * 8 + 1,
        "read float64 coord + cached rays, write float64 xyz + bool valid",
        "", None, f"{err_mm:.1e} mm vs truth"))
    # A wavy surface over the wall, so normals and distances vary (the wall is flat).
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 1100.0 + 15.0 * np.sin(u / 40.0) * np.cos(v / 55.0) + np.where(u > 900, 60.0, 0.0)
    pts = np.ascontiguousarray(d * (z[..., None] / d[..., 2:]))
    nrm = organized_normals(pts)
    ref_n = _reference_normals(pts)
    # |n - n_ref| of unit vectors is the angle between them (to second order), in rad
    ang = float(np.nanmax(np.linalg.norm(nrm - ref_n, axis=-1)))
    rows.append(("normals (organised central differences)", timeit(
        lambda: organized_normals(pts), repeat, cold=True), 2 * 3 * 8,
        "read float64 xyz, write xyz",
        "Open3D KNN-30 normals", _open3d_normals(pts), f"{ang:.1e} rad"))
    keep = discontinuity_mask(pts)
    ref_keep, ref_med = _reference_keep(pts)
    dh, dv = np.empty((H, W - 1)), np.empty((H - 1, W))
    neighbour_distances_kernel(pts, dh, dv)
    all_d = np.concatenate([dh.ravel(), dv.ravel()])
    med_ok = "equal" if finite_median(all_d) == ref_med else "DIFFERS"
    rows.append(("cleaning (jump filter + grazing, with normals)", timeit(
        lambda: discontinuity_mask(pts), repeat, cold=True), 3 * 8 + 9 + 9 + 1,
        "read float64 xyz, write each point's largest squared neighbour distance (float64) "
        "and its grazing/finite flag, read them back and write bool: the exact median is "
        "needed before the first decision, and the 31 MB cloud does not stay in the cache "
        "(storing 9 B instead of reading the 24 B again; with one read the floor is 0.58x)",
        "np.partition median alone", timeit(lambda: all_d.copy().partition(all_d.size // 2),
                                            repeat, cold=True),
        f"{int((keep != ref_keep).sum())} pixels differ, median {med_ok}"))

    bw_after = copy_bandwidth(repeat)
    print(f"copy bandwidth before the kernels: {bw.how}; after: {bw_after.how}")
    bw = max(bw, bw_after)
    print(f"kernels at {W} x {H} beside their floor: bytes they must read + write (per pixel, "
          f"the production dtypes) / the larger sustained copy bandwidth, "
          f"{bw.bytes_per_s / 1e9:.1f} GB/s")
    print(f"load average before: {load0}, after: {loadavg()} (on {os.cpu_count()} cores)")
    width = max(len(r[0]) for r in rows)
    print(f"{'kernel'.ljust(width)}  {'best ms':>7}  {'median':>7}  {'floor ms':>8}  "
          f"{'x floor':>7}  {'x (median)':>10}  {'B/px':>5}  accuracy vs float64 numpy"
          f"                 | bytes counted | peer: best ms")
    for name, t, bpp, how, peer, tpeer, acc in rows:
        fl = floor_ms(bpp, bw)
        peer_txt = f"{peer}: {tpeer.best:.1f} ms" if tpeer else ""
        print(f"{name.ljust(width)}  {t.best:7.1f}  {t:7.1f}  {fl:8.2f}  {t.best / fl:7.2f}  "
              f"{t / fl:10.2f}  {bpp:5.0f}  {acc:<40} | {how} | {peer_txt}")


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
