"""Collection rules shared by the whole suite.

The desktop modules import PySide6 at their top; where PySide6 is not installed
(the core is usable without its GUI extra) their doctests are not collected, so
``pytest`` still passes on the processing layer alone.
"""

import importlib.util
import os
import select
import shutil
import subprocess
import time

import pytest

collect_ignore_glob = []
if importlib.util.find_spec("PySide6") is None:
    collect_ignore_glob += ["app/gui.py", "app/graph_editor.py", "app/viewport.py",
                            "app/image_views.py", "app/session_panel.py"]


@pytest.fixture(scope="session")
def two_screen_display():
    """A private two-screen Xvfb (1280x1024 and 1920x1080) on a free display number.

    For the screen projector and the emulated rig, whose projector is a full-screen
    window on screen 1 (``DISPLAY=:N``, Qt's screen index 1). Skips where Xvfb is
    missing or does not start.
    """
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: xvfb)")
    read_fd, write_fd = os.pipe()
    cmd = ["Xvfb", "-displayfd", str(write_fd), "-nolisten", "tcp", "-noreset",
           "-screen", "0", "1280x1024x24", "-screen", "1", "1920x1080x24"]
    proc = subprocess.Popen(cmd, pass_fds=(write_fd,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    os.close(write_fd)
    number = b""
    deadline = time.monotonic() + 20
    while not number.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([read_fd], [], [], 0.5)
        if ready:
            chunk = os.read(read_fd, 16)
            if not chunk:
                break
            number += chunk
    os.close(read_fd)
    if not number.strip():
        proc.kill()
        pytest.skip(f"Xvfb did not start: {proc.communicate(timeout=5)[1][-500:]!r}")
    yield f":{int(number)}"
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
