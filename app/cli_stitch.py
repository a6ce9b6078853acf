"""``fringescan stitch``, ``fringescan mesh`` and ``fringescan export``: from views to a CAD file.

``stitch`` registers the per-view clouds (``view_NNN/results/points.ply``
written by ``fringescan process``) and writes ``model/registration.json``
(poses, per-view diagnostics, loop closure); ``mesh`` fuses the registered
views into a watertight mesh ``model/mesh.ply``; ``export`` writes that mesh
as STL, PLY, OBJ, GLB or STEP with a provenance sidecar. Errors a user can act
on are one line on stderr with exit status 2.

Register with ``cli_stitch.add_commands(sub)`` in :func:`fringescan.app.cli.build_parser`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _guarded(func: Any) -> Any:
    """Turn the errors a user can act on into one line and exit status 2."""

    def run(args: argparse.Namespace) -> int:
        from fringescan.processing.locking import remove_stray_temporaries, session_lock
        from fringescan.processing.session import SessionError

        try:
            if not Path(args.session).is_dir():
                raise SessionError(f"no session folder at {args.session}")
            # One writer at a time: a second command on the session is refused by name.
            with session_lock(args.session, f"fringescan {args.command}"):
                remove_stray_temporaries(args.session)  # a killed writer's (we hold the lock)
                return int(func(args) or 0)
        except (SessionError, FileNotFoundError, ValueError, OSError, KeyError) as exc:
            return _fail(str(exc).strip("'\""))

    run.__name__ = func.__name__
    run.__doc__ = func.__doc__
    return run


def _progress(desc: str, quiet: bool) -> Any:
    from fringescan.app.cli import TqdmProgress

    return TqdmProgress(desc, disable=quiet)


def cmd_stitch(args: argparse.Namespace) -> int:
    """Register the views of a session and write model/registration.json."""
    from fringescan.processing.model import model_paths, stitch_session
    from fringescan.processing.session import Session

    calib = Session.open(args.session).calibration
    if calib.turntable_axis_point is None or calib.turntable_axis_direction is None:
        print("no turntable axis in the calibration: registering the views globally "
              "(FPFH + RANSAC), in the order they were captured")
    bar = _progress(f"stitch {Path(args.session).name}", args.quiet)
    t0 = time.time()
    try:
        doc = stitch_session(args.session, voxel_mm=args.voxel_mm,
                             min_fitness=args.min_fitness, colored=args.colored,
                             seed=args.seed, progress=bar)
    finally:
        bar.close()
    indices = doc["views"]
    for idx, d in zip(indices, doc["diagnostics"], strict=True):
        res = "-" if d["residual_mm"] is None else f"{d['residual_mm']:.3f} mm"
        flag = f"  RESCAN: {d['reason']}" if d["rescan"] else ""
        print(f"view {idx}: start {d['initialisation']}, residual {res}, correction "
              f"{d['correction_deg']:.3f} deg / {d['correction_mm']:.3f} mm{flag}")
    if doc.get("loop_closure_deg") is not None:
        print(f"loop closure before optimisation: {doc['loop_closure_deg']:.4f} deg, "
              f"{doc['loop_closure_mm']:.4f} mm")
    out = model_paths(args.session)["registration"]
    print(f"registered {len(indices)} views in {time.time() - t0:.1f} s -> {out}")
    rescan = [i for i, d in zip(indices, doc["diagnostics"], strict=True) if d["rescan"]]
    if rescan:
        print(f"views to rescan: {rescan}", file=sys.stderr)
    return 0


def cmd_mesh(args: argparse.Namespace) -> int:
    """Fuse the registered views into a watertight mesh (model/mesh.ply)."""
    from fringescan.processing.model import mesh_session, model_paths

    t0 = time.time()
    props = mesh_session(args.session, depth=args.depth, trim=args.trim,
                         voxel_mm=args.voxel_mm, smooth=args.smooth, triangles=args.triangles,
                         colour_white=None if args.raw_colours else args.colour_white)
    g = props.get("colour_gain")
    gain = "" if g is None else f"colour gain {g:.2f}, "
    print(f"mesh: {props['triangles']} triangles, watertight {props['watertight']}, area "
          f"{props['area_mm2']:.0f} mm^2, volume {props['volume_mm3']:.0f} mm^3 "
          f"({gain}{time.time() - t0:.1f} s) -> {model_paths(args.session)['mesh']}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export model/mesh.ply as STL, PLY, OBJ, GLB or STEP with a provenance sidecar."""
    import json

    from fringescan.processing.model import export_session_mesh

    files = export_session_mesh(args.session, args.format, args.output,
                                step_triangles=args.step_triangles,
                                texture_size_px=args.texture_size)
    prov = json.loads(files[-1].read_text(encoding="utf-8"))
    print(f"wrote {', '.join(str(f) for f in files)} (mm; "
          f"{len(prov.get('raw_frames_sha256') or {})} frame hashes)")
    return 0


def add_commands(subparsers: Any) -> None:
    """Add ``stitch``, ``mesh`` and ``export`` to the ``fringescan`` sub-command parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.

    Examples
    --------
    >>> ap = argparse.ArgumentParser(prog="fringescan")
    >>> add_commands(ap.add_subparsers(dest="command"))
    >>> ap.parse_args(["export", "s", "--format", "stl"]).format
    'stl'
    """
    s = subparsers.add_parser(
        "stitch", help="register the turntable views of a session (poses and diagnostics)",
        description="Register the per-view point clouds (results/points.ply from `fringescan "
                    "process`) starting from the turntable axis and angles: checked ICP, "
                    "global registration where the prior fails, pose graph with loop closure. "
                    "Writes SESSION/model/registration.json; lengths in mm, angles in degrees.")
    s.add_argument("session", help="session folder")
    s.add_argument("--voxel-mm", type=float, default=1.0,
                   help="ICP sampling in mm (default 1.0; about twice the point spacing)")
    s.add_argument("--min-fitness", type=float, default=0.3,
                   help="least overlap (fraction of points) of neighbouring views (default 0.3)")
    s.add_argument("--colored", action="store_true",
                   help="coloured ICP (uses the fringe background as texture)")
    s.add_argument("--seed", type=int, default=0, help="seed of the global registration")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_guarded(cmd_stitch))

    m = subparsers.add_parser(
        "mesh", help="fuse the registered views into a watertight mesh",
        description="Screened Poisson reconstruction of the registered views, density "
                    "trimming, hole filling, optional Taubin smoothing and decimation, "
                    "per-vertex colour blended across views and brightened by one gain "
                    "(--colour-white). Writes SESSION/model/mesh.ply (mm) and mesh.json.")
    m.add_argument("session", help="session folder (after `fringescan stitch`)")
    m.add_argument("--depth", type=int, default=8,
                   help="octree depth (default 8: cell = 1.1 x object size / 256)")
    m.add_argument("--trim", type=float, default=0.02,
                   help="density quantile trimmed away (default 0.02)")
    m.add_argument("--voxel-mm", type=float, default=0.5,
                   help="point sampling before meshing, mm (default 0.5)")
    m.add_argument("--smooth", type=int, default=0,
                   help="Taubin smoothing iterations (default 0)")
    m.add_argument("--triangles", type=int, default=0,
                   help="triangle budget (default 0: no decimation)")
    m.add_argument("--colour-white", type=float, default=0.95,
                   help="the brightest 1%% of the surface is scaled to this grey, one gain for "
                        "the whole model (default 0.95; the gain is in model/mesh.json)")
    m.add_argument("--raw-colours", action="store_true",
                   help="keep the fringe background as a fraction of full scale (no gain)")
    m.set_defaults(func=_guarded(cmd_mesh))

    e = subparsers.add_parser(
        "export", help="export the mesh as STL, PLY, OBJ, GLB or STEP",
        description="Write SESSION/model/mesh.ply in another format (mm; GLB in metres as "
                    "glTF requires), with a provenance sidecar FILE.json (software version, "
                    "parameters, calibration, hashes of the raw frames).")
    e.add_argument("session", help="session folder (after `fringescan mesh`)")
    e.add_argument("--format", required=True, choices=["stl", "ply", "obj", "glb", "step"],
                   help="file format")
    e.add_argument("--output", default=None,
                   help="output file (default: SESSION/model/mesh.FORMAT, mesh_export.ply for "
                        "PLY; never over the session's frames, manifest, calibration or model)")
    e.add_argument("--step-triangles", type=int, default=5000,
                   help="STEP: decimate to this many triangles first (default 5000)")
    e.add_argument("--texture-size", type=int, default=0, metavar="PX",
                   help="OBJ/GLB: bake the vertex colours into a PX x PX texture atlas "
                        "(UVs + PNG) instead of vertex colours (default 0: vertex colours)")
    e.set_defaults(func=_guarded(cmd_export))
