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
    """Register the views of a session and write model/registration.json.

    Exit status 2 (after writing the document, for inspection) when half of
    the views or more could not be merged.
    """
    from fringescan.processing.model import model_paths, stitch_session

    bar = _progress(f"stitch {Path(args.session).name}", args.quiet)
    t0 = time.time()
    try:
        doc = stitch_session(args.session, voxel_mm=args.voxel_mm,
                             min_fitness=args.min_fitness, colored=args.colored,
                             seed=args.seed, progress=bar)
    finally:
        bar.close()
    if doc["global_start"]:
        print("no view has a prior (no turntable axis, angle or pose): every pair of views "
              "was registered globally (FPFH + RANSAC)")
    indices = doc["views"]
    for idx, d in zip(indices, doc["diagnostics"], strict=True):
        res = "-" if d["residual_mm"] is None else f"{d['residual_mm']:.3f} mm"
        if not d["merged"]:
            flag = f"  LEFT OUT: {d['reason']}"
        else:
            flag = "".join(f"  WARNING: {w}" for w in d["warnings"])
        corr = ("" if d["correction_deg"] is None else
                f", correction {d['correction_deg']:.3f} deg / {d['correction_mm']:.3f} mm")
        print(f"view {idx}: start {d['initialisation']}, neighbours "
              f"{[indices[j] for j in d['neighbours']]}, residual {res}{corr}{flag}")
    for r in doc.get("rejected_edges", []):
        print(f"rejected: {r['reason']}")
    if doc.get("loop_closure_deg") is not None:
        print(f"largest cycle residual before optimisation: {doc['loop_closure_deg']:.4f} deg, "
              f"{doc['loop_closure_mm']:.4f} mm")
    out = model_paths(args.session)["registration"]
    merged = [i for i, d in zip(indices, doc["diagnostics"], strict=True) if d["merged"]]
    print(f"registered {len(merged)} of {len(indices)} views in {time.time() - t0:.1f} s "
          f"-> {out}")
    rescan = [i for i, d in zip(indices, doc["diagnostics"], strict=True) if d["rescan"]]
    if rescan:
        print(f"views to rescan: {rescan}", file=sys.stderr)
    if 2 * len(merged) <= len(indices):
        left = [i for i in indices if i not in merged]
        return _fail(f"only {len(merged)} of {len(indices)} views could be registered "
                     f"(views {left} left out, reasons above); the model would be mostly "
                     "missing: rescan them or check their angles and passes")
    return 0


def cmd_mesh(args: argparse.Namespace) -> int:
    """Fuse the registered views into a watertight mesh (model/mesh.ply)."""
    from fringescan.processing.model import mesh_session, model_paths

    t0 = time.time()
    props = mesh_session(args.session, depth=args.depth, trim=args.trim,
                         voxel_mm=args.voxel_mm, smooth=args.smooth, triangles=args.triangles,
                         colour_white=None if args.raw_colours else args.colour_white,
                         max_filled_share=args.max_filled_share)
    g = props.get("colour_gain")
    gain = "" if g is None else f"colour gain {g:.2f}, "
    if props.get("edits"):
        e = props["edits"]
        print(f"edits of model/edits.json applied: {e['kept_points']:,} of "
              f"{e['fused_points']:,} fused points kept ({e['edits']} edits)")
    closed = "closed (watertight)" if props["watertight"] else "open (not watertight)"
    print(f"mesh: {props['triangles']:,} triangles in {props['components']} component(s), "
          f"{closed}, area {props['area_mm2']:,.0f} mm², volume "
          f"{props['volume_mm3']:,.0f} mm³ ({gain}{time.time() - t0:.1f} s) -> "
          f"{model_paths(args.session)['mesh']}")
    print(f"filled (not measured: farther than {props['measured_tolerance_mm']:.2f} mm from "
          f"every measured point): {props['filled_area_mm2']:,.0f} mm², "
          f"{props['filled_share']:.1%} of the surface")
    for shell in props["inner_shells_removed"]:
        print(f"removed an inner shell: {shell['triangles']} triangles, "
              f"{shell['volume_mm3']:.1f} mm³, {shell['reason']}")
    for hole in props["open_holes"]:
        print(f"hole left open: {hole['edges']} edges, perimeter {hole['perimeter_mm']:.1f} mm "
              f"({hole['reason']})", file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export model/mesh.ply as STL, PLY, OBJ, GLB or STEP with a provenance sidecar."""
    import json

    from fringescan.processing.model import export_session_mesh

    triangles = args.triangles if args.triangles is not None else args.step_triangles
    files = export_session_mesh(args.session, args.format, args.output, triangles=triangles,
                                frame=args.frame, texture_size_px=args.texture_size)
    prov = json.loads(files[-1].read_text(encoding="utf-8"))
    extra = prov.get("extra") or {}
    res, fr = extra.get("resolution", {}), extra.get("frame", {})
    default = " (the STEP default; --triangles N or full to choose)" \
        if res.get("default_used") and res["triangles_written"] < res["triangles_in_mesh"] else ""
    print(f"wrote {', '.join(str(f) for f in files)} (mm; "
          f"{len(prov.get('raw_frames_sha256') or {})} frame hashes)")
    print(f"{res.get('triangles_written')} of {res.get('triangles_in_mesh')} triangles"
          f"{default}; frame: {fr.get('description')}")
    if fr.get("name") == "object" and "fallback" in str(fr.get("description")):
        print(f"warning: {fr['axis']}", file=sys.stderr)
    filled = extra.get("filled") or {}
    if filled.get("filled_known"):
        print(f"filled (not measured) surface: {filled['filled_area_mm2']:.0f} mm², "
              f"{filled['filled_share']:.1%}")
    if "step_check" in extra:
        c = extra["step_check"]
        print(f"STEP read back: {c['solids']} solid(s), volume {c['volume_mm3']:.1f} mm³ "
              f"(mesh {c['mesh_volume_mm3']:.1f}), area {c['area_mm2']:.1f} mm² "
              f"(mesh {c['mesh_area_mm2']:.1f})")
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
        "stitch", help="register the views of a session (poses and diagnostics)",
        description="Register the per-view point clouds (results/points.ply from `fringescan "
                    "process`, or the cloud files of a point-cloud session): every pair of "
                    "views is tried, from the turntable angles of its pass or the given poses "
                    "where both views have them, by global registration (FPFH + RANSAC) "
                    "otherwise, scored after ICP; wrong alignments are rejected by the "
                    "residuals of the pose graph's cycles, duplicates and views that fit "
                    "nowhere are named and left out; pose-graph optimisation. Writes "
                    "SESSION/model/registration.json; lengths in mm, angles in degrees. "
                    "Exit status 2 when half of the views or more are left out.")
    s.add_argument("session", help="session folder")
    s.add_argument("--voxel-mm", type=float, default=1.0,
                   help="ICP sampling in mm (default 1.0; about twice the point spacing)")
    s.add_argument("--min-fitness", type=float, default=0.3,
                   help="least overlap (fraction of points) for ICP from a prior to pass "
                        "without a global registration being tried (default 0.3)")
    s.add_argument("--colored", action="store_true",
                   help="coloured ICP (uses the fringe background as texture)")
    s.add_argument("--seed", type=int, default=0, help="seed of the global registration")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_guarded(cmd_stitch))

    m = subparsers.add_parser(
        "mesh", help="fuse the registered views into a watertight mesh",
        description="Screened Poisson reconstruction of the registered views, density "
                    "trimming, hole filling (minimum-area, manifold; holes too large stay "
                    "open and are listed), inner shells removed, optional Taubin smoothing "
                    "and decimation, per-vertex colour blended across views and brightened "
                    "by one gain (--colour-white). Every vertex and triangle is flagged "
                    "measured or filled by its distance to the nearest measured point. "
                    "Writes SESSION/model/mesh.ply (mm) and mesh.json (filled area and share, "
                    "components, open holes); refused when more than half is filled.")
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
    m.add_argument("--max-filled-share", type=float, default=0.5,
                   help="refuse a mesh with more of its area filled than measured (default "
                        "0.5; 1 meshes a deliberately partial scan)")
    m.set_defaults(func=_guarded(cmd_mesh))

    e = subparsers.add_parser(
        "export", help="export the mesh as STL, PLY, OBJ, GLB or STEP",
        description="Write SESSION/model/mesh.ply in another format (mm; GLB in metres and "
                    "+Y up as glTF requires) in the object frame, with a provenance sidecar "
                    "FILE.json (units, frame and its transform, resolution, filled area, "
                    "software version, parameters, calibration, hashes of the raw frames). "
                    "Surface no view measured is marked: PLY vertex/face property 'filled' and "
                    "'distance_mm', OBJ/GLB material 'fringescan_filled'. STEP: one solid per "
                    "component, read back and checked (volume and area within 0.1 %%).")
    e.add_argument("session", help="session folder (after `fringescan mesh`)")
    e.add_argument("--format", required=True, choices=["stl", "ply", "obj", "glb", "step"],
                   help="file format")
    e.add_argument("--output", default=None,
                   help="output file (default: SESSION/model/mesh.FORMAT, mesh_export.ply for "
                        "PLY; never over the session's frames, manifest, calibration or model)")
    e.add_argument("--triangles", default=None, metavar="N|full",
                   help="resolution written: decimate to N triangles (each component keeps its "
                        "share) or 'full' (default: full, STEP 20000: one CAD face each)")
    e.add_argument("--step-triangles", type=int, default=None, help=argparse.SUPPRESS)
    e.add_argument("--frame", choices=["object", "camera"], default="object",
                   help="coordinates: 'object' (default: +Z along the turntable axis, origin "
                        "on it, the lowest measured point at z = 0, mm) or 'camera' (view "
                        "0's camera frame)")
    e.add_argument("--texture-size", type=int, default=0, metavar="PX",
                   help="OBJ/GLB: bake the vertex colours into a PX x PX texture atlas "
                        "(UVs + PNG) instead of vertex colours (default 0: vertex colours)")
    e.set_defaults(func=_guarded(cmd_export))
