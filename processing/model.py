"""A session's model: stitch the processed views, fuse them into a mesh, texture and export it.

The steps after ``fringescan process``, as plain functions taking a progress
object, shared by the command line (``fringescan stitch``, ``mesh``,
``export``) and the window's session panel (which runs them in a worker
process). Everything lands in ``SESSION/model/``:

- ``registration.json``: poses (view -> object frame of view 0), per-view
  diagnostics, loop closure (:func:`stitch_session`);
- ``mesh.ply`` + ``mesh.json``: the watertight fused mesh with blended vertex
  colours and its properties (:func:`mesh_session`);
- ``textured/mesh.obj`` + ``.mtl`` + ``.png`` (+ ``.npz``: vertices,
  triangles and UVs as arrays, what the viewport loads): a decimated copy
  with a texture atlas (:func:`texture_session`);
- any export (:func:`export_session_mesh`) with its provenance sidecar.

Lengths are mm, angles degrees where the name says ``_deg``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fringescan.processing.progress import Progress, SubProgress, check_cancelled, ensure_progress

__all__ = ["MODEL_DIR", "STEP_DEFAULT_TRIANGLES", "TEXTURED_MESH", "build_model",
           "export_session_mesh", "mesh_session", "object_transform",
           "model_paths", "registration_document", "stitch_session", "texture_session"]

MODEL_DIR = "model"
TEXTURED_MESH = "textured/mesh.obj"


def mesh_record(report: Mapping[str, Any], parameters: dict, edit_info: dict | None) -> dict:
    """How a fused mesh was made, as ``mesh.json`` records it (``fringescan mesh`` and the
    graph's ``mesh.poisson`` + ``session.save_model`` alike).

    Parameters
    ----------
    report : mapping
        :func:`~fringescan.processing.meshing.poisson_mesh`'s report (``tolerance_mm``,
        ``holes_filled``, ``open_holes``, ``inner_shells_removed``).
    parameters : dict
        The meshing parameters (depth, trim, voxel_mm, smooth, triangles).
    edit_info : dict or None
        ``{"edits", "kept_points", "fused_points"}`` when the session's edits applied.

    Returns
    -------
    dict
        ``parameters``, ``edits``, the hole report, ``units``, ``frame`` and
        ``watertight_check`` entries.
    """
    return {
        "parameters": dict(parameters),
        "edits": edit_info,
        "measured_tolerance_mm": report["tolerance_mm"],
        "holes_filled_triangles": report["holes_filled"],
        "open_holes": report["open_holes"],
        "inner_shells_removed": report["inner_shells_removed"],
        "units": "mm",
        "frame": "registration frame (view 0's camera frame); exports default to the "
                 "object frame",
        "watertight_check": ("every edge shared by exactly two triangles after merging "
                             "vertices within 1e-8 mm (as trimesh's is_watertight)"),
    }


def model_paths(session_path: str | os.PathLike) -> dict[str, Path]:
    """Where the model files of a session live.

    Examples
    --------
    >>> sorted(model_paths("s"))
    ['mesh', 'mesh_info', 'registration', 'textured']
    >>> model_paths("s")["textured"].as_posix()
    's/model/textured/mesh.obj'
    """
    root = Path(session_path) / MODEL_DIR
    return {"registration": root / "registration.json", "mesh": root / "mesh.ply",
            "mesh_info": root / "mesh.json", "textured": root / TEXTURED_MESH}


def registration_document(session_path: str | os.PathLike) -> dict:
    """``model/registration.json`` of a session (FileNotFoundError naming the command)."""
    path = model_paths(session_path)["registration"]
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; run `fringescan stitch {session_path}` "
                                "first")
    return json.loads(path.read_text(encoding="utf-8"))


def stitch_session(session_path: str | os.PathLike, *, voxel_mm: float = 1.0,
                   min_fitness: float = 0.3, colored: bool = False, seed: int = 0,
                   progress: Progress | None = None) -> dict:
    """Register the views of a session; writes ``model/registration.json``.

    Every pair of views is tried (from the priors where two views share one,
    by global registration otherwise), the pose graph is checked for
    consistency around its cycles and optimised
    (:func:`~fringescan.processing.registration.register_views`). The priors
    come from the manifest (:func:`~fringescan.processing.registration.read_session_views`):
    ``pose`` of a view, else ``angle_deg`` with its pass's turntable axis,
    else none.

    Parameters
    ----------
    session_path : path
        A session whose views have ``results/points.ply``, or a session of
        point clouds (views with ``"cloud"``).
    voxel_mm : float
        ICP sampling, mm (about twice the point spacing).
    min_fitness : float
        Least overlap for ICP from a prior to pass its check without a
        global registration being tried.
    colored : bool
        Coloured ICP (the fringe background as texture) instead of point-to-plane.
    seed : int
        Seed of the global registration.
    progress : Progress, optional

    Returns
    -------
    dict
        The registration document as written (``poses``, ``diagnostics`` with
        ``merged``, ``warnings``, ``rescan`` and ``reason``, ``edges``,
        ``rejected_edges``, ``loop_closure_deg`` ..., ``views``,
        ``angles_deg``, ``passes``, ``groups``) plus ``"global_start": True``
        when no view had a prior (every pair from global registration).

    Raises
    ------
    ValueError
        Fewer than two processed views, or fewer than two that could be
        registered together (naming each view left out and why; nothing is
        written).
    FileNotFoundError
        Views without a point cloud (naming ``fringescan process``).
    Cancelled
        When the progress object asks to stop (nothing is written).
    """
    from fringescan.processing.registration import read_session_views, register_views
    from fringescan.processing.session import Session, atomic_write_text

    progress = ensure_progress(progress)
    session = Session.open(session_path)
    progress.update(0.0, "reading the view clouds")
    d = read_session_views(session)
    views, angles, indices = d["clouds"], d["angles_deg"], d["views"]
    if len(views) < 2:
        raise ValueError(f"{session_path} has {len(views)} processed view(s); stitching "
                         "needs at least two")
    global_start = all(p is None for p in d["priors"])
    result = register_views(views, d["priors"], groups=d["groups"], voxel_mm=voxel_mm,
                            min_fitness=min_fitness,
                            method="colored" if colored else "point_to_plane", rng=seed,
                            progress=SubProgress(progress, 0.02, 1.0))
    merged = [x["merged"] for x in result.diagnostics]
    if sum(merged) < 2:
        raise ValueError("no two views of " + f"{session_path} could be registered together: "
                         + "; ".join(x["reason"] for x in result.diagnostics if x["reason"]))
    doc = result.to_dict()
    doc["views"] = indices
    doc["angles_deg"] = angles
    doc["passes"] = d["passes"]
    doc["groups"] = d["groups"]
    out = model_paths(session_path)["registration"]
    atomic_write_text(out, json.dumps(doc, indent=1, default=float))
    progress.update(1.0, f"registered {sum(merged)} of {len(views)} views")
    return {**json.loads(json.dumps(doc, default=float)), "global_start": global_start}


MAX_FILLED_SHARE = 0.5  # a model more invented than measured is refused, not written


def mesh_session(session_path: str | os.PathLike, *, depth: int = 8, trim: float = 0.02,
                 voxel_mm: float = 0.5, smooth: int = 0, triangles: int = 0,
                 colour_white: float | None = 0.95,
                 max_filled_share: float = MAX_FILLED_SHARE,
                 progress: Progress | None = None) -> dict:
    """Fuse the registered views into a watertight mesh; writes ``model/mesh.ply`` and ``.json``.

    Screened Poisson reconstruction, density trimming, hole filling, optional
    Taubin smoothing and decimation, per-vertex colour blended across views
    and stretched by one gain (:func:`~fringescan.processing.meshing.stretch_colours`).

    Parameters
    ----------
    session_path : path
        After :func:`stitch_session`.
    depth : int
        Octree depth (8: cell = 1.1 x object size / 256).
    trim : float
        Density quantile trimmed away.
    voxel_mm : float
        Point sampling before meshing, mm.
    smooth : int
        Taubin smoothing iterations (0: none).
    triangles : int
        Triangle budget (0: no decimation).
    colour_white : float or None
        The 99th percentile of the seen vertices' colours is scaled to this
        (default 0.95; the fringe background alone is about 0.3 of full
        scale); None keeps the background as a fraction of full scale.
        Unseen vertices are grey 0.5 either way.
    max_filled_share : float
        A mesh with a larger share of its area filled rather than measured is
        refused (default :data:`MAX_FILLED_SHARE`; 1 accepts any, e.g. a
        deliberately partial scan).
    progress : Progress, optional

    The session's edits (``model/edits.json``: crop box, lasso, plane cut,
    :mod:`~fringescan.processing.cloud_edit`) are applied to the fused points
    before meshing.

    Returns
    -------
    dict
        :func:`~fringescan.processing.meshing.mesh_properties` (triangles,
        watertight, components, area_mm2, volume_mm3, ...) plus
        ``parameters``, ``colour_gain`` (the colours divided by it are the
        background as a fraction of the camera's full scale), the honest-surface
        figures of :func:`~fringescan.processing.meshing.filled_report`
        (``filled_area_mm2``, ``filled_share``, ...), ``measured_tolerance_mm``,
        ``open_holes`` (left open: too large to fill without a non-manifold
        edge), ``inner_shells_removed``, ``units`` and ``frame``.

    Raises
    ------
    FileNotFoundError
        No registration yet.
    ValueError
        The views changed since the registration, or more than half of the
        surface is filled rather than measured (nothing is written).
    Cancelled
        Checked between the steps (nothing is written).
    """
    from fringescan.processing.export import ply_bytes
    from fringescan.processing.meshing import (
        blend_vertex_colors,
        decimate_components,
        filled_report,
        flag_filled,
        fuse_views,
        mesh_properties,
        poisson_mesh,
        smooth_mesh,
        stretch_colours,
    )
    from fringescan.processing.registration import read_session_views
    from fringescan.processing.session import atomic_write_bytes, atomic_write_text

    progress = ensure_progress(progress)
    reg = registration_document(session_path)
    progress.update(0.0, "reading the view clouds")
    d = read_session_views(session_path)
    views, indices = d["clouds"], d["views"]
    if indices != reg["views"]:
        raise ValueError("the views changed since the registration; stitch again "
                         f"(`fringescan stitch {session_path}`)")
    poses = np.asarray(reg["poses"])
    merged = [x["merged"] for x in reg["diagnostics"]]
    check_cancelled(progress)
    progress.update(0.1, "fusing the views")
    pts, nrm, _ = fuse_views(views, poses, merged)
    from fringescan.processing.cloud_edit import apply_edits, load_edits

    edits = load_edits(session_path)
    edit_info = None
    if edits:
        keep = apply_edits(pts, edits)
        edit_info = {"edits": len(edits), "kept_points": int(keep.sum()),
                     "fused_points": int(len(pts))}
        if keep.sum() < 100:
            raise ValueError(f"the {len(edits)} edits of model/edits.json keep "
                             f"{int(keep.sum())} of {len(pts)} points: nothing to mesh "
                             f"(`fringescan edit {session_path}` lists them, --undo/--clear)")
        pts, nrm = pts[keep], nrm[keep]
        progress.update(0.12, f"edits applied: {int(keep.sum())} of {keep.size} points kept")
    check_cancelled(progress)
    progress.update(0.15, f"Poisson reconstruction of {len(pts)} points (depth {depth})")
    mesh, _, report = poisson_mesh(pts, nrm, depth=depth, density_quantile=trim,
                                   voxel_mm=voxel_mm, return_report=True)
    check_cancelled(progress)
    if smooth:
        progress.update(0.7, f"smoothing ({smooth} iterations)")
        mesh = smooth_mesh(mesh, smooth)
    if triangles:
        progress.update(0.75, f"decimating to {triangles} triangles")
        mesh = decimate_components(mesh, triangles)
    if smooth or triangles:  # the vertices moved: measure their distances again
        mesh = flag_filled(mesh, pts, tolerance_mm=report["tolerance_mm"])
    check_cancelled(progress)
    gain = None
    if all(v.colors is not None for v in views):
        progress.update(0.8, "blending the views' colours")
        col = blend_vertex_colors(mesh.vertices, views, poses, merged=merged,
                                  radius_mm=2.0 * voxel_mm)
        gain = 1.0
        if colour_white is not None:
            col, gain = stretch_colours(col, white=colour_white)
        mesh.vertex_colors = np.nan_to_num(col, nan=0.5)
    paths = model_paths(session_path)
    data = ply_bytes(mesh)
    props = mesh_properties(mesh)
    record = mesh_record(report, {"depth": depth, "trim": trim, "voxel_mm": voxel_mm,
                                  "smooth": smooth, "triangles": triangles}, edit_info)
    record["parameters"].update(colour_white=colour_white, max_filled_share=max_filled_share)
    props.update(record)
    props["colour_gain"] = gain
    props.update(filled_report(mesh))
    if props["filled_share"] > max_filled_share:
        raise ValueError(
            f"{props['filled_share']:.0%} of the mesh surface ({props['filled_area_mm2']:.0f} "
            f"of {props['area_mm2']:.0f} mm^2) lies farther than "
            f"{report['tolerance_mm']:.2f} mm from every measured point: the views do not "
            "cover the object (scan more views, or check that the registration merged them; "
            "--max-filled-share 1 meshes a deliberately partial scan); nothing was written")
    # mesh.json names the mesh it describes: a reader can tell a torn pair.
    props["mesh_sha256"] = hashlib.sha256(data).hexdigest()
    from fringescan.processing.transaction import Transaction

    with Transaction(paths["mesh"].parent) as tx:  # the pair appears together or not at all
        atomic_write_bytes(tx.stage(paths["mesh"]), data)
        atomic_write_text(tx.stage(paths["mesh_info"]), json.dumps(props, indent=1))
    progress.update(1.0, f"mesh: {props['triangles']} triangles")
    return props


def check_model(session_path: str | os.PathLike) -> list[Path]:
    """Repair an interrupted model write and refuse a torn mesh/metadata pair.

    Rolls forward (or cleans up) the interrupted transactions of ``model/``
    (:func:`~fringescan.processing.transaction.recover`) and checks that
    ``mesh.json`` describes ``mesh.ply`` (its ``mesh_sha256``). Returns the files
    a repair completed.

    Raises
    ------
    ValueError
        ``mesh.json`` belongs to another mesh (written apart by an older
        fringescan and interrupted): mesh again.
    """
    from fringescan.processing.transaction import recover

    paths = model_paths(session_path)
    repaired = recover(paths["mesh"].parent)
    mesh, info = paths["mesh"], paths["mesh_info"]
    if mesh.is_file() and info.is_file():
        want = json.loads(info.read_text(encoding="utf-8")).get("mesh_sha256")
        if want is not None and want != hashlib.sha256(mesh.read_bytes()).hexdigest():
            raise ValueError(f"{info.name} does not describe {mesh.name} (a write was "
                             f"interrupted): run `fringescan mesh {session_path}` again")
    return repaired


def _read_mesh(session_path: str | os.PathLike) -> Any:
    from fringescan.processing.export import read_ply_mesh

    src = model_paths(session_path)["mesh"]
    check_model(session_path)
    if not src.is_file():
        raise FileNotFoundError(f"{src} is missing; run `fringescan mesh {session_path}` first")
    return read_ply_mesh(src)  # keeps the measured/filled flags


def _object_axis(session_path: str | os.PathLike, reg: dict) -> tuple[Any, Any, str] | None:
    """The turntable axis in the registration frame: ``(point, direction, source)`` or None.

    The axis of the first pass that has one (the manifest's ``passes`` entry,
    else the calibration's), carried into the registration frame by the
    registered poses of that pass's merged views (the axis is fixed in the
    camera frame of each of them) and averaged over them."""
    from fringescan.processing.session import Session

    session = Session.open(session_path)
    calib_axis = None
    try:
        cal = session.calibration
        if cal.turntable_axis_point is not None and cal.turntable_axis_direction is not None:
            calib_axis = (np.asarray(cal.turntable_axis_point, dtype=np.float64),
                          np.asarray(cal.turntable_axis_direction, dtype=np.float64))
    except (OSError, ValueError, KeyError):  # a point-cloud session may have no calibration
        calib_axis = None
    axes: dict[int, Any] = {}
    for p in session.manifest.get("passes") or []:
        if p.get("axis_point") is not None and p.get("axis_direction") is not None:
            axes[int(p["pass"])] = (np.asarray(p["axis_point"], dtype=np.float64),
                                    np.asarray(p["axis_direction"], dtype=np.float64))
        elif "axis" in p and p["axis"] is None:
            axes[int(p["pass"])] = None
    passes = reg.get("passes") or [0] * len(reg["views"])
    angles = reg.get("angles_deg") or [None] * len(reg["views"])
    poses = np.asarray(reg["poses"], dtype=np.float64)
    for want in sorted(set(passes)):
        axis = axes.get(want, calib_axis)
        if axis is None:
            continue
        rows = [i for i, (p, a, d) in enumerate(zip(passes, angles, reg["diagnostics"],
                                                    strict=True))
                if p == want and a is not None and d["merged"]]
        if not rows:
            continue
        c = np.mean([poses[i, :3, :3] @ axis[0] + poses[i, :3, 3] for i in rows], axis=0)
        d = np.sum([poses[i, :3, :3] @ axis[1] for i in rows], axis=0)
        src = "pass axis" if want in axes else "calibration"
        return c, d / np.linalg.norm(d), f"turntable axis of pass {want} ({src})"
    return None


def object_transform(session_path: str | os.PathLike, mesh: Any,
                     frame: str = "object") -> dict:
    """The transform of an export's frame and its description (what the sidecar states).

    Parameters
    ----------
    session_path : path
    mesh : Mesh
        The session's mesh in the registration frame (view 0's camera frame).
    frame : {"object", "camera"}
        ``"object"``: +Z along the turntable axis (upwards), origin on the
        axis, the lowest measured vertex at z = 0 (a vertex flagged measured:
        within the measured tolerance of a measured point); without a known axis (a
        session of point clouds, no calibration), +Z is the reference view's
        camera up (-y) through the centroid of the measured surface, and the
        description says so. ``"camera"``: view 0's camera frame unchanged.

    Returns
    -------
    dict
        ``name``, ``transform`` (4, 4) list (``X_file = T X_view0``),
        ``units`` ("mm"), ``axis`` (how +Z was chosen) and ``description``.
    """
    from fringescan.processing.export import object_frame

    if frame not in ("object", "camera"):
        raise ValueError(f"unknown frame '{frame}': use object or camera")
    if frame == "camera":
        return {"name": "camera", "units": "mm", "transform": np.eye(4).tolist(), "axis": None,
                "description": "view 0's camera frame (x right, y down, z along the optical "
                               "axis), mm"}
    base = mesh.vertices if mesh.vertex_filled is None or mesh.vertex_filled.all() \
        else mesh.vertices[~mesh.vertex_filled]
    found = _object_axis(session_path, registration_document(session_path))
    if found is None:
        c, d = base.mean(axis=0), np.array([0.0, -1.0, 0.0])
        how = ("no turntable axis is known (no calibrated axis for any pass): fallback, +Z "
               "is view 0's camera up (-y) through the centroid of the measured surface")
    else:
        c, d, how = found
    T = object_frame(mesh.vertices, c, d, base_vertices=base)
    return {"name": "object", "units": "mm", "transform": T.tolist(), "axis": how,
            "description": "+Z along the turntable axis (up), origin on the axis, the lowest "
                           "measured vertex at z = 0, mm" if found is not None else
                           "fallback object frame: " + how + "; lowest measured vertex at z = 0"}


STEP_DEFAULT_TRIANGLES = 20000  # one B-rep face each: ~10 s to write, light enough for CAD


def _provenance(session_path: str | os.PathLike, export_params: dict) -> dict:
    from fringescan.processing.export import file_sha256
    from fringescan.processing.session import Session

    session = Session.open(session_path)
    reg = registration_document(session_path)
    info = model_paths(session_path)["mesh_info"]
    params = {"registration": reg.get("parameters"),
              "mesh": json.loads(info.read_text()).get("parameters") if info.is_file() else None,
              "export": export_params}
    hashes = {}
    for v in session.views:
        for i in range(len(v.get("frames", []))):
            p = session.frame_path(v["index"], i)
            if p.is_file():
                hashes[str(p.relative_to(session.root))] = file_sha256(p)
    try:
        calibration = session.calibration.to_dict()
    except (OSError, ValueError, KeyError):  # a point-cloud session may have none
        calibration = None
    return {"parameters": params, "calibration": calibration,
            "frame_hashes": hashes, "extra": {"units": "mm", "poses": reg.get("poses"),
                                              "views": reg.get("views")}}


def export_session_mesh(session_path: str | os.PathLike, fmt: str,
                        output: str | os.PathLike | None = None, *,
                        triangles: int | str | None = None, frame: str = "object",
                        step_triangles: int | None = None,
                        texture_size_px: int = 0) -> list[Path]:
    """Write ``model/mesh.ply`` as STL, PLY, OBJ, GLB or STEP with a provenance sidecar.

    Parameters
    ----------
    session_path : path
        After :func:`mesh_session`.
    fmt : {"stl", "ply", "obj", "glb", "step"}
    output : path, optional
        Default ``model/mesh.<fmt>`` (``model/mesh_export.ply`` for PLY: the model's
        own ``mesh.ply`` is an input). Refused inside the session's frames, results,
        manifest or calibration, and over the model's mesh, metadata and registration.
    triangles : int or "full", optional
        Resolution written: decimate to this many triangles (each component
        keeps its share) or ``"full"``/0 for every triangle. Default: every
        triangle, except STEP (one B-rep face per triangle):
        :data:`STEP_DEFAULT_TRIANGLES`. The sidecar states what was written.
    frame : {"object", "camera"}
        Coordinates of the file (:func:`object_transform`): the object frame
        by default; GLB additionally turns +Z up into glTF's +Y up.
    step_triangles : int, optional
        Older name of ``triangles`` (STEP only).
    texture_size_px : int
        OBJ/GLB: bake the vertex colours into a square texture atlas of this
        side (0: vertex colours).

    Returns
    -------
    list of Path
        Files written, the sidecar last. The sidecar's ``extra`` holds
        ``units``, ``frame`` (name, transform, how the axis was found),
        ``resolution`` (triangles in the mesh and written), ``filled``
        (filled area and share) and, for STEP, ``step_check`` (volume and
        area read back).

    Raises
    ------
    FileNotFoundError
        No mesh (or registration) yet.
    ValueError
        A texture for another format than OBJ/GLB, a mesh without colours, a
        bad resolution or frame, a decimation that opens the surface (STEP),
        or a STEP file whose read-back volume or area differs from the mesh
        by more than 0.1 % (naming both numbers; nothing is written).
    """
    from fringescan.processing.export import FORMATS, GLTF_FROM_Z_UP, export_mesh, transform_mesh
    from fringescan.processing.meshing import decimate_components, filled_report, mesh_properties

    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format '{fmt}': use one of {', '.join(FORMATS)}")
    texture = int(texture_size_px) > 0
    if texture and fmt not in ("obj", "glb"):
        raise ValueError(f"a texture size applies to OBJ and GLB only, not {fmt}")
    if triangles is None and step_triangles is not None and fmt == "step":
        triangles = step_triangles
    if isinstance(triangles, str):
        if triangles.strip().lower() == "full":
            triangles = 0
        else:
            try:
                triangles = int(triangles)
            except ValueError:
                raise ValueError(f"--triangles must be a number of triangles or 'full', got "
                                 f"'{triangles}'") from None
    if triangles is None:
        triangles = STEP_DEFAULT_TRIANGLES if fmt == "step" else 0
    if triangles != 0 and int(triangles) < 4:
        raise ValueError(f"--triangles must be at least 4 (or 'full'), got {triangles}")
    paths = model_paths(session_path)
    # Beside the mesh under its own name; a PLY export must not replace the model's mesh.
    default = paths["mesh"].with_name("mesh_export.ply" if fmt == "ply" else f"mesh.{fmt}")
    out = Path(output) if output else default
    from fringescan.processing.locking import check_output_path

    check_output_path(session_path, out, inputs=[paths["mesh"], paths["mesh_info"],
                                                 paths["registration"]])
    mesh = _read_mesh(session_path)
    if texture and mesh.vertex_colors is None:
        raise ValueError(f"{model_paths(session_path)['mesh']} has no vertex colours to bake "
                         "into a texture; mesh views with colour, or export without a texture")
    n_mesh = len(mesh.triangles)
    if triangles and n_mesh > int(triangles):
        mesh = decimate_components(mesh, int(triangles))
        if fmt == "step" and not mesh_properties(mesh)["watertight"]:
            raise ValueError(f"decimating the mesh to {triangles} triangles opened its surface, "
                             "which STEP needs closed; export with more triangles or "
                             "--triangles full")
    frame_doc = object_transform(session_path, mesh, frame)
    T = np.asarray(frame_doc["transform"])
    if fmt == "glb":
        T = GLTF_FROM_Z_UP @ T if frame == "object" else T
        frame_doc["gltf"] = ("glTF axes: +Y up (the object's +Z), units metres"
                             if frame == "object" else "camera frame, units metres")
    mesh = transform_mesh(mesh, T)
    resolution = {"triangles_in_mesh": n_mesh, "triangles_written": len(mesh.triangles),
                  "requested": "full" if not triangles else int(triangles),
                  "default_used": triangles == STEP_DEFAULT_TRIANGLES and fmt == "step"}
    prov = _provenance(session_path, {"format": fmt, "triangles": resolution["requested"],
                                      "frame": frame,
                                      "texture_size_px": int(texture_size_px)})
    fr = filled_report(mesh)
    prov["extra"].update(frame=frame_doc, resolution=resolution, filled=fr,
                         attributes={"ply": "vertex filled (uchar), distance_mm (float); face "
                                            "filled (uchar)",
                                     "obj": "material fringescan_filled for filled triangles",
                                     "glb": "second primitive, material fringescan_filled",
                                     "stl": "none (STL has no attributes)",
                                     "step": "none (one solid per component)"}[fmt])
    return export_mesh(out, mesh, fmt, texture=texture,
                       texture_size_px=int(texture_size_px) or 2048, provenance=prov)


def texture_session(session_path: str | os.PathLike, *, triangles: int = 50000,
                    texture_size_px: int = 2048,
                    progress: Progress | None = None) -> list[Path]:
    """A decimated, texture-mapped copy of the mesh for viewing: ``model/textured/mesh.obj``.

    The viewport draws this (an OBJ with UVs, its MTL and PNG atlas) instead
    of the full mesh: at 50,000 triangles a software-rendered frame stays
    interactive, and the 2048 px atlas keeps the fringe-background texture.

    Parameters
    ----------
    session_path : path
        After :func:`mesh_session`.
    triangles : int
        Triangle budget of the copy (0: keep every triangle).
    texture_size_px : int
        Side of the texture atlas, pixels.
    progress : Progress, optional

    Returns
    -------
    list of Path
        The OBJ, MTL, PNG, the NPZ of its arrays and the provenance sidecar.

    Raises
    ------
    FileNotFoundError
        No mesh yet.
    ValueError
        A mesh without vertex colours.
    """
    import io

    from fringescan.processing.export import export_mesh
    from fringescan.processing.meshing import decimate_mesh, texture_atlas
    from fringescan.processing.session import atomic_write_bytes

    progress = ensure_progress(progress)
    mesh = _read_mesh(session_path)
    if mesh.vertex_colors is None:
        raise ValueError(f"{model_paths(session_path)['mesh']} has no vertex colours to "
                         "texture")
    if triangles and len(mesh.triangles) > triangles:
        progress.update(0.0, f"decimating {len(mesh.triangles)} to {triangles} triangles")
        mesh = decimate_mesh(mesh, triangles)
    check_cancelled(progress)
    progress.update(0.4, f"texture atlas {texture_size_px} px")
    atlas = texture_atlas(mesh, size_px=texture_size_px)
    check_cancelled(progress)
    out = model_paths(session_path)["textured"]
    out.parent.mkdir(parents=True, exist_ok=True)
    files = export_mesh(out, mesh, "obj", texture=True, texture_size_px=texture_size_px,
                        atlas=atlas, provenance=_provenance(session_path, {
                            "format": "obj", "texture_size_px": texture_size_px,
                            "triangles": triangles, "purpose": "viewing"}))
    buf = io.BytesIO()
    extra = {}
    if mesh.triangle_filled is not None and len(mesh.triangle_filled) == len(atlas.triangles):
        extra["triangle_filled"] = mesh.triangle_filled.astype(bool)  # the viewer marks them
    np.savez(buf, vertices=atlas.vertices.astype(np.float32),
             triangles=atlas.triangles.astype(np.int32), uvs=atlas.uvs.astype(np.float32),
             **extra)
    npz = out.with_suffix(".npz")
    atomic_write_bytes(npz, buf.getvalue())
    progress.update(1.0, f"textured mesh: {len(mesh.triangles)} triangles")
    return [*files[:-1], npz, files[-1]]


def build_model(session_path: str | os.PathLike, *, stitch: dict | None = None,
                mesh: dict | None = None, texture: dict | None = None,
                progress: Progress | None = None) -> dict:
    """Stitch, mesh and texture a processed session in one go (what the window's button does).

    Parameters
    ----------
    session_path : path
    stitch, mesh, texture : dict, optional
        Keyword arguments of :func:`stitch_session`, :func:`mesh_session` and
        :func:`texture_session`.
    progress : Progress, optional
        Registration 0-40 %, meshing 40-80 %, texture 80-100 %.

    Returns
    -------
    dict
        ``registration`` (as :func:`stitch_session`), ``mesh`` (properties),
        ``textured`` (the OBJ path), ``rescan`` (views the registration flagged).
    """
    progress = ensure_progress(progress)
    reg = stitch_session(session_path, progress=SubProgress(progress, 0.0, 0.4, "stitch: "),
                         **(stitch or {}))
    props = mesh_session(session_path, progress=SubProgress(progress, 0.4, 0.8, "mesh: "),
                         **(mesh or {}))
    files = texture_session(session_path, progress=SubProgress(progress, 0.8, 1.0, "texture: "),
                            **(texture or {}))
    rescan = [int(v) for v, d in zip(reg["views"], reg["diagnostics"], strict=True)
              if d["rescan"]]
    progress.update(1.0, f"model: {props['triangles']} triangles from {len(reg['views'])} views")
    return {"registration": reg, "mesh": props, "textured": os.fspath(files[0]),
            "rescan": rescan}
