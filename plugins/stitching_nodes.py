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
    """All views' point clouds of a session (results/points.ply) with the turntable prior."""

    type_name = "source.session_views"
    version = 1
    category = "source"
    description = ("Read every view's results/points.ply (from `fringescan process`), its "
                   "turntable angle and the calibrated turntable axis.")
    outputs = (Port("views", "views", "clouds in their camera frames, with angles and axis"),)
    params = (Param("path", "str", "", description="session folder"),)
    cacheable = False  # reads files

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["path"]:
            raise ValueError("source.session_views: set 'path' to a session folder")
        from fringescan.processing.registration import read_session_views

        return {"views": read_session_views(params["path"])}


class RegisterViewsNode(Node):
    """Register turntable views: checked ICP from the prior, global fallback, pose graph."""

    type_name = "stitch.register_views"
    version = 1
    category = "stitching"
    description = ("Poses of every view from the turntable axis and angles, refined by "
                   "point-to-plane (or coloured) ICP, global registration (FPFH + RANSAC) "
                   "where the prior fails its check, and a pose graph with loop closure.")
    inputs = (Port("views", "views", "clouds with angles and turntable axis"),)
    outputs = (Port("registration", "registration", "poses and per-view diagnostics"),)
    params = (
        Param("voxel_mm", "float", 1.0, range=(0.05, 50.0), unit="mm",
              description="ICP sampling (about twice the point spacing)"),
        Param("min_fitness", "float", 0.3, range=(0.01, 1.0),
              description="least overlap for a prior to pass its check"),
        Param("min_overlap", "float", 0.05, range=(0.001, 1.0),
              description="least overlap for two views to count as overlapping"),
        Param("method", "choice", "point_to_plane", choices=("point_to_plane", "colored"),
              description="ICP variant"),
        Param("seed", "int", 0, range=(0, 2**31 - 1), description="global registration seed"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.registration import register_views, turntable_poses

        v = inputs["views"]
        if v.get("axis_point") is None or v.get("axis_direction") is None:
            raise ValueError("stitch.register_views: the views carry no turntable axis; "
                             "calibrate the turntable first")
        prior = turntable_poses(v["angles_deg"], v["axis_point"], v["axis_direction"])
        res = register_views(v["clouds"], prior, voxel_mm=params["voxel_mm"],
                             min_fitness=params["min_fitness"],
                             min_overlap=params["min_overlap"], method=params["method"],
                             rng=params["seed"], progress=progress)
        return {"registration": res}


class PoissonMeshNode(Node):
    """Fuse registered views into a watertight mesh (screened Poisson, trim, fill, smooth)."""

    type_name = "mesh.poisson"
    version = 1
    category = "meshing"
    description = ("Screened Poisson reconstruction of the merged views with density "
                   "trimming and hole filling, optional Taubin smoothing and decimation, "
                   "per-vertex colour blended across views.")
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
            decimate_mesh,
            fuse_views,
            poisson_mesh,
            smooth_mesh,
        )

        clouds = inputs["views"]["clouds"]
        reg = inputs["registration"]
        merged = [d["merged"] for d in reg.diagnostics]
        pts, nrm, _ = fuse_views(clouds, reg.poses, merged)
        check_cancelled(progress)
        mesh, _ = poisson_mesh(pts, nrm, depth=params["depth"], density_quantile=params["trim"],
                               voxel_mm=params["voxel_mm"] or None)
        if params["smooth"]:
            mesh = smooth_mesh(mesh, params["smooth"])
        if params["triangles"]:
            mesh = decimate_mesh(mesh, params["triangles"])
        if all(c.colors is not None for c in clouds):
            col = blend_vertex_colors(mesh.vertices, clouds, reg.poses, merged=merged,
                                      radius_mm=max(2.0 * (params["voxel_mm"] or 0.5), 1.0))
            mesh.vertex_colors = np.nan_to_num(col, nan=0.5)
        if progress is not None:
            progress.update(1.0, "mesh done")
        return {"mesh": mesh}


class CompareMeshNode(Node):
    """Signed distances of a mesh's vertices to a reference mesh (RMS, percentiles)."""

    type_name = "analysis.compare_mesh"
    version = 1
    category = "analysis"
    description = "Cloud-to-mesh signed distances of the model to a reference mesh file (mm)."
    inputs = (Port("mesh", "mesh"),)
    outputs = (Port("report", "report", "distances_mm per vertex, rms_mm, p50/p95/p99_mm"),)
    params = (
        Param("reference", "str", "", description="reference mesh file (PLY/STL/OBJ)"),
        Param("scale", "float", 1.0, range=(1e-6, 1e6),
              description="multiplies the reference coordinates into mm (1000 for metres)"),
        Param("max_distance_mm", "float", None, range=(0.0, 1e6), unit="mm", optional=True,
              description="leave farther vertices out of the statistics"),
    )
    cacheable = False  # reads a file

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["reference"] or not os.path.isfile(params["reference"]):
            raise ValueError(f"analysis.compare_mesh: reference mesh file not found: "
                             f"'{params['reference']}'")
        import open3d as o3d

        from fringescan.processing.meshing import Mesh, compare_meshes

        ref = Mesh.from_open3d(o3d.io.read_triangle_mesh(params["reference"]))
        ref.vertices = ref.vertices * params["scale"]
        return {"report": compare_meshes(inputs["mesh"].vertices, ref,
                                         max_distance_mm=params["max_distance_mm"])}


class ExportMeshNode(Node):
    """Write a mesh as STL, PLY, OBJ, GLB or STEP with its provenance sidecar."""

    type_name = "io.export_mesh"
    version = 1
    category = "io"
    description = ("Export the mesh (mm; GLB in metres) with a provenance sidecar FILE.json; "
                   "STEP is a faceted solid of the mesh decimated to 'step_triangles'.")
    inputs = (Port("mesh", "mesh"),)
    outputs = (Port("path", "path", "the file written"),)
    params = (
        Param("path", "str", "", description="output file"),
        Param("format", "choice", "stl", choices=("stl", "ply", "obj", "glb", "step")),
        Param("step_triangles", "int", 5000, range=(4, 10**6),
              description="STEP: decimate to this many triangles first"),
    )
    cacheable = False  # a side effect: always write

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        if not params["path"]:
            raise ValueError("io.export_mesh: set 'path' to the output file")
        from fringescan.processing.export import export_mesh
        from fringescan.processing.meshing import decimate_mesh

        mesh = inputs["mesh"]
        if params["format"] == "step":
            mesh = decimate_mesh(mesh, params["step_triangles"])
        files = export_mesh(params["path"], mesh, params["format"],
                            provenance={"parameters": dict(params)})
        return {"path": os.fspath(files[0])}


NODES = [SessionViewsNode, RegisterViewsNode, PoissonMeshNode, CompareMeshNode, ExportMeshNode]
