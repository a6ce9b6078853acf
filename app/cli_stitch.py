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
import json
import sys
import time
from pathlib import Path
from typing import Any

EXIT_USAGE = 2
MODEL_DIR = "model"


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _guarded(func: Any) -> Any:
    """Turn the errors a user can act on into one line and exit status 2."""

    def run(args: argparse.Namespace) -> int:
        from fringescan.processing.session import SessionError

        try:
            return int(func(args) or 0)
        except (SessionError, FileNotFoundError, ValueError, OSError, KeyError) as exc:
            return _fail(str(exc).strip("'\""))

    run.__name__ = func.__name__
    run.__doc__ = func.__doc__
    return run


def _progress(desc: str, quiet: bool) -> Any:
    from fringescan.app.cli import TqdmProgress

    return TqdmProgress(desc, disable=quiet)


def _load_views(session: Any) -> tuple[list, list[float], list[int]]:
    from fringescan.processing.registration import read_session_views

    d = read_session_views(session)
    return d["clouds"], d["angles_deg"], d["views"]


def cmd_stitch(args: argparse.Namespace) -> int:
    """Register the views of a session and write model/registration.json."""

    import numpy as np

    from fringescan.processing.registration import register_views, turntable_poses
    from fringescan.processing.session import Session, atomic_write_text

    session = Session.open(args.session)
    calib = session.calibration
    views, angles, indices = _load_views(session)
    if len(views) < 2:
        return _fail(f"{args.session} has {len(views)} view(s); stitching needs at least two")
    if calib.turntable_axis_point is None or calib.turntable_axis_direction is None:
        # Views placed by hand: no prior; every view's check fails and FPFH + RANSAC
        # global registration against its predecessor seeds the same refinement.
        print("no turntable axis in the calibration: registering the views globally "
              "(FPFH + RANSAC), in the order they were captured")
        prior = np.repeat(np.eye(4)[None], len(views), axis=0)
    else:
        prior = turntable_poses(angles, calib.turntable_axis_point,
                                calib.turntable_axis_direction)
    bar = _progress(f"stitch {Path(args.session).name}", args.quiet)
    t0 = time.time()
    result = register_views(views, prior, voxel_mm=args.voxel_mm, min_fitness=args.min_fitness,
                            method="colored" if args.colored else "point_to_plane",
                            rng=args.seed, progress=bar)
    bar.close()
    doc = result.to_dict()
    doc["views"] = indices
    doc["angles_deg"] = angles
    out = Path(args.session) / MODEL_DIR / "registration.json"
    atomic_write_text(out, json.dumps(doc, indent=1, default=float))
    for idx, d in zip(indices, result.diagnostics, strict=True):
        res = "-" if d["residual_mm"] is None else f"{d['residual_mm']:.3f} mm"
        flag = f"  RESCAN: {d['reason']}" if d["rescan"] else ""
        print(f"view {idx}: start {d['initialisation']}, residual {res}, correction "
              f"{d['correction_deg']:.3f} deg / {d['correction_mm']:.3f} mm{flag}")
    if result.loop_closure_deg is not None:
        print(f"loop closure before optimisation: {result.loop_closure_deg:.4f} deg, "
              f"{result.loop_closure_mm:.4f} mm")
    print(f"registered {len(views)} views in {time.time() - t0:.1f} s -> {out}")
    rescan = [i for i, d in zip(indices, result.diagnostics, strict=True) if d["rescan"]]
    if rescan:
        print(f"views to rescan: {rescan}", file=sys.stderr)
    return 0


def _registration(session_path: str) -> dict:
    path = Path(session_path) / MODEL_DIR / "registration.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; run `fringescan stitch {session_path}` "
                                "first")
    return json.loads(path.read_text())


def cmd_mesh(args: argparse.Namespace) -> int:
    """Fuse the registered views into a watertight mesh (model/mesh.ply)."""
    import numpy as np

    from fringescan.processing.export import ply_bytes
    from fringescan.processing.meshing import (
        blend_vertex_colors,
        decimate_mesh,
        fuse_views,
        mesh_properties,
        poisson_mesh,
        smooth_mesh,
    )
    from fringescan.processing.session import Session, atomic_write_bytes, atomic_write_text

    session = Session.open(args.session)
    reg = _registration(args.session)
    views, _, indices = _load_views(session)
    if indices != reg["views"]:
        return _fail("the views changed since `fringescan stitch`; run it again")
    poses = np.asarray(reg["poses"])
    merged = [d["merged"] for d in reg["diagnostics"]]
    t0 = time.time()
    pts, nrm, _ = fuse_views(views, poses, merged)
    mesh, _ = poisson_mesh(pts, nrm, depth=args.depth, density_quantile=args.trim,
                           voxel_mm=args.voxel_mm)
    if args.smooth:
        mesh = smooth_mesh(mesh, args.smooth)
    if args.triangles:
        mesh = decimate_mesh(mesh, args.triangles)
    if all(v.colors is not None for v in views):
        col = blend_vertex_colors(mesh.vertices, views, poses, merged=merged,
                                  radius_mm=2.0 * args.voxel_mm)
        mesh.vertex_colors = np.nan_to_num(col, nan=0.5)
    out = Path(args.session) / MODEL_DIR / "mesh.ply"
    atomic_write_bytes(out, ply_bytes(mesh))
    props = mesh_properties(mesh)
    props["parameters"] = {"depth": args.depth, "trim": args.trim, "voxel_mm": args.voxel_mm,
                           "smooth": args.smooth, "triangles": args.triangles}
    atomic_write_text(out.with_suffix(".json"), json.dumps(props, indent=1))
    print(f"mesh: {props['triangles']} triangles, watertight {props['watertight']}, area "
          f"{props['area_mm2']:.0f} mm^2, volume {props['volume_mm3']:.0f} mm^3 "
          f"({time.time() - t0:.1f} s) -> {out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export model/mesh.ply as STL, PLY, OBJ, GLB or STEP with a provenance sidecar."""
    import numpy as np

    from fringescan.processing.export import export_mesh, file_sha256
    from fringescan.processing.meshing import Mesh, decimate_mesh
    from fringescan.processing.session import Session

    session = Session.open(args.session)
    src = Path(args.session) / MODEL_DIR / "mesh.ply"
    if not src.is_file():
        return _fail(f"{src} is missing; run `fringescan mesh {args.session}` first")
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(src))
    mesh = Mesh.from_open3d(m)
    if args.format == "step":
        mesh = decimate_mesh(mesh, args.step_triangles)
    out = Path(args.output) if args.output else src.with_suffix("." + args.format)
    reg = _registration(args.session)
    mesh_info = src.with_suffix(".json")
    params = {"registration": reg.get("parameters"),
              "mesh": json.loads(mesh_info.read_text()).get("parameters")
              if mesh_info.is_file() else None,
              "export": {"format": args.format, "step_triangles": args.step_triangles,
                         "texture_size_px": args.texture_size}}
    hashes = {}
    for v in session.views:
        for i in range(len(v.get("frames", []))):
            p = session.frame_path(v["index"], i)
            if p.is_file():
                hashes[str(p.relative_to(session.root))] = file_sha256(p)
    texture = args.texture_size > 0
    if texture and args.format not in ("obj", "glb"):
        return _fail(f"--texture-size applies to OBJ and GLB only, not {args.format}")
    if texture and mesh.vertex_colors is None:
        return _fail(f"{src} has no vertex colours to bake into a texture; rerun "
                     "`fringescan mesh` on views with colour, or drop --texture-size")
    files = export_mesh(out, mesh, args.format, texture=texture,
                        texture_size_px=args.texture_size or 2048, provenance={
        "parameters": params, "calibration": session.calibration.to_dict(),
        "frame_hashes": hashes, "extra": {"poses": reg.get("poses"),
                                          "views": reg.get("views")}})
    print(f"wrote {', '.join(str(f) for f in files)} ({len(mesh.triangles)} triangles, mm; "
          f"{int(np.sum([1 for _ in hashes]))} frame hashes)")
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
                    "per-vertex colour blended across views. Writes SESSION/model/mesh.ply "
                    "(mm).")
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
                   help="output file (default: SESSION/model/mesh.FORMAT)")
    e.add_argument("--step-triangles", type=int, default=5000,
                   help="STEP: decimate to this many triangles first (default 5000)")
    e.add_argument("--texture-size", type=int, default=0, metavar="PX",
                   help="OBJ/GLB: bake the vertex colours into a PX x PX texture atlas "
                        "(UVs + PNG) instead of vertex colours (default 0: vertex colours)")
    e.set_defaults(func=_guarded(cmd_export))
