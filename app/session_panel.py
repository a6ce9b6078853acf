"""The session panel: device, object, exposure, bit depth, protocol, the ring of turntable views.

Capture and processing use the core exactly as the command line does
(``fringescan scan`` / ``fringescan process``): :func:`capture_views` drives a
:class:`~fringescan.devices.virtual.VirtualRig` into a
:class:`~fringescan.processing.session.Session` (``write_frame`` then
``mark_view_complete``, per-frame noise seeds so a rescan or a resume gives the
same frames as an uninterrupted capture), and :func:`process_views` runs a
processing graph (the built-in one by default) per view with the session as
its source. Both are plain functions taking a progress object; the panel runs
them in a worker process (:class:`ProcessWorker`, relayed to Qt signals by a
thread) so the window never blocks, not even while the rig's ray casting holds
the GIL, and shows each view's state on a ring: missing, captured,
processed or flagged (processing failed; the tooltip says why).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, QThread, QTimer, Signal
from PySide6.QtGui import QColor, QFont, QPainter, QPen
from PySide6.QtWidgets import (
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from fringescan.app.widgets import exposure_spin_box
from fringescan.processing.progress import Progress, SubProgress, ensure_progress

__all__ = [
    "CaptureSettings",
    "NewPassDialog",
    "ProcessWorker",
    "SessionPanel",
    "ViewRing",
    "build_session_model",
    "capture_views",
    "frame_rate_text",
    "frame_range_text",
    "process_views",
    "view_reasons",
    "view_states",
    "views_text",
]

VIRTUAL_RIG_TEXT = "virtual rig (1280x1024 14-bit camera, 1920x1080 projector)"
CHOOSE_RIG_TEXT = "rig file..."
NEW_RIG_TEXT = "new rig from the detected devices..."

STATE_COLOURS = {"missing": "#707070", "captured": "#3a78c8", "processed": "#3aa050",
                 "flagged": "#e08a20", "busy": "#e0d040"}
# what the ring's legend and tooltips call each state
STATE_LABELS = {"missing": "missing frames", "captured": "captured, not processed",
                "processed": "processed", "flagged": "flagged (see its tooltip)",
                "busy": "working"}


@dataclass
class CaptureSettings:
    """What the session panel captures with.

    Attributes
    ----------
    object : str
        Built-in mesh of the virtual rig or a mesh file (mm).
    protocol : str
        A preset of :data:`fringescan.processing.patterns.PROTOCOLS`.
    bit_depth : int or None
        Projector bit depth 1..14 (Table 4.1); None keeps the protocol's.
    exposure_ms : float
        Camera exposure; the virtual signal scales with it (10 ms: 82 % of full well on white).
    views : int
        Number of turntable views.
    step_deg : float
        Turntable rotation between views, degrees (the thesis: 30).
    seed : int
        Noise seed.
    rig : str or None
        A rig file (real devices or an emulated rig); None: the virtual rig
        (``object``, ``exposure_ms`` and ``seed`` apply to it).

    Examples
    --------
    >>> s = CaptureSettings(views=2)
    >>> CaptureSettings.from_dict(s.to_dict()) == s
    True
    >>> s.protocol_object().name
    'demo'
    """

    object: str = "bunny"
    protocol: str = "demo"
    bit_depth: int | None = None
    exposure_ms: float = 10.0
    views: int = 12
    step_deg: float = 30.0
    seed: int = 0
    rig: str | None = None

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> CaptureSettings:
        """Inverse of :meth:`to_dict` (unknown keys are ignored, for newer projects)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in dict(d).items() if k in names})

    def protocol_object(self):
        """The :class:`~fringescan.processing.patterns.Protocol` with this bit depth."""
        from fringescan.processing.patterns import get_protocol

        p = get_protocol(self.protocol)
        if self.bit_depth is not None and int(self.bit_depth) != p.bit_depth:
            p = dataclasses.replace(p, bit_depth=int(self.bit_depth))
        return p


def frame_rate_text(bit_depth: int) -> str:
    """The Table 4.1 frame rate and exposure of a projector bit depth, for a label.

    Examples
    --------
    >>> frame_rate_text(9)
    '512 gray levels: 24 fps, 4.22 ms per frame (Table 4.1)'
    """
    from fringescan.processing.patterns import projector_timing

    t = projector_timing(int(bit_depth))
    return (f"{t.gray_levels} gray levels: {t.frame_rate_fps:g} fps, "
            f"{t.exposure_ms:g} ms per frame (Table 4.1)")


def view_states(session_path: str | os.PathLike, session: Any = None) -> dict[int, str]:
    """``{view index: "missing" | "captured" | "processed" | "flagged"}`` of a session folder.

    A view counts as missing while any of its frames is absent, whatever its
    manifest says (an interrupted capture); a processed view whose stored quality
    names a problem (empty or mostly invalid) is "flagged". ``session``: the
    session already opened from ``session_path`` (opening repairs the status from
    the disk, about 1,400 stat calls for 12 views: done once, not per question).
    """
    from fringescan.processing.session import Session

    s = session if session is not None else Session.open(session_path)
    out = {}
    for v in s.views:
        status = v.get("status", "missing")
        if status != "missing" and s.missing_frames(v["index"]):
            status = "missing"
        if status == "processed" and v.get("results", {}).get("quality", {}).get("problem"):
            status = "flagged"
        out[int(v["index"])] = (status if status in ("captured", "processed", "flagged")
                                else "missing")
    return out


def frame_range_text(names: list[str]) -> str:
    """Frame file names shortened for a message: a run of frame numbers as ``first..last``.

    The session's frames are named by their number first (``0013_fringe_x_P128_s01.png``).

    Examples
    --------
    >>> frame_range_text(["0013_fringe_x_P128_s00", "0014_fringe_x_P128_s01", "0015_white"])
    'frames 0013..0015'
    >>> frame_range_text(["0002_black"])
    'frame 0002_black'
    >>> frame_range_text(["0002_a", "0007_b", "0009_c", "0011_d", "0012_e"])
    'frames 0002_a, 0007_b, 0009_c, ... 0012_e'
    """
    if not names:
        return ""
    if len(names) == 1:
        return f"frame {names[0]}"
    heads = [re.match(r"(\d+)", n) for n in names]
    if all(heads):
        nums = [int(m.group(1)) for m in heads]
        if all(b - a == 1 for a, b in zip(nums, nums[1:], strict=False)):
            return f"frames {heads[0].group(1)}..{heads[-1].group(1)}"
    return "frames " + ", ".join(names[:3]) + (f", ... {names[-1]}" if len(names) > 3 else "")


def view_reasons(session_path: str | os.PathLike, session: Any = None) -> dict[int, str]:
    """Why each view is in its state, in words, with the frame counts.

    ``"view 3: 12 of 24 frames missing (frames 0012..0023)"``, ``"view 5: refused - only
    41.0 % of the lit area is valid (at least 50 % expected)"``, ``"view 2: captured, not
    processed"`` or ``"view 0: processed - 90 % valid, ..."`` (the stored quality).
    """
    from fringescan.plugins.builtin import quality_text
    from fringescan.processing.session import Session

    s = session if session is not None else Session.open(session_path)
    states = view_states(session_path, s)
    text = quality_text
    from fringescan.processing.stereo import is_two_camera_manifest

    if is_two_camera_manifest(s.manifest):  # the line `fringescan stereo process` prints
        from fringescan.processing.stereo import quality_line

        def text(q: dict, i: int = 0) -> str:
            try:
                return re.sub(r"^view \d+: ", "", quality_line(i, q))
            except KeyError:  # figures of an older writer: shown as stored
                return quality_text(q)
    out: dict[int, str] = {}
    for v in s.views:
        i = int(v["index"])
        state = states.get(i, "missing")
        quality = v.get("results", {}).get("quality", {})
        if state == "missing":
            missing = [Path(p).stem for p in s.missing_frames(i)]
            out[i] = (f"view {i}: {len(missing)} of {len(v['frames'])} frames missing "
                      f"({frame_range_text(missing)}); Capture resumes it")
        elif state == "flagged":
            out[i] = f"view {i}: refused \u2014 {quality['problem']}"
        elif state == "captured":
            out[i] = f"view {i}: captured, not processed"
        else:
            figures = {k: x for k, x in quality.items() if k != "problem"}
            out[i] = (f"view {i}: processed \u2014 {text(figures)}" if figures
                      else f"view {i}: processed")
    return out


def views_text(views: list[int] | tuple[int, ...]) -> str:
    """View indices for a message, runs shortened: ``"0-4, 7, 9-11"``.

    Examples
    --------
    >>> views_text([0, 1, 2, 3, 7, 9, 10])
    '0-3, 7, 9-10'
    >>> views_text([])
    'none'
    """
    vs = sorted(int(v) for v in views)
    if not vs:
        return "none"
    runs: list[list[int]] = [[vs[0], vs[0]]]
    for v in vs[1:]:
        if v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def capture_views(session_path: str | os.PathLike, settings: CaptureSettings,
                  progress: Progress | None = None, views: list[int] | None = None,
                  rescan: bool = False,
                  on_view: Callable[[int, str], None] | None = None,
                  new_pass: Mapping | None = None) -> list[int]:
    """Capture turntable views into a session folder (as ``fringescan scan``).

    The rig is ``settings.rig`` (a rig file) or the virtual rig; the frames go
    through the same capture loop as the command line's
    (:func:`fringescan.devices.capture.capture_session`).

    Parameters
    ----------
    session_path : path
        Session folder; created with ``settings`` when it holds no session, else
        opened (the rig that captured it is used again, as ``scan --resume``).
    settings : CaptureSettings
    progress : Progress, optional
        ``update(fraction, "view i frame k/n")``; cancellation is checked before each frame.
    views : list of int, optional
        Views to capture (default: every view with missing frames).
    rescan : bool
        Capture the given views again even if complete (their results are removed).
    on_view : callable, optional
        ``on_view(index, "captured")`` after each view (called on the capturing thread).
    new_pass : mapping, optional
        ``{"views": n, "step_deg": s, "tilt_deg": t}``: first append a new
        turntable pass to the existing session (as ``scan --new-pass``;
        ``tilt_deg`` for the virtual rig only) and capture its views.

    Returns
    -------
    list of int
        The views captured.

    Raises
    ------
    Cancelled
        When the progress object asks to stop; finished frames stay on disk.
    ValueError
        Unknown object or protocol, an invalid rig file, or a session whose rig is unknown.
    """
    from fringescan.app.cli import session_calibration, session_rig_spec
    from fringescan.devices.capture import capture_session
    from fringescan.devices.rig import build_rig, load_rig_file, virtual_rig_spec
    from fringescan.devices.virtual import available_meshes
    from fringescan.processing.session import MANIFEST, Session

    progress = ensure_progress(progress)
    root = Path(session_path)
    if (root / MANIFEST).is_file():
        session = Session.open(root)
        spec, rig_path = session_rig_spec(session)
        dev = session.manifest.get("device", {})
        protocol = session.protocol
        if "rig" not in dev and "exposure_ms" in dev:  # sessions from before rig files
            spec["camera"]["exposure_ms"] = float(dev["exposure_ms"])
    elif new_pass is not None:
        raise ValueError(f"{root} holds no session yet: capture the first pass, then add a "
                         "new pass to it")
    else:
        if settings.views < 1:
            raise ValueError(f"the number of views must be at least 1, got {settings.views}")
        protocol = settings.protocol_object()
        session = None
        if settings.rig:
            spec, rig_path = load_rig_file(settings.rig), Path(settings.rig)
        else:
            if settings.object not in available_meshes() and not Path(settings.object).is_file():
                raise ValueError(f"unknown object {settings.object!r}: use one of "
                                 f"{available_meshes()} or a mesh file (mm)")
            spec = virtual_rig_spec(settings.object, int(settings.seed),
                                    {"projector_bits": protocol.bit_depth},
                                    exposure_ms=float(settings.exposure_ms))
            rig_path = None
    progress.update(0.0, "opening the rig")
    rig = build_rig(spec, path=rig_path)
    with rig:
        if session is None:
            calib = session_calibration(rig)
            session = Session.create(
                root, protocol=protocol, calibration=calib,
                angles_deg=[i * float(settings.step_deg) for i in range(int(settings.views))],
                camera_bit_depth=rig.camera.bit_depth, device=rig.describe())
        specs = protocol.frames()
        if new_pass is not None:
            from fringescan.devices.capture import plan_pass

            views = plan_pass(session, spec, views=int(new_pass["views"]),
                              step_deg=float(new_pass["step_deg"]),
                              tilt_deg=new_pass.get("tilt_deg"))
            progress.update(0.0, f"pass {session.views[-1]['pass']}: views {views_text(views)}")
        if views is None:
            views = [v for v in session.view_indices
                     if rescan or not all(session.frame_done(v, i) for i in range(len(specs)))]
        unknown = [v for v in views if v not in session.view_indices]
        if unknown:
            raise ValueError(f"views {unknown} are not in this session "
                             f"(views: {session.view_indices})")
        if rescan:
            for v in views:
                entry = session._view(v)
                for p in session.results_dir(v).glob("*"):
                    p.unlink()
                entry.pop("results", None)
                for i in range(len(specs)):
                    if session.frame_done(v, i):
                        session.frame_path(v, i).unlink()
                entry["status"] = "missing"
        # the New pass dialog had the person remount the object before it started
        ask = (lambda message: True) if new_pass is not None else None
        report = capture_session(session, rig, protocol=protocol, views=list(views),
                                 progress=progress, on_view=on_view, ask=ask)
    progress.update(1.0, f"captured {len(views)} views: {report.summary()}")
    return list(views)


def _maps_of(results: Mapping) -> dict[str, np.ndarray]:
    """Wrapped/unwrapped phase, modulation and mask of one view's graph results."""
    maps: dict[str, np.ndarray] = {}
    for outs in results.values():
        if "phase_set" in outs and "wrapped" not in maps:
            ps = outs["phase_set"]
            maps["wrapped"] = np.asarray(ps["wrapped"][-1])
            if ps.get("modulation") is not None:
                maps["modulation"] = np.asarray(ps["modulation"])
        if "absolute_phase" in outs and "unwrapped" not in maps:
            maps["unwrapped"] = np.asarray(outs["absolute_phase"]["phase"])
        if "mask" in outs and isinstance(outs["mask"], np.ndarray):
            maps["mask"] = np.asarray(outs["mask"], bool)
        if "modulation" in outs and isinstance(outs["modulation"], np.ndarray):
            maps.setdefault("modulation", np.asarray(outs["modulation"]))
        if "height" in outs and isinstance(outs["height"], np.ndarray):
            maps["height"] = np.asarray(outs["height"])
    return maps


def process_views(session_path: str | os.PathLike, views: list[int] | None = None,
                  graph: Any = None, progress: Progress | None = None,
                  on_view: Callable[[int, dict], None] | None = None,
                  check: bool = False) -> dict[int, dict]:
    """Run a processing graph over views of a session (as ``fringescan process``).

    A two-camera session (manifest ``cameras``) is measured by
    :func:`fringescan.processing.stereo.process_stereo_view` instead, view by
    view, as ``fringescan stereo process`` does (``graph`` does not apply to it).

    Parameters
    ----------
    session_path : path
    views : list of int, optional
        Default: every captured view.
    graph : Graph, dict or None
        The per-view graph (or its JSON document) with a ``source.session_view``
        node; default the per-view graph of the shipped whole-session graph
        (:data:`fringescan.plugins.session_nodes.SESSION_GRAPH`), or the built-in
        graph of the session's protocol when that one cannot read it (FFT).
    progress : Progress, optional
        Each view gets an equal share.
    on_view : callable, optional
        ``on_view(index, result)`` after each view, with ``result`` as returned.
    check : bool
        Check the frames, shifts, periods and calibration of the views first
        (``fringescan check``, as ``session.views`` with ``check`` on); a session
        that fails is refused with the findings, nothing processed.

    Returns
    -------
    dict
        ``{view: {"paths": [...], "n_points": int or None, "quality": {figure: value},
        "quality_text": str, "problem": str or None, "maps": {name: (H, W)}}}``; a
        ``problem`` says why a view's result is empty or mostly invalid.

    Raises
    ------
    ValueError
        Incomplete views (naming the missing frames), a graph without a session
        source, a graph that does not validate, or failed checks.
    GraphError
        A node failed (the node is named).
    """
    from fringescan.plugins.graph import Graph
    from fringescan.processing.session import Session
    from fringescan.processing.stereo import is_two_camera_manifest
    from fringescan.resources import graph_path

    progress = ensure_progress(progress)
    session = Session.open(session_path)
    if views is None:
        views = [v for v in session.view_indices if not session.missing_frames(v)]
    incomplete = {v: session.missing_frames(v) for v in views}
    incomplete = {v: m for v, m in incomplete.items() if m}
    if incomplete:
        raise ValueError("the session is incomplete, nothing was processed: " + "; ".join(
            f"view {v}: {len(m)} frames missing, first {m[0].name}"
            for v, m in incomplete.items()) + " (capture or rescan those views)")
    if is_two_camera_manifest(session.manifest):
        return _process_two_camera_views(session_path, views, progress, on_view)
    if graph is None:
        from fringescan.plugins.builtin import default_graph_name

        name = default_graph_name(session.manifest)
        if name == "thesis-sculpture":
            from fringescan.plugins.session_nodes import load_session_graph, view_graph_of

            graph = view_graph_of(load_session_graph())
        else:
            graph = Graph.load(graph_path(name))
    elif isinstance(graph, Mapping):
        graph = Graph.from_dict(graph)
    sources = [n for n in graph.node_ids if graph.node_type(n) == "source.session_view"]
    if not sources:
        raise ValueError("the graph has no 'source.session_view' node to read the session")
    from fringescan.plugins.builtin import (
        apply_reference_plane,
        check_graph_outputs,
        graph_needs_calibration,
        process_view,
        quality_text,
        session_calibration,
    )

    if graph_needs_calibration(graph) and session_calibration(session) is None:
        raise ValueError("this session has no calibration, so the graph cannot triangulate "
                         "points: choose the phase-only graph (wrapped and unwrapped phase and "
                         "the projector coordinate), or add the rig's calibration")
    problems = check_graph_outputs(graph) + graph.validate()
    if problems:
        raise ValueError("the graph is not valid: " + "; ".join(problems))
    apply_reference_plane(graph, session.manifest)
    if check and views:
        from fringescan.processing.checks import check_session

        progress.update(0.0, "checking the frames, shifts and periods")
        checked = check_session(session, list(views), shift_views=list(views)[:1])
        if not checked.ok:
            raise ValueError("the session fails its checks, nothing was processed: "
                             + "; ".join(f.line() for f in checked.errors)
                             + f" (`fringescan check {session_path}` for the report)")
    out: dict[int, dict] = {}
    for k, v in enumerate(views):
        sub = SubProgress(progress, k / len(views), (k + 1) / len(views), prefix=f"view {v}: ")
        r = process_view(graph, session_path, v, progress=sub)
        # the same per-view figures as `fringescan process`; an empty or mostly invalid
        # view is flagged with its reason (the window shows it), never passed as a success
        out[v] = {"paths": [os.fspath(p) for p in r["paths"]], "n_points": r["n_points"],
                  "quality": {q: x for q, x in r["quality"].items()
                              if isinstance(x, (int, float, str, type(None)))},
                  "quality_text": quality_text(r["quality"]), "problem": r["problem"],
                  "maps": _maps_of(r["results"])}
        if on_view is not None:
            on_view(v, out[v])
    progress.update(1.0, f"processed {len(views)} views")
    return out


def _process_two_camera_views(session_path: str | os.PathLike, views: list[int],
                              progress: Progress,
                              on_view: Callable[[int, dict], None] | None) -> dict[int, dict]:
    """:func:`process_views` of a two-camera session: both cameras' phase, matched, triangulated.

    Each view as ``fringescan stereo process`` measures it (its ``results/points.ply``
    and quality in the manifest); an empty or mostly invalid view is returned with its
    ``problem``, as for one camera.
    """
    from fringescan.processing.stereo import process_stereo_view

    out: dict[int, dict] = {}
    for k, v in enumerate(views):
        sub = SubProgress(progress, k / len(views), (k + 1) / len(views), prefix=f"view {v}: ")
        r = process_stereo_view(session_path, int(v), progress=sub)
        out[v] = {"paths": list(r["paths"]), "n_points": r["n_points"],
                  "quality": dict(r["quality"]),
                  # the line `stereo process` prints, without its "view N: " (the ring adds it)
                  "quality_text": re.sub(r"^view \d+: ", "", r["quality_text"]),
                  "problem": r["problem"], "maps": r.get("maps", {})}
        if on_view is not None:
            on_view(v, out[v])
    progress.update(1.0, f"processed {len(views)} views (two cameras)")
    return out


def build_session_model(session_path: str | os.PathLike, graph: Any = None, *,
                        texture: Mapping | None = None,
                        progress: Progress | None = None) -> dict:
    """Stitch + mesh with a whole-session graph's own nodes and parameters, then texture.

    The part of ``graph`` after its ``session.views`` node
    (:func:`fringescan.plugins.session_nodes.model_graph`: registration, meshing,
    ``session.save_model``) runs on the clouds Process wrote, so the model is the
    one the graph run from the editor or ``fringescan run`` gives; then the
    textured viewing copy (:func:`fringescan.processing.model.texture_session`).

    Parameters
    ----------
    session_path : path
        A processed session.
    graph : Graph, dict or None
        A graph with one ``session.views`` node (or its JSON document); default the
        shipped :data:`~fringescan.plugins.session_nodes.SESSION_GRAPH`.
    texture : mapping, optional
        Keyword arguments of :func:`~fringescan.processing.model.texture_session`.
    progress : Progress, optional
        The graph 0-80 %, the texture 80-100 %.

    Returns
    -------
    dict
        As :func:`fringescan.processing.model.build_model`: ``registration`` (the
        document written), ``mesh`` (``model/mesh.json``), ``textured`` (the OBJ),
        ``rescan`` (views the registration flagged); plus ``graph`` (the document run).

    Raises
    ------
    GraphError
        A node failed (named, with its reason); nothing of the model is written
        when registration or meshing fails.
    """
    import json

    from fringescan.plugins.graph import Graph
    from fringescan.plugins.session_nodes import load_session_graph, model_graph
    from fringescan.processing.model import model_paths, texture_session

    progress = ensure_progress(progress)
    if graph is None:
        graph = load_session_graph()
    elif isinstance(graph, Mapping):
        graph = Graph.from_dict(graph)
    g = model_graph(graph, session_path)
    g.execute(progress=SubProgress(progress, 0.0, 0.8))
    paths = model_paths(session_path)
    reg = json.loads(paths["registration"].read_text(encoding="utf-8"))
    # mesh.json holds the meshing parameters, as `fringescan mesh` records them (the
    # meshing node hands them to session.save_model with the hole report)
    props = json.loads(paths["mesh_info"].read_text(encoding="utf-8"))
    files = texture_session(session_path, progress=SubProgress(progress, 0.8, 1.0, "texture: "),
                            **dict(texture or {}))
    rescan = [int(v) for v, d in zip(reg["views"], reg["diagnostics"], strict=True)
              if d["rescan"]]
    progress.update(1.0, f"model: {props['triangles']} triangles from {len(reg['views'])} views")
    return {"registration": reg, "mesh": props, "textured": os.fspath(files[0]),
            "rescan": rescan, "graph": g.to_dict()}


# --------------------------------------------------------------------------- worker process
class _QueueProgress:
    """Progress of the child process: updates go to a queue, cancel is a shared event."""

    def __init__(self, queue: Any, cancel: Any) -> None:
        self.queue, self.cancel = queue, cancel

    def update(self, fraction: float, message: str = "") -> None:  # noqa: D102
        self.queue.put(("progress", float(fraction), str(message)))

    def cancelled(self) -> bool:  # noqa: D102
        return self.cancel.is_set()


def _child_main(kind: str, kwargs: dict, queue: Any, cancel: Any) -> None:
    """Entry point of the worker process: run :func:`capture_views` or :func:`process_views`."""
    from fringescan.processing.progress import Cancelled

    if hasattr(os, "nice"):
        os.nice(10)  # background work: the window (and the X server) keep the CPU first
    # OpenMP threads (Open3D's ICP and Poisson) sleep instead of spinning while they wait,
    # so they leave the cores to the window between their parallel regions.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    progress = _QueueProgress(queue, cancel)
    from fringescan.processing.locking import session_lock

    folder = kwargs.get("session_path")
    lock = (session_lock(folder, f"the fringescan window ({kind})") if folder
            else contextlib.nullcontext())
    try:
        with lock:  # one writer per session: the window's work and the commands exclude each other
            _run_job(kind, kwargs, queue, progress)
    except Cancelled:
        queue.put(("cancelled",))
    except Exception as exc:  # reported to the window, never lost in the child
        msg = str(exc) if type(exc).__name__ == "GraphError" else f"{type(exc).__name__}: {exc}"
        queue.put(("error", msg))


def _run_job(kind: str, kwargs: dict, queue: Any, progress: Any) -> None:
    """The job itself (under the session lock of :func:`_child_main`)."""
    if kind == "capture":
        result = capture_views(progress=progress,
                               on_view=lambda v, s: queue.put(("view", v, s, None)),
                               **kwargs)
    elif kind == "model":
        result = build_session_model(progress=progress, **kwargs)
    elif kind == "export":
        from fringescan.processing.model import export_session_mesh

        progress.update(0.0, f"exporting {kwargs.get('fmt', '')}")
        result = [os.fspath(p) for p in export_session_mesh(**kwargs)]
    else:
        result = process_views(progress=progress,
                               on_view=lambda v, r: queue.put(("view", v, "processed", r)),
                               **kwargs)
        # the maps went with each view already; the summary carries only paths and counts
        result = {v: {k: x for k, x in r.items() if k != "maps"} for v, r in result.items()}
    queue.put(("done", result))


def _warm_up_multiprocessing() -> None:
    import multiprocessing as mp
    import multiprocessing.popen_spawn_posix  # noqa: F401 (imported by the first start)

    ctx = mp.get_context("spawn")
    ctx.Event()
    ctx.Queue().close()


class ProcessWorker(QThread):
    """Runs a capture or a processing in a separate process; reports by Qt signals.

    The virtual rig's ray casting and parts of the processing hold Python's GIL
    for hundreds of milliseconds; in another process they cannot freeze the
    window. This thread only relays the child's queue to signals.

    Signals
    -------
    progressed(float, str), view_event(int, str, object), succeeded(object),
    failed(str, object), was_cancelled()
    """

    progressed = Signal(float, str)
    view_event = Signal(int, str, object)
    succeeded = Signal(object)
    failed = Signal(str, object)
    was_cancelled = Signal()

    def __init__(self, kind: str, kwargs: dict, parent: Any = None,
                 target: Callable | None = None) -> None:
        super().__init__(parent)
        import multiprocessing as mp

        self._ctx = mp.get_context("spawn")
        self._kind, self._kwargs = kind, kwargs
        # The child's entry point: ``target(kind, kwargs, queue, cancel)``, a module-level
        # function (spawn pickles it by name); default the panel's capture/process jobs.
        self._target = _child_main if target is None else target
        self._queue = self._ctx.Queue()
        self._cancel = self._ctx.Event()

    def cancel(self) -> None:
        """Ask the child to stop at its next cancellation check."""
        self._cancel.set()

    def run(self) -> None:  # noqa: D102 (the relay thread)
        import queue as _q

        proc = self._ctx.Process(target=self._target, daemon=True,
                                 args=(self._kind, self._kwargs, self._queue, self._cancel))
        try:
            proc.start()
        except Exception as exc:  # out of memory or processes, or a frozen/odd interpreter
            self.failed.emit(f"could not start the {self._kind} process: "
                             f"{' '.join(str(exc).split())}", exc)
            return
        outcome = None
        while outcome is None:
            try:
                msg = self._queue.get(timeout=0.1)
            except _q.Empty:
                if proc.is_alive():
                    continue
                try:  # the last message may arrive just after the child ended
                    msg = self._queue.get(timeout=1.0)
                except _q.Empty:
                    outcome = ("error", f"the {self._kind} process ended unexpectedly "
                                        f"(exit code {proc.exitcode})")
                    break
            if msg[0] == "progress":
                self.progressed.emit(msg[1], msg[2])
            elif msg[0] == "view":
                self.view_event.emit(int(msg[1]), msg[2], msg[3])
            else:
                outcome = msg
        proc.join(10)
        if outcome[0] == "done":
            self.succeeded.emit(outcome[1])
        elif outcome[0] == "cancelled":
            self.was_cancelled.emit()
        else:
            self.failed.emit(outcome[1], None)


def _narrow(box: QComboBox, chars: int = 14) -> None:
    """A combo box as wide as ``chars`` characters, not as its longest item (tooltips and
    the open list show the whole text)."""
    box.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
    box.setMinimumContentsLength(chars)


# --------------------------------------------------------------------------- the ring
class ViewRing(QWidget):
    """The turntable views on a circle, coloured by state; click one to select it."""

    view_clicked = Signal(int)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        # small enough for a 1280 x 720 screen; the circle scales with the widget
        self.setMinimumSize(150, 190)
        self.angles: dict[int, float] = {}
        self.states: dict[int, str] = {}
        self.reasons: dict[int, str] = {}
        #: the turntable pass of each view (absent: 0); pass N is drawn on a circle 0.6**N as big
        self.passes: dict[int, int] = {}
        self.selected: int | None = None
        self.setMouseTracking(True)

    def set_views(self, angles: Mapping[int, float], states: Mapping[int, str],
                  passes: Mapping[int, int] | None = None) -> None:
        """Show views ``{index: angle_deg}`` with states ``{index: state}`` and their
        turntable passes ``{index: pass}`` (default: all pass 0, one circle)."""
        self.angles = dict(angles)
        self.passes = {v: int(p) for v, p in (passes or {}).items() if v in self.angles}
        self.states = {v: states.get(v, "missing") for v in self.angles}
        self.reasons = {v: r for v, r in self.reasons.items() if v in self.angles}
        if self.selected not in self.angles:
            self.selected = next(iter(self.angles), None)
        self.update()

    def set_state(self, view: int, state: str, reason: str = "") -> None:
        """Change one view's state (``reason`` shown as its tooltip when flagged)."""
        self.states[view] = state
        if reason:
            self.reasons[view] = reason
        else:
            self.reasons.pop(view, None)
        self.update()

    _LEGEND_PX = 56  # four legend rows of 13 px, drawn top left

    def _circle(self) -> tuple[QPointF, float]:
        """Centre and radius of the ring, below the legend so that neither hides the other."""
        w, h = self.width(), self.height() - self._LEGEND_PX
        return QPointF(w / 2, self._LEGEND_PX + h / 2), 0.38 * max(min(w, h), 40)

    def pass_radius(self, number: int) -> float:
        """Radius of the circle of a turntable pass (pass 0 outermost)."""
        return self._circle()[1] * 0.6 ** int(number)

    def _centres(self) -> dict[int, QPointF]:
        c, _ = self._circle()
        out = {}
        for v, a in self.angles.items():
            r = self.pass_radius(self.passes.get(v, 0))
            # angle 0 at the top, counter-clockwise as the turntable turns seen from above
            out[v] = c + QPointF(-r * math.sin(math.radians(a)), -r * math.cos(math.radians(a)))
        return out

    def paintEvent(self, event: Any) -> None:  # noqa: D102
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing)
        c, r = self._circle()
        p.setPen(QPen(QColor("#888888"), 1, Qt.DashLine))
        for number in sorted(set(self.passes.values()) | {0}):
            rp = self.pass_radius(number)
            p.drawEllipse(c, rp, rp)
        p.setFont(QFont("Sans", 8))
        # the fullest circle sets the marker size, so the markers of one ring never overlap
        per = [sum(1 for v in self.angles if self.passes.get(v, 0) == k)
               / self.pass_radius(k) * r for k in set(self.passes.values()) | {0}]
        n = max(per, default=len(self.angles))
        rad = max(6.0, min(16.0, math.pi * r / max(n, 1) * 0.8))
        for v, at in self._centres().items():
            p.setPen(QPen(QColor("#ffd54a") if v == self.selected else QColor("#202020"),
                          3 if v == self.selected else 1))
            p.setBrush(QColor(STATE_COLOURS.get(self.states.get(v, "missing"), "#707070")))
            p.drawEllipse(at, rad, rad)
            p.setPen(QColor("#ffffff"))
            p.drawText(QRectF(at.x() - rad, at.y() - rad, 2 * rad, 2 * rad),
                       int(Qt.AlignCenter), str(v))
        p.setPen(QColor("#404040"))
        y = 4
        for state in ("missing", "captured", "processed", "flagged"):
            p.setBrush(QColor(STATE_COLOURS[state]))
            p.drawRect(QRectF(4, y + 2, 8, 8))
            p.drawText(QRectF(16, y, 160, 12), int(Qt.AlignLeft | Qt.AlignVCenter),
                       STATE_LABELS[state])
            y += 13
        p.end()

    def _view_at(self, pos: QPointF) -> int | None:
        best, dist = None, 1e9
        for v, c in self._centres().items():
            d = math.hypot(c.x() - pos.x(), c.y() - pos.y())
            if d < dist:
                best, dist = v, d
        return best if dist < 22 else None

    def mousePressEvent(self, event: Any) -> None:  # noqa: D102
        v = self._view_at(event.position())
        if v is not None:
            self.selected = v
            self.update()
            self.view_clicked.emit(v)

    def mouseMoveEvent(self, event: Any) -> None:  # noqa: D102
        v = self._view_at(event.position())
        if v is None:
            self.setToolTip("")
        else:
            state = STATE_LABELS.get(self.states.get(v, "missing"), "missing")
            number = self.passes.get(v, 0)
            text = (f"view {v} at {self.angles[v]:g}\u00b0"
                    + (f" (pass {number})" if number else "") + f": {state}")
            reason = self.reasons.get(v, "")
            if reason:  # the reason names the view too: say it once
                text += "\n" + re.sub(rf"^view {v}: ", "", reason)
            self.setToolTip(text)


# --------------------------------------------------------------------------- new pass
NEW_PASS_TEXT = (
    "A new pass is a second ring of views of the same object, standing another way on the "
    "turntable: tilt it or lay it on its side (turn it over for the underside), so that the "
    "top and the underside are measured instead of filled. Stitch + mesh registers the "
    "passes to each other.")


class NewPassDialog(QDialog):
    """Asks how the new pass is captured: views, step, and (virtual rig) the object's tilt."""

    def __init__(self, parent: QWidget | None = None, *, virtual: bool = True,
                 number: int = 1, views: int = 6, step_deg: float = 60.0,
                 tilt_deg: float = 60.0) -> None:
        super().__init__(parent)
        self.setWindowTitle(f"New pass {number}")
        text = QLabel(NEW_PASS_TEXT + ("" if virtual else
                                       "\n\nTurn the object over or tilt it now, then press OK."))
        text.setWordWrap(True)
        self.views = QSpinBox()
        self.views.setRange(1, 360)
        self.views.setValue(int(views))
        self.step = QDoubleSpinBox()
        self.step.setRange(0.0, 360.0)
        self.step.setValue(float(step_deg))
        self.step.setSuffix("\u00b0")
        self.tilt = QDoubleSpinBox()
        self.tilt.setRange(-180.0, 180.0)
        self.tilt.setValue(float(tilt_deg) if virtual else 0.0)
        self.tilt.setSuffix("\u00b0")
        self.tilt.setEnabled(virtual)
        self.tilt.setToolTip("virtual rig: the object turned about the horizontal x axis "
                             "through the turntable axis" if virtual else
                             "a real rig: you tilt the object by hand")
        form = QFormLayout()
        form.addRow("views", self.views)
        form.addRow("step", self.step)
        form.addRow("tilt (virtual rig)", self.tilt)
        box = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        box.accepted.connect(self.accept)
        box.rejected.connect(self.reject)
        lay = QVBoxLayout(self)
        lay.addWidget(text)
        lay.addLayout(form)
        lay.addWidget(box)
        self.virtual = virtual

    def values(self) -> dict:
        """``{"views", "step_deg", "tilt_deg"}`` as :func:`capture_views` takes them
        (``tilt_deg`` None on a real rig)."""
        return {"views": int(self.views.value()), "step_deg": float(self.step.value()),
                "tilt_deg": float(self.tilt.value()) if self.virtual else None}


# --------------------------------------------------------------------------- the panel
class SessionPanel(QWidget):
    """Capture settings, the ring of views, capture / process / rescan with progress and cancel.

    Signals
    -------
    session_changed(str)
        A session folder was opened or created.
    view_selected(int)
    view_processed(int, object)
        A view's result (see :func:`process_views`), as soon as that view is done.
    capture_finished(object), process_finished(object), model_finished(object),
    export_finished(object)
        The list of captured views / the dict of processed results / what
        :func:`fringescan.processing.model.build_model` returned / the files exported.
    work_failed(str)
        A capture or processing failed or was cancelled (the message says which).
    busy_changed(bool)
    live_requested(str, float)
        The user asked for the live preview of this object at this exposure (ms).
    rig_changed(str)
        A rig file was chosen (its path), or the virtual rig (``""``).
    """

    session_changed = Signal(str)
    view_selected = Signal(int)
    view_processed = Signal(int, object)
    capture_finished = Signal(object)
    process_finished = Signal(object)
    model_finished = Signal(object)
    export_finished = Signal(object)
    live_requested = Signal(str, float)
    rig_changed = Signal(str)
    work_failed = Signal(str)
    busy_changed = Signal(bool)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        from fringescan.devices.virtual import available_meshes
        from fringescan.processing.patterns import PROTOCOLS

        self.session_path: str | None = None
        self.graph_provider: Callable[[], Any] | None = None
        self._worker: ProcessWorker | None = None
        self._kind = ""
        self._processing: list[int] | None = None  # the views the running process was given
        self._pending_note = ""  # what the running process leaves out, said when it ends
        self.last_result: Any = None
        self.last_message = ""

        self.device = QComboBox()
        self.device.addItem(VIRTUAL_RIG_TEXT, None)
        self.device.addItem(CHOOSE_RIG_TEXT, "choose")
        self.device.addItem(NEW_RIG_TEXT, "new")
        self.device.setToolTip("the virtual rig, or a rig file with your camera, projector and "
                               "turntable (README: Scanning with your own hardware)")
        self._device_index = 0
        self.device.activated.connect(self._device_chosen)
        for box in (self.device,):
            _narrow(box)
        self.object = QComboBox()
        self.object.addItems(available_meshes())
        self.object.setEditable(True)
        self.object.setCurrentText("bunny")
        self.object.setToolTip("built-in mesh of the virtual rig, or a mesh file in mm")
        self.protocol = QComboBox()
        self.protocol.addItems(list(PROTOCOLS))
        self.protocol.setCurrentText("demo")
        _narrow(self.object)
        _narrow(self.protocol)
        self.protocol_info = QLabel("")
        self.protocol_info.setWordWrap(True)
        self.bits = QSpinBox()
        self.bits.setRange(1, 14)
        self.bits.setToolTip("projector bit depth: each bit halves the frame rate (Table 4.1)")
        self.rate = QLabel("")
        self.rate.setWordWrap(True)  # no width forced on the panel by one long line
        self.exposure = exposure_spin_box("longer saturates (see the histogram)")
        self.n_views = QSpinBox()
        self.n_views.setRange(1, 360)
        self.n_views.setValue(12)
        self.step = QDoubleSpinBox()
        self.step.setRange(0.0, 360.0)
        self.step.setValue(30.0)
        self.step.setSuffix("\u00b0")
        self.step.setToolTip("turntable rotation between views (the thesis: 30 degrees)")
        self.folder = QLineEdit()
        self.folder.setPlaceholderText("session folder")
        browse = QPushButton("...")
        browse.setMaximumWidth(30)
        browse.clicked.connect(self._browse)

        self.ring = ViewRing()
        self.ring.view_clicked.connect(self.view_selected.emit)
        self.capture_button = QPushButton("Capture")
        self.process_button = QPushButton("Process")
        self.rescan_button = QPushButton("Rescan view")
        self.live_button = QPushButton("Live preview")
        self.live_button.setToolTip("show the live camera image and its histogram to set the "
                                    "exposure before capturing")
        self.live_button.clicked.connect(lambda: self.live_requested.emit(
            self.object.currentText(), float(self.exposure.value())))
        self.model_button = QPushButton("Stitch + mesh")
        self.model_button.setToolTip(
            "register the processed views (turntable prior, checked ICP, loop closure), fuse "
            "them into a watertight mesh and texture it: SESSION/model/")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.capture_button.clicked.connect(lambda: self.capture())
        self.process_button.clicked.connect(lambda: self.process())
        self.rescan_button.clicked.connect(lambda: self.rescan())
        self.model_button.clicked.connect(lambda: self.build_model())
        self.new_pass_button = QPushButton("New pass...")
        self.new_pass_button.setToolTip("another ring of views with the object tilted or turned "
                                        "over: its top and underside measured, not filled")
        self.new_pass_button.clicked.connect(lambda: self.ask_new_pass())
        self.cancel_button.clicked.connect(self.cancel)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.status = QLabel("")
        self.status.setWordWrap(True)
        # a fixed height: a new message repaints the label, never relays out the panel
        self.status.setFixedHeight(3 * self.status.fontMetrics().lineSpacing() + 4)
        self.status.setAlignment(Qt.AlignLeft | Qt.AlignTop)
        self._latest_progress: tuple[float, str] | None = None
        self.last_progress_message = ""
        self._progress_timer = QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(200)
        self._progress_timer.timeout.connect(self._show_progress)

        form = QFormLayout()
        form.addRow("device", self.device)
        form.addRow("object", self.object)
        form.addRow("protocol", self.protocol)
        form.addRow("", self.protocol_info)
        form.addRow("bit depth", self.bits)
        form.addRow("", self.rate)
        form.addRow("exposure", self.exposure)
        form.addRow("views", self.n_views)
        form.addRow("step", self.step)
        row = QHBoxLayout()
        row.addWidget(self.folder)
        row.addWidget(browse)
        form.addRow("session", row)
        # two columns: the panel stays narrow enough for a 1280 px screen beside the 3D view
        buttons = QGridLayout()
        for k, b in enumerate((self.capture_button, self.process_button, self.rescan_button,
                               self.model_button, self.live_button, self.new_pass_button,
                               self.cancel_button)):
            buttons.addWidget(b, k // 2, k % 2)
        lay = QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.ring, 1)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)

        # Start multiprocessing's helpers (its resource tracker) once the window is
        # idle, not in the click that starts the first capture.
        QTimer.singleShot(500, _warm_up_multiprocessing)
        self.protocol.currentTextChanged.connect(self._protocol_changed)
        self.bits.valueChanged.connect(self._bits_changed)
        self._protocol_changed(self.protocol.currentText())

    # ----------------------------------------------------------------- settings
    def _protocol_changed(self, name: str) -> None:
        from fringescan.processing.patterns import PROTOCOLS

        p = PROTOCOLS.get(name)
        if p is None:
            return
        periods = ", ".join(f"{x:g}" for x in p.periods_px)
        self.protocol_info.setText(f"{p.n_frames} frames: {p.n_steps} steps at periods "
                                   f"{periods} px"
                                   + (f", {p.gray_bits} Gray bits" if p.gray_bits else "")
                                   + (" (single-frame FFT)" if p.method == "fft" else ""))
        self.bits.setValue(p.bit_depth)
        self._bits_changed(p.bit_depth)

    def _bits_changed(self, bits: int) -> None:
        self.rate.setText(frame_rate_text(bits))

    # ----------------------------------------------------------------- the rig
    def rig_file(self) -> str | None:
        """The rig file chosen in the device box (None: the virtual rig)."""
        data = self.device.currentData()
        return data if data not in (None, "choose", "new") else None

    def set_rig_file(self, path: str | os.PathLike | None) -> None:
        """Choose a rig file (validated: RigFileError if it is not one) or None."""
        if path is None:
            self.device.setCurrentIndex(0)
            self._device_index = 0
            self.object.setEnabled(True)
            return
        from fringescan.devices.rig import load_rig_file

        path = os.fspath(path)
        load_rig_file(path)
        i = self.device.findData(path)
        if i < 0:
            i = self.device.count() - 2
            self.device.insertItem(i, f"rig file: {Path(path).name}", path)
            self.device.setItemData(i, path, Qt.ToolTipRole)
        self.device.setCurrentIndex(i)
        self._device_index = i
        self.object.setEnabled(False)
        self.rig_changed.emit(path)

    def _device_chosen(self, index: int) -> None:
        data = self.device.itemData(index)
        if data == "choose":
            name, _ = QFileDialog.getOpenFileName(self, "Rig file", "",
                                                  "Rig files (*.yml *.yaml *.json)")
            self._pick_rig(name)
        elif data == "new":
            from fringescan.app.rig_dialog import RigDialog

            dlg = RigDialog(self)
            if dlg.exec():
                self._pick_rig(dlg.saved_path)
            else:
                self.device.setCurrentIndex(self._device_index)
        else:
            self._device_index = index
            self.object.setEnabled(data is None)
            self.rig_changed.emit(data or "")

    def _pick_rig(self, path: str | None) -> None:
        if not path:
            self.device.setCurrentIndex(self._device_index)
            return
        try:
            self.set_rig_file(path)
        except ValueError as exc:
            self.device.setCurrentIndex(self._device_index)
            self._say(f"not a usable rig file: {exc}", error=True)

    def settings(self) -> CaptureSettings:
        """The settings shown."""
        return CaptureSettings(object=self.object.currentText(),
                               protocol=self.protocol.currentText(),
                               bit_depth=int(self.bits.value()),
                               exposure_ms=float(self.exposure.value()),
                               views=int(self.n_views.value()),
                               step_deg=float(self.step.value()),
                               rig=self.rig_file())

    def set_settings(self, s: CaptureSettings) -> None:
        """Show ``s`` (as saved in a project)."""
        self.object.setCurrentText(s.object)
        self.protocol.setCurrentText(s.protocol)
        if s.bit_depth is not None:
            self.bits.setValue(int(s.bit_depth))
        self.exposure.setValue(float(s.exposure_ms))
        self.n_views.setValue(int(s.views))
        self.step.setValue(float(s.step_deg))
        try:
            self.set_rig_file(s.rig)
        except ValueError as exc:  # a project whose rig file moved: say so, keep the rest
            self.set_rig_file(None)
            self._say(f"the project's rig file cannot be used: {exc}", error=True)

    def _browse(self) -> None:
        name = QFileDialog.getExistingDirectory(self, "Session folder")
        if name:
            self.folder.setText(name)
            if (Path(name) / "session.json").is_file():
                self.open_session(name)

    # ----------------------------------------------------------------- session
    def open_session(self, path: str | os.PathLike) -> None:
        """Show an existing session folder (SessionError if it is not one)."""
        from fringescan.processing.session import Session

        s = Session.open(path)
        self.session_path = os.fspath(path)
        self.folder.setText(self.session_path)
        # views off the turntable (a pose, a cloud, no angle) sit at 0 on the ring
        self.ring.set_views({int(v["index"]): float(v.get("angle_deg") or 0.0) for v in s.views},
                            view_states(path, s),
                            {int(v["index"]): int(v.get("pass", 0)) for v in s.views})
        self.ring.reasons = view_reasons(path, s)
        proto = s.manifest.get("protocol", {}).get("name")
        if proto:
            self.protocol.setCurrentText(proto)
        dev = s.manifest.get("device", {})
        if dev.get("kind") == "virtual-rig" and isinstance(dev.get("object"), str):
            # what the session shows, not the last choice for a new one (a resumed capture
            # uses the session's own rig whatever the box says)
            self.object.setCurrentText(dev["object"])
        self.session_changed.emit(self.session_path)

    def selected_view(self) -> int | None:
        """The view selected on the ring."""
        return self.ring.selected

    def select_view(self, view: int) -> None:
        """Select a view on the ring."""
        self.ring.selected = view
        self.ring.update()
        self.view_selected.emit(view)

    # ----------------------------------------------------------------- work
    @property
    def is_busy(self) -> bool:
        """True while a capture or processing runs."""
        return self._worker is not None

    def _start(self, kind: str, kwargs: dict) -> bool:
        if self._worker is not None:
            self._say("busy: cancel the current work first", error=True)
            return False
        self._kind = kind
        self.last_progress_message = ""
        w = ProcessWorker(kind, kwargs, self)
        w.progressed.connect(self._on_progress)
        w.view_event.connect(self._on_view_event)
        w.succeeded.connect(self._on_done)
        w.failed.connect(lambda msg, exc: self._on_failed(msg))
        w.was_cancelled.connect(lambda: self._on_failed(f"{kind} cancelled"))
        w.finished.connect(self._on_thread_finished)
        self._worker = w
        for b in self._work_buttons():
            b.setEnabled(False)
        self.cancel_button.setEnabled(True)
        # In a later turn: QProgressBar.setValue repaints the window synchronously, and
        # with the 3D view that is a full frame (43 ms with llvmpipe) in this turn, on
        # top of starting the worker and the render of what the buttons changed.
        QTimer.singleShot(0, lambda: self.progress.setValue(0) if self._worker is w else None)
        self.busy_changed.emit(True)
        w.start()
        return True

    def _folder(self) -> str | None:
        path = self.folder.text().strip() or self.session_path
        if not path:
            self._say("choose a session folder first", error=True)
            return None
        return path

    def capture(self, views: list[int] | None = None, rescan: bool = False) -> bool:
        """Capture (or resume) the session in the folder on a worker thread."""
        path = self._folder()
        if path is None:
            return False
        settings = self.settings()
        if not (Path(path) / "session.json").is_file():
            angles = {i: i * settings.step_deg for i in range(settings.views)}
            self.ring.set_views(angles, {})
        self.session_path = path
        self._say("capturing..." if not rescan
                  else f"rescanning view{'s' if len(views or []) != 1 else ''} "
                       f"{views_text(views or [])}...")
        return self._start("capture", {"session_path": path, "settings": settings,
                                       "views": views, "rescan": rescan})

    def rescan(self, view: int | None = None) -> bool:
        """Capture one view again (default: the selected view)."""
        view = self.selected_view() if view is None else view
        if view is None:
            self._say("select a view on the ring first", error=True)
            return False
        self.ring.set_state(view, "missing")
        return self.capture(views=[view], rescan=True)

    def new_pass_dialog(self) -> NewPassDialog | None:
        """The dialog of "New pass..." for the open session (None, said, without one)."""
        from fringescan.app.cli import session_rig_spec
        from fringescan.processing.session import Session, SessionError

        path = self._folder()
        if path is None:
            return None
        try:
            s = Session.open(path)
            spec, _ = session_rig_spec(s)
        except (SessionError, ValueError) as exc:
            self._say(f"New pass needs a captured session: {exc}", error=True)
            return None
        number = max((int(v.get("pass", 0)) for v in s.views), default=-1) + 1
        return NewPassDialog(self, virtual=spec.get("scene") is not None, number=number)

    def ask_new_pass(self) -> bool:
        """Session > New pass...: the dialog, then :meth:`new_pass` with what it says."""
        dialog = self.new_pass_dialog()
        if dialog is None or dialog.exec() != QDialog.Accepted:
            return False
        return self.new_pass(**dialog.values())

    def new_pass(self, views: int = 6, step_deg: float = 60.0,
                 tilt_deg: float | None = None) -> bool:
        """Capture a new turntable pass into the open session on a worker thread."""
        path = self._folder()
        if path is None:
            return False
        if not (Path(path) / "session.json").is_file():
            self._say("New pass adds a ring to a captured session: capture the first pass "
                      "first", error=True)
            return False
        self.session_path = path
        self._say(f"capturing a new pass of {views} views...")
        return self._start("capture", {"session_path": path, "settings": self.settings(),
                                       "new_pass": {"views": int(views),
                                                    "step_deg": float(step_deg),
                                                    "tilt_deg": tilt_deg}})

    def process(self, views: list[int] | None = None, redo: bool = False) -> bool:
        """Process captured views in the worker process: the ``session.views`` part of
        :meth:`session_graph` (its per-view graph, its ``check`` and ``views``).

        When the editor holds a per-view graph (a ``source.session_view``) rather than
        a whole-session one, that graph runs on each view instead. A two-camera session
        is measured by both cameras (:func:`process_views`).

        Processing resumes where it stopped: by default only the captured views
        that are not processed yet are processed (a finished view has its
        ``view_NNN/results/points.ply`` on disk and stays as it is); ``redo=True``
        processes every captured view again. Views with missing frames are left
        out and named with their frame counts (:func:`view_reasons`).
        """
        path = self._folder()
        if path is None:
            return False
        if views is None and (Path(path) / "session.json").is_file():
            states = view_states(path)
            todo = [v for v, st in sorted(states.items())
                    if st == "captured" or (redo and st in ("processed", "flagged"))]
            missing = [v for v, st in sorted(states.items()) if st == "missing"]
            reasons = view_reasons(path)
            for v in missing:
                self.ring.set_state(v, "missing", reasons[v])
            skipped = ("; left out: " + "; ".join(reasons[v] for v in missing)) if missing else ""
            if not todo:
                done = [v for v, st in states.items() if st in ("processed", "flagged")]
                self._say(("every captured view is processed already (Process again "
                           "redoes them)" if done else "no captured view to process")
                          + skipped, error=not done)
                return False
            views = todo
            self._pending_note = skipped
        else:
            self._pending_note = ""
        try:
            session_graph, origin = self.session_graph()
        except ValueError as exc:
            self._say(str(exc), error=True)
            return False
        from fringescan.plugins.session_nodes import aggregate_node, parse_views

        agg = session_graph.params(aggregate_node(session_graph))
        graph = None
        if origin == "editor":  # the editor's whole-session graph: its per-view graph
            from fringescan.plugins.session_nodes import view_graph_of

            try:
                graph = view_graph_of(session_graph)
                if agg["views"].strip() and views is not None:  # its selection of views
                    known = (sorted(view_states(path)) if (Path(path) / "session.json")
                             .is_file() else list(views))
                    named = parse_views(agg["views"], known)
                    views = [v for v in views if v in named]
            except ValueError as exc:
                self._say(f"the editor's session graph: {exc}", error=True)
                return False
            if views is not None and not views:
                self._say(f"the editor's session graph names views {agg['views']}: none of "
                          "them is left to process", error=True)
                return False
        elif self.graph_provider is not None:  # the editor's per-view graph, as before
            g = self.graph_provider()
            if g is not None and any(g.node_type(n) == "source.session_view"
                                     for n in g.node_ids):
                graph = g
        self._processing = list(views) if views is not None else None
        self._say(f"processing views {views_text(views)}..." if views is not None
                  else "processing...")
        return self._start("process", {"session_path": path, "views": views,
                                       "graph": None if graph is None else graph.to_dict(),
                                       "check": bool(agg["check"])})

    def session_graph(self) -> tuple[Any, str]:
        """The whole-session graph the buttons run, and whose it is (``"editor"`` or
        ``"shipped"``).

        The editor's graph when it holds a ``session.views`` node (so a parameter
        changed there changes what Process and Stitch + mesh do), else the shipped
        :data:`~fringescan.plugins.session_nodes.SESSION_GRAPH`. Raises ValueError
        when the editor's graph holds more than one ``session.views`` node.
        """
        from fringescan.plugins.session_nodes import aggregate_node, load_session_graph

        g = self.graph_provider() if self.graph_provider is not None else None
        if g is not None and aggregate_node(g) is not None:
            return g, "editor"
        return load_session_graph(registry=None if g is None else g.registry), "shipped"

    def build_model(self, texture_triangles: int = 40000, texture_px: int = 1024,
                    depth: int | None = None) -> bool:
        """Stitch, mesh and texture the processed views on a worker (``SESSION/model/``).

        The registration, meshing and ``session.save_model`` nodes of
        :meth:`session_graph` with their parameters
        (:func:`build_session_model`), then a textured viewing copy; views the
        registration asks to rescan are flagged on the ring. ``depth`` (None: the
        graph's) overrides the Poisson octree depth for this run.
        """
        path = self._folder()
        if path is None:
            return False
        try:
            graph, origin = self.session_graph()
        except ValueError as exc:
            self._say(str(exc), error=True)
            return False
        if depth is not None:
            for n in graph.node_ids:
                if graph.node_type(n) == "mesh.poisson":
                    graph.set_param(n, "depth", int(depth))
        whose = "the editor's session graph" if origin == "editor" else "thesis-session"
        self._say(f"stitching and meshing ({whose})...")
        return self._start("model", {"session_path": path, "graph": graph.to_dict(),
                                     "texture": {"triangles": int(texture_triangles),
                                                 "texture_size_px": int(texture_px)}})

    def export_mesh(self, output: str | os.PathLike, fmt: str | None = None,
                    texture_px: int = 0, triangles: int | None = None,
                    frame: str = "object") -> bool:
        """Export the session's mesh (``model/mesh.ply``) on a worker, as ``fringescan export``.

        ``fmt`` defaults to the suffix of ``output`` (stl, ply, obj, glb, step);
        ``texture_px`` > 0 bakes a texture atlas (OBJ and GLB); ``triangles``
        the resolution (None: the format's default, 0: every triangle);
        ``frame`` "object" or "camera".
        """
        path = self._folder()
        if path is None:
            return False
        fmt = (fmt or Path(output).suffix.lstrip(".")).lower()
        fmt = "step" if fmt == "stp" else fmt
        self._say(f"exporting {Path(output).name}...")
        job = {"session_path": path, "fmt": fmt, "output": os.fspath(output),
               "texture_size_px": int(texture_px), "frame": frame}
        if triangles is not None:
            job["triangles"] = int(triangles) or "full"
        return self._start("export", job)

    def _work_buttons(self) -> tuple:
        return (self.capture_button, self.process_button, self.rescan_button,
                self.model_button, self.new_pass_button)

    def cancel(self) -> None:
        """Ask the running capture or processing to stop."""
        if self._worker is not None:
            self._worker.cancel()
            self._say("cancelling...")

    def wait(self, ms: int = 60000) -> bool:
        """Block until the worker ends (shutdown); True if it ended."""
        return True if self._worker is None else self._worker.wait(ms)

    def _on_view_event(self, view: int, state: str, result: Any = None) -> None:
        problem = result.get("problem") if isinstance(result, dict) else None
        if state == "processed" and problem:
            # An empty or mostly invalid result is flagged with its reason, never a success.
            self.ring.set_state(view, "flagged", f"view {view}: {problem}")
            self._say(f"view {view} flagged: {problem}", error=True)
        else:
            reason = result.get("quality_text", "") if isinstance(result, dict) else ""
            self.ring.set_state(view, state)
            if reason and state == "processed":
                self.ring.reasons[view] = f"view {view}: {reason}"
        if state == "processed" and result is not None:
            self.view_processed.emit(view, result)

    def _on_progress(self, fraction: float, message: str) -> None:
        # Shown at most every 0.2 s: each repaint is a flush to the X server, which
        # waits on it while the worker keeps the cores busy.
        self._latest_progress = (fraction, message)
        self.last_progress_message = message
        if not self._progress_timer.isActive():
            self._progress_timer.start()

    def _show_progress(self) -> None:
        if self._latest_progress is not None:
            fraction, message = self._latest_progress
            self._latest_progress = None
            self.progress.setValue(int(round(fraction * 1000)))
            self.status.setText(message)

    def _on_done(self, result: Any) -> None:
        self.last_result = result
        if self._kind == "capture":
            self._say(f"captured views {views_text(result)}" if result
                      else "every view was captured already")
            if self.session_path:
                self.open_session(self.session_path)
            self.capture_finished.emit(result)
        elif self._kind == "export":
            self._say("exported " + ", ".join(Path(p).name for p in result))
            self.export_finished.emit(result)
        elif self._kind == "model":
            reg = result["registration"]
            for v, d in zip(reg["views"], reg["diagnostics"], strict=True):
                if d["rescan"]:
                    self.ring.set_state(int(v), "flagged", f"registration: {d['reason']}")
            m = result["mesh"]
            text = (f"model: {m['triangles']} triangles, "
                    + ("watertight" if m["watertight"] else "not watertight (holes)")
                    + f", area {m['area_mm2']:.0f} mm\u00b2, "
                    f"volume {m['volume_mm3'] / 1000:.0f} cm\u00b3")
            if reg.get("loop_closure_deg") is not None:
                text += (f"; loop closure {reg['loop_closure_deg']:.3f}\u00b0 / "
                         f"{reg['loop_closure_mm']:.3f} mm")
            if result["rescan"]:
                text += f"; rescan views {views_text(result['rescan'])}"
            self._say(text)
            self.model_finished.emit(result)
        else:
            self._say((f"processed views {views_text(sorted(result))}" if result
                       else "nothing to process") + self._pending_note)
            self.process_finished.emit(result)

    def _on_failed(self, message: str) -> None:
        if self._kind == "process":
            import re

            m = re.search(r"view (\d+):", self.last_progress_message)
            if m and "cancelled" not in message:
                self.ring.set_state(int(m.group(1)), "flagged", message)
        shown = message
        if self.session_path and (Path(self.session_path) / "session.json").is_file():
            # the disk says what is finished: those views stay (and stay shown), the rest
            # say why they are not processed
            states = view_states(self.session_path)
            reasons = view_reasons(self.session_path)
            for v, s in states.items():
                if self.ring.states.get(v) != "flagged" or s == "flagged":
                    self.ring.set_state(v, s, reasons.get(v, ""))
            if self._kind == "process" and message == "process cancelled":
                done = [v for v in (self._processing or []) if states.get(v) == "processed"]
                left = [v for v in (self._processing or []) if states.get(v) == "captured"]
                shown = (f"processing cancelled: views {views_text(done)} processed, "
                         f"{views_text(left)} not processed (Process resumes with them)")
        self._say(shown, error=True)
        self.work_failed.emit(message)

    def _on_thread_finished(self) -> None:
        w, self._worker = self._worker, None
        if w is not None:
            w.deleteLater()
        for b in self._work_buttons():
            b.setEnabled(True)
        self.cancel_button.setEnabled(False)
        self.busy_changed.emit(False)

    def _say(self, text: str, error: bool = False) -> None:
        if self._latest_progress is not None:  # the bar catches up; the message is this one
            self.progress.setValue(int(round(self._latest_progress[0] * 1000)))
            self._latest_progress = None
            self._progress_timer.stop()
        self.last_message = text
        self.status.setStyleSheet("color: #d04040" if error else "")
        self.status.setText(text)
