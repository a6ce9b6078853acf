"""The demo's preview picture: the views placed by the turntable, rendered off screen."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fringescan.app.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("DISPLAY"), reason="needs a display (make test starts Xvfb)")
def test_render_preview_draws_the_views(tmp_path):
    pytest.importorskip("pyvista")
    out = tmp_path / "s"
    assert main(["scan", str(out), "--object", "sphere", "--views", "2", "--step-deg", "90",
                 "--protocol", "demo", "--quiet"]) == 0
    import cv2

    def render(name: str) -> np.ndarray:
        png = tmp_path / name
        res = subprocess.run([sys.executable, str(ROOT / "scripts" / "render_preview.py"),
                              str(out), str(png)], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        img = cv2.imread(str(png))
        assert img is not None and img.shape[:2] == (900, 1200)
        return img

    blank = render("blank.png")  # no view processed yet: only the title and the axes
    assert main(["process", str(out), "--quiet"]) == 0
    drawn = render("preview.png")
    ink = lambda img: float(np.mean(img.min(axis=2) < 200))  # noqa: E731
    # The 100 mm sphere's disc is ~3 % of the picture at this camera distance; drawn as
    # every 4th point, 2 px wide, it inks about half of that. Require 1 % more ink than
    # the blank render, which a failed or empty render cannot give.
    assert ink(drawn) > ink(blank) + 0.01, (ink(drawn), ink(blank))
