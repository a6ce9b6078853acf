"""Projector gamma: fitted on the virtual rig (gamma 2.2) and removed from the phase.

Truth: the rig's configured ``projector_gamma`` and its exact projector
coordinate behind every camera pixel (``GroundTruth.projector_uv``), which
gives the true phase ``2 pi u_p / P`` on a plane.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.processing.gamma import (
    ProjectorResponse,
    correct_intensities,
    fit_response,
    phase_ripple,
    predistort_patterns,
    ramp_levels,
)
from fringescan.processing.patterns import fringe_patterns
from fringescan.processing.phase import phase_from_equal_steps

PERIOD = 32.0
#: 3 steps: the 2nd intensity harmonic of a gamma curve aliases into the phase
#: at 3 Phi with the largest amplitude of any N (the worst, most telling case).
N_STEPS = 3


@pytest.fixture(scope="module")
def rig_run():
    # A quarter-resolution camera (same field of view) keeps the test fast.
    cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_gamma=2.2)
    rig = VirtualRig("plane", cfg, rng=1)
    gt = rig.ground_truth()
    levels = ramp_levels(18, cfg.projector_bits)
    blank = np.ones(cfg.projector_size[::-1])
    ramp = np.stack([rig.render(lv * blank) for lv in levels]).astype(np.float64)
    resp = fit_response(levels, ramp, mask=gt.mask)
    pats = fringe_patterns(PERIOD, N_STEPS, size=cfg.projector_size)
    true = 2 * np.pi * gt.projector_uv[..., 0] / PERIOD
    raw = rig.render_sequence(pats).astype(np.float64)
    pre = rig.render_sequence(predistort_patterns(pats, resp)).astype(np.float64)
    # NaN off the plane (no light): phase_from_equal_steps wants finite frames
    lin = np.nan_to_num(correct_intensities(raw, ramp[0], ramp[-1], resp))

    def ripple(images):
        return phase_ripple(phase_from_equal_steps(images).wrapped_phase, true, N_STEPS,
                            mask=gt.mask)

    return resp, ripple(raw), ripple(pre), ripple(lin)


def test_fitted_gamma(rig_run):
    resp = rig_run[0]
    # The median over ~65,000 pixels of a response with ~0.8 % per-pixel shot
    # noise is good to ~1e-4; the levels lie on the 8-bit grid so the
    # projector's rounding adds nothing: 0.005 leaves a wide margin.
    assert resp.gamma == pytest.approx(2.2, abs=0.005)
    assert resp.power_law_rms < 0.002


@pytest.mark.parametrize("which", [2, 3], ids=["predistorted", "intensity-corrected"])
def test_ripple_falls_tenfold(rig_run, which):
    raw, corrected = rig_run[1], rig_run[which]
    # The acceptance figure: at least 10x, both as the N-th harmonic
    # amplitude (noise averages out) and as the plain RMS phase error (noise
    # included: the corrected RMS is the N-step noise floor, ~0.012 rad).
    assert raw["harmonic"] > 0.1  # the ripple is really there (0.28 rad)
    assert corrected["harmonic"] * 10 <= raw["harmonic"]
    assert corrected["rms"] * 10 <= raw["rms"]


def test_linear_projector_fits_gamma_one():
    cfg = RigConfig(camera_size=(64, 48), camera_f_px=2835.0 / 20)
    rig = VirtualRig("plane", cfg, rng=2)
    levels = ramp_levels(8, cfg.projector_bits)
    ramp = np.stack([rig.render(lv * np.ones(cfg.projector_size[::-1])) for lv in levels])
    # 3072 pixels, per-pixel noise ~1 %: the median is good to ~3e-4 in y.
    assert fit_response(levels, ramp, mask=rig.ground_truth().mask).gamma == \
        pytest.approx(1.0, abs=0.01)


def test_bad_input_messages():
    x = ramp_levels(6)
    with pytest.raises(ValueError, match="one image per level"):
        fit_response(x, np.zeros((5, 4, 4)))
    with pytest.raises(ValueError, match="no pixel changes"):
        fit_response(x, np.zeros((6, 4, 4)))
    with pytest.raises(ValueError, match="increase from 0"):
        fit_response(x[::-1], np.zeros((6, 4, 4)))
    resp = ProjectorResponse(x, x ** 2, 2.0, 0.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        predistort_patterns(np.array([1.5]), resp)
    with pytest.raises(ValueError, match="n_levels"):
        ramp_levels(300, 8)


def test_cli_gamma_prints_table(capsys):
    import argparse

    from fringescan.app.cli_calibrate import add_commands

    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["calibrate", "gamma", "--gamma", "2.2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "fitted gamma 2.19" in out or "fitted gamma 2.20" in out
    assert "corrected intensities" in out
    args = ap.parse_args(["calibrate", "gamma", "--steps", "2"])
    assert args.func(args) == 2
    assert "--steps must be at least 3" in capsys.readouterr().err


def test_gamma_node_linearises_frames():
    from fringescan.plugins.calibration_nodes import GammaCorrectNode
    from fringescan.processing.progress import NullProgress

    cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_gamma=2.2)
    rig = VirtualRig("plane", cfg, rng=3)
    gt = rig.ground_truth()
    pats = fringe_patterns(PERIOD, N_STEPS, size=cfg.projector_size)
    ones = np.ones(cfg.projector_size[::-1])
    frames = {"stacks": {("x", PERIOD): rig.render_sequence(pats).astype(np.float64)},
              "white": rig.render(ones).astype(np.float64),
              "black": rig.render(0 * ones).astype(np.float64), "content_hash": "abc"}
    params = {**{p.name: p.default for p in GammaCorrectNode.params}, "gamma": 2.2}
    out = GammaCorrectNode().run({"frames": frames}, params, NullProgress())["frames"]
    true = 2 * np.pi * gt.projector_uv[..., 0] / PERIOD

    def ripple(stack):
        return phase_ripple(phase_from_equal_steps(stack).wrapped_phase, true, N_STEPS,
                            mask=gt.mask)["harmonic"]

    # a power law with the rig's own gamma: the same 10x as the fitted response
    assert ripple(out["stacks"][("x", PERIOD)]) * 10 <= ripple(frames["stacks"][("x", PERIOD)])
    assert out["content_hash"] != "abc"
    with pytest.raises(ValueError, match="white and black"):
        GammaCorrectNode().run({"frames": {"stacks": {}}}, params, NullProgress())
