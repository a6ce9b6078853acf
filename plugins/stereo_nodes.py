"""Nodes for two-camera (binocular) sessions: read both cameras' frames, measure by phase matching.

Registered through the ``fringescan.nodes`` entry point ``stereo =
fringescan.plugins.stereo_nodes:NODES``. Each ``run`` calls one function of
:mod:`fringescan.processing.stereo`. A graph reads ``source.two_camera_view``,
measures with ``stereo.measure`` and writes the ``points`` port like any other
organised cloud (``io.write_ply``).
"""

from __future__ import annotations

import hashlib

from fringescan.plugins.graph import Node, Param, Port, register_port_type
from fringescan.processing.progress import Progress, check_cancelled

register_port_type("two_camera_frames",
                   "dict: view1, view2 (ViewData of camera 1 and 2), calibration "
                   "(TwoCameraCalibration), extent_px, axis, scheme (temporal, gray-code or "
                   "heterodyne), complementary_gray, content_hash")

__all__ = ["NODES", "TwoCameraViewNode", "StereoMeasureNode"]


class TwoCameraViewNode(Node):
    """One view of a two-camera session: both cameras' frames and the calibration."""

    type_name = "source.two_camera_view"
    version = 1
    category = "source"
    description = ("Read one view of a two-camera session (manifest 'cameras', 'camera: 0|1' "
                   "per frame) with its two-camera calibration.")
    outputs = (Port("frames", "two_camera_frames", "both cameras' frames and the models"),)
    params = (
        Param("path", "str", "", description="session folder"),
        Param("view", "int", 0, range=(0, 100000), description="view index"),
    )
    cacheable = False  # reads files

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.session import Session
        from fringescan.processing.stereo import (
            load_two_camera_view,
            two_camera_calibration,
            unwrapping_scheme,
        )

        if not params["path"]:
            raise ValueError("source.two_camera_view: set 'path' to a two-camera session folder")
        session = Session.open(params["path"])
        cal = two_camera_calibration(session)
        v1, v2 = load_two_camera_view(session, int(params["view"]))
        proto = session.manifest.get("protocol") or {}
        axis = str(proto.get("axis", "x"))
        # how each camera unwraps is the protocol's (heterodyne beats, Gray code with or
        # without its complementary bit, temporal): part of the content the result depends on
        scheme = unwrapping_scheme(proto)
        complementary = bool(proto.get("complementary_gray"))
        prj = session.manifest.get("projector") or {}
        extent = prj.get("width" if axis == "x" else "height") or (
            cal.projector.size[0 if axis == "x" else 1] if cal.projector is not None else None)
        if not extent:
            raise ValueError("source.two_camera_view: the session states no projector size "
                             "(manifest 'projector' width/height); it is needed to unwrap")
        h = hashlib.sha256((v1.content_hash + v2.content_hash).encode())
        h.update((session.root / session.manifest.get("calibration", "calibration.yml"))
                 .read_bytes())
        h.update(f"{scheme}/{complementary}".encode())
        return {"frames": {"view1": v1, "view2": v2, "calibration": cal,
                           "extent_px": float(extent), "axis": axis, "scheme": scheme,
                           "complementary_gray": complementary,
                           "content_hash": h.hexdigest()}}


class StereoMeasureNode(Node):
    """Absolute phase per camera, rectification, phase matching, triangulation, cleaning."""

    type_name = "stereo.measure"
    version = 2  # 2: unwraps as the protocol asks (heterodyne; Gray code's complementary bit)
    category = "geometry"
    description = ("measure_two_camera: absolute phase of each camera (temporal, Gray code "
                   "or heterodyne beats, as the session's protocol asks), rows of equal phase "
                   "matched to sub-pixel with a left-right check, points from the two cameras; "
                   "optionally each camera with the projector, and their agreement.")
    inputs = (Port("frames", "two_camera_frames", "a view of a two-camera session"),)
    outputs = (
        Port("points", "points", "organised cloud on the rectified camera-1 grid, with "
                                 "normals and uncertainty"),
        Port("quality", "report", "points, valid fraction, left-right rejections, ambiguity, "
                                  "uncertainty, camera-projector agreement"),
    )
    params = (
        Param("min_modulation", "float", 0.02, range=(0.0, 1.0),
              description="smallest modulation, fraction of the camera full scale"),
        Param("max_jump_mm", "float", None, range=(0.0, 1.0e6), unit="mm", optional=True,
              description="largest 4-neighbour distance; default 5 x the median spacing"),
        Param("max_angle_deg", "float", 80.0, range=(1.0, 90.0), unit="deg",
              description="largest angle between normal and viewing ray"),
        Param("eps", "float", None, range=(0.0, 3.14159), unit="rad", optional=True,
              description="heterodyne: 3 sigma phase error of one wrapped map, checked against "
                          "the beat chain's noise amplification and setting its ambiguity "
                          "margins; default: margin pi/4, no check"),
        Param("agreement", "bool", True,
              description="also triangulate each camera with the projector (if calibrated) "
                          "and report the depth differences"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.stereo import measure_two_camera, procam_agreement

        f = inputs["frames"]
        r = measure_two_camera(f["view1"], f["view2"], f["calibration"],
                               extent_px=f["extent_px"], axis=f["axis"],
                               min_modulation=params["min_modulation"],
                               max_jump_mm=params["max_jump_mm"],
                               max_angle_deg=params["max_angle_deg"],
                               complementary_gray=bool(f.get("complementary_gray")),
                               scheme=f.get("scheme"), eps=params["eps"], progress=progress)
        check_cancelled(progress)
        quality = dict(r.quality)
        if params["agreement"] and f["calibration"].projector is not None and quality["n_points"]:
            quality["agreement"] = procam_agreement(r, f["calibration"])
        return {"points": r.cloud, "quality": quality}


#: The nodes of this module (the ``stereo`` entry point of ``fringescan.nodes``).
NODES = [TwoCameraViewNode, StereoMeasureNode]
