"""``fringescan stereo scan|process``: two cameras and one projector (binocular).

``stereo scan OUT`` renders a two-camera session of the virtual rig (a second
camera beside the first, the projector between them) with its true calibration;
``stereo process SESSION`` measures each view by phase matching between the two
cameras (:func:`fringescan.processing.stereo.process_stereo_view`), each camera's
phase unwrapped as the protocol asks (temporal, Gray code, or heterodyne beats for
``heterodyne-3f``), writes ``view_XXX/results/points.ply`` and prints each view's
quality (with each camera's ambiguous share) and, where the projector is calibrated
too, how the camera-projector depth of each camera agrees.
User errors and empty or mostly invalid results: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _triple(text: str, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        raise ValueError(f"{what} expects X,Y,Z in mm (e.g. 1200,0,0), got '{text}'")
    return v


def cmd_scan(args: argparse.Namespace) -> int:
    """Render a two-camera session of the virtual rig."""
    from fringescan.devices.virtual import (
        RigConfig,
        VirtualRig,
        available_meshes,
        render_two_camera_session,
    )
    from fringescan.processing.calibration_io import parse_size
    from fringescan.processing.patterns import PROTOCOLS

    if args.protocol not in PROTOCOLS:
        return _fail(f"unknown protocol '{args.protocol}': use one of {sorted(PROTOCOLS)}")
    if PROTOCOLS[args.protocol].to_dict().get("method") != "phase-shift":
        return _fail(f"protocol '{args.protocol}' is not a phase-shift sequence; the two-camera "
                     "path unwraps each camera temporally, by Gray code or by heterodyne beats: "
                     "use e.g. fast-4step, thesis-cylinder, graycode-4step or heterodyne-3f")
    if args.object not in available_meshes():
        return _fail(f"unknown object '{args.object}': use one of {available_meshes()}")
    if args.views < 1:
        return _fail("--views must be at least 1")
    try:
        centre = _triple(args.second_camera, "--second-camera")
        size = parse_size(args.camera_size, "--camera-size")
    except ValueError as exc:
        return _fail(str(exc))
    # the default field of view at any size: f scales with the width (as the tests bin)
    cfg = RigConfig(camera_size=size, camera_f_px=2835.0 * size[0] / 1280,
                    second_camera={"center_mm": centre})
    rig = VirtualRig(args.object, cfg, rng=args.seed)
    angles = [i * args.step_deg for i in range(args.views)]
    render_two_camera_session(rig, args.output, PROTOCOLS[args.protocol], angles_deg=angles,
                              seed=args.seed)
    if not args.quiet:
        print(f"two-camera session of '{args.object}' in {args.output}: {args.views} view(s), "
              f"second camera at {centre} mm, protocol {args.protocol}")
    return 0


def cmd_process(args: argparse.Namespace) -> int:
    """Measure the views of a two-camera session, under its write lock (as ``process``)."""
    from pathlib import Path

    from fringescan.processing.locking import remove_stray_temporaries, session_lock
    from fringescan.processing.session import SessionError

    if not Path(args.session).is_dir():
        raise SessionError(f"no session folder at {args.session}")
    with session_lock(args.session, "fringescan stereo process"):
        remove_stray_temporaries(args.session)  # a killed writer's, now that we hold the lock
        return _process(args)


def _process(args: argparse.Namespace) -> int:
    from fringescan.processing.session import Session
    from fringescan.processing.stereo import is_two_camera_manifest, process_stereo_view

    session = Session.open(args.session)
    if not is_two_camera_manifest(session.manifest):
        return _fail(f"{args.session} is a one-camera session (no 'cameras' list of two in "
                     "session.json): process it with `fringescan process`")
    views = session.view_indices
    if args.views:
        try:
            views = [int(v) for v in args.views.split(",") if v.strip()]
        except ValueError:
            return _fail(f"--views expects comma-separated view indices, got '{args.views}'")
        unknown = sorted(set(views) - set(session.view_indices))
        if unknown:
            return _fail(f"views {unknown} are not in this session "
                         f"(views: {session.view_indices})")
    if args.eps is not None and not 0.0 <= args.eps < 3.1416:
        return _fail(f"--eps is 3 sigma of one wrapped phase map in rad (0 to pi), got {args.eps}")
    bad = []
    for v in views:
        out = process_stereo_view(args.session, v, agreement=not args.no_agreement,
                                  eps=args.eps)
        if out["problem"]:
            bad.append(f"view {v}: {out['problem']}")
            continue
        if not args.quiet:
            print(out["quality_text"])
    if bad:
        return _fail(f"{len(bad)} of {len(views)} views have an empty or mostly invalid result: "
                     + "; ".join(bad))
    return 0


def add_commands(sub: Any) -> None:
    """Add ``stereo scan`` and ``stereo process`` to the ``fringescan`` sub-commands.

    Examples
    --------
    >>> ap = argparse.ArgumentParser(prog="fringescan")
    >>> add_commands(ap.add_subparsers(dest="command"))
    >>> a = ap.parse_args(["stereo", "process", "S", "--views", "0"])
    >>> a.session, a.views, a.func.__name__
    ('S', '0', 'cmd_process')
    """
    st = sub.add_parser("stereo", help="two cameras and one projector (binocular)",
                        description="Two-camera sessions: the depth comes from the two cameras "
                                    "(phase matching along rectified rows); the projector only "
                                    "supplies the fringes.")
    ss = st.add_subparsers(dest="stereo_command")
    sc = ss.add_parser("scan", help="render a two-camera session of the virtual rig")
    sc.add_argument("output", help="new session folder")
    sc.add_argument("--object", default="sphere", help="built-in mesh (default sphere)")
    sc.add_argument("--protocol", default="thesis-cylinder",
                    help="phase-shift protocol: temporal, Gray code or heterodyne, e.g. "
                         "heterodyne-3f (default thesis-cylinder)")
    sc.add_argument("--second-camera", default="1200,0,0",
                    help="second camera's centre X,Y,Z in mm in camera 1's frame (default "
                         "1200,0,0: the projector at 600,0,0 sits between the cameras)")
    sc.add_argument("--camera-size", default="1280x1024", help="both cameras' WxH (the field "
                    "of view stays the default's)")
    sc.add_argument("--views", type=int, default=1)
    sc.add_argument("--step-deg", type=float, default=30.0)
    sc.add_argument("--seed", type=int, default=0)
    sc.add_argument("--quiet", action="store_true")
    sc.set_defaults(func=cmd_scan)
    pr = ss.add_parser("process", help="measure a two-camera session")
    pr.add_argument("session", help="session folder")
    pr.add_argument("--views", default=None, help="comma-separated view indices (default: all)")
    pr.add_argument("--no-agreement", action="store_true",
                    help="skip the camera-projector comparison")
    pr.add_argument("--eps", type=float, default=None,
                    help="heterodyne protocols: 3 sigma of one wrapped phase map (rad), checked "
                         "against the beat chain's noise amplification and setting its "
                         "ambiguity margins (default: margin pi/4, no check)")
    pr.add_argument("--quiet", action="store_true")
    pr.set_defaults(func=cmd_process)
