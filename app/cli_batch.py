"""``fringescan batch``: process, stitch, mesh and export a collection of sessions on Dask.

The engine is :mod:`fringescan.processing.batch`; this module adds the view
step (the processing graph lives in ``plugins/``, above the engine's layer),
the cluster (a ``LocalCluster`` of worker processes, or ``--scheduler``), the
progress bar and the summary table. Errors a user can act on are one line on
stderr with exit status 2; a failed session is reported with its error while
the others go on, and the exit status is then 2 as well.

Register with ``cli_batch.add_commands(sub)`` in :func:`fringescan.app.cli.build_parser`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


# --------------------------------------------------------------------------- the view step
def _graph_for(session: Any, graph: str | None) -> tuple[Any, Path]:
    from fringescan.app.cli import _default_graph_for, _load_graph

    return _load_graph(graph or _default_graph_for(session))


def prepare_session(session_path: str, graph: str | None, only_graph: bool = False) -> dict:
    """Check a session as ``fringescan process`` does; returns ``{"graph_path": str}``.

    Raises
    ------
    ValueError
        Missing frames, a graph that cannot run on this session, no calibration
        for a triangulating graph, or failed checks, each named with its fix.
    """
    from fringescan.plugins.builtin import (
        apply_reference_plane,
        check_graph_outputs,
        graph_needs_calibration,
        session_calibration,
    )
    from fringescan.processing.checks import check_session
    from fringescan.processing.session import Session

    session = Session.open(session_path)
    graph, gpath = _graph_for(session, graph)
    if only_graph:
        return {"graph_path": str(gpath)}
    missing = {v: session.missing_frames(v) for v in session.view_indices}
    missing = {v: m for v, m in missing.items() if m}
    if missing:
        v, m = next(iter(missing.items()))
        raise ValueError(f"{session_path} is incomplete ({len(missing)} view(s) with missing "
                         f"frames, view {v} first: {m[0].name}); finish it with: fringescan "
                         f"scan {session_path} --resume")
    sources = [n for n in graph.node_ids if graph.node_type(n) == "source.session_view"]
    if not sources:
        raise ValueError(f"graph {gpath.name} has no 'source.session_view' node to read the "
                         "session")
    if any(graph.params(n).get("reference") for n in sources) \
            and "reference" not in session.manifest:
        raise ValueError(f"graph {gpath.name} needs a reference-plane view; capture one with "
                         "`fringescan scan ... --reference-plane`")
    if graph_needs_calibration(graph) and session_calibration(session) is None:
        raise ValueError(f"graph {gpath.name} triangulates points and needs a calibration, but "
                         f"{session_path} has none: add the rig's calibration")
    problems = check_graph_outputs(graph)
    apply_reference_plane(graph, session.manifest)
    problems += graph.validate()
    if problems:
        raise ValueError(f"graph {gpath.name}: " + "; ".join(problems))
    views = session.view_indices
    report = check_session(session, views, shift_views=views[:1])
    if not report.ok:
        raise ValueError(f"{session_path} fails its checks, nothing was processed: "
                         + "; ".join(f.line() for f in report.errors)
                         + f" (`fringescan check {session_path}` for the whole report)")
    return {"graph_path": str(gpath)}


def process_session_view(session_path: str, view: int, graph: str | None) -> dict:
    """Run the session's graph on one view (``plugins.builtin.process_view``), as ``process``."""
    from fringescan.plugins.builtin import apply_reference_plane, process_view
    from fringescan.processing.session import Session

    session = Session.open(session_path)
    g, _ = _graph_for(session, graph)
    apply_reference_plane(g, session.manifest)
    out = process_view(g, session_path, view)
    return {"paths": [str(p) for p in out["paths"]], "n_points": out["n_points"],
            "valid_fraction": out["quality"].get("valid_fraction"), "problem": out["problem"]}


def view_processor() -> Any:
    """The :class:`~fringescan.processing.batch.ViewProcessor` of the built-in graphs."""
    from fringescan.processing.batch import ViewProcessor

    return ViewProcessor(prepare=prepare_session, process=process_session_view)


# --------------------------------------------------------------------------- the command
def _client(args: argparse.Namespace) -> tuple[Any, Any]:
    """``(client, cluster or None)``: the scheduler named, or a LocalCluster of processes."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("fringescan batch needs Dask: pip install 'fringescan[batch]' "
                         "(dask[distributed])") from None
    if args.scheduler:
        try:
            return Client(args.scheduler, timeout="10s"), None
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"no Dask scheduler answers at {args.scheduler} ({exc}); start "
                             "one with `dask scheduler`, or leave out --scheduler for a local "
                             "cluster") from None
    import importlib.util

    n = args.workers or os.cpu_count() or 1
    # One thread per worker process: the ray casting, numba and Open3D steps hold the GIL.
    dash = "127.0.0.1:0" if importlib.util.find_spec("bokeh") else None
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=dash)
    return Client(cluster), cluster


def _table(rows: list) -> str:
    head = ("session", "views", "points", "residual mm", "triangles", "time s", "result")
    lines = [head]
    for s in rows:
        lines.append((s.path.name, "-" if s.views is None else str(s.views),
                      "-" if s.points is None else str(s.points),
                      "-" if s.residual_mm is None else f"{s.residual_mm:.3f}",
                      "-" if s.triangles is None else str(s.triangles),
                      f"{s.time_s:.1f}",
                      f"FAILED: {s.error}" if s.error else
                      ("ok" + (f" ({s.skipped} steps up to date)" if s.skipped else ""))))
    widths = [max(len(r[i]) for r in lines) for i in range(len(head) - 1)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True))
                     + "  " + r[-1] for r in lines)


def cmd_batch(args: argparse.Namespace) -> int:
    """Run the steps over every session named or found; a summary table at the end."""
    from fringescan.processing.batch import (
        BatchSettings,
        build_tasks,
        find_sessions,
        parse_steps,
        run_tasks,
        summarise,
    )

    steps = parse_steps(args.steps)
    if args.workers is not None and args.workers < 1:
        return _fail(f"--workers {args.workers}: give at least 1 worker process")
    if args.workers is not None and args.scheduler:
        return _fail("--workers sizes the local cluster; with --scheduler the cluster's "
                     "workers are used: leave out one of them")
    formats = tuple(f.strip().lower() for f in args.formats.split(",") if f.strip())
    from fringescan.processing.export import FORMATS

    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        return _fail(f"--formats {args.formats!r}: unknown {', '.join(bad) or '(none)'}; "
                     f"choose from {','.join(FORMATS)}")
    sessions = find_sessions(args.sessions)
    base = BatchSettings()
    settings = BatchSettings(steps=steps, graph=args.graph, export_formats=formats,
                             mesh={**base.mesh, "depth": args.depth, "trim": args.trim})
    client, cluster = _client(args)
    try:
        link = None
        if "dashboard" in (client.scheduler_info().get("services") or {}):
            link = client.dashboard_link
        n_workers = len(client.scheduler_info().get("workers", {}))
        where = args.scheduler or "a local cluster"
        print(f"{len(sessions)} session(s), steps {','.join(steps)}, on {where} with "
              f"{n_workers} worker(s)" + (f"; dashboard {link}" if link else ""))
        t0 = time.perf_counter()
        tasks = build_tasks(client, sessions, settings,
                            view_processor() if "process" in steps else None)
        from tqdm import tqdm

        total = sum(len(t.all()) for t in tasks)
        bar = tqdm(total=total, desc="batch", unit="task", disable=args.quiet)

        def on_done(done: int, failed: int, _total: int) -> None:
            bar.set_postfix_str(f"done {done}, failed {failed}", refresh=False)
            bar.update(1)

        try:
            run_tasks(tasks, on_done)
        finally:
            bar.close()
        rows = summarise(tasks)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    print(_table(rows))
    failed = [s for s in rows if s.error]
    print(f"{len(rows) - len(failed)} of {len(rows)} session(s) done in "
          f"{time.perf_counter() - t0:.1f} s")
    if failed:
        return _fail(f"{len(failed)} of {len(rows)} session(s) failed ({failed[0].path.name}: "
                     f"{failed[0].error}); fix them and run the same command again: finished "
                     "views and steps are skipped")
    return 0


def add_commands(subparsers: Any) -> None:
    """Add ``batch`` to the ``fringescan`` sub-command parsers.

    Examples
    --------
    >>> ap = argparse.ArgumentParser(prog="fringescan")
    >>> add_commands(ap.add_subparsers(dest="command"))
    >>> ap.parse_args(["batch", "a", "b", "--workers", "2"]).workers
    2
    """
    b = subparsers.add_parser(
        "batch", help="process, stitch, mesh and export many sessions on a Dask cluster",
        description="Run process (one task per view), stitch, mesh and export (one task per "
                    "session) over sessions on a Dask cluster: a local cluster of worker "
                    "processes by default, or the scheduler at --scheduler. Finished views and "
                    "steps (same inputs and parameters, by content hash) are skipped; a "
                    "failed session is reported while the others go on. The sessions must be "
                    "on storage every worker sees under the same path.")
    b.add_argument("sessions", nargs="+", metavar="SESSION_OR_FOLDER",
                   help="session folders, or folders whose sub-folders are sessions")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address, e.g. tcp://host:8786 (default: a local "
                        "cluster)")
    b.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local cluster: worker processes (default: one per CPU core)")
    b.add_argument("--steps", default=",".join(("process", "stitch", "mesh", "export")),
                   help="comma-separated steps (default: process,stitch,mesh,export)")
    b.add_argument("--graph", default=None,
                   help="process: built-in graph name or JSON file (default: as `fringescan "
                        "process`)")
    b.add_argument("--depth", type=int, default=8,
                   help="mesh: Poisson octree depth (default 8, as `fringescan mesh`)")
    b.add_argument("--trim", type=float, default=0.02,
                   help="mesh: density quantile trimmed away (default 0.02, as `fringescan "
                        "mesh`)")
    b.add_argument("--formats", default="stl",
                   help="export: comma-separated formats (stl, ply, obj, glb, step; "
                        "default stl)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_batch)
