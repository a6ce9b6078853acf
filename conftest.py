"""Collection rules shared by the whole suite.

The desktop modules import PySide6 at their top; where PySide6 is not installed
(the core is usable without its GUI extra) their doctests are not collected, so
``pytest`` still passes on the processing layer alone.
"""

import importlib.util

import pytest

collect_ignore_glob = []
if importlib.util.find_spec("PySide6") is None:
    collect_ignore_glob += ["app/gui.py", "app/graph_editor.py", "app/viewport.py",
                            "app/image_views.py", "app/session_panel.py",
                            "app/check_report.py", "app/rig_dialog.py",
                            "app/calibration_dialog.py", "app/live_preview.py"]


@pytest.fixture(scope="session")
def two_screen_display():
    """A private two-screen Xvfb (1280x1024 and 1920x1080) on a free display number.

    For the screen projector and the emulated rig, whose projector is a full-screen
    window on screen 1 (``DISPLAY=:N``, Qt's screen index 1). Skips where Xvfb is
    missing or does not start.
    """
    from fringescan.devices.base import DeviceError
    from fringescan.devices.screen import start_virtual_display, stop_virtual_display

    try:
        display, proc = start_virtual_display()
    except DeviceError as exc:
        pytest.skip(str(exc))
    yield display
    stop_virtual_display(proc)
