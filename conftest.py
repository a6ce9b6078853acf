"""Collection rules shared by the whole suite.

The desktop modules import PySide6 at their top; where PySide6 is not installed
(the core is usable without its GUI extra) their doctests are not collected, so
``pytest`` still passes on the processing layer alone.
"""

import importlib.util

collect_ignore_glob = []
if importlib.util.find_spec("PySide6") is None:
    collect_ignore_glob += ["app/gui.py", "app/graph_editor.py", "app/viewport.py",
                            "app/image_views.py", "app/session_panel.py"]
