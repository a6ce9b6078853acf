"""GUI tests: a real window under a display (Xvfb; scripts/test.sh starts one).

Each test module skips itself (``pytest.skip(allow_module_level=True)``) when
there is no display or PySide6 / pytest-qt are not installed, so the core's
tests run the same with the Qt layer uninstalled.
"""

from __future__ import annotations

import os

# pyvistaqt picks its Qt binding through qtpy: use the one fringescan installs.
os.environ.setdefault("QT_API", "pyside6")
