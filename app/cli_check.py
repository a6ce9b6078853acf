"""``fringescan check SESSION``: every frame, shift, period and the calibration, without processing.

Prints the report of :func:`fringescan.processing.checks.check_session` grouped by
view, errors first, each finding with its fix (``--json``: the same as JSON). Exit
status 1 when there is an error, 0 otherwise (warnings allowed), 2 for a user error
(no session, unknown view) with one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

EXIT_ERRORS = 1
EXIT_USAGE = 2


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _parse_views(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--views expects comma-separated view indices, got '{text}'") from None


def cmd_check(args: argparse.Namespace) -> int:
    """Run the checks of a session and print the report; the exit status says the verdict."""
    from fringescan.processing.checks import check_session
    from fringescan.processing.session import Session, SessionError

    try:
        views = _parse_views(args.views)
        session = Session.open(args.session)
        report = check_session(session, views)
    except (SessionError, ValueError, OSError) as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps(report.to_dict(), indent=1))
    else:
        print(f"fringescan check {args.session}")
        print(report.text())
    return 0 if report.ok else EXIT_ERRORS


def add_commands(sub: Any) -> None:
    """Add ``check`` to the ``fringescan`` sub-command parsers.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.

    Examples
    --------
    >>> ap = argparse.ArgumentParser(prog="fringescan")
    >>> add_commands(ap.add_subparsers(dest="command"))
    >>> a = ap.parse_args(["check", "S", "--views", "0,2", "--json"])
    >>> a.session, a.views, a.json
    ('S', '0,2', True)
    """
    c = sub.add_parser(
        "check", help="check a session's frames, shifts, periods and calibration (no processing)",
        description="Check every frame (bit depth and code range against camera.bit_depth, "
                    "codes stored in the top bits, 8-bit frames among deeper ones, repeated, "
                    "black, half-exposed or signal-free frames, saturation), the declared "
                    "shift_rad and period_px against the images (sign, degrees, phase origin, "
                    "period typos) and the calibration (finite values, rotation, R = I with "
                    "T = 0, T in metres, R/T inverted, plausible depths). Exit status 1 when "
                    "there is an error.")
    c.add_argument("session", help="session folder")
    c.add_argument("--views", default=None, help="comma-separated view indices (default: all)")
    c.add_argument("--json", action="store_true", help="machine-readable report")
    c.set_defaults(func=cmd_check)


def main_check(argv: list[str]) -> int:
    """``fringescan check`` on its own (tests; ``fringescan.app.cli.main`` runs the same).

    Examples
    --------
    >>> main_check(["/nonexistent/session"])
    2
    """
    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["check", *argv])
    return args.func(args)
