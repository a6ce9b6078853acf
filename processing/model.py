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
from pathlib import Path
from typing import Any

import numpy as np

from fringescan.processing.progress import Progress, SubProgress, check_cancelled, ensure_progress

__all__ = ["MODEL_DIR", "TEXTURED_MESH", "build_model", "export_session_mesh", "mesh_session",
           "model_paths", "registration_document", "stitch_session", "texture_session"]

MODEL_DIR = "model"
TEXTURED_MESH = "textured/mesh.obj"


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
    """Register the views of a processed session; writes ``model/registration.json``.

    Parameters
    ----------
    session_path : path
        A session whose views have ``results/points.ply``.
    voxel_mm : float
        ICP sampling, mm (about twice the point spacing).
    min_fitness : float
        Least overlap of neighbouring views (fraction of points).
    colored : bool
        Coloured ICP (the fringe background as texture) instead of point-to-plane.
    seed : int
        Seed of the global registration.
    progress : Progress, optional

    Returns
    -------
    dict
        The registration document as written (``poses``, ``diagnostics`` with
        ``rescan`` flags, ``loop_closure_deg`` ..., ``views``, ``angles_deg``)
        plus ``"global_start": True`` when the calibration had no turntable
        axis and every view started from global registration.

    Raises
    ------
    ValueError
        Fewer than two processed views.
    FileNotFoundError
        Views without a point cloud (naming ``fringescan process``).
    Cancelled
        When the progress object asks to stop (nothing is written).
    """
    from fringescan.processing.registration import (
        read_session_views,
        register_views,
        turntable_poses,
    )
    from fringescan.processing.session import Session, atomic_write_text

    progress = ensure_progress(progress)
    session = Session.open(session_path)
    progress.update(0.0, "reading the view clouds")
    d = read_session_views(session)
    views, angles, indices = d["clouds"], d["angles_deg"], d["views"]
    if len(views) < 2:
        raise ValueError(f"{session_path} has {len(views)} processed view(s); stitching "
                         "needs at least two")
    calib = session.calibration
    global_start = calib.turntable_axis_point is None or calib.turntable_axis_direction is None
    if global_start:
        # Views placed by hand: no prior; every view's check fails and FPFH + RANSAC
        # global registration against its predecessor seeds the same refinement.
        prior = np.repeat(np.eye(4)[None], len(views), axis=0)
    else:
        prior = turntable_poses(angles, calib.turntable_axis_point,
                                calib.turntable_axis_direction)
    result = register_views(views, prior, voxel_mm=voxel_mm, min_fitness=min_fitness,
                            method="colored" if colored else "point_to_plane", rng=seed,
                            progress=SubProgress(progress, 0.02, 1.0))
    doc = result.to_dict()
    doc["views"] = indices
    doc["angles_deg"] = angles
    out = model_paths(session_path)["registration"]
    atomic_write_text(out, json.dumps(doc, indent=1, default=float))
    progress.update(1.0, f"registered {len(views)} views")
    return {**json.loads(json.dumps(doc, default=float)), "global_start": global_start}


def mesh_session(session_path: str | os.PathLike, *, depth: int = 8, trim: float = 0.02,
                 voxel_mm: float = 0.5, smooth: int = 0, triangles: int = 0,
                 colour_white: float | None = 0.95,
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
    progress : Progress, optional

    Returns
    -------
    dict
        :func:`~fringescan.processing.meshing.mesh_properties` (triangles,
        watertight, area_mm2, volume_mm3, ...) plus ``parameters`` and
        ``colour_gain`` (the colours divided by it are the background as a
        fraction of the camera's full scale).

    Raises
    ------
    FileNotFoundError
        No registration yet.
    ValueError
        The views changed since the registration.
    Cancelled
        Checked between the steps (nothing is written).
    """
    from fringescan.processing.export import ply_bytes
    from fringescan.processing.meshing import (
        blend_vertex_colors,
        decimate_mesh,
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
    check_cancelled(progress)
    progress.update(0.15, f"Poisson reconstruction of {len(pts)} points (depth {depth})")
    mesh, _ = poisson_mesh(pts, nrm, depth=depth, density_quantile=trim, voxel_mm=voxel_mm)
    check_cancelled(progress)
    if smooth:
        progress.update(0.7, f"smoothing ({smooth} iterations)")
        mesh = smooth_mesh(mesh, smooth)
    if triangles:
        progress.update(0.75, f"decimating to {triangles} triangles")
        mesh = decimate_mesh(mesh, triangles)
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
    props["parameters"] = {"depth": depth, "trim": trim, "voxel_mm": voxel_mm,
                           "smooth": smooth, "triangles": triangles,
                           "colour_white": colour_white}
    props["colour_gain"] = gain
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
    from fringescan.processing.meshing import Mesh

    src = model_paths(session_path)["mesh"]
    check_model(session_path)
    if not src.is_file():
        raise FileNotFoundError(f"{src} is missing; run `fringescan mesh {session_path}` first")
    import open3d as o3d

    return Mesh.from_open3d(o3d.io.read_triangle_mesh(str(src)))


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
    return {"parameters": params, "calibration": session.calibration.to_dict(),
            "frame_hashes": hashes, "extra": {"poses": reg.get("poses"),
                                              "views": reg.get("views")}}


def export_session_mesh(session_path: str | os.PathLike, fmt: str,
                        output: str | os.PathLike | None = None, *, step_triangles: int = 5000,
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
    step_triangles : int
        STEP: decimate to this many triangles first (one B-rep face each).
    texture_size_px : int
        OBJ/GLB: bake the vertex colours into a square texture atlas of this
        side (0: vertex colours).

    Returns
    -------
    list of Path
        Files written, the sidecar last.

    Raises
    ------
    FileNotFoundError
        No mesh (or registration) yet.
    ValueError
        A texture for another format than OBJ/GLB, or a mesh without colours.
    """
    from fringescan.processing.export import FORMATS, export_mesh
    from fringescan.processing.meshing import decimate_mesh

    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format '{fmt}': use one of {', '.join(FORMATS)}")
    texture = int(texture_size_px) > 0
    if texture and fmt not in ("obj", "glb"):
        raise ValueError(f"a texture size applies to OBJ and GLB only, not {fmt}")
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
    if fmt == "step":
        mesh = decimate_mesh(mesh, step_triangles)
    prov = _provenance(session_path, {"format": fmt, "step_triangles": step_triangles,
                                      "texture_size_px": int(texture_size_px)})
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
    np.savez(buf, vertices=atlas.vertices.astype(np.float32),
             triangles=atlas.triangles.astype(np.int32), uvs=atlas.uvs.astype(np.float32))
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
