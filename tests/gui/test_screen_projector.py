"""The screen projector on a two-screen Xvfb, its pixels grabbed back by xwd and compared exactly.

The test starts its own ``Xvfb -screen 0 1280x1024x24 -screen 1 1920x1080x24``
(two X screens, ``:N.0`` and ``:N.1``), shows fringe and Gray-code patterns on
screen 1 through :class:`~fringescan.devices.screen.ScreenProjector` (its Qt
helper process), and reads the screen back with ``xwd -root`` (x11-apps), a
separate X client that knows nothing of Qt, parsed here from the documented
XWD file format. Every pixel must equal the pattern's 8-bit level in R, G and B.
Negative control: the same comparison fails for a window drawn naively with
``QT_SCALE_FACTOR=1.25``; with the factor and the driver's device-pixel drawing
it passes.
"""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("PySide6", reason="the screen projector's helper needs PySide6 (gui extra)")
if shutil.which("Xvfb") is None:
    pytest.skip("Xvfb is not installed (Debian: xvfb)", allow_module_level=True)
if shutil.which("xwd") is None:
    pytest.skip("xwd is not installed (Debian: x11-apps)", allow_module_level=True)

from fringescan.devices.base import DeviceError, DeviceTimeout  # noqa: E402
from fringescan.devices.screen import ScreenProjector, to_gray8  # noqa: E402
from fringescan.processing.patterns import (  # noqa: E402
    fringe_patterns,
    gray_code_patterns,
    quantize,
)

SCREENS = ((1280, 1024), (1920, 1080))


@pytest.fixture(scope="session")
def xvfb(two_screen_display):
    """The suite's private two-screen Xvfb (conftest.py): screens of SCREENS' sizes."""
    return two_screen_display


def read_xwd(data: bytes) -> np.ndarray:
    """An XWD dump (X11's XWDFile.h: big-endian header, ZPixmap) as an (H, W, 3) uint8 RGB array."""
    fields = struct.unpack(">25I", data[:100])
    (header_size, version, pixmap_format, depth, width, height, _xoffset, byte_order,
     _unit, _bit_order, _pad, bits_per_pixel, bytes_per_line, _visual, red_mask, green_mask,
     blue_mask, _bits_rgb, _cmap_entries, ncolors) = fields[:20]
    assert version == 7 and pixmap_format == 2, "not an XWD version 7 ZPixmap"
    assert bits_per_pixel == 32 and depth == 24, f"expected 24-bit TrueColor, got {depth}"
    start = header_size + 12 * ncolors  # XWDColor entries: 12 bytes each
    raw = np.frombuffer(data, dtype="<u4" if byte_order == 0 else ">u4",
                        count=height * bytes_per_line // 4, offset=start)
    pixels = raw.reshape(height, bytes_per_line // 4)[:, :width]

    def channel(mask: int) -> np.ndarray:
        shift = (mask & -mask).bit_length() - 1
        return ((pixels & mask) >> shift).astype(np.uint8)

    return np.stack([channel(red_mask), channel(green_mask), channel(blue_mask)], axis=-1)


def grab(display: str, screen: int) -> np.ndarray:
    """The root window of one X screen, read by xwd (an X client independent of Qt)."""
    out = subprocess.run(["xwd", "-root", "-silent", "-display", f"{display}.{screen}"],
                         capture_output=True, timeout=30, check=True)
    return read_xwd(out.stdout)


def shows_exactly(shot: np.ndarray, levels: np.ndarray) -> bool:
    """Every pixel's R, G and B equal the pattern's 8-bit level."""
    return shot.shape[:2] == levels.shape and bool(np.all(shot == levels[..., None]))


def projector(display: str, **kwargs) -> ScreenProjector:
    env = {"QT_SCALE_FACTOR": "1"} | kwargs.pop("env", {})
    return ScreenProjector(screen=1, display=display, timeout_s=20.0, env=env, **kwargs)


def test_lists_both_screens(xvfb, monkeypatch):
    monkeypatch.setenv("DISPLAY", xvfb)
    monkeypatch.delenv("QT_QPA_PLATFORM", raising=False)
    found = ScreenProjector.detect()
    assert [d.id for d in found] == ["0", "1"]
    assert [(d.details["width"], d.details["height"]) for d in found] == list(SCREENS)


def test_fringe_and_gray_code_are_shown_pixel_exact(xvfb):
    size = SCREENS[1]
    fringes = quantize(fringe_patterns(37.7, 4, size=size), 8)
    gray = gray_code_patterns(11, size=size, axis="x")
    gray_rows = gray_code_patterns(11, size=size, axis="y")[-2:]  # the finest: 1 px stripes
    with projector(xvfb) as proj:
        assert proj.resolution == size
        for pattern in [*fringes, *gray, *gray_rows]:
            proj.show(pattern)
            shot = grab(xvfb, 1)
            assert shows_exactly(shot, to_gray8(pattern))
        assert grab(xvfb, 0).shape[:2] == SCREENS[0][::-1]


def test_scaled_drawing_fails_the_comparison(xvfb):
    pattern = quantize(fringe_patterns(37.7, 4, size=SCREENS[1]), 8)[1]
    levels = to_gray8(pattern)
    # The comparison rejects the pattern resampled by 1.25 (nearest pixel centre) ...
    rows, cols = (np.floor((np.arange(n) + 0.5) / 1.25).astype(int) for n in levels.shape)
    resampled = levels[rows][:, cols]
    assert not shows_exactly(resampled[..., None].repeat(3, -1), levels)
    # ... and a real window drawn naively in logical pixels at QT_SCALE_FACTOR=1.25.
    with projector(xvfb, env={"QT_SCALE_FACTOR": "1.25"}, helper_args=["--draw", "logical"]) as p:
        assert p.info["device_pixel_ratio"] == 1.25
        p.show(pattern)
        shot = grab(xvfb, 1)
    assert not shows_exactly(shot, levels)
    # It is the 1.25 scaling that fails: the shot is the resampled image, not the pattern.
    off_resampled = np.mean(np.abs(shot[..., 0].astype(int) - resampled))
    off_pattern = np.mean(np.abs(shot[..., 0].astype(int) - levels))
    print(f"\nnaive 1.25 window: mean |shot - pattern| {off_pattern:.2f}, "
          f"|shot - pattern resampled by 1.25| {off_resampled:.3f} gray levels")
    assert off_resampled < 0.1 * off_pattern


def test_device_pixels_stay_exact_with_a_scale_factor(xvfb):
    size = SCREENS[1]
    with projector(xvfb, env={"QT_SCALE_FACTOR": "1.25"}) as proj:
        assert proj.info["device_pixel_ratio"] == 1.25
        assert (proj.info["window_width"], proj.info["window_height"]) == size
        for pattern in [quantize(fringe_patterns(16.3, 3, size=size), 8)[2],
                        gray_code_patterns(11, size=size)[-1]]:
            proj.show(pattern)
            assert shows_exactly(grab(xvfb, 1), to_gray8(pattern))


def test_wrong_resolution_is_refused(xvfb):
    proj = projector(xvfb, width=1280, height=1024)
    with pytest.raises(DeviceError, match="the screen is 1920x1080 px, the rig file expects "
                                          "1280x1024"):
        proj.open()
    assert not proj.is_open and proj._proc is None


def test_missing_screen_and_a_helper_that_dies_at_start(xvfb):
    with pytest.raises(DeviceError, match="no screen 7 on display ':.*'; it has 2"):
        ScreenProjector(7, display=xvfb)
    with pytest.raises(DeviceError, match=r"died while opening the window \(exit 2\).*"
                                          "unrecognized arguments: --bogus"):
        projector(xvfb, helper_args=["--bogus"]).open()


def test_helper_killed_is_reported(xvfb):
    pattern = np.full(SCREENS[1][::-1], 0.5)
    with projector(xvfb) as proj:
        proj.show(pattern)
        os.kill(proj._proc.pid, signal.SIGKILL)
        proj._proc.wait(10)
        with pytest.raises(DeviceError, match=r"window helper died while .* \(exit -9\)"):
            proj.show(pattern)


def test_frozen_helper_times_out(xvfb):
    pattern = np.zeros(SCREENS[1][::-1])
    proj = projector(xvfb)
    proj.open()
    proj.timeout_s = 1.0
    os.kill(proj._proc.pid, signal.SIGSTOP)
    try:
        with pytest.raises(DeviceTimeout, match="took no input for 1 s"):
            proj.show(pattern)
    finally:
        proj.close()
    assert proj._proc is None


def test_describe_and_round_trip(xvfb):
    size = SCREENS[1]
    patterns = quantize(fringe_patterns(64, 8, size=size), 8)
    with projector(xvfb, width=1920, height=1080, latency_ms=30.0) as proj:
        d = proj.describe()
        t0 = time.perf_counter()
        n = 0
        for _ in range(5):
            for k in proj.show_sequence(patterns):
                n += 1
                assert proj.presented_at is not None and proj.current_metadata[
                    "sequence_index"] == k
        elapsed = time.perf_counter() - t0
        trips = np.array(proj.round_trips_s)[-n:] * 1e3
    assert d["driver"] == "screen" and d["resolution"] == [1920, 1080] and d["bit_depth"] == 8
    assert d["screen_geometry"] == [0, 0, 1920, 1080] and d["platform"] == "xcb"
    assert d["settings"] == {"screen": 1, "screen_name": None, "display": xvfb, "width": 1920,
                             "height": 1080, "latency_ms": 30.0, "timeout_s": 20.0}
    assert proj.latency_ms == 30.0 and k == len(patterns) - 1
    print(f"\nscreen projector 1920x1080 on Xvfb: show -> presented median {np.median(trips):.1f}"
          f" ms, p95 {np.percentile(trips, 95):.1f} ms, {n / elapsed:.0f} patterns/s "
          "(show() incl. validation)")


def test_from_rig_settings(xvfb):
    settings = ScreenProjector.check_settings({"screen": 1, "display": xvfb})
    proj = ScreenProjector.from_settings(settings, None)
    assert proj.resolution == SCREENS[1] and proj.latency_ms == 0.0
    with pytest.raises(ValueError, match="has no setting 'screens'"):
        ScreenProjector.check_settings({"screens": 1})
