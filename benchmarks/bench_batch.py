"""Batch processing on a local Dask cluster: 8 small sessions with 1 and 2 worker processes.

Prints, per worker count: the wall time of process + stitch + mesh + export over the folder,
the speed-up over one worker, the time of a second run where every step is up to date
(hashing the inputs and checking the records), and the scheduler's overhead per task (the
round trip of an empty task on the same cluster, and the batch's wall time beyond its tasks'
own time spread over the workers).

Run: ``.venv/bin/python benchmarks/bench_batch.py [--sessions 8] [--workers 1,2] [--keep DIR]``
(the sessions are 2-view demo-protocol sphere scans on the virtual rig binned 4x, 320x256 px,
as in ``tests/test_batch.py``; scanning them takes about 3 s each and is not timed). Speed-up
past one machine: the tasks only pass paths, so each added machine adds its cores as long as
the shared storage keeps up with the frames (about 0.3 MB a view here, 3.5 GB a thesis
session).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

#: The rig of tests/test_batch.py and benchmarks/kill_campaign.py.
RIG_CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}


def make_sessions(folder: Path, n: int) -> list[Path]:
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    out = []
    for i in range(n):
        rig = folder / f"rig{i}.yml"
        save_rig_file(rig, virtual_rig_spec("sphere", i, RIG_CONFIG))
        s = folder / "raw" / f"s{i}"
        if main(["scan", str(s), "--rig", str(rig), "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) != 0:
            raise RuntimeError(f"scan of {s} failed")
        out.append(s)
    return out


def _noop(x: int) -> int:
    return x


def run(folder: Path, n_workers: int) -> dict:
    from distributed import Client, LocalCluster

    from fringescan.app.cli_batch import view_processor
    from fringescan.processing.batch import BatchSettings, build_tasks, run_tasks, summarise

    work = folder / f"w{n_workers}"
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(folder / "raw", work)
    sessions = sorted(work.iterdir())
    base = BatchSettings()
    settings = BatchSettings(mesh={**base.mesh, "depth": 6, "trim": 0.2})
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=None) as cluster, \
            Client(cluster) as client:
        # warm the workers (imports) so the first batch does not pay them alone
        client.gather(client.map(_noop, range(n_workers), pure=False))
        t0 = time.perf_counter()
        tasks = build_tasks(client, sessions, settings, view_processor())
        run_tasks(tasks)
        wall = time.perf_counter() - t0
        rows = summarise(tasks)
        failed = [r for r in rows if r.error]
        if failed:
            raise RuntimeError(f"{failed[0].path.name}: {failed[0].error}")
        n_tasks = sum(len(t.all()) for t in tasks)
        busy = sum(r.time_s for r in rows)
        t0 = time.perf_counter()
        again = build_tasks(client, sessions, settings, view_processor())
        run_tasks(again)
        skip = time.perf_counter() - t0
        n = 500
        t0 = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        noop = (time.perf_counter() - t0) / n
    return {"workers": n_workers, "wall_s": wall, "tasks": n_tasks, "busy_s": busy,
            "skip_s": skip, "noop_ms": 1e3 * noop,
            "overhead_ms": 1e3 * max(wall * n_workers - busy, 0.0) / n_tasks}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary)")
    args = ap.parse_args(argv)
    folder = Path(args.keep or tempfile.mkdtemp(prefix="bench_batch_"))
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "raw").is_dir():
        make_sessions(folder, args.sessions)
    results = [run(folder, int(w)) for w in args.workers.split(",")]
    t1 = results[0]["wall_s"]
    print(f"{args.sessions} sessions x 2 views, demo protocol, 320x256 px; "
          f"{results[0]['tasks']} tasks")
    print("workers  wall s  speed-up  task time s  rerun (all skipped) s  "
          "empty task ms  overhead/task ms")
    for r in results:
        print(f"{r['workers']:7d}  {r['wall_s']:6.1f}  {t1 / r['wall_s']:8.2f}  "
              f"{r['busy_s']:11.1f}  {r['skip_s']:21.2f}  {r['noop_ms']:13.2f}  "
              f"{r['overhead_ms']:16.1f}")
    if not args.keep:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
