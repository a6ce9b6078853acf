"""Single-frame speed: FFT phase beside OpenCV's FTP, height maps per second, the live stream.

Run: ``.venv/bin/python benchmarks/bench_stream.py [--repeat 15] [--quick]``.

Prints, for 640 x 480 and 1280 x 1024:

- the FFT phase of one frame (``processing.ftp``) beside OpenCV's
  ``structured_light.SinusoidalPattern`` FTP on the same frame (its own
  generated pattern, the first of its list, which is what it analyses), with
  each one's largest and RMS phase error against the analytic phase (up to a
  constant, since OpenCV's origin differs), clean and with 2 codes of noise;
- reference-plane height maps per second from frames in memory (one thread,
  then two worker threads through ``run_stream``), against the targets of
  issue 14 (200/s at 640 x 480, 60/s at 1280 x 1024);
- a stream paced at 60 fps at 640 x 480: frames dropped and the achieved rate;
- the array backend on CuPy where a GPU is present.

Times are the best of ``--repeat`` runs (the machine is shared: the minimum is
the figure least disturbed by others); medians are printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from fringescan.processing.ftp import ftp_plan
from fringescan.processing.stream import HeightMapper, run_stream

TARGETS = {(640, 480): 200.0, (1280, 1024): 60.0}


def timeit(fn, repeat):
    fn()
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1e3 * min(t), 1e3 * float(np.median(t))


def wrap(x):
    return np.angle(np.exp(1j * x))


def errors(phase, truth, inner):
    d = wrap(np.asarray(phase, np.float64) - truth)
    d = wrap(d - np.angle(np.mean(np.exp(1j * d[inner]))))  # up to a constant
    return float(np.abs(d[inner]).max()), float(np.sqrt(np.mean(d[inner] ** 2)))


def opencv_ftp(w, h, periods):
    params = cv2.structured_light.SinusoidalPattern.Params()
    params.width, params.height, params.nbrOfPeriods = w, h, periods
    params.methodId = cv2.structured_light.FTP
    sp = cv2.structured_light.SinusoidalPattern_create(params)
    _, pats = sp.generate()
    return sp, list(pats)


def bench_phase(w, h, repeat, rng):
    periods = w // 16  # 16 px per fringe, as the shipped fft-single protocol
    sp, pats = opencv_ftp(w, h, periods)
    frame = np.asarray(pats[0], np.float64)
    # The analytic phase of OpenCV's own pattern: fit it from the pattern's definition
    # (a cosine of nbrOfPeriods periods across the width), so both are judged alike.
    u = np.arange(w)[None, :]
    truth = np.broadcast_to(2 * np.pi * periods * u / w, (h, w))
    carrier = (periods / w, 0.0)
    plan = ftp_plan((h, w), carrier)
    inner = (slice(8, h - 8), slice(8, w - 8))  # OpenCV's borders ring over a few px
    rows = []
    for label, img in (("clean", frame), ("noise 2/255", frame + rng.normal(0, 2, frame.shape))):
        img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        cv_list = [img8] + pats[1:]
        ours_ms = timeit(lambda img8=img8: plan.phase(img8), repeat)
        cv_ms = timeit(lambda cv_list=cv_list: sp.computePhaseMap(cv_list), repeat)
        ours_err = errors(plan.phase(img8).wrapped_phase, truth, inner)
        cv_phase = sp.computePhaseMap(cv_list)[0]
        # OpenCV's phase falls along u (its sign convention is the opposite of ours).
        cv_err = errors(-cv_phase, truth, inner)
        rows.append((label, ours_ms, cv_ms, ours_err, cv_err))
    return rows


def road_like_frames(w, h, n, rng):
    """Frames of a moving bumpy surface in memory (analytic, cheap to make at any size)."""
    u = np.arange(w)[None, :].astype(np.float64)
    v = np.arange(h)[:, None].astype(np.float64)
    ref = np.broadcast_to(2000 + 1500 * np.cos(2 * np.pi * u / 10.7), (h, w))
    frames = []
    for i in range(n):
        bump = 1.5 * np.exp(-((u - w / 2) ** 2 + (v - (h * (1 - i / n))) ** 2) / (0.02 * w * w))
        img = 2000 + 1500 * np.cos(2 * np.pi * u / 10.7 - bump) + rng.normal(0, 30, (h, w))
        frames.append(np.clip(img, 0, 16383).astype(np.uint16))
    return ref, frames


def bench_heights(w, h, repeat, rng):
    ref, frames = road_like_frames(w, h, 16, rng)
    params = {"L_mm": 1100.0, "D_mm": 600.0, "f0_per_mm": 0.1, "phase_sign": "-1"}
    one = HeightMapper(ref, params)
    best, med = timeit(lambda: one(frames[3]), repeat)
    # Two workers, one FFT thread each, frames pushed as fast as they are taken.
    two = HeightMapper(ref, params, workers=1)
    rates = []
    for _ in range(max(3, repeat // 3)):
        rep = run_stream(frames * 8, two, workers=2, queue_size=8)
        rates.append(rep.achieved_rate_hz)
    return best, med, max(rates), float(np.median(rates))


def bench_paced(w, h, fps, rng, n=240):
    ref, frames = road_like_frames(w, h, 16, rng)
    mapper = HeightMapper(ref, {"L_mm": 1100.0, "D_mm": 600.0, "f0_per_mm": 0.1}, workers=1)
    source = (frames[i % len(frames)] for i in range(n))
    return run_stream(source, mapper, fps=fps, workers=2, queue_size=4)


def bench_gpu(w, h, repeat, rng):
    from fringescan.processing.gpu import array_backend, gpu_available

    ok, why = gpu_available()
    if not ok:
        return f"GPU path not measured: {why}"
    be = array_backend("gpu")
    xp = be.xp
    ref, frames = road_like_frames(w, h, 4, rng)
    dev = xp.asarray(frames[1])
    c = be.ftp_analytic(dev, (1 / 10.7, 0.0))

    def step():
        be.ftp_analytic(dev, (1 / 10.7, 0.0))
        xp.cuda.Stream.null.synchronize()

    best, med = timeit(step, repeat)
    shifts = np.arange(4) * np.pi / 2
    stack = xp.asarray(np.stack(frames))

    def nstep():
        be.phase_from_shifts(stack, shifts)
        xp.cuda.Stream.null.synchronize()

    b4, m4 = timeit(nstep, repeat)
    del c
    return (f"GPU ({why}): FFT lobe {best:.2f} ms (median {med:.2f}), 4-step phase "
            f"{b4:.2f} ms (median {m4:.2f}), data on the device")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="640 x 480 only")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"{os.cpu_count()} CPUs, OpenCV {cv2.__version__}, numpy {np.__version__}; "
          f"best of {args.repeat} (median)")
    sizes = [(640, 480)] if args.quick else [(640, 480), (1280, 1024)]
    for w, h in sizes:
        print(f"\n--- {w} x {h}")
        for label, ours, cv, oe, ce in bench_phase(w, h, args.repeat, rng):
            print(f"FFT phase, {label:12s} ours {ours[0]:7.2f} ms ({ours[1]:.2f})  "
                  f"OpenCV FTP {cv[0]:7.2f} ms ({cv[1]:.2f})  x{cv[0] / ours[0]:.1f} faster; "
                  f"error max/RMS ours {oe[0]:.2e}/{oe[1]:.2e} rad, OpenCV "
                  f"{ce[0]:.2e}/{ce[1]:.2e} rad")
        best, med, rate2, rate2_med = bench_heights(w, h, args.repeat, rng)
        target = TARGETS[(w, h)]
        print(f"height map, one thread: {best:.2f} ms ({med:.2f}) = {1e3 / best:.0f}/s; "
              f"two workers: {rate2:.0f}/s (median {rate2_med:.0f}); target {target:.0f}/s "
              f"{'met' if rate2 >= target else 'NOT met'}")
        print(bench_gpu(w, h, args.repeat, rng))
    rep = bench_paced(640, 480, 60.0, rng)
    print(f"\nstream at 60 fps, 640 x 480, 240 frames: {rep.message}")


if __name__ == "__main__":
    main()
