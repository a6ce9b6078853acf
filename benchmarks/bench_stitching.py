"""Time and peak memory of registering and meshing 12 turntable views (issue 4 target:
under 60 s and under 8 GB for 12 views at 1280x1024).

Not a test: it prints a table. Run ``python benchmarks/bench_stitching.py [--binned]``.
The views of the bunny are rendered on the virtual rig (demo protocol) and
computed by the measurement core first (not timed); registration and meshing
then run in a fresh child process so that its peak resident memory
(``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``) covers only them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()


def render(path: Path, binned: bool) -> int:
    sys.path.insert(0, str(HERE.parents[1] / "tests"))
    from test_registration_virtual import ANGLES, view_cloud

    from fringescan.devices.virtual import RigConfig, VirtualRig
    from fringescan.processing.patterns import get_protocol

    cfg = (RigConfig(camera_size=(640, 512), camera_f_px=2835 / 2) if binned else RigConfig())
    rig = VirtualRig("bunny", cfg, rng=0)
    views = [view_cloud(rig, get_protocol("demo"), a) for a in ANGLES]
    np.savez(path, angles=ANGLES, axis_point=np.asarray(cfg.turntable_axis_point_mm),
             axis_direction=np.asarray(cfg.turntable_axis_direction),
             **{f"v{i}": np.hstack([v.points, v.normals, v.colors]) for i, v in enumerate(views)})
    return sum(len(v.points) for v in views)


def measure(path: Path) -> None:
    from fringescan.processing.meshing import fuse_views, mesh_properties, poisson_mesh
    from fringescan.processing.registration import ViewCloud, register_views, turntable_poses

    z = np.load(path)
    n = len(z["angles"])
    views = [ViewCloud(z[f"v{i}"][:, :3], z[f"v{i}"][:, 3:6], z[f"v{i}"][:, 6:9], name=str(i))
             for i in range(n)]
    prior = turntable_poses(z["angles"], z["axis_point"], z["axis_direction"])
    t0 = time.perf_counter()
    res = register_views(views, prior, voxel_mm=1.0)
    t1 = time.perf_counter()
    pts, nrm, _ = fuse_views(views, res.poses, [d["merged"] for d in res.diagnostics])
    mesh, _ = poisson_mesh(pts, nrm, depth=8, density_quantile=0.02, voxel_mm=0.5)
    t2 = time.perf_counter()
    print(json.dumps({"register_s": t1 - t0, "mesh_s": t2 - t1,
                      "triangles": mesh_properties(mesh)["triangles"],
                      "loop_closure_deg": res.loop_closure_deg}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--binned", action="store_true",
                    help="640x512 camera (same field of view) instead of 1280x1024")
    ap.add_argument("--measure", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.measure:
        measure(args.measure)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "views.npz"
        t0 = time.perf_counter()
        npts = render(path, args.binned)
        t_render = time.perf_counter() - t0
        out = subprocess.run([sys.executable, str(HERE), "--measure", str(path)],
                             capture_output=True, text=True, check=True)
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    r = json.loads(out.stdout.strip().splitlines()[-1])
    size = "640x512" if args.binned else "1280x1024"
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    print(f"12 views at {size}: {npts} points (rendering and phase processing "
          f"{t_render:.1f} s, not counted)")
    print(f"{'step':<28}{'time (s)':>10}")
    print(f"{'registration (12 views)':<28}{r['register_s']:>10.1f}")
    print(f"{'Poisson mesh (depth 8)':<28}{r['mesh_s']:>10.1f}")
    print(f"{'total':<28}{r['register_s'] + r['mesh_s']:>10.1f}   (target < 60 s)")
    print(f"peak resident memory: {peak_mb:.0f} MB (target < 8192 MB); "
          f"{r['triangles']} triangles; loop closure {r['loop_closure_deg']:.4f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
