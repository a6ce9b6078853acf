"""GUI tests: a real window under a display (Xvfb; scripts/test.sh starts one).

Without a display, PySide6 (the gui extra) or pytest-qt (the test extra), the
modules here are not collected at all (they import Qt at the top) and the
session header says why, so the core's tests run the same with the Qt layer
uninstalled.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

# pyvistaqt picks its Qt binding through qtpy: use the one fringescan installs.
os.environ.setdefault("QT_API", "pyside6")


def _why_not() -> str | None:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        return "no display (scripts/test.sh starts Xvfb)"
    for module, extra in (("PySide6", "gui"), ("pytestqt", "test")):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed (the {extra} extra)"
    return None


WHY_NOT = _why_not()
if WHY_NOT:
    collect_ignore_glob = ["test_*.py"]


def pytest_report_header(config):
    return f"GUI tests (tests/gui) not collected: {WHY_NOT}" if WHY_NOT else None


@pytest.fixture
def shots() -> Path:
    """Where the tests save screenshots of the main states: out/screenshots (git-ignored), or
    $FRINGESCAN_SCREENSHOTS. docs/screenshots holds the copies the README shows (refresh
    them from there)."""
    path = Path(os.environ.get("FRINGESCAN_SCREENSHOTS",
                               Path(__file__).resolve().parents[2] / "out" / "screenshots"))
    path.mkdir(parents=True, exist_ok=True)
    return path
