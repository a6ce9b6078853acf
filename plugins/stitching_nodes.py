"""Nodes for 360-degree digitisation: session views, registration, meshing, comparison, export.

Registered through the ``fringescan.nodes`` entry point ``stitching =
fringescan.plugins.stitching_nodes:NODES``. Each ``run`` calls one function of
:mod:`fringescan.processing.registration`, :mod:`~fringescan.processing.meshing`
or :mod:`~fringescan.processing.export`. Lengths are mm, angles degrees.
"""

from __future__ import annotations

import os

import numpy as np

from fringescan.plugins.graph import Node, Param, Port, register_port_type
from fringescan.processing.progress import Progress, check_cancelled

register_port_type("views", "dict: clouds (list of ViewCloud, camera frames, mm), angles_deg, "
                            "views, axis_point (3,) mm, axis_direction (3,), session_path")
register_port_type("registration", "RegistrationResult: poses (n, 4, 4) view -> object, "
                                   "per-view diagnostics, loop closure")
register_port_type("mesh", "Mesh: vertices (V, 3) mm, triangles (F, 3), normals, colours")

__all__ = ["NODES", "CompareMeshNode", "ExportMeshNode", "PoissonMeshNode",
           "RegisterViewsNode", "SessionViewsNode"]


class SessionViewsNode(Node):
    """All views' point clouds of a session with the priors its manifest declares."""

    type_name = "source.session_views"
    version = 2
    category = "source"
    description = ("Read every view's cloud (results/points.ply from `fringescan process`, or "
                   "the cloud file of a point-cloud session) and its prior: the view's pose, "
                   "or its turntable angle with its pass's axis, or none.")
    outputs = (Port("views", "views", "clouds in their own frames, with priors and groups"),)
    params = (Param("path", "str", "", description="session folder"),)
    cacheable = False  # reads files

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["path"]:
            raise ValueError("source.session_views: set 'path' to a session folder")
        from fringescan.processing.registration import read_session_views

        return {"views": read_session_views(params["path"])}


class RegisterViewsNode(Node):
    """Register views: all candidate pairs, cycle-checked pose graph, named flags."""

    type_name = "stitch.register_views"
    version = 2
    category = "stitching"
    description = ("Poses of every view: each pair tried from the priors (turntable angles "
                   "of one pass, given poses) or by global registration (FPFH + RANSAC), "
                   "scored after ICP; wrong edges rejected by the pose graph's cycle "
                   "residuals; duplicates and views that fit nowhere named and left out.")
    inputs = (Port("views", "views", "clouds with priors (or angles and a turntable axis)"),)
    outputs = (Port("registration", "registration", "poses and per-view diagnostics"),)
    params = (
        Param("voxel_mm", "float", 1.0, range=(0.05, 50.0), unit="mm",
              description="ICP sampling (about twice the point spacing)"),
        Param("min_fitness", "float", 0.3, range=(0.01, 1.0),
              description="least overlap for a prior to pass its check"),
        Param("min_overlap", "float", 0.05, range=(0.001, 1.0),
              description="least overlap for two views to count as overlapping"),
        Param("cycle_tolerance_deg", "float", 2.0, range=(0.01, 45.0), unit="deg",
              description="largest rotation residual around a consistent cycle of views"),
        Param("method", "choice", "point_to_plane", choices=("point_to_plane", "colored"),
              description="ICP variant"),
        Param("seed", "int", 0, range=(0, 2**31 - 1), description="global registration seed"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.registration import register_views, turntable_poses

        v = inputs["views"]
        if "priors" in v:  # from source.session_views
            prior, groups = v["priors"], v.get("groups")
        elif v.get("axis_point") is not None and v.get("axis_direction") is not None:
            prior = turntable_poses(v["angles_deg"], v["axis_point"], v["axis_direction"])
            groups = None
        else:  # no prior at all: every pair by global registration
            prior, groups = None, None
        res = register_views(v["clouds"], prior, groups=groups, voxel_mm=params["voxel_mm"],
                             min_fitness=params["min_fitness"],
                             min_overlap=params["min_overlap"],
                             cycle_tolerance_deg=params["cycle_tolerance_deg"],
                             method=params["method"], rng=params["seed"], progress=progress)
        return {"registration": res}


class PoissonMeshNode(Node):
    """Fuse registered views into a watertight mesh (screened Poisson, trim, fill, smooth)."""

    type_name = "mesh.poisson"
    version = 2
    category = "meshing"
    description = ("Screened Poisson reconstruction of the merged views with density "
                   "trimming, manifold hole filling and inner shells removed, optional Taubin "
                   "smoothing and decimation, per-vertex colour blended across views; every "
                   "vertex and triangle flagged measured or filled.")
    inputs = (Port("views", "views"), Port("registration", "registration"))
    outputs = (Port("mesh", "mesh", "watertight mesh, mm"),)
    params = (
        Param("depth", "int", 8, range=(4, 12), description="octree depth"),
        Param("trim", "float", 0.02, range=(0.0, 0.5), description="density quantile removed"),
        Param("voxel_mm", "float", 0.5, range=(0.0, 20.0), unit="mm",
              description="point sampling before meshing (0: all points)"),
        Param("smooth", "int", 0, range=(0, 100), description="Taubin iterations"),
        Param("triangles", "int", 0, range=(0, 10**8),
              description="triangle budget (0: no decimation)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.meshing import (
            blend_vertex_colors,
            decimate_components,
            flag_filled,
            fuse_views,
            poisson_mesh,
            smooth_mesh,
        )

        clouds = inputs["views"]["clouds"]
        reg = inputs["registration"]
        merged = [d["merged"] for d in reg.diagnostics]
        pts, nrm, _ = fuse_views(clouds, reg.poses, merged)
        edit_info = None
        root = inputs["views"].get("session_path")
        if root:  # the session's edits (crop, lasso, plane cut), as `fringescan mesh` applies
            from fringescan.processing.cloud_edit import apply_edits, load_edits

            edits = load_edits(root)
            if edits:
                keep = apply_edits(pts, edits)
                if keep.sum() < 100:
                    raise ValueError(f"the {len(edits)} edits of {root}/model/edits.json keep "
                                     f"{int(keep.sum())} of {len(pts)} points: nothing to mesh")
                edit_info = {"edits": len(edits), "kept_points": int(keep.sum()),
                             "fused_points": int(len(pts))}
                pts, nrm = pts[keep], nrm[keep]
        check_cancelled(progress)
        mesh, _, report = poisson_mesh(pts, nrm, depth=params["depth"],
                                       density_quantile=params["trim"],
                                       voxel_mm=params["voxel_mm"] or None, return_report=True)
        if params["smooth"]:
            mesh = smooth_mesh(mesh, params["smooth"])
        if params["triangles"]:
            mesh = decimate_components(mesh, params["triangles"])
        if params["smooth"] or params["triangles"]:  # vertices moved: measure again
            mesh = flag_filled(mesh, pts, tolerance_mm=report["tolerance_mm"])
        if all(c.colors is not None for c in clouds):
            col = blend_vertex_colors(mesh.vertices, clouds, reg.poses, merged=merged,
                                      radius_mm=max(2.0 * (params["voxel_mm"] or 0.5), 1.0))
            mesh.vertex_colors = np.nan_to_num(col, nan=0.5)
        from fringescan.processing.model import mesh_record

        # what `fringescan mesh` writes into mesh.json, for session.save_model to write too
        mesh.info = mesh_record(report, {k: params[k] for k in ("depth", "trim", "voxel_mm",
                                                                 "smooth", "triangles")},
                                edit_info)
        if progress is not None:
            progress.update(1.0, "mesh done")
        return {"mesh": mesh}


class CompareMeshNode(Node):
    """Mesh against a reference mesh by area-uniform sampling, both ways (RMS, percentiles)."""

    type_name = "analysis.compare_mesh"
    version = 2
    category = "analysis"
    description = ("Distances of the model to a reference mesh file and back (mm), from "
                   "points sampled uniformly by area on each surface; vertex-based figures "
                   "hide large flat triangles.")
    inputs = (Port("mesh", "mesh"),)
    outputs = (Port("report", "report", "mesh_to_reference and reference_to_mesh: rms_mm, "
                                        "mean_mm, p50/p95/p99_mm, max_mm; rms_mm of both"),)
    params = (
        Param("reference", "str", "", description="reference mesh file (PLY/STL/OBJ)"),
        Param("scale", "float", 1.0, range=(1e-6, 1e6),
              description="multiplies the reference coordinates into mm (1000 for metres)"),
        Param("max_distance_mm", "float", None, range=(0.0, 1e6), unit="mm", optional=True,
              description="leave farther samples out of the statistics"),
        Param("samples", "int", 100_000, range=(100, 10**7),
              description="points sampled on each surface"),
        Param("seed", "int", 0, range=(0, 2**31 - 1), description="sampling seed"),
    )
    cacheable = False  # reads a file

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["reference"] or not os.path.isfile(params["reference"]):
            raise ValueError(f"analysis.compare_mesh: reference mesh file not found: "
                             f"'{params['reference']}'")
        import open3d as o3d

        from fringescan.processing.meshing import Mesh, surface_distance

        ref = Mesh.from_open3d(o3d.io.read_triangle_mesh(params["reference"]))
        if len(ref.triangles) == 0:
            raise ValueError(f"analysis.compare_mesh: '{params['reference']}' holds no "
                             "triangles (a point cloud?); give a mesh file")
        ref.vertices = ref.vertices * params["scale"]
        return {"report": surface_distance(inputs["mesh"], ref, params["samples"],
                                           rng=params["seed"],
                                           max_distance_mm=params["max_distance_mm"])}


class ExportMeshNode(Node):
    """Write a mesh as STL, PLY, OBJ, GLB or STEP with its provenance sidecar."""

    type_name = "io.export_mesh"
    version = 2
    category = "io"
    description = ("Export the mesh (mm; GLB in metres) with a provenance sidecar FILE.json; "
                   "STEP is one faceted solid per component, read back and checked; "
                   "'triangles' sets the resolution (0: every triangle).")
    inputs = (Port("mesh", "mesh"),)
    outputs = (Port("path", "path", "the file written"),)
    params = (
        Param("path", "str", "", description="output file"),
        Param("format", "choice", "stl", choices=("stl", "ply", "obj", "glb", "step")),
        Param("triangles", "int", 0, range=(0, 10**8),
              description="decimate to this many triangles first (0: every triangle)"),
    )
    cacheable = False  # a side effect: always write

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["path"]:
            raise ValueError("io.export_mesh: set 'path' to the output file")
        from fringescan.processing.export import export_mesh
        from fringescan.processing.meshing import decimate_components

        mesh = inputs["mesh"]
        n = len(mesh.triangles)
        if params["triangles"]:
            if params["triangles"] < 4:
                raise ValueError("io.export_mesh: 'triangles' must be 0 (all) or at least 4")
            mesh = decimate_components(mesh, params["triangles"])
        files = export_mesh(params["path"], mesh, params["format"],
                            provenance={"parameters": dict(params), "extra": {
                                "units": "mm", "frame": "the mesh's own (as given)",
                                "resolution": {"triangles_in_mesh": n,
                                               "triangles_written": len(mesh.triangles)}}})
        return {"path": os.fspath(files[0])}


NODES = [SessionViewsNode, RegisterViewsNode, PoissonMeshNode, CompareMeshNode, ExportMeshNode]
