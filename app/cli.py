"""The ``fringescan`` command line: scan, process, run a graph, list nodes and protocols.

Every long step shows a progress bar; errors a user can act on are printed as
one clear line (exit status 2), never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

EXIT_USAGE = 2


class TqdmProgress:
    """A :class:`fringescan.processing.progress.Progress` drawn with tqdm."""

    def __init__(self, desc: str, disable: bool = False) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=1000, desc=desc, unit="‰", disable=disable, leave=True,
                         bar_format="{desc}: {percentage:3.0f}%|{bar}| "
                                    "{elapsed}<{remaining} {postfix}")
        self._last = 0

    def update(self, fraction: float, message: str = "") -> None:
        n = int(round(min(max(fraction, 0.0), 1.0) * 1000))
        if n > self._last:
            self._bar.update(n - self._last)
            self._last = n
        if message:
            self._bar.set_postfix_str(message[:40], refresh=False)

    def cancelled(self) -> bool:
        return False

    def close(self) -> None:
        self.update(1.0)
        self._bar.close()


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


# --------------------------------------------------------------------------- scan
def _console_ask(message: str) -> bool:
    if not sys.stdin or not sys.stdin.isatty():
        raise OSError(f"{message}: standard input is not a terminal to confirm on")
    return input(f"{message} (Enter to go on, q to stop): ").strip().lower() not in ("q", "quit")


def session_rig_spec(session, rig_file: str | None = None) -> tuple[dict, Path | None]:
    """The rig that captured a session (to resume or rescan it), or ``rig_file`` if given.

    Sessions from before rig files (``device.kind == "virtual-rig"`` without a
    ``rig`` entry) get the virtual rig they were captured on.
    """
    from fringescan.devices.rig import load_rig_file, virtual_rig_spec

    if rig_file is not None:
        return load_rig_file(rig_file), Path(rig_file)
    dev = session.manifest.get("device", {})
    if "rig" in dev:
        path = dev.get("rig_file")
        return dev["rig"], (Path(path) if path else None)
    if dev.get("kind") == "virtual-rig":
        return virtual_rig_spec(dev["object"], int(dev["seed"]), dev.get("config")), None
    raise ValueError(f"{session.root} does not say which rig captured it; resume it with "
                     "--rig RIG_FILE")


def session_calibration(rig):
    """The calibration a new session starts with: the rig file's, else the scene's truth.

    Raises
    ------
    ValueError
        A real rig without a calibration file (with the command that makes one).
    """
    import numpy as np

    from fringescan.processing.session import Calibration, load_calibration

    if rig.calibration_path is not None:
        return load_calibration(rig.calibration_path)
    if rig.scene is not None:
        cfg = rig.scene.config
        return Calibration(rig.scene.camera_model(), rig.scene.projector_model(),
                           turntable_axis_point=np.asarray(cfg.turntable_axis_point_mm),
                           turntable_axis_direction=np.asarray(cfg.turntable_axis_direction),
                           source="virtual rig: true parameters")
    raise ValueError("the rig file names no calibration: capture board poses with "
                     "`fringescan calibrate capture --rig RIG OUT`, calibrate them with "
                     "`fringescan calibrate procam ... --output rig.yml`, and add "
                     "'calibration: rig.yml' to the rig file")


def _plan_new_pass(session, spec: dict, args: argparse.Namespace) -> str | None:
    """Append the views of ``--new-pass`` to a session; the line to print, None on a refusal."""
    from fringescan.devices.capture import plan_pass
    from fringescan.processing.session import SessionError

    try:
        new = plan_pass(session, spec, views=args.views, step_deg=args.step_deg,
                        tilt_deg=args.tilt_deg)
    except (ValueError, SessionError) as exc:
        _fail(str(exc))
        return None
    number = session.views[-1]["pass"]
    how = (f"the virtual object tilted by {args.tilt_deg or 0.0:g} deg"
           if spec.get("scene") is not None else
           "the object turned over or tilted on the turntable: you are asked to confirm "
           "before its first view")
    return (f"pass {number} of {session.root}: {len(new)} views x {args.step_deg:g} deg "
            f"(views {new[0]}..{new[-1]}), {how}")


def cmd_scan(args: argparse.Namespace) -> int:
    """``scan`` under the session's write lock (one writer; stray temporaries of a killed
    writer removed before a resume)."""
    from fringescan.processing.locking import remove_stray_temporaries, session_lock
    from fringescan.processing.session import SessionError

    out = Path(args.output)
    existing = args.resume or args.rescan is not None or args.new_pass
    if existing and not out.is_dir():
        raise SessionError(f"no session folder at {out}" + (
            ": --new-pass adds a pass to a session you captured (scan it first without "
            "--new-pass)" if args.new_pass else ""))
    with session_lock(out, "fringescan scan"):
        if existing:
            stray = remove_stray_temporaries(out)
            if stray:
                print(f"removed {len(stray)} unfinished temporary files of an interrupted "
                      "write", file=sys.stderr)
        return _cmd_scan(args)


def _cmd_scan(args: argparse.Namespace) -> int:
    from fringescan.devices.capture import capture_session
    from fringescan.devices.rig import build_rig, load_rig_file, virtual_rig_spec
    from fringescan.devices.virtual import available_meshes
    from fringescan.processing.patterns import get_protocol
    from fringescan.processing.progress import Cancelled
    from fringescan.processing.session import Session, SessionError

    out = Path(args.output)
    if args.new_pass and (args.resume or args.rescan is not None):
        return _fail("--new-pass starts a new pass; --resume/--rescan continue the views there "
                     "are: use one of them")
    if args.tilt_deg is not None and not args.new_pass:
        return _fail("--tilt-deg mounts the object of a new pass: use it with --new-pass")
    if args.rescan is not None:
        args.resume = True
    if args.resume or args.new_pass:
        session = Session.open(out)
        spec, rig_path = session_rig_spec(session, args.rig)
        protocol = session.protocol
        if args.new_pass:
            new_pass = _plan_new_pass(session, spec, args)
            if new_pass is None:
                return 2
    else:
        protocol = get_protocol(args.protocol)
        if args.views < 1:
            return _fail("--views must be at least 1")
        if args.rig:
            spec, rig_path = load_rig_file(args.rig), Path(args.rig)
        else:
            if args.object not in available_meshes() and not Path(args.object).is_file():
                return _fail(f"unknown object '{args.object}': use one of {available_meshes()} "
                             "or a path to a mesh file (mm)")
            # The virtual projector shows the protocol's gray levels (Table 4.1 bit depth).
            config = {"projector_bits": protocol.bit_depth,
                      "projector_gamma": 1.0 if args.gamma is None else args.gamma}
            spec, rig_path = virtual_rig_spec(args.object, args.seed, config,
                                              turntable=args.turntable), None
    from fringescan.devices.manual import console_prompt

    rig = build_rig(spec, path=rig_path, prompt=console_prompt)
    bar = TqdmProgress(f"scan {out.name}", disable=args.quiet)
    t0 = time.time()
    report = None
    try:
        with rig:
            if not (args.resume or args.new_pass):
                calib = session_calibration(rig)
                if tuple(calib.camera.size) != tuple(rig.camera.resolution):
                    return _fail(f"the calibration is for a {calib.camera.size[0]}x"
                                 f"{calib.camera.size[1]} camera but the rig's camera is "
                                 f"{rig.camera.resolution[0]}x{rig.camera.resolution[1]}")
                angles = [i * args.step_deg for i in range(args.views)]
                try:
                    session = Session.create(
                        out, protocol=protocol, calibration=calib, angles_deg=angles,
                        camera_bit_depth=rig.camera.bit_depth, reference=args.reference_plane,
                        device=rig.describe())
                except SessionError as exc:
                    return _fail(str(exc))
                if args.reference_plane and rig.scene is not None:
                    # Eq. 2.5 needs L, D and f0; on the virtual rig they are known exactly.
                    session.manifest["reference_plane"] = rig.scene.reference_plane_parameters(
                        float(protocol.periods_px[-1]))
                    session.save_manifest()
            elif args.new_pass:
                print(new_pass)
            else:
                if args.rescan is not None:
                    removed = session.discard_view(args.rescan)
                    print(f"rescanning view {args.rescan} of {out} ({removed} old frames "
                          "removed)")
                print(f"resuming {out}: {len(session.missing_frames())} frames missing")
            report = capture_session(session, rig, protocol=protocol, progress=bar,
                                     ask=_console_ask)
    except (KeyboardInterrupt, Cancelled):
        bar.close()
        print(f"\ninterrupted: the frames written so far are kept; "
              f"continue with: fringescan scan {out} --resume", file=sys.stderr)
        return 130
    bar.close()
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"captured {report.frames} frames in {time.time() - t0:.1f} s into {out} "
          f"({len(session.views)} views x {protocol.n_frames} frames, protocol "
          f"'{protocol.name}', rig '{rig.name}')")
    if report.frames:
        print(f"capture loop: {report.summary()}")
    return 0


# --------------------------------------------------------------------------- process
def _load_graph(name_or_path: str):
    from fringescan.plugins.graph import Graph
    from fringescan.resources import graph_path

    p = Path(name_or_path)
    if not p.is_file():
        p = graph_path(name_or_path.removesuffix(".json"))
        if not p.is_file():
            raise FileNotFoundError(f"no graph file or built-in graph named '{name_or_path}'")
    return Graph.load(p), p


def cmd_process(args: argparse.Namespace) -> int:
    """``process`` under the session's write lock (a scan or another process is refused)."""
    from fringescan.processing.locking import session_lock
    from fringescan.processing.session import SessionError

    if not Path(args.session).is_dir():
        raise SessionError(f"no session folder at {args.session}")
    from fringescan.processing.locking import remove_stray_temporaries

    with session_lock(args.session, "fringescan process"):
        remove_stray_temporaries(args.session)  # a killed writer's, now that we hold the lock
        return _cmd_process(args)


def _cmd_process(args: argparse.Namespace) -> int:
    from fringescan.plugins.builtin import (
        MIN_VALID_FRACTION,
        apply_reference_plane,
        check_graph_outputs,
        graph_needs_calibration,
        process_view,
        quality_text,
        session_calibration,
    )
    from fringescan.processing.session import Session

    session = Session.open(args.session)
    from fringescan.processing.stereo import is_two_camera_manifest

    if is_two_camera_manifest(session.manifest):
        return _fail(f"{args.session} is a two-camera session (manifest 'cameras'): measure it "
                     f"with `fringescan stereo process {args.session}`")
    if args.outputs == "phase" and args.graph:
        return _fail("--outputs phase runs the built-in 'phase-only' graph; leave out --graph "
                     f"{args.graph} (or put the phase outputs into your graph's outputs)")
    graph_name = args.graph or _default_graph_for(session, args.outputs)
    try:
        views = (session.view_indices if not args.views
                 else [int(v) for v in args.views.split(",")])
    except ValueError:
        return _fail(f"--views expects comma-separated view indices, got '{args.views}'")
    unknown = [v for v in views if v not in session.view_indices]
    if unknown:
        return _fail(f"views {unknown} are not in this session (views: {session.view_indices})")
    clouds = [v for v in views if "cloud" in session._view(v)]
    if clouds and not args.views and len(clouds) < len(views):
        # a mixed session: the point-cloud views are measured already (`stitch` reads them);
        # a session of clouds only, or a cloud asked for by --views, is refused by name below
        print(f"views {', '.join(map(str, clouds))} are point clouds (manifest 'cloud'): "
              "nothing to process, `fringescan stitch` uses them as they are")
        views = [v for v in views if v not in clouds]
    incomplete = {v: session.missing_frames(v) for v in views}
    incomplete = {v: m for v, m in incomplete.items() if m}
    if incomplete:
        lines = [f"view {v}: {len(m)} frames missing, first {m[0].name}"
                 for v, m in incomplete.items()]
        return _fail("the session is incomplete, nothing was processed:\n  "
                     + "\n  ".join(lines)
                     + f"\nfinish the capture with: fringescan scan {args.session} --resume")
    graph, gpath = _load_graph(graph_name)
    sources = [n for n in graph.node_ids if graph.node_type(n) == "source.session_view"]
    if not sources:
        return _fail(f"graph {gpath.name} has no 'source.session_view' node to read the session")
    if "reference" in [graph.params(n).get("reference") and "reference" for n in sources] \
            and "reference" not in session.manifest:
        return _fail(f"graph {gpath.name} needs a reference-plane view; capture one with "
                     "`fringescan scan ... --reference-plane`")
    if graph_needs_calibration(graph) and session_calibration(session) is None:
        cal_name = session.manifest.get("calibration", "calibration.yml")
        why = ('its manifest says "calibration": null' if cal_name is None
               else f"{cal_name} is missing")
        return _fail(f"graph {gpath.name} triangulates points and needs a calibration, but "
                     f"{args.session} has none ({why}): get the phase maps with `fringescan "
                     f"process {args.session} --outputs phase`, or add the rig's calibration")
    problems = check_graph_outputs(graph)
    if problems:
        return _fail(f"graph {gpath.name}: " + "\n  ".join(problems))
    apply_reference_plane(graph, session.manifest)
    status = _apply_sets(graph, args.set)
    if status:
        return status
    problems = graph.validate()
    if problems:
        return _fail(f"graph {gpath.name} is not valid:\n  " + "\n  ".join(problems))
    if not args.no_check:
        # Frames are checked before use (every view), the declared shifts and periods
        # against the first view's images: an input that cannot be right stops here, named.
        from fringescan.processing.checks import check_session

        report = check_session(session, views, shift_views=views[:1])
        for f in report.warnings:
            print(f.line(), file=sys.stderr)
        if not report.ok:
            lines = "\n  ".join(f.line() for f in report.errors)
            return _fail(f"{args.session} fails its checks, nothing was processed:\n  {lines}"
                         f"\n(`fringescan check {args.session}` for the whole report; "
                         "--no-check processes anyway)")
    t0 = time.time()
    bad = []
    for v in views:
        bar = TqdmProgress(f"process view {v}", disable=args.quiet)
        try:
            out = process_view(graph, args.session, v, progress=bar)
        finally:
            bar.close()
        print(f"view {v}: {quality_text(out['quality'])}")
        for path in out["paths"]:
            print(f"  wrote {path}")
        if out["problem"]:
            bad.append((v, out["problem"]))
            print(f"{'warning' if args.keep_invalid else 'error'}: view {v}: {out['problem']}",
                  file=sys.stderr)
    print(f"processed {len(views)} views in {time.time() - t0:.1f} s with graph {gpath.name}")
    if bad and not args.keep_invalid:
        first = bad[0]
        return _fail(f"{len(bad)} of {len(views)} views have an empty or mostly invalid result "
                     f"(view {first[0]}: {first[1]}); below {100 * MIN_VALID_FRACTION:g} % "
                     "valid a view is an error: check its frames with `fringescan check "
                     f"{args.session}`, or keep such results with --keep-invalid")
    return 0


def _default_graph_for(session, outputs: str = "points") -> str:
    if outputs == "phase":
        return "phase-only"
    from fringescan.plugins.builtin import default_graph_name

    return default_graph_name(session.manifest)


# --------------------------------------------------------------------------- run
def _parse_value(text: str):
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _apply_sets(graph, items: list[str] | None) -> int:
    """Apply ``--set NODE.PARAM=VALUE`` overrides; returns an exit status (0: fine)."""
    for item in items or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            return _fail(f"--set expects NODE.PARAM=VALUE, got '{item}'")
        key, value = item.split("=", 1)
        node_id, param = key.split(".", 1)
        if node_id not in graph.node_ids:
            return _fail(f"--set names node '{node_id}', which is not in the graph "
                         f"(nodes: {', '.join(graph.node_ids)})")
        try:
            declared = graph.node_class(node_id).param(param)
        except (KeyError, ValueError):
            declared = None
        # Text and choice parameters take the text as typed ("-1" stays "-1").
        text = declared is not None and declared.type in ("str", "choice")
        graph.set_param(node_id, param, value if text else _parse_value(value))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    graph, gpath = _load_graph(args.graph)
    status = _apply_sets(graph, args.set)
    if status:
        return status
    problems = graph.validate()
    if problems:
        return _fail(f"graph {gpath.name} is not valid:\n  " + "\n  ".join(problems))
    bar = TqdmProgress(f"run {gpath.name}", disable=args.quiet)
    t0 = time.time()
    results = graph.execute(progress=bar)
    bar.close()
    from fringescan.plugins.builtin import quality_text, view_quality

    for node_id, outs in results.items():
        shown = {k: v for k, v in outs.items() if isinstance(v, (str, int, float))}
        if shown:
            print(f"{node_id}: {shown}")
    # A whole-session graph (``thesis-session``) measures its views inside one node, which
    # reports each view's state and figures: printed per view, as `process` does.
    rows = [r for outs in results.values() if isinstance(outs.get("report"), dict)
            for r in (outs["report"].get("views") or []) if isinstance(r, dict) and "view" in r]
    for r in rows:
        print(f"view {r['view']} ({float(r.get('angle_deg') or 0.0):g} deg): {r.get('state')}, "
              f"{r.get('why') or r.get('quality')}")
    q = view_quality(graph, results)
    if rows and not any(v is not None for v in q.values()):
        states = [str(r.get("state")) for r in rows]
        counts = ", ".join(f"{states.count(s)} {s}" for s in ("done", "cached", "failed")
                           if states.count(s))
        points = sum(int(r.get("n_points") or 0) for r in rows)
        print(f"quality: {len(rows)} views ({counts}), {points} points in all; each view's "
              "figures above")
    else:
        print(f"quality: {quality_text(q)}")
    print(f"ran {len(results)} nodes in {time.time() - t0:.1f} s")
    return 0


# --------------------------------------------------------------------------- listings
def cmd_nodes(args: argparse.Namespace) -> int:
    from fringescan.plugins.registry import discover

    reg = discover()
    for name in sorted(reg.types()):
        cls = reg.get(name)
        params = ", ".join(f"{p.name}[{p.unit}]" if p.unit else p.name for p in cls.params)
        summary = cls.description.splitlines()[0] if cls.description else ""
        print(f"{name} (v{cls.version}): {summary}"
              + (f"\n    params: {params}" if params else ""))
    for ep, msg in reg.errors:
        print(f"skipped plugin '{ep}': {msg}", file=sys.stderr)
    return 0


def cmd_protocols(args: argparse.Namespace) -> int:
    from fringescan.processing.patterns import PROTOCOLS

    for name, p in PROTOCOLS.items():
        t = p.timing()
        periods = ", ".join(f"{x:g}" for x in p.periods_px)
        print(f"{name}: {p.n_frames} frames; {p.n_steps} steps at periods [{periods}] px, "
              f"axis {p.axis}, {p.bit_depth}-bit projection ({t.frame_rate_fps:g} fps, "
              f"{t.exposure_ms:g} ms per frame)")
    return 0


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fringescan",
        description="3D shape measurement by fringe projection. Lengths are in millimetres, "
                    "angles in degrees, fringe periods in projector pixels.")
    ap.add_argument("--version", action="version", version=_version())
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("scan", help="capture a session (turntable views) with a rig or the "
                                    "virtual rig",
                       description="Capture fringe images of an object on a turntable into a "
                                   "session folder, with the devices of a rig file (--rig) or "
                                   "the built-in virtual rig (a pinhole camera 1280x1024 14-bit "
                                   "and a 1920x1080 projector, baseline 600 mm at about 1.1 m).")
    s.add_argument("output", help="session folder to create (or to resume with --resume)")
    s.add_argument("--rig", default=None, metavar="RIG_FILE",
                   help="rig file (YAML/JSON: camera, projector, turntable, calibration; see "
                        "the README and examples/rigs/); default: the virtual rig")
    s.add_argument("--object", default="bunny",
                   help="virtual rig only: built-in mesh (bunny, plane, sphere, cylinder, "
                        "step_gauge, dome) or a mesh file in millimetres (default: bunny)")
    s.add_argument("--views", type=int, default=12,
                   help="number of turntable views (default: 12, the thesis's sculpture)")
    s.add_argument("--step-deg", type=float, default=30.0,
                   help="turntable rotation between views, degrees (default: 30)")
    s.add_argument("--protocol", default="thesis-sculpture",
                   help="pattern protocol (see `fringescan protocols`; default: "
                        "thesis-sculpture, 16 steps at 2048 and 512...4 px, 146 frames a view; "
                        "'demo' is 4 steps at 2048/128/16 px, 14 frames)")
    s.add_argument("--turntable", choices=("virtual", "manual"), default="virtual",
                   help="virtual rig only: virtual turns the object; manual: you are asked to "
                        "turn it and confirm before each view (default: virtual)")
    s.add_argument("--gamma", type=float, default=None,
                   help="projector gamma of the virtual projector (default: 1.0, linear)")
    s.add_argument("--reference-plane", action="store_true",
                   help="also capture a flat reference plane (for the reference-plane method)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    s.add_argument("--resume", action="store_true",
                   help="continue an interrupted capture in OUTPUT (settings come from its "
                        "manifest)")
    s.add_argument("--rescan", type=int, default=None, metavar="VIEW",
                   help="capture view VIEW of OUTPUT again, replacing its frames and "
                        "discarding its results")
    s.add_argument("--new-pass", action="store_true",
                   help="add a turntable pass to the existing session OUTPUT: --views views "
                        "--step-deg apart, the object tilted or turned over (its underside "
                        "and top measured); process and stitch register the passes together")
    s.add_argument("--tilt-deg", type=float, default=None,
                   help="virtual rig only, with --new-pass: tilt the object by this many "
                        "degrees about the horizontal x axis for the pass (default: 0)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_scan)

    p = sub.add_parser("process", help="turn a session into per-view point clouds (PLY)",
                       description="Run a processing graph over every view of a session and "
                                   "write results/points.ply (x y z in mm, normals, intensity, "
                                   "modulation) beside each view's frames.")
    p.add_argument("session", help="session folder")
    p.add_argument("--graph", default=None,
                   help="built-in graph name or JSON file (default: by the session's protocol: "
                        "fft-single for single-frame, heterodyne for heterodyne-3f, graycode "
                        "for Gray-code protocols, else thesis-sculpture)")
    p.add_argument("--views", default=None, help="comma-separated view indices (default: all)")
    p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="override a graph parameter, e.g. height.L=1100 (mm); repeatable; "
                        "see `fringescan nodes` for every parameter and its unit")
    p.add_argument("--outputs", choices=("points", "phase"), default="points",
                   help="points: the default graph (needs a calibration); phase: wrapped and "
                        "unwrapped phase and the projector coordinate as float32 TIFF in "
                        "results/ (graph phase-only; no calibration needed)")
    p.add_argument("--keep-invalid", action="store_true",
                   help="keep going with exit status 0 when a view's result is empty or "
                        "mostly invalid (under 5 %% of the lit area); it is still reported")
    p.add_argument("--no-check", action="store_true",
                   help="skip the checks of the frames, shifts, periods and calibration "
                        "that run before processing (`fringescan check` runs them alone)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_process)

    r = sub.add_parser("run", help="run any processing graph (JSON)")
    r.add_argument("graph", help="graph JSON file or built-in graph name")
    r.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="override a parameter (value as JSON, or text); repeatable")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)

    n = sub.add_parser("nodes", help="list the registered processing nodes and their parameters")
    n.set_defaults(func=cmd_nodes)
    pr = sub.add_parser("protocols", help="list the built-in pattern protocols")
    pr.set_defaults(func=cmd_protocols)

    from fringescan.app import (
        cli_batch,
        cli_calibrate,
        cli_check,
        cli_devices,
        cli_edit,
        cli_gui,
        cli_stitch,
    )

    cli_devices.add_commands(sub)
    cli_check.add_commands(sub)
    cli_calibrate.add_commands(sub)
    cli_stitch.add_commands(sub)
    cli_gui.add_commands(sub)
    cli_batch.add_commands(sub)
    cli_edit.add_commands(sub)
    from fringescan.app import cli_stream

    cli_stream.add_commands(sub)
    from fringescan.app import cli_stereo

    cli_stereo.add_commands(sub)
    return ap


def _version() -> str:
    from fringescan import __version__

    return f"fringescan {__version__}"


def _interrupted_message(args: argparse.Namespace) -> str:
    """What Ctrl-C kept, and how to go on, in one line."""
    cmd = getattr(args, "command", "") or "command"
    where = getattr(args, "session", None) or getattr(args, "output", None) or ""
    again = " ".join(getattr(args, "argv", None) or [cmd])
    if cmd == "process":
        kept = ("the views processed before are kept and the one in progress is unchanged "
                "(every result is written whole or not at all)")
    elif cmd in ("stitch", "mesh", "export"):
        kept = "nothing was half-written: the model files are the previous ones"
    else:
        kept = "nothing was half-written"
    return (f"interrupted: {kept}; continue with: fringescan {again}"
            if where else f"interrupted: {kept}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fringescan`` command."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    from fringescan.devices.base import DeviceError
    from fringescan.processing.session import SessionError

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("\n" + _interrupted_message(args), file=sys.stderr)
        return 130
    except (SessionError, OSError, ValueError, DeviceError) as exc:
        return _fail(str(exc))
    except Exception as exc:  # graph errors name the failing node
        from fringescan.plugins.graph import GraphError

        if isinstance(exc, GraphError):
            return _fail(str(exc))
        raise


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
