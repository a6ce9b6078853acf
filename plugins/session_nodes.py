"""The ``views`` aggregate: one graph node that runs a per-view sub-graph over a whole session.

``session.views`` fans a per-view graph (source -> phase -> unwrap -> triangulate ->
clean, by default the shipped ``thesis-sculpture``) over the turntable views of a
session folder and outputs what ``stitch.register_views`` takes: the views' clouds
WITH their metadata (view index, turntable angle, prior pose, the calibrated axis).
Each view runs with the outer run's :class:`~fringescan.plugins.graph.ResultCache`
(content-hash keys, so an unchanged view is served from it) and reports its state
(done, cached, failed and why) through :attr:`Node.context`, which the graph editor
draws on the node. ``session.save_model`` writes the registration and the mesh into
the session's ``model/`` folder as ``fringescan stitch`` and ``fringescan mesh`` do,
so the shipped ``thesis-session`` graph holds the whole chain.

The window's session panel runs that graph in two parts (:data:`SESSION_GRAPH`, or the
editor's session graph): Process runs the aggregate's per-view graph view by view
(:func:`view_graph_of`; resumable, each cloud drawn as it finishes), Stitch + mesh the nodes
after it (:func:`model_graph`), fed by ``session.processed_views`` from what Process wrote.
A two-camera session (manifest ``cameras``) is measured by both cameras
(:func:`~fringescan.processing.stereo.process_stereo_view`) in place of the per-view graph.

Registered through the ``fringescan.nodes`` entry point ``session =
fringescan.plugins.session_nodes:NODES``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

import fringescan.plugins.stitching_nodes  # noqa: F401 - declares the views/registration/mesh types
from fringescan.plugins.graph import Graph, GraphError, Node, Param, Port
from fringescan.processing.progress import Cancelled, Progress, SubProgress, check_cancelled

__all__ = ["NODES", "SESSION_GRAPH", "ProcessedViewsNode", "SaveModelNode",
           "SessionViewsProcessNode", "aggregate_node", "cloud_to_view", "load_session_graph",
           "model_graph", "parse_views", "view_graph_of"]

#: The whole-session graph the window's session panel runs by default (issue 13 item 2):
#: Process runs its ``session.views`` part, Stitch + mesh the rest.
SESSION_GRAPH = "thesis-session"


def parse_views(text: str, available: list[int]) -> list[int]:
    """The view indices a ``views`` parameter names (``""``: every view).

    Raises
    ------
    ValueError
        Not comma-separated integers, or a view the session does not have.

    Examples
    --------
    >>> parse_views("", [0, 1, 2]), parse_views("2, 0", [0, 1, 2])
    ([0, 1, 2], [2, 0])
    >>> parse_views("5", [0, 1])
    Traceback (most recent call last):
    ...
    ValueError: session.views: views 5 are not in this session (views: 0, 1)
    """
    if not text.strip():
        return list(available)
    try:
        views = [int(t) for t in text.replace(";", ",").split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"session.views: 'views' must be comma-separated view numbers such "
                         f"as 0, 3, 5 (empty: all), got {text!r}") from None
    unknown = [v for v in views if v not in available]
    if unknown:
        raise ValueError(f"session.views: views {', '.join(map(str, unknown))} are not in this "
                         f"session (views: {', '.join(map(str, available))})")
    return views


def cloud_to_view(cloud: dict, name: str, full_scale: float) -> Any:
    """An organised cloud as the :class:`~fringescan.processing.registration.ViewCloud` that
    ``fringescan stitch`` reads back from its ``results/points.ply``.

    The same points (valid, finite, with a finite normal), stored as float32 as the
    PLY stores them, colour = intensity / camera full scale (grey): the aggregate and
    the command line register bit-identical clouds.
    """
    from fringescan.processing.registration import ViewCloud

    pts = np.asarray(cloud["points"])
    ok = np.all(np.isfinite(pts), axis=-1)
    if cloud.get("valid") is not None:
        ok &= np.asarray(cloud["valid"], bool)
    nrm = cloud.get("normals")
    if nrm is not None:
        nrm = np.asarray(nrm)
        ok &= np.all(np.isfinite(nrm), axis=-1)

    def f32(a: Any) -> np.ndarray:
        return np.asarray(a)[ok].astype(np.float32).astype(np.float64)

    col = None
    if cloud.get("intensity") is not None:
        g = np.clip(f32(cloud["intensity"]) / full_scale, 0.0, 1.0)
        col = np.repeat(g[:, None], 3, axis=1)
    return ViewCloud(f32(pts).reshape(-1, 3), None if nrm is None else f32(nrm).reshape(-1, 3),
                     col, name=name)


def _view_graph(name: str, registry: Any) -> Graph:
    from fringescan.resources import graph_path

    path = graph_path(name) if not name.endswith(".json") else name
    if not os.path.isfile(path):
        raise ValueError(f"session.views: per-view graph {name!r} not found: give a built-in "
                         "graph name (thesis-sculpture, fast-4step, heterodyne, graycode) or "
                         "a graph JSON file")
    g = Graph.load(path, registry=registry)
    if not any(g.node_type(n) == "source.session_view" for n in g.node_ids):
        raise ValueError(f"session.views: per-view graph {name!r} has no source.session_view "
                         "node to read each view")
    return g


def _cloud_of(graph: Graph, results: dict) -> dict | None:
    """The cloud a per-view run made: the declared ``points`` output (the last one)."""
    cloud = None
    for ref in graph.outputs:
        node_id, port = ref.split(".", 1)
        if graph.node_class(node_id).output(port).type == "points":
            cloud = results.get(node_id, {}).get(port)
    return cloud


class SessionViewsProcessNode(Node):
    """Every view of a session through a per-view graph: clouds with their turntable metadata."""

    type_name = "session.views"
    version = 1
    category = "session"
    description = ("Run a per-view graph (default thesis-sculpture: phase, unwrap, "
                   "triangulate, clean) over the session's turntable views, as `fringescan "
                   "process` does, and hand the clouds with their view, angle and prior pose "
                   "to registration. Each view is cached by content and shows its state.")
    outputs = (
        Port("views", "views", "clouds (camera frames, mm) with views, angles, prior poses, axis"),
        Port("report", "report", "per view: state (done, cached, failed), why, quality"),
    )
    params = (
        Param("path", "str", "", kind="folder", label="session folder",
              description="the captured session (its views, frames and calibration)"),
        Param("views", "str", "", label="views",
              description="comma-separated view numbers, e.g. 0, 3, 5; empty: every view"),
        Param("view_graph", "str", "thesis-sculpture", label="per-view graph",
              choices=("thesis-sculpture", "fast-4step", "heterodyne", "graycode"),
              description="built-in graph name or graph JSON file run on each view "
                          "(heterodyne and graycode for those protocols' sessions)"),
        Param("write", "bool", True, label="write results", affects_result=False,
              description="write each view's results/points.ply and quality into the "
                          "session, as `fringescan process` does"),
        Param("check", "bool", True, label="check frames first", affects_result=False,
              description="check the frames, shifts, periods and calibration before "
                          "processing (`fringescan check`)"),
        Param("keep_invalid", "bool", False, label="keep invalid views",
              description="go on when a view's result is empty or mostly invalid (it is "
                          "left out of the views and reported)"),
    )
    cacheable = False  # reads files; the views' content hashes key everything downstream
    aggregate = True

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.plugins.builtin import (
            apply_reference_plane,
            quality_problem,
            quality_text,
            view_quality,
            write_graph_outputs,
        )
        from fringescan.processing.session import Session

        if not params["path"]:
            raise ValueError("session.views: set 'session folder' (path) to a captured session")
        if not os.path.isfile(os.path.join(params["path"], "session.json")):
            raise ValueError(f"session.views: {params['path']} is not a session folder (no "
                             "session.json); capture one with `fringescan scan`")
        ctx = self.context
        registry = ctx.registry if ctx is not None else None
        cache = ctx.cache if ctx is not None else None

        def report(item: str, state: str, why: str = "") -> None:
            if ctx is not None:
                ctx.report(item, state, why)

        session = Session.open(params["path"])
        views = parse_views(params["views"], session.view_indices)
        template = _view_graph(params["view_graph"], registry)
        apply_reference_plane(template, session.manifest)
        rows: list[dict] = []
        ready = []
        for v in views:
            missing = session.missing_frames(v)
            if missing:
                n_all = len(session._view(v).get("frames", []))
                why = (f"{len(missing)} of {n_all} frames missing (first {missing[0].name}); "
                       f"finish it with `fringescan scan {params['path']} --resume`")
                rows.append({"view": v, "state": "failed", "why": why})
                report(f"view {v}", "failed", why)
            else:
                ready.append(v)
        from fringescan.processing.stereo import is_two_camera_manifest

        two_camera = is_two_camera_manifest(session.manifest)
        if two_camera and not params["write"]:
            raise ValueError("session.views: a two-camera session's views are measured into "
                             "their results/points.ply (as `fringescan stereo process`); set "
                             "'write results' on")
        if params["check"] and ready and not two_camera:  # the checks read one camera
            from fringescan.processing.checks import check_session

            checked = check_session(session, ready, shift_views=ready[:1])
            if not checked.ok:
                raise ValueError("session.views: the session fails its checks:\n  "
                                 + "\n  ".join(f.line() for f in checked.errors)
                                 + f"\n(`fringescan check {params['path']}` for the report)")
        full_scale = float(2 ** int(session.camera_bit_depth) - 1)
        clouds, angles, indices = [], [], []
        for i, v in enumerate(ready):
            check_cancelled(progress)
            sub = SubProgress(progress, i / len(ready), (i + 1) / len(ready),
                              prefix=f"view {v}: ")
            report(f"view {v}", "running")
            if two_camera:  # both cameras, matched along rectified rows (issue 16)
                row, cloud = _two_camera_view(params["path"], int(v), sub, full_scale)
                angle = float(session._view(v).get("angle_deg") or 0.0)
                row["angle_deg"] = angle
                rows.append(row)
                report(f"view {v}", row["state"], row["why"] or row["quality"])
                if cloud is not None:
                    clouds.append(cloud)
                    angles.append(angle)
                    indices.append(int(v))
                continue
            g = Graph.from_dict(template.to_dict(), registry=template.registry)
            for n in g.node_ids:
                if g.node_type(n) == "source.session_view":
                    g.set_param(n, "path", os.fspath(params["path"]))
                    if not g.params(n).get("reference"):
                        g.set_param(n, "view", int(v))
                elif g.node_type(n) == "io.write_ply" and not params["write"]:
                    g.remove_node(n)  # nothing written into the session: no PLY node either
            seen: dict[str, str] = {}

            def inner(node_id: str, item: Any, state: str, detail: str,
                      seen: dict = seen) -> None:
                if item is None:
                    seen[node_id] = state

            try:
                results = g.execute(progress=sub, cache=cache, observer=inner)
            except Cancelled:
                report(f"view {v}", "cancelled")
                raise
            except GraphError as exc:
                rows.append({"view": v, "state": "failed", "why": str(exc)})
                report(f"view {v}", "failed", str(exc))
                continue
            if params["write"]:
                write_graph_outputs(Session.open(params["path"]), v, g, results)
            quality = view_quality(g, results)
            cloud = _cloud_of(g, results)
            if quality.get("n_points") is None and cloud is not None:
                quality["n_points"] = int(len(cloud_to_view(cloud, "", full_scale).points))
            problem = quality_problem(quality) or (
                None if cloud is not None else "the per-view graph declares no points output")
            if params["write"]:
                s2 = Session.open(params["path"])
                entry = s2._view(v)
                stored = {k: q for k, q in quality.items()
                          if isinstance(q, (int, float, str, type(None)))}
                if problem:
                    stored["problem"] = problem
                entry.setdefault("results", {})["quality"] = stored
                s2.save_manifest()
            cacheable = [n for n in g.node_ids if g.node_class(n).cacheable]
            state = "cached" if cacheable and all(seen.get(n) == "cached"
                                                  for n in cacheable) else "done"
            if problem:
                state = "failed"
            angle = float(session._view(v).get("angle_deg") or 0.0)
            rows.append({"view": v, "angle_deg": angle, "state": state, "why": problem or "",
                         "quality": quality_text(quality), "n_points": quality.get("n_points")})
            report(f"view {v}", state, problem or quality_text(quality))
            if problem:
                continue
            clouds.append(cloud_to_view(cloud, f"view {v}", full_scale))
            angles.append(angle)
            indices.append(int(v))
        failed = [r for r in rows if r["state"] == "failed"]
        if failed and not params["keep_invalid"]:
            first = failed[0]
            raise ValueError(f"session.views: {len(failed)} of {len(views)} views failed "
                             f"(view {first['view']}: {first['why']}); fix them or set 'keep "
                             "invalid views' to go on without them")
        if len(clouds) < 2:
            raise ValueError(f"session.views: {len(clouds)} view(s) gave a cloud; a whole "
                             "session needs at least two to register")
        cal = session.calibration
        ap, ad = cal.turntable_axis_point, cal.turntable_axis_direction
        axis_point = None if ap is None else np.asarray(ap, dtype=np.float64)
        axis_direction = None if ad is None else np.asarray(ad, dtype=np.float64)
        priors, groups, passes = _session_priors(session, indices, angles, axis_point,
                                                 axis_direction)
        prior = (np.stack(priors) if priors and all(T is not None for T in priors)
                 else None)
        progress.update(1.0, f"{len(clouds)} views")
        return {"views": {"clouds": clouds, "angles_deg": angles, "views": indices,
                          "prior_poses": prior, "priors": priors, "groups": groups,
                          "passes": passes, "axis_point": axis_point,
                          "axis_direction": axis_direction,
                          "session_path": os.fspath(params["path"])},
                "report": {"views": rows}}


def _two_camera_view(path: str, view: int, progress: Progress,
                     full_scale: float) -> tuple[dict, Any]:
    """One view of a two-camera session measured and written
    (:func:`~fringescan.processing.stereo.process_stereo_view`), its cloud read back as
    ``fringescan stitch`` reads it: ``(report row, ViewCloud or None)``."""
    import re

    from fringescan.processing.registration import view_cloud_from_ply
    from fringescan.processing.session import SessionError, read_ply
    from fringescan.processing.stereo import process_stereo_view

    try:
        r = process_stereo_view(path, view, progress=progress)
    except (SessionError, ValueError) as exc:
        return {"view": view, "state": "failed", "why": str(exc)}, None
    text = re.sub(r"^view \d+: ", "", r["quality_text"])
    row = {"view": view, "state": "failed" if r["problem"] else "done",
           "why": r["problem"] or "", "quality": text, "n_points": r["n_points"]}
    if r["problem"] or not r["path"]:
        return row, None
    return row, view_cloud_from_ply(read_ply(r["path"]), full_scale, name=f"view {view}")


def _session_priors(session: Any, indices: list[int], angles: list[float],
                    axis_point: np.ndarray | None,
                    axis_direction: np.ndarray | None) -> tuple[list, list, list]:
    """Each view's prior, prior group and pass, as ``fringescan stitch`` reads them
    (:func:`~fringescan.processing.registration.read_session_views`): the view's
    ``pose``, else its angle with its pass's turntable axis (group ``"pass N"``: the
    object was set down anew for each pass), else none."""
    from fringescan.processing.registration import _pass_axes, turntable_poses

    calib_axis = (None if axis_point is None or axis_direction is None
                  else (axis_point, axis_direction))
    axes = _pass_axes(session.manifest, calib_axis)
    priors: list[np.ndarray | None] = []
    groups: list[str | None] = []
    passes: list[int] = []
    for v, a in zip(indices, angles, strict=True):
        entry = session._view(v)
        number = int(entry.get("pass", 0))
        axis = axes.get(number, calib_axis)
        passes.append(number)
        if entry.get("pose") is not None:
            priors.append(np.asarray(entry["pose"], dtype=np.float64))
            groups.append("pose")
        elif entry.get("angle_deg") is not None and axis is not None:
            priors.append(turntable_poses([a], axis[0], axis[1])[0])
            groups.append(f"pass {number}")
        else:
            priors.append(None)
            groups.append(None)
    return priors, groups, passes


class SaveModelNode(Node):
    """Write the registration and the mesh into the session's model folder (stitch + mesh)."""

    type_name = "session.save_model"
    version = 2
    category = "session"
    description = ("Write model/registration.json and model/mesh.ply (+ mesh.json) into the "
                   "session the views came from, as `fringescan stitch` and `fringescan mesh` "
                   "do, so the window and `fringescan export` use the graph's model.")
    inputs = (Port("views", "views", "the views the registration used"),
              Port("registration", "registration", "poses and diagnostics"),
              Port("mesh", "mesh", "the fused mesh, mm"))
    outputs = (Port("path", "path", "model/mesh.ply"),
               Port("report", "report", "mesh properties and the registration summary"))
    params = (
        Param("colour_white", "float", 0.95, range=(0.05, 1.0), label="colour white level",
              description="the 99th percentile of the seen vertices' colours is scaled to "
                          "this, as `fringescan mesh --colour-white`"),
        # default: processing.model.MAX_FILLED_SHARE
        Param("max_filled_share", "float", 0.5, range=(0.0, 1.0), label="largest filled share",
              description="refuse a mesh with more of its area filled than measured, as "
                          "`fringescan mesh --max-filled-share`"),
    )
    cacheable = False  # writes files

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        import dataclasses
        import hashlib
        import json
        from pathlib import Path

        from fringescan.processing.export import ply_bytes
        from fringescan.processing.meshing import mesh_properties, stretch_colours
        from fringescan.processing.model import model_paths
        from fringescan.processing.session import atomic_write_bytes, atomic_write_text
        from fringescan.processing.transaction import Transaction

        v, reg, mesh = inputs["views"], inputs["registration"], inputs["mesh"]
        root = v.get("session_path")
        if not root:
            raise ValueError("session.save_model: the views carry no session folder (feed it "
                             "from session.views)")
        merged = [d["merged"] for d in reg.diagnostics]
        if sum(merged) < 2:  # as `fringescan stitch` refuses it: nothing written
            raise ValueError(f"no two views of {root} could be registered together: "
                             + "; ".join(d["reason"] for d in reg.diagnostics if d["reason"]))
        paths = model_paths(root)
        doc = reg.to_dict()
        doc["views"] = list(v["views"])
        doc["angles_deg"] = list(v["angles_deg"])
        for key in ("passes", "groups"):  # multi-pass sessions, as `fringescan stitch` writes
            if v.get(key) is not None:
                doc[key] = list(v[key])
        atomic_write_text(paths["registration"], json.dumps(doc, indent=1, default=float))
        if mesh.vertex_colors is not None:
            mesh = dataclasses.replace(mesh)  # the input is shared (cache): never modified
            col, gain = stretch_colours(mesh.vertex_colors, white=params["colour_white"])
            mesh.vertex_colors = np.nan_to_num(col, nan=0.5)
        else:
            gain = None
        data = ply_bytes(mesh)
        props = mesh_properties(mesh)
        if mesh.has_fill_flags:  # the same honest-surface figures and refusal as `mesh`
            from fringescan.processing.meshing import filled_report

            props.update(filled_report(mesh))
            if props["filled_share"] > params["max_filled_share"]:
                raise ValueError(
                    f"{props['filled_share']:.0%} of the mesh surface is filled, not measured "
                    f"(more than {params['max_filled_share']:.0%}): the views do not cover the "
                    "object; scan more views (or raise max_filled_share for a deliberately "
                    "partial scan); nothing was written")
        if mesh.info:  # parameters, edits and hole report of the meshing node
            record = dict(mesh.info)
            record["parameters"] = dict(record.get("parameters") or {}) | {
                "colour_white": params["colour_white"],
                "max_filled_share": params["max_filled_share"]}
            props.update(record)
        props["units"] = "mm"
        props["colour_gain"] = gain
        props["mesh_sha256"] = hashlib.sha256(data).hexdigest()
        props["graph"] = "session.save_model"
        with Transaction(Path(paths["mesh"]).parent) as tx:
            atomic_write_bytes(tx.stage(paths["mesh"]), data)
            atomic_write_text(tx.stage(paths["mesh_info"]), json.dumps(props, indent=1,
                                                                       default=float))
        progress.update(1.0, f"model: {props['triangles']} triangles")
        return {"path": os.fspath(paths["mesh"]),
                "report": {"triangles": props["triangles"], "views": list(v["views"])}}


class ProcessedViewsNode(Node):
    """The clouds Process already wrote, with the manifest's priors (no processing again)."""

    type_name = "session.processed_views"
    version = 1
    category = "session"
    description = ("Read the clouds processing wrote (each view's results/points.ply) with "
                   "their priors (the view's pose, or its turntable angle with its pass's "
                   "axis), as `fringescan stitch` reads them: the session panel's Stitch + "
                   "mesh feeds a session graph's registration and meshing from it.")
    outputs = (Port("views", "views", "clouds (camera frames, mm) with views, angles, priors"),)
    params = (
        Param("path", "str", "", kind="folder", label="session folder",
              description="a processed session"),
        Param("views", "str", "", label="views",
              description="comma-separated view numbers, e.g. 0, 3, 5; empty: every view"),
    )
    cacheable = False  # reads files

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.registration import read_session_views
        from fringescan.processing.session import Session

        if not params["path"]:
            raise ValueError("session.processed_views: set 'session folder' (path) to a "
                             "processed session")
        if not os.path.isfile(os.path.join(params["path"], "session.json")):
            raise ValueError(f"session.processed_views: {params['path']} is not a session "
                             "folder (no session.json)")
        session = Session.open(params["path"])
        wanted = parse_views(params["views"], session.view_indices)
        d = read_session_views(session)
        if params["views"].strip():
            keep = [i for i, v in enumerate(d["views"]) if v in wanted]
            for key in ("clouds", "angles_deg", "views", "passes", "priors", "groups"):
                d[key] = [d[key][i] for i in keep]
        if len(d["clouds"]) < 2:
            raise ValueError(f"session.processed_views: {params['path']} has "
                             f"{len(d['clouds'])} processed view(s) of those asked for; "
                             "stitching needs at least two")
        progress.update(1.0, f"{len(d['clouds'])} views read")
        return {"views": d}


# --------------------------------------------------------------------------- the panel's parts
def aggregate_node(graph: Graph) -> str | None:
    """The id of the graph's ``session.views`` node (None: it has none).

    Raises
    ------
    ValueError
        More than one: which one the session panel should run is not clear.
    """
    ids = [n for n in graph.node_ids if graph.node_type(n) == "session.views"]
    if len(ids) > 1:
        raise ValueError(f"the graph holds {len(ids)} session.views nodes ({', '.join(ids)}); "
                         "the session panel runs a graph with one")
    return ids[0] if ids else None


def load_session_graph(name: str = SESSION_GRAPH, registry: Any = None) -> Graph:
    """A shipped whole-session graph (default :data:`SESSION_GRAPH`)."""
    from fringescan.resources import graph_path

    if registry is None:
        from fringescan.plugins.registry import default_registry

        registry = default_registry()
    return Graph.load(graph_path(name), registry=registry)


def view_graph_of(graph: Graph, manifest: dict | None = None) -> Graph:
    """The per-view graph the ``session.views`` node of ``graph`` runs on each view.

    Its ``view_graph`` parameter loaded (a built-in name or a JSON file) with the
    session's reference plane applied, as the aggregate itself does: the session
    panel's Process runs exactly this, view by view.
    """
    from fringescan.plugins.builtin import apply_reference_plane

    node = aggregate_node(graph)
    if node is None:
        raise ValueError("the graph has no session.views node")
    template = _view_graph(graph.params(node)["view_graph"], graph.registry)
    if manifest is not None:
        apply_reference_plane(template, manifest)
    return template


def model_graph(graph: Graph, session_path: str | os.PathLike) -> Graph:
    """The part of a session graph after its ``session.views`` node, fed from the disk.

    The aggregate is replaced by ``session.processed_views`` (same id, same ``views``
    selection): what Process wrote is registered, meshed and saved with the graph's
    own nodes and parameters. Nodes that do not depend on the views are left out.

    Raises
    ------
    ValueError
        No ``session.views`` node, or a node downstream takes its ``report``.
    """
    node = aggregate_node(graph)
    if node is None:
        raise ValueError("the graph has no session.views node")
    links = graph.links
    down: set[str] = set()
    frontier = [node]
    while frontier:
        n = frontier.pop()
        for src, dst in links:
            d = dst.split(".", 1)[0]
            if src.split(".", 1)[0] == n and d not in down:
                down.add(d)
                frontier.append(d)
    needed = set(down)
    frontier = list(down)
    while frontier:  # what the downstream nodes also take (other sources, parameters)
        n = frontier.pop()
        for src, dst in links:
            s = src.split(".", 1)[0]
            if dst.split(".", 1)[0] == n and s != node and s not in needed:
                needed.add(s)
                frontier.append(s)
    bad = [dst for src, dst in links if src == f"{node}.report" and dst.split(".")[0] in needed]
    if bad:
        raise ValueError(f"{', '.join(bad)} take(s) {node}.report, which only a processing "
                         "run makes; link it to the views only")
    g = Graph.from_dict(graph.to_dict(), registry=graph.registry)
    views = g.params(node)["views"]
    for n in list(g.node_ids):
        if n not in needed:
            g.remove_node(n)
    g.add_node("session.processed_views", {"path": os.fspath(session_path), "views": views},
               node_id=node)
    for src, dst in links:
        if src.split(".", 1)[0] == node and dst.split(".", 1)[0] in needed:
            g.connect(src, dst)
    for ref in graph.outputs:
        if ref.split(".", 1)[0] in needed and ref not in g.outputs:
            g.outputs.append(ref)
    return g


NODES = [SessionViewsProcessNode, SaveModelNode, ProcessedViewsNode]
