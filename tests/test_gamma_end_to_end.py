"""Gamma end to end: measured with a rig file, saved in the calibration, applied in a graph.

Truth: the virtual rig's configured ``projector_gamma`` and its exact projector
column behind every camera pixel (``GroundTruth.projector_uv``), which gives the
true phase ``2 pi u_p / P``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.devices.rig import save_rig_file, virtual_rig_spec
from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.plugins.calibration_nodes import GammaCorrectNode
from fringescan.processing.calibration_io import read_projector_response
from fringescan.processing.gamma import fit_response, phase_ripple, ramp_levels
from fringescan.processing.patterns import fringe_patterns
from fringescan.processing.phase import phase_from_equal_steps
from fringescan.processing.progress import NullProgress
from fringescan.processing.session import load_calibration
from fringescan.processing.unwrap import wrap

SMALL = {"camera_size": [320, 256], "camera_f_px": 2835.0 / 4}
PERIOD, N_STEPS = 32.0, 4  # fast-4step's finest period and its steps


def _rig_file(tmp_path, gamma: float, **extra) -> str:
    path = tmp_path / f"rig_{gamma:g}.json"
    save_rig_file(path, virtual_rig_spec("plane", seed=1,
                                         config={**SMALL, "projector_gamma": gamma, **extra}))
    return str(path)


def test_calibrate_gamma_with_a_rig_file(tmp_path, capsys):
    from fringescan.app.cli import main

    rig, cal = _rig_file(tmp_path, 2.2), tmp_path / "calibration.yml"
    assert main(["calibrate", "gamma", "--rig", rig, "--output", str(cal)]) == 0
    assert "fitted gamma 2.2" in capsys.readouterr().out
    resp = read_projector_response(cal)
    # as tests/test_gamma.py: the median over ~65,000 pixels is good to ~1e-4
    assert resp.gamma == pytest.approx(2.2, abs=0.005)
    assert load_calibration(cal).camera.size == (320, 256)  # the models came along
    # measured again into the same file: the models are kept, the response replaced
    assert main(["calibrate", "gamma", "--rig", _rig_file(tmp_path, 1.0), "--output",
                 str(cal)]) == 0
    assert read_projector_response(cal).gamma == pytest.approx(1.0, abs=0.005)


def test_calibrate_gamma_refusals(tmp_path, capsys):
    from fringescan.app.cli import main

    rig = _rig_file(tmp_path, 2.2)
    assert main(["calibrate", "gamma", "--rig", rig]) == 2  # nowhere to save
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: the response was not saved") and "--output" in err
    assert main(["calibrate", "gamma", "--output", str(tmp_path / "c.yml")]) == 2
    assert "--output needs --rig" in capsys.readouterr().err
    dark = _rig_file(tmp_path, 2.2, white_level=0.0005)  # the projector barely lights the plane
    assert main(["calibrate", "gamma", "--rig", dark, "--output", str(tmp_path / "c.yml")]) == 2
    assert "all dark" in capsys.readouterr().err


@pytest.fixture(scope="module")
def ripple_run():
    """4-step captures of a plane by a gamma-2.2 and a linear projector, two noise seeds each.

    16-bit projector levels and no defocus: an 8-bit pattern's rounding alone gives a
    linear projector a 4 Phi ripple of 0.003 rad at P = 32 (23 % of gamma's 0.013), and a
    blur after the gamma curve mixes harmonics that no per-pixel correction undoes
    (defocus 0.5 px leaves 0.0010 rad); neither is gamma, so both are kept out here.
    """
    out = {}
    for gamma in (2.2, 1.0):
        cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_gamma=gamma,
                        projector_bits=16, defocus_px=0.0)
        rig = VirtualRig("plane", cfg, rng=5)
        gt = rig.ground_truth()
        levels = ramp_levels(18, 8)
        ones = np.ones(cfg.projector_size[::-1])
        ramp = np.stack([rig.render(lv * ones) for lv in levels]).astype(np.float64)
        resp = fit_response(levels, ramp, mask=gt.mask)
        pats = fringe_patterns(PERIOD, N_STEPS, size=cfg.projector_size)
        runs = []
        for _ in range(2):  # the rig's noise generator advances: two independent captures
            runs.append({"stacks": {("x", PERIOD): rig.render_sequence(pats).astype(np.float64)},
                         "white": rig.render(ones).astype(np.float64),
                         "black": rig.render(0 * ones).astype(np.float64),
                         "bit_depth": cfg.camera_bits, "content_hash": "h"})
        out[gamma] = (resp, runs, gt)
    return out


def _phase(frames) -> np.ndarray:
    return phase_from_equal_steps(frames["stacks"][("x", PERIOD)]).wrapped_phase


def _figures(runs, gt):
    """(4 Phi ripple amplitude, random phase noise) against the rig's true phase, rad."""
    true = 2 * np.pi * gt.projector_uv[..., 0] / PERIOD
    m = gt.mask
    e1, e2 = (wrap(_phase(f) - true) for f in runs)
    ripple = phase_ripple(_phase(runs[0]), true, N_STEPS, mask=m)["harmonic"]
    # the ripple is the same in both captures, the noise independent: std(e1 - e2) / sqrt(2)
    noise = float(np.std(wrap(e1 - e2)[m]) / np.sqrt(2))
    return ripple, noise


def test_gamma_correction_ripple_and_noise(ripple_run):
    resp, runs, gt = ripple_run[2.2]
    node, params = GammaCorrectNode(), GammaCorrectNode.defaults()
    corrected = [node.run({"frames": f, "calibration": {"projector_response": resp}}, params,
                          NullProgress())["frames"] for f in runs]
    raw_ripple, raw_noise = _figures(runs, gt)
    ripple, noise = _figures(corrected, gt)
    lin_ripple, lin_noise = _figures(ripple_run[1.0][1], ripple_run[1.0][2])
    assert raw_ripple > 0.008  # gamma's 4 Phi ripple is really there (0.010 rad)
    # measured: 0.0103 -> 0.00037 rad (28x); the harmonic's own noise over 65,000 pixels
    # is ~2 * 0.01 / sqrt(65,000) = 8e-5 rad, so 10x is decided far outside it
    assert ripple * 10 <= raw_ripple
    # noise measured 1.13x the linear projector's (0.0109 / 0.0097 rad); each estimate from
    # 65,000 pixels has a relative standard error of 1 / sqrt(2 * 65,000) = 0.3 %: far
    # inside the 1.2 limit
    assert noise <= 1.2 * lin_noise
    assert corrected[0]["bit_depth"] == runs[0]["bit_depth"]  # the bit depth is kept
    assert corrected[0]["content_hash"] != "h"
    assert "fitted gamma 2.2" in corrected[0]["gamma_correction"]
    print(f"4-step P{PERIOD:g}: ripple raw {raw_ripple:.5f} corrected {ripple:.5f} linear "
          f"{lin_ripple:.5f} rad; noise corrected {noise:.5f} linear {lin_noise:.5f} "
          f"raw {raw_noise:.5f} rad")


def test_gamma_node_without_a_response_passes_frames_through(ripple_run):
    _, runs, _ = ripple_run[2.2]
    out = GammaCorrectNode().run({"frames": runs[0]}, GammaCorrectNode.defaults(),
                                 NullProgress())["frames"]
    assert out["stacks"] is runs[0]["stacks"] and out["content_hash"] == "h"
    assert out["gamma_correction"].startswith("none")


def _without_gamma_node(graph_file) -> dict:
    """The built-in graph with its calibration.gamma_correct node taken out."""
    doc = json.loads(graph_file.read_text())
    doc["nodes"] = [n for n in doc["nodes"] if n["id"] != "gamma"]
    doc["links"] = [lk for lk in doc["links"] if not lk["to"].startswith("gamma.")]
    for link in doc["links"]:
        if link["from"] == "gamma.frames":
            link["from"] = "source.frames"
    return doc


@pytest.mark.slow
def test_gamma_correct_in_the_default_graph_gives_a_full_cloud(tmp_path, capsys):
    from fringescan.app.cli import main
    from fringescan.plugins import builtin
    from fringescan.plugins.graph import Graph

    rig, session = _rig_file(tmp_path, 2.2), tmp_path / "S"
    assert main(["scan", str(session), "--rig", rig, "--protocol", "fast-4step",
                 "--views", "1", "--quiet"]) == 0
    graph_file = builtin.graphs_dir() / "fast-4step.json"

    def points(doc) -> int:
        g = Graph.from_dict(doc)
        out = g.execute(overrides={"source": {"path": str(session)},
                                   "unwrap": {"extent_px": 1920.0}})
        return int(np.count_nonzero(out["clean"]["points"]["valid"])), out

    plain, _ = points(_without_gamma_node(graph_file))
    assert plain > 20000  # the plane fills most of the 320 x 256 image
    # the shipped graph has the node; with no response in the calibration it changes nothing
    same, out = points(json.loads(graph_file.read_text()))
    assert same == plain and out["gamma"]["frames"]["gamma_correction"].startswith("none")
    assert main(["calibrate", "gamma", "--rig", rig, "--output",
                 str(session / "calibration.yml")]) == 0
    corrected, out = points(json.loads(graph_file.read_text()))  # the shipped graph applies it
    assert "projector response (fitted gamma 2.2" in out["gamma"]["frames"]["gamma_correction"]
    # version 1 of the node gave 0 points here; linearised frames keep the counts' scale,
    # so the validity masks select the same pixels to within the noise at their threshold
    assert corrected >= 0.98 * plain
