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


if __name__ == "__main__":
    main()
