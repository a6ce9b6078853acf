"""Per-point uncertainty against the scatter of repeated virtual-rig measurements of a plane.

Truth: the rig's sensor noise model (shot + read noise, ``RigConfig``) and
its exact camera/projector models; repeated captures differ only by noise, so
the per-pixel standard deviation of the measured points over the repeats is
the quantity the first-order propagation predicts.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.processing.geometry import projector_from_phase, triangulate
from fringescan.processing.patterns import fringe_patterns
from fringescan.processing.phase import phase_from_equal_steps
from fringescan.processing.uncertainty import (
    coordinate_sigma,
    noise_from_residuals,
    point_uncertainty,
    sensor_noise_sigma,
)

PERIOD, N_STEPS, REPEATS = 32.0, 8, 16


@pytest.fixture(scope="module")
def repeats():
    # projector_bits=16 so the projector's rounding adds no (fixed) harmonic
    cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_bits=16)
    rig = VirtualRig("plane", cfg, rng=5)
    gt = rig.ground_truth()
    true_phi = 2 * np.pi * gt.projector_uv[..., 0] / PERIOD
    pats = fringe_patterns(PERIOD, N_STEPS, size=cfg.projector_size)
    cam, prj = rig.camera_model(), rig.projector_model()
    dist, mods, bgs, resid = [], [], [], []
    for _ in range(REPEATS):
        ims = rig.render_sequence(pats).astype(np.float64)
        r = phase_from_equal_steps(ims)
        # unwrap with the true order: only the phase noise is under test here
        phi = r.wrapped_phase + 2 * np.pi * np.round((true_phi - r.wrapped_phase) / (2 * np.pi))
        pts = triangulate(cam, prj, projector_from_phase(phi, PERIOD), mask=gt.mask).points
        dist.append(np.linalg.norm(pts, axis=-1))  # along the camera ray (centre at 0)
        mods.append(r.modulation)
        bgs.append(r.background)
        resid.append(noise_from_residuals(ims, r.wrapped_phase, r.modulation, r.background))
    return cfg, rig, gt, np.array(dist), np.array(mods), np.array(bgs), np.array(resid)


def _predict(rig, gt, b, noise):
    u = np.where(gt.mask, gt.projector_uv[..., 0], np.nan)
    return point_uncertainty(rig.camera_model(), rig.projector_model(), u, b, noise, N_STEPS,
                             PERIOD).sigma_mm


def test_predicted_sigma_matches_scatter(repeats):
    cfg, rig, gt, dist, mods, bgs, _ = repeats
    m = gt.mask
    noise = sensor_noise_sigma(bgs.mean(0), full_well_e=cfg.full_well_e, max_code=cfg.max_code,
                               read_noise_e=cfg.read_noise_e)
    pred = _predict(rig, gt, mods.mean(0), noise)
    obs_var = np.var(dist, axis=0, ddof=1)
    # Pooled over ~65,000 pixels: the sampling error of the observed variance
    # is sqrt(2 / (15 * 65000)) ~ 0.1 %; the limit is 20 %.
    ratio = np.sqrt(np.mean(pred[m] ** 2) / np.mean(obs_var[m]))
    assert ratio == pytest.approx(1.0, abs=0.2)
    # and across the field: left and right halves (different ray/plane angles)
    for half in (np.s_[:, : cfg.camera_size[0] // 2], np.s_[:, cfg.camera_size[0] // 2:]):
        mm = m[half]
        r = np.sqrt(np.mean(pred[half][mm] ** 2) / np.mean(obs_var[half][mm]))
        assert r == pytest.approx(1.0, abs=0.2)
    assert 0.005 < np.nanmedian(pred[m]) < 0.5  # a plausible size: tens of micrometres


def test_noise_estimated_from_residuals(repeats):
    cfg, rig, gt, dist, mods, bgs, resid = repeats
    m = gt.mask
    # each pixel's residual estimate has N - 3 = 5 degrees of freedom; pooling
    # its variance over the repeats and pixels makes it exact to < 1 %
    noise = np.sqrt(np.mean(resid ** 2, axis=0))
    pred = _predict(rig, gt, mods.mean(0), noise)
    ratio = np.sqrt(np.mean(pred[m] ** 2) / np.mean(np.var(dist, axis=0, ddof=1)[m]))
    assert ratio == pytest.approx(1.0, abs=0.2)


def test_bad_input():
    with pytest.raises(ValueError, match="n_steps"):
        coordinate_sigma(1.0, 1.0, 2, 32.0)
    with pytest.raises(ValueError, match="period_px"):
        coordinate_sigma(1.0, 1.0, 4, 0.0)
    with pytest.raises(ValueError, match="N >= 4"):
        noise_from_residuals(np.zeros((3, 2, 2)), np.zeros((2, 2)), np.ones((2, 2)),
                             np.zeros((2, 2)))
    assert np.isnan(coordinate_sigma(np.array([0.0]), 1.0, 4, 32.0)[0])



def test_uncertainty_node_attaches_sigma(repeats):
    from fringescan.plugins.calibration_nodes import PointUncertaintyNode
    from fringescan.processing.progress import NullProgress

    cfg, rig, gt, dist, mods, bgs, resid = repeats
    pats = fringe_patterns(PERIOD, N_STEPS, size=cfg.projector_size)
    stack = rig.render_sequence(pats).astype(np.float64)
    r = phase_from_equal_steps(stack)
    u = np.where(gt.mask, gt.projector_uv[..., 0], np.nan)
    cloud = {"points": gt.points, "valid": gt.mask}
    params = dict({p.name: p.default for p in PointUncertaintyNode.params}, n_steps=N_STEPS,
                  period_px=PERIOD)
    out = PointUncertaintyNode().run(
        {"points": cloud, "projector_coord": {"coord": u, "axis": "x"}, "modulation": r.modulation,
         "calibration": {"camera": rig.camera_model(), "projector": rig.projector_model()},
         "frames": {"stacks": {("x", PERIOD): stack}}}, params, NullProgress())["points"]
    sig = out["uncertainty"]
    obs = np.sqrt(np.mean(np.var(dist, axis=0, ddof=1)[gt.mask]))
    # noise from one capture's residuals, median-filtered over 7 x 7 pixels
    # (5 x 49 degrees of freedom): the pooled prediction stays within the 20 %
    assert np.sqrt(np.nanmean(sig[gt.mask] ** 2)) == pytest.approx(obs, rel=0.2)
    assert np.all(np.isnan(sig[~gt.mask]))
