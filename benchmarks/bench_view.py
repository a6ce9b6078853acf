"""CPU of one view, end to end from PNG frames, beside a plain numpy reference pipeline.

Not a test: it prints a table. Run with ``python benchmarks/bench_view.py
[--repeat N] [--session DIR ...]``; without ``--session`` it renders one view of the
virtual rig (1280 x 1024, bunny) for the 16-step thesis protocol and for the 4-step
``fast-4step`` protocol into a temporary folder first (about 15 s and 2 s).

The reference is what one would write in an afternoon with numpy and OpenCV:
``cv2.imread`` each PNG in turn, N-step sums by ``np.tensordot`` and ``np.arctan2``
(Eq. 3.20), hierarchical temporal unwrapping (Eq. 3.24) as whole-array passes,
the modulation mask, and the ray / projector-plane intersection with the session's
calibration; no checks, no quality figures, no cleaning, no uncertainty, nothing
written. Its camera rays are computed once and reused, as fringescan's are, so the
comparison does not flatter fringescan. fringescan's side is
``plugins.builtin.process_view`` with the ``thesis-sculpture`` graph: everything the
``process`` command does for a view (gamma node, phase, quality figures, unwrapping,
triangulation, cleaning and normals, per-point uncertainty, the PLY and the
manifest), minus the session checks.

CPU is ``getrusage`` user + system of the whole process (all threads), so parallel
decoding does not hide work. The machine is shared: the minimum over the repeats of
each figure is printed, both pipelines measured alternately in the same run.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RATIO_TARGET = 1.5  # issue 14: at most 1.5x the reference's CPU


def cpu_seconds() -> float:
    """User + system CPU seconds of this process, every thread included."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def render(folder: Path, protocol: str) -> Path:
    """One view of the virtual rig's bunny with ``protocol`` into ``folder``."""
    out = folder / protocol
    subprocess.run([sys.executable, "-m", "fringescan", "scan", str(out), "--views", "1",
                    "--protocol", protocol, "--quiet"], check=True)
    return out


class Reference:
    """The plain numpy pipeline, with the camera rays computed once per session."""

    def __init__(self, root: Path) -> None:
        from fringescan.processing.session import Session

        self.session = Session.open(root)
        cal = self.session.calibration
        self.camera, self.projector = cal.camera, cal.projector
        self.rays = self.camera.rays(self.camera.pixel_grid())  # (H, W, 3), reused

    def run(self, view: int = 0) -> int:
        import cv2

        s = self.session
        v = next(x for x in s.views if x["index"] == view)
        groups: dict[float, list] = {}
        for f in v["frames"]:
            img = cv2.imread(str(s.root / v["folder"] / f["file"]), cv2.IMREAD_UNCHANGED)
            if f["kind"] == "fringe" and f["axis"] == "x":
                groups.setdefault(float(f["period_px"]), []).append(img)
        full_scale = 2.0 ** s.camera_bit_depth - 1
        phi = None
        valid = None
        prev_period = None
        for period in sorted(groups, reverse=True):  # coarse to fine
            stack = np.array(groups[period], dtype=np.float64)
            n = stack.shape[0]
            alpha = 2 * np.pi * np.arange(n) / n
            sin_sum = np.tensordot(np.sin(alpha), stack, axes=1)
            cos_sum = np.tensordot(np.cos(alpha), stack, axes=1)
            wrapped = np.arctan2(-sin_sum, cos_sum)
            modulation = 2.0 / n * np.hypot(sin_sum, cos_sum)
            ok = modulation >= 0.02 * full_scale
            valid = ok if valid is None else valid & ok
            if phi is None:
                phi = np.mod(wrapped, 2 * np.pi)  # the coarsest period holds one fringe
            else:
                k = np.round((phi * prev_period / period - wrapped) / (2 * np.pi))
                phi = wrapped + 2 * np.pi * k
            prev_period = period
        u_p = np.where(valid, phi * prev_period / (2 * np.pi), np.nan)
        prj = self.projector
        fx, skew, cx = prj.K[0]
        o_p = prj.R @ self.camera.center + prj.t
        d_p = self.rays @ prj.R.T
        nx, ny, nz = fx, skew, cx - u_p
        s_ray = -(nx * o_p[0] + ny * o_p[1] + nz * o_p[2]) / (
            nx * d_p[..., 0] + ny * d_p[..., 1] + nz * d_p[..., 2])
        points = self.camera.center + s_ray[..., None] * self.rays
        return int(np.isfinite(points).all(axis=-1).sum())


def measure(fn, repeat: int) -> tuple[float, float]:
    """Minimum wall and CPU seconds of ``fn()`` over ``repeat`` calls."""
    walls, cpus = [], []
    for _ in range(repeat):
        c0, t0 = cpu_seconds(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(cpu_seconds() - c0)
    return min(walls), min(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions (minimum)")
    ap.add_argument("--session", action="append", type=Path,
                    help="session folder(s) to use instead of rendering")
    args = ap.parse_args()
    from fringescan.plugins.builtin import builtin_graphs, process_view

    tmp = Path(tempfile.mkdtemp(prefix="fringescan-bench-"))
    try:
        sessions = args.session or [render(tmp, "thesis-sculpture"), render(tmp, "fast-4step")]
        print(f"per-view CPU, {os.cpu_count()} cores, minimum of {args.repeat} "
              f"(shared machine: compare within a row)")
        print(f"{'session':<22} {'frames':>6}  {'ref wall s':>10} {'ref CPU s':>9}  "
              f"{'ours wall s':>11} {'ours CPU s':>10}  {'CPU ratio':>9}")
        for root in sessions:
            if args.session:  # never write into a user's session: work on a copy
                shutil.copytree(root, tmp / root.name)
                root = tmp / root.name
            ref = Reference(root)
            n_frames = len(ref.session.views[0]["frames"])
            graph = builtin_graphs()["thesis-sculpture"]
            ref.run()
            process_view(graph, root, 0)  # warm: imports, compiled kernels, caches
            ref_wall, ref_cpu = measure(ref.run, args.repeat)
            our_wall, our_cpu = measure(lambda root=root, g=graph: process_view(g, root, 0),
                                        args.repeat)
            ratio = our_cpu / ref_cpu
            flag = "" if ratio <= RATIO_TARGET else f"  (over the {RATIO_TARGET}x target)"
            print(f"{root.name:<22} {n_frames:>6}  {ref_wall:10.2f} {ref_cpu:9.2f}  "
                  f"{our_wall:11.2f} {our_cpu:10.2f}  {ratio:9.2f}{flag}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
