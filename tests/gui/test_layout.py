"""The window fits common screens: 1280 x 720 at 100 % and 1920 x 1080 at 150 % scaling.

Every control of the session panel and of the cutting-plane tool must lie inside the
window, scrolled into view where it sits in a scroll area (the docks scroll), and the
window's own minimum size must fit the screen. The 150 % case runs this same test in a
child pytest with ``QT_SCALE_FACTOR=1.5`` on its own 1920 x 1080 Xvfb (the scale factor
is read once, when Qt starts, so it cannot be changed inside this process). Also: the
window's geometry, docks and last project come back, and a closed dock returns from the
View menu.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PySide6.QtCore import QPoint, QRect, QSettings
from PySide6.QtWidgets import (
    QAbstractButton,
    QAbstractSlider,
    QAbstractSpinBox,
    QApplication,
    QComboBox,
    QLineEdit,
    QProgressBar,
    QScrollArea,
    QScrollBar,
    QWidget,
)

# the logical size the window gets: 1280 x 720 px, which is 1920 x 1080 at 150 %
SIZE = tuple(int(x) for x in os.environ.get("FRINGESCAN_LAYOUT_SIZE", "1280x720").split("x"))
CONTROLS = (QAbstractButton, QComboBox, QAbstractSpinBox, QLineEdit, QAbstractSlider,
            QProgressBar)


def _rect_in(widget: QWidget, ancestor: QWidget) -> QRect:
    return QRect(widget.mapTo(ancestor, QPoint(0, 0)), widget.size())


def _scroll_area(widget: QWidget) -> QScrollArea | None:
    p = widget.parentWidget()
    while p is not None:
        if isinstance(p, QScrollArea):
            return p
        p = p.parentWidget()
    return None


def controls_outside(window: QWidget, roots: list[QWidget]) -> tuple[list[str], int]:
    """Controls under ``roots`` that the user cannot see inside ``window``, and how many
    were checked. A control inside a scroll area is first scrolled into view (as the
    scroll bars or the Tab key would), then it must lie inside the area's viewport and
    the viewport inside the window."""
    bad, checked = [], 0
    frame = window.rect()
    for root in roots:
        for w in [root, *root.findChildren(QWidget)]:
            if (not isinstance(w, CONTROLS) or isinstance(w, QScrollBar)
                    or not w.isVisibleTo(window)):
                continue
            if isinstance(w.parentWidget(), (QComboBox, QAbstractSpinBox)):
                continue  # the line edit inside an editable box: the box is checked
            checked += 1
            area = _scroll_area(w)
            label = w.text() if hasattr(w, "text") else ""
            name = f"{type(w).__name__} '{label or w.objectName() or w.toolTip()[:40]}'"
            if area is not None:
                area.ensureWidgetVisible(w, 0, 0)
                QApplication.processEvents()
                port = area.viewport()
                if not frame.contains(_rect_in(port, window)):
                    bad.append(f"{name}: its scroll area {_rect_in(port, window)} is outside "
                               f"the window {frame}")
                    continue
                r = _rect_in(w, port)
                if not port.rect().contains(r):
                    bad.append(f"{name}: {r} cannot be scrolled into {port.rect()}")
                continue
            r = _rect_in(w, window)
            if not frame.contains(r):
                bad.append(f"{name}: {r} outside the window {frame}")
    return bad, checked


@pytest.fixture
def settings(tmp_path):
    return QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)


def _window(qtbot, settings, size=SIZE):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=settings)
    qtbot.addWidget(w)
    if size is not None:
        w.resize(*size)
    w.show()
    qtbot.waitExposed(w)
    qtbot.waitUntil(lambda: w.viewport.plotter is not None, timeout=30000)
    QApplication.processEvents()
    return w


@pytest.mark.slow
def test_every_control_fits_the_window(qtbot, settings, shots):
    screen = QApplication.primaryScreen().availableGeometry()
    if screen.width() < SIZE[0] or screen.height() < SIZE[1]:
        pytest.skip(f"the screen is {screen.width()} x {screen.height()} logical px, smaller "
                    f"than the {SIZE[0]} x {SIZE[1]} tested")
    w = _window(qtbot, settings)
    try:
        assert (w.width(), w.height()) == SIZE
        hint = w.minimumSizeHint()
        # the window can be made smaller than the screen: nothing forces it wider or taller
        assert hint.width() <= SIZE[0] and hint.height() <= SIZE[1], hint
        assert w.session_dock.isVisible() and w.section_dock.isVisible()
        w.section_tool.set_enabled(True)  # the tool as it is used, its readout filled
        QApplication.processEvents()
        bad, checked = controls_outside(w, [w.session_panel, w.section_tool])
        # session panel: 6 buttons, 3 boxes, 3 spin boxes + exposure, folder, browse,
        # progress; section tool: 2 checks, normal, slider, offset, thickness
        assert checked >= 20, checked
        assert bad == []
        scale = os.environ.get("QT_SCALE_FACTOR", "1")
        w.screenshot(shots / f"window_{SIZE[0]}x{SIZE[1]}_scale{scale}.png")
    finally:
        w.close()


def _private_xvfb(width: int, height: int):
    """An Xvfb of this size on a free display (``-displayfd`` picks it); (process, ":N")."""
    r, wfd = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(wfd), "-screen", "0",
                             f"{width}x{height}x24", "-nolisten", "tcp"],
                            pass_fds=(wfd,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(wfd)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:
        proc.kill()
        raise RuntimeError("Xvfb did not start")
    return proc, f":{number}"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="needs Xvfb for a 1920x1080 screen")
@pytest.mark.skipif(os.environ.get("QT_SCALE_FACTOR") is not None,
                    reason="already the scaled child run")
def test_every_control_fits_1920x1080_at_150_percent(tmp_path):
    proc, display = _private_xvfb(1920, 1080)
    try:
        env = dict(os.environ, DISPLAY=display, QT_SCALE_FACTOR="1.5",
                   FRINGESCAN_LAYOUT_SIZE="1280x720",  # 1920 x 1080 device pixels
                   FRINGESCAN_SCREENSHOTS=os.environ.get(
                       "FRINGESCAN_SCREENSHOTS",
                       str(Path(__file__).resolve().parents[2] / "out" / "screenshots")))
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              f"{__file__}::test_every_control_fits_the_window"],
                             capture_output=True, text=True, env=env, timeout=300,
                             cwd=tmp_path)
    finally:
        proc.terminate()
        proc.wait(10)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "1 passed" in out.stdout, out.stdout[-2000:]  # ran, not skipped


def test_geometry_docks_and_last_project_come_back(qtbot, settings, tmp_path):
    w = _window(qtbot, settings, size=(1100, 650))
    w.section_dock.close()  # the user closes the cutting plane
    QApplication.processEvents()
    project = w.save_project(tmp_path / "p.fsproj")
    w.close()
    w2 = _window(qtbot, settings, size=None)  # the size the settings give
    try:
        assert (w2.width(), w2.height()) == (1100, 650)
        assert not w2.section_dock.isVisible() and w2.session_dock.isVisible()
        # View > Cutting plane brings it back
        w2.section_dock.toggleViewAction().trigger()
        QApplication.processEvents()
        assert w2.section_dock.isVisible()
        assert w2.restore_last_project()
        assert w2.project_path == project
    finally:
        w2.close()
