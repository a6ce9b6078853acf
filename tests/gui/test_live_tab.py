"""The Live 3D tab (app/live_tab.py): height maps drawn as they come, the rate on screen."""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.app.live_tab import LiveTab, height_image
from fringescan.processing.stream import HeightMapper

W, H = 256, 64
PARAMS = {"L_mm": 1000.0, "D_mm": 500.0, "f0_per_mm": 0.1, "phase_sign": "-1"}


def _frames(n):
    u = np.arange(W)[None, :]
    ref = np.tile(2000 + 1500 * np.cos(2 * np.pi * u / 16), (H, 1))
    # A phase step of 0.3 rad on the right half: Eq. 2.5 gives 1000*0.3/(2 pi 0.1 500 + 0.3)
    # = 0.954 mm there, 0 on the left.
    step = np.where(u >= W // 2, 0.3, 0.0)
    f = np.tile(2000 + 1500 * np.cos(2 * np.pi * u / 16 - step), (H, 1)).astype(np.uint16)
    return ref, [f] * n


@pytest.fixture
def tab(qtbot):
    w = LiveTab()
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.stop()
    w.wait()


def test_stream_draws_maps_and_shows_the_rate(qtbot, tab, shots):
    ref, frames = _frames(40)
    tab.set_source(frames, HeightMapper(ref, PARAMS, workers=1), fps=100.0)
    assert tab.start_button.isEnabled() and "40 frames" in tab.status_label.text()
    with qtbot.waitSignal(tab.finished, timeout=20000) as sig:
        tab.start()
    report = sig.args[0]
    assert report.processed + report.dropped == 40
    assert tab.shown_count >= 1 and tab.shown_count <= report.processed
    assert "maps/s shown" in tab.rate_label.text() and "dropped" in tab.rate_label.text()
    assert "valid" in tab.quality_label.text()
    assert tab.status_label.text() == report.message
    img = tab.image.pixmap().toImage()
    assert not img.isNull()
    # The drawn map: left half at 0 mm, right half at 0.95 mm, on the scale shown.
    lo, hi = tab._range
    left = img.pixelColor(img.width() // 4, img.height() // 2)
    right = img.pixelColor(3 * img.width() // 4, img.height() // 2)
    exp_left = height_image(np.full((1, 1), 0.0), lo, hi).pixelColor(0, 0)
    exp_right = height_image(np.full((1, 1), 0.954), lo, hi).pixelColor(0, 0)
    assert left == exp_left and right == exp_right and left != right
    tab.grab().save(str(shots / "live_tab.png"))


def test_stop_ends_the_stream_early(qtbot, tab):
    ref, frames = _frames(400)
    tab.set_source(frames, HeightMapper(ref, PARAMS, workers=1), fps=50.0)  # 8 s of frames
    with qtbot.waitSignal(tab.map_shown, timeout=10000):
        tab.start()
    assert tab.is_running() and tab.stop_button.isEnabled()
    with qtbot.waitSignal(tab.finished, timeout=10000) as sig:
        tab.stop()
    assert sig.args[0].frames < 400
    assert not tab.stop_button.isEnabled()


def test_source_cannot_change_while_running(qtbot, tab):
    ref, frames = _frames(400)
    mapper = HeightMapper(ref, PARAMS, workers=1)
    tab.set_source(frames, mapper, fps=50.0)
    with qtbot.waitSignal(tab.map_shown, timeout=10000):
        tab.start()
    with pytest.raises(RuntimeError, match="stop the stream before changing its source"):
        tab.set_source(frames, mapper)


def test_height_image_colours():
    img = height_image(np.array([[np.nan, -5.0, 5.0]]), -5.0, 5.0)
    assert img.pixelColor(0, 0).getRgb()[:3] == (0, 0, 0)  # invalid is black
    assert img.pixelColor(1, 0) != img.pixelColor(2, 0)


@pytest.mark.slow
def test_virtual_road_renders_in_another_process(qtbot, tab):
    tab.load_virtual_road(size=(96, 72), n_frames=3)
    assert not tab.road_button.isEnabled() and "rendering 3 frames" in tab.status_label.text()
    qtbot.waitUntil(lambda: tab.start_button.isEnabled(), timeout=120000)
    assert "3 frames" in tab.status_label.text()
    with qtbot.waitSignal(tab.finished, timeout=20000) as sig:
        tab.start()
    assert sig.args[0].processed == 3
