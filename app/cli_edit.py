"""``fringescan edit``: the edits applied to the fused clouds before meshing.

The window's crop box, lasso eraser and base-plane removal write
``model/edits.json`` (:mod:`fringescan.processing.cloud_edit`); ``fringescan
mesh`` applies them. This command lists them, adds a crop box or a base-plane
cut from the terminal, removes the last one or clears them all, so a batch
run can use the same edits as the window.

Register with ``cli_edit.add_commands(sub)`` in :func:`fringescan.app.cli.build_parser`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _describe(e: dict) -> str:
    import numpy as np

    if e["op"] == "crop":
        c = np.round(e["center"], 1).tolist()
        h = np.round(np.asarray(e["half_size"]) * 2, 1).tolist()
        return f"crop box: centre {c} mm, size {h} mm, keep {e.get('keep', 'inside')}"
    if e["op"] == "erase":
        return f"lasso erase: {len(e['polygon_px'])}-point polygon drawn on a " \
               f"{e['size_px'][0]} x {e['size_px'][1]} px view"
    n = np.round(e["normal"], 4).tolist()
    margin = e.get("margin_mm", 1.0)
    return f"plane cut: normal {n}, offset {e['offset']:.2f} mm, margin {margin} mm"


def _fused_points(session: str) -> Any:
    """The registered views fused in the model frame (as ``fringescan mesh`` fuses them)."""
    import numpy as np

    from fringescan.processing.meshing import fuse_views
    from fringescan.processing.model import registration_document
    from fringescan.processing.registration import read_session_views

    reg = registration_document(session)
    d = read_session_views(session)
    if d["views"] != reg["views"]:
        raise ValueError(f"the views changed since the registration; run `fringescan stitch "
                         f"{session}` first")
    merged = [x["merged"] for x in reg["diagnostics"]]
    pts, _, _ = fuse_views(d["clouds"], np.asarray(reg["poses"]), merged)
    return pts


def cmd_edit(args: argparse.Namespace) -> int:
    """List, add, undo or clear the session's edits (model/edits.json)."""
    import numpy as np

    from fringescan.processing import cloud_edit as ce
    from fringescan.processing.locking import session_lock
    from fringescan.processing.session import SessionError

    if not Path(args.session).is_dir():
        return _fail(f"no session folder at {args.session}")
    try:
        with session_lock(args.session, "fringescan edit"):
            edits = ce.load_edits(args.session)
            changed = False
            if args.clear:
                edits, changed = [], True
            if args.undo:
                if not edits:
                    return _fail("there is no edit to undo")
                edits.pop()
                changed = True
            if args.crop is not None:
                c, h = np.asarray(args.crop[:3]), np.asarray(args.crop[3:])
                edits.append(ce.crop_box(c, h / 2.0))
                changed = True
            if args.remove_base_plane:
                pts = _fused_points(args.session)
                keep = ce.apply_edits(pts, edits)
                up = None
                try:
                    from fringescan.processing.session import Session

                    cal = Session.open(args.session).calibration
                    up = -np.asarray(cal.turntable_axis_direction, dtype=np.float64)
                    if up[1] > 0:  # the camera's y is down: up has negative y
                        up = -up
                except Exception:  # no axis: fit without the hint
                    up = None
                n, off, share = ce.fit_base_plane(pts[keep], up, threshold_mm=args.margin_mm)
                edits.append(ce.plane_cut(n, off, margin_mm=args.margin_mm))
                print(f"base plane: {share:.0%} of the kept points within {args.margin_mm} mm")
                changed = True
            if changed:
                path = ce.save_edits(args.session, edits)
                print(f"wrote {path}" if edits else f"removed {path} (no edits)")
    except (ce.EditError, SessionError, FileNotFoundError, ValueError, OSError) as exc:
        return _fail(str(exc).strip("'\""))
    if not edits:
        print("no edits: `fringescan mesh` meshes every registered point")
        return 0
    for i, e in enumerate(edits):
        print(f"{i}: {_describe(e)}")
    if not changed or args.remove_base_plane or args.crop is not None:
        try:
            pts = _fused_points(args.session)
        except (FileNotFoundError, ValueError):
            return 0  # not stitched yet: nothing to count
        keep = ce.apply_edits(pts, edits)
        print(f"{int(keep.sum()):,} of {len(pts):,} registered points kept "
              f"({keep.mean():.1%}); frame: model (view 0 camera), mm")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``edit`` to the ``fringescan`` parser."""
    e = subparsers.add_parser(
        "edit", help="list or change the edits applied before meshing (crop, erase, plane)",
        description="The crop box, lasso and base-plane edits made in the window live in "
                    "SESSION/model/edits.json and `fringescan mesh` applies them. Without an "
                    "option: list them and count the points they keep.")
    e.add_argument("session", help="the session folder")
    e.add_argument("--crop", nargs=6, type=float, metavar=("CX", "CY", "CZ", "SX", "SY", "SZ"),
                   help="add a crop box: centre and size along the model frame's x, y, z (mm)")
    e.add_argument("--remove-base-plane", action="store_true",
                   help="fit the plane the object stands on (after `fringescan stitch`) and "
                        "add a cut removing it and everything below")
    e.add_argument("--margin-mm", type=float, default=1.0,
                   help="base plane: points within this of the plane go too (default 1 mm)")
    e.add_argument("--undo", action="store_true", help="remove the last edit")
    e.add_argument("--clear", action="store_true", help="remove every edit")
    e.set_defaults(func=cmd_edit)
