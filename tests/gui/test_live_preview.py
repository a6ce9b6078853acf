"""The live preview driven as an operator would: start, change exposure, pattern and angle, stop.

Every frame is compared with what the virtual rig must record, derived from
its ground truth (``devices/virtual.py``, ``VirtualRig`` Notes): per pixel with
a surface, ``e = s F rho (cos(theta) L + ambient)`` electrons with
``s = exposure / 10 ms``, ``F = full_well * white_level``, ``L`` the projector
light (1 for white, 0 for black, lit pixels only), then Gaussian noise of
variance ``e + read^2``, clipping at the full well and the code
``round(e * (2**14 - 1) / full_well)``. The frame rate is printed (``-s``),
never asserted.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

# Generous for a first frame: spawn + imports + open3d + mesh + ray casting (~3 s idle),
# on a 2-core machine shared with other work.
START_MS = 60000
FRAME_MS = 20000


@pytest.fixture(scope="module")
def truth():
    """Expected electrons of the preview's frames, from the rig's ground truth (bunny, seed 0)."""
    from fringescan.devices.virtual import RigConfig, VirtualRig

    cfg = RigConfig()
    rig = VirtualRig(mesh="bunny", config=cfg, rng=0)
    gt = rig.ground_truth()
    hit = gt.hit
    cp = rig.projector_model().center
    with np.errstate(invalid="ignore"):
        to_p = cp - gt.points
        cos = np.einsum("ijk,ijk->ij", gt.normals, to_p) / np.linalg.norm(to_p, axis=2)
    # light reaches a pixel only where it is lit and inside the DMD (GroundTruth.mask);
    # the white pattern is 1 there after rounding, the 0.5 px defocus and the bilinear
    # sampling (the bunny lies >= 100 px inside the DMD: RigConfig docstring)
    lambert = np.where(gt.mask, cos, 0.0)
    F = cfg.full_well_e * cfg.white_level
    albedo = np.where(hit, gt.albedo, 0.0)
    e_white = np.where(hit, F * albedo * (lambert + cfg.ambient), 0.0)  # at 10 ms
    e_black = np.where(hit, F * albedo * cfg.ambient, 0.0)
    rig.set_turntable(90.0)
    hit90 = rig.ground_truth().hit.copy()
    return {"cfg": cfg, "hit": hit, "e_white": e_white, "e_black": e_black, "hit90": hit90,
            "gain": cfg.max_code / cfg.full_well_e}


def _zscores(frame, e_mean, var_e, truth, n_frames=1):
    """Per-pixel (code - expected) / sigma over the surface pixels.

    sigma^2 = gain^2 var_e + n_frames / 12: the noise in electrons scaled to codes,
    plus the uniform rounding to integer codes of each frame summed. Only surface
    pixels: they hold >= 256 e (ambient alone), 15 sigma above the clipping at 0.
    """
    g, hit = truth["gain"], truth["hit"]
    sigma = np.sqrt(g**2 * var_e[hit] + n_frames / 12.0)
    return (np.asarray(frame, np.float64)[hit] - g * e_mean[hit]) / sigma


def _check_noise_only(z):
    """Residuals that are the rig's noise alone: mean 0 and rms 1.

    Over n ~ 2.3e5 surface pixels the mean of z has sigma 1/sqrt(n) ~ 0.002 and the rms
    of z has sigma 1/sqrt(2n) ~ 0.0015; 0.05 is > 20 sigma of both, while a wrong
    exposure, pattern, step or object moves them by far more (a 1 % gain error alone
    biases a 13000 e pixel by 130 e, > 1 sigma).
    """
    assert z.size > 100000
    assert abs(float(np.mean(z))) < 0.05, float(np.mean(z))
    assert abs(float(np.sqrt(np.mean(z**2))) - 1.0) < 0.05, float(np.sqrt(np.mean(z**2)))


def _saturation_bounds(e_mean, truth):
    """Fraction of pixels that must / may saturate for expected electrons ``e_mean``.

    A pixel saturates when its noisy e reaches the full well (code 2**14 - 1; e within
    0.6 e below rounds there too). sigma at the full well is sqrt(FW + read^2) ~ 141 e;
    a pixel more than 7 sigma above saturates and one more than 7 sigma below does
    not except with probability < 1e-11 (1e-5 over the whole frame). Above the full
    well sigma grows as sqrt(e), which moves the 7 sigma point to >= 6.8 sigma.
    """
    cfg = truth["cfg"]
    fw = cfg.full_well_e
    band = 7.0 * np.sqrt(fw + cfg.read_noise_e**2)
    n = e_mean.size
    return (np.count_nonzero(e_mean >= fw + band) / n,
            np.count_nonzero(e_mean > fw - band - 1.0) / n)


def _wait_meta(qtbot, preview, timeout=FRAME_MS, **want):
    """Wait for a frame rendered with the given settings; return (frame, meta)."""
    def ok():
        m = preview.last_meta
        return m is not None and all(m.get(k) == v for k, v in want.items())

    qtbot.waitUntil(ok, timeout=timeout)
    return preview.last_frame.copy(), dict(preview.last_meta)


@pytest.fixture
def preview(qtbot):
    from fringescan.app.live_preview import LivePreview

    w = LivePreview()
    qtbot.addWidget(w)
    w.resize(1300, 760)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.stop()


def test_live_preview_exposure_pattern_angle_while_running(qtbot, preview, truth, shots):
    from fringescan.devices.virtual import available_meshes

    assert [preview.object.itemText(i) for i in range(preview.object.count())] \
        == available_meshes()
    preview.set_object("bunny")
    preview.set_pattern("white")
    preview.set_exposure(10.0)
    assert preview.start()
    assert preview.is_running
    assert not preview.start()  # already running

    # -- white, 10 ms: no saturation. The brightest pixel expects
    # F rho (1 + ambient) = 16000 * 0.8 * 1.02 = 13056 e, 60 sigma (114 e) below the full well.
    frame, meta = _wait_meta(qtbot, preview, timeout=START_MS, pattern="white",
                             exposure_ms=10.0, angle_deg=0.0)
    assert frame.shape == (1024, 1280) and frame.dtype == np.uint16
    e10 = truth["e_white"]
    lo, hi = _saturation_bounds(e10, truth)
    assert (lo, hi) == (0.0, 0.0)
    assert preview.saturated_fraction == 0.0
    counts, edges, sat = preview.histogram
    assert sat.sum() == 1 and counts[sat].sum() == 0  # the red bin is empty
    _check_noise_only(_zscores(frame, e10, e10 + truth["cfg"].read_noise_e**2, truth))

    # -- raise the exposure while running: 40 ms = 4x the signal, so every lit pixel with
    # rho (cos + ambient) >= 20000 / (4 * 16000) = 0.3125 saturates (14 % of the image).
    preview.set_exposure(40.0)
    frame, meta = _wait_meta(qtbot, preview, pattern="white", exposure_ms=40.0)
    assert meta["seq"] > 0  # the same process kept running
    lo, hi = _saturation_bounds(4.0 * e10, truth)
    assert lo > 0.1
    frac = preview.saturated_fraction
    assert lo <= frac <= hi, (lo, frac, hi)
    assert frac == np.count_nonzero(frame == 2**14 - 1) / frame.size
    counts, edges, sat = preview.histogram
    red = [c == "#d01010" for c in preview.hist.bar_colours]
    assert red == sat.tolist() and sat[-1]  # the top-code bin, drawn red
    assert counts[sat].sum() >= np.count_nonzero(frame == 2**14 - 1)
    assert "saturated" in preview.hist.note and "saturated" in preview.saturation_label.text()
    qtbot.wait(50)
    assert preview.grab().save(os.fspath(shots / "live_preview.png"), "PNG")

    # -- black at 10 ms: ambient light only, F rho ambient = 256 e = 209.7 codes everywhere
    preview.set_exposure(10.0)
    preview.set_pattern("black")
    frame, meta = _wait_meta(qtbot, preview, pattern="black", exposure_ms=10.0)
    eb = truth["e_black"]
    _check_noise_only(_zscores(frame, eb, eb + truth["cfg"].read_noise_e**2, truth))

    # -- fringes P = 32 px, steps 0 and 2 of 4 (shifts 0 and pi): L_0 + L_2 = 1 at every
    # projector pixel and defocus and sampling are linear, so frame_0 + frame_2 expects
    # e_white + e_black with the variances of the two frames added (e_0 + e_2 + 2 read^2).
    # A step that did not reach the child leaves 2 L_0 - 1 = cos(...) in the residual:
    # thousands of electrons.
    preview.set_pattern("fringe", period_px=32.0, step=0, n_steps=4)
    f0, _ = _wait_meta(qtbot, preview, pattern="fringe", period_px=32.0, step=0, n_steps=4)
    preview.set_pattern("fringe", step=2)
    f2, _ = _wait_meta(qtbot, preview, pattern="fringe", period_px=32.0, step=2, n_steps=4)
    both = f0.astype(np.float64) + f2
    e_sum = e10 + eb
    _check_noise_only(_zscores(both, e_sum, e_sum + 2 * truth["cfg"].read_noise_e**2, truth,
                               n_frames=2))

    # at least two frames timed: the readout is a measurement (its value is printed only;
    # measured before the turn, whose ray casting pauses the stream for ~1 s)
    assert preview.fps > 0
    m = preview.last_meta
    print(f"\nlive preview: {preview.fps:.1f} fps shown, camera "
          f"{1000 / m['frame_interval_ms']:.1f} fps, render {m['render_ms']:.0f} ms/frame")

    # -- turn the object to 90 deg (black): surface pixels at 209.7 +- 13.7 codes, empty
    # ones at read noise 5 e = 4.1 codes rms; 105 codes is 7.6 and 25 sigma from them,
    # so thresholding there recovers the true silhouette at 90 deg pixel for pixel.
    preview.set_pattern("black")
    preview.set_angle(90.0)
    frame, meta = _wait_meta(qtbot, preview, pattern="black", angle_deg=90.0)
    assert np.array_equal(frame > 105, truth["hit90"])
    assert not np.array_equal(truth["hit90"], truth["hit"])  # the angle matters

    proc = preview.process
    assert proc is not None and proc.is_alive()
    assert preview.stop()
    assert not preview.is_running
    qtbot.waitUntil(lambda: not proc.is_alive(), timeout=5000)
    assert proc.exitcode == 0  # it ended on the stop event, not terminated


def test_closing_the_window_ends_the_preview_process(qtbot):
    """A child widget never sees the window's close event; the preview watches the window."""
    from PySide6.QtWidgets import QTabWidget

    from fringescan.app.live_preview import LivePreview

    window = QTabWidget()
    qtbot.addWidget(window)
    preview = LivePreview()
    window.addTab(preview, "Live")
    window.show()
    qtbot.waitExposed(window)
    shown = []
    preview.frame_shown.connect(shown.append)
    assert preview.start(object="sphere", exposure_ms=5.0)
    qtbot.waitUntil(lambda: len(shown) >= 1, timeout=START_MS)
    assert shown[0].shape == (1024, 1280)
    assert preview.last_meta["object"] == "sphere" and preview.last_meta["exposure_ms"] == 5.0
    proc = preview.process
    assert proc.is_alive()
    window.close()
    qtbot.waitUntil(lambda: not proc.is_alive(), timeout=5000)
    assert proc.exitcode == 0
    assert not preview.is_running


def test_show_frame_marks_exactly_the_saturated_pixels(qtbot):
    """Histogram and image of a made-up frame: the red bin and red pixels are the top code."""
    from fringescan.app.live_preview import LivePreview

    w = LivePreview()
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    frame = np.full((64, 80), 1000, np.uint16)
    frame[:, :40] = 16000  # below the top bin 16320 .. 16383 (256 bins over 14 bits)
    frame[3, 5:12] = 16383  # 7 saturated pixels
    w.show_frame(frame, {"bit_depth": 14})
    counts, edges, sat = w.histogram
    assert w.saturated_fraction == 7 / frame.size
    assert counts[sat].tolist() == [7]
    assert counts.sum() == frame.size
    assert [c == "#d01010" for c in w.hist.bar_colours] == sat.tolist()
    img = w.canvas._image.convertToFormat(w.canvas._image.Format.Format_RGB888)
    red = [(u, v) for v in range(64) for u in range(80)
           if img.pixelColor(u, v).getRgb()[:3] == (255, 0, 0)]
    assert red == [(u, 3) for u in range(5, 12)]
    assert img.pixelColor(0, 0).getRgb()[:3] == (249, 249, 249)  # 16000 / 16383 * 255


def test_preview_patterns_are_the_fringe_convention():
    from fringescan.app.live_preview import PreviewSettings, preview_pattern
    from fringescan.processing.patterns import fringe_patterns

    stack = fringe_patterns(32.0, 4, size=(1920, 1080))
    for k in range(4):
        p = preview_pattern("fringe", (1920, 1080), period_px=32.0, step=k, n_steps=4)
        np.testing.assert_allclose(p, stack[k], rtol=0, atol=1e-12)  # same formula, fp noise
    assert preview_pattern("black", (1920, 1080)).max() == 0.0
    with pytest.raises(ValueError, match="pattern must be one of"):
        preview_pattern("checker", (16, 8))
    with pytest.raises(ValueError, match="exposure_ms"):
        PreviewSettings(exposure_ms=0.0)
