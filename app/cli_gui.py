"""``fringescan gui``: declared here, without Qt, so the command line starts fast and
works where the GUI extra (PySide6, pyvistaqt) is not installed."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cmd_gui(args: argparse.Namespace) -> int:
    """``fringescan gui [PROJECT]``: import the window only now."""
    try:
        from fringescan.app import gui
    except ImportError as exc:
        print(f"fringescan: error: the desktop application needs the GUI extra "
              f"(pip install 'fringescan[gui]'): {exc}", file=sys.stderr)
        return 2
    argv = [args.project] if args.project else []
    if args.exit_when_shown:
        argv.append("--exit-when-shown")
    return gui.main(argv)


def add_commands(subparsers: Any) -> None:
    """Add ``gui`` to the ``fringescan`` command line (``subparsers`` of its parser)."""
    g = subparsers.add_parser("gui", help="open the desktop application",
                              description="Open the fringescan window: live preview, capture "
                                          "on the virtual rig, process, stitch and mesh, view "
                                          "clouds and the textured mesh with a cutting plane, "
                                          "export (STL, PLY, OBJ, GLB, STEP), edit graphs.")
    g.add_argument("project", nargs="?", default=None,
                   help="project file (.fsproj) or session folder to open")
    g.add_argument("--exit-when-shown", action="store_true",
                   help="print the launch-to-window time and quit once the window is shown")
    g.set_defaults(func=cmd_gui)
