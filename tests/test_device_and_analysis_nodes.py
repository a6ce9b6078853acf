"""The device node (virtual rig through the device interfaces) and the analysis nodes."""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig
from fringescan.plugins.graph import Graph
from fringescan.processing.progress import Cancelled, RecordingProgress


def capture_graph(obj: str, protocol: str = "demo", binning: str = "4") -> Graph:
    g = Graph()
    g.add_node("device.virtual_capture", {"object": obj, "protocol": protocol,
                                          "binning": binning}, node_id="capture")
    g.add_node("phase.phase_set", node_id="phase")
    g.add_node("unwrap.temporal", node_id="unwrap")
    g.add_node("geometry.projector_coordinate", node_id="projector")
    g.add_node("geometry.triangulate", node_id="triangulate")
    g.connect("capture.frames", "phase.frames")
    g.connect("phase.phase_set", "unwrap.phase_set")
    g.connect("unwrap.absolute_phase", "projector.absolute_phase")
    g.connect("projector.projector_coord", "triangulate.projector_coord")
    g.connect("capture.calibration", "triangulate.calibration")
    g.connect("unwrap.mask", "triangulate.mask")
    return g


def test_capture_node_measures_the_rig_truth():
    """Capture -> phase -> temporal unwrap -> triangulate on a 4x binned camera (320x256).

    The rig with binning 4 is the same geometry at a quarter of the resolution, so the
    truth is the ground truth of a VirtualRig with that RigConfig. Per-point noise is
    ~0.05 mm at 16 px fringes (see test_measurement); bound the median at 0.1 mm.
    """
    g = capture_graph("sphere")
    g.add_node("analysis.sphere_fit", node_id="fit")
    g.connect("triangulate.points", "fit.points")
    progress = RecordingProgress()
    out = g.execute(progress=progress)
    assert any("capture: frame 14/14" in m for _, m in progress.updates)
    base = RigConfig()
    cfg = RigConfig(camera_size=(320, 256), camera_f_px=base.camera_f_px / 4)
    gt = VirtualRig("sphere", cfg).ground_truth()
    pts = out["triangulate"]["points"]["points"]
    ok = out["triangulate"]["points"]["valid"] & gt.mask
    d = np.linalg.norm(pts[ok] - gt.points[ok], axis=1)
    assert ok.sum() > 0.9 * gt.mask.sum()
    assert np.median(d) < 0.1
    # The sphere is 100 mm across; ~5000 points at ~0.05 mm give a diameter to ~0.01 mm.
    assert abs(out["fit"]["report"]["diameter_mm"] - 100.0) < 0.05


def test_capture_node_can_be_cancelled():
    g = capture_graph("plane")
    with pytest.raises(Cancelled):
        g.execute(progress=RecordingProgress(cancel_after=4))


def test_frame_statistics_reports_saturation():
    g = Graph()
    g.add_node("device.virtual_capture", {"object": "plane", "binning": "4"}, node_id="capture")
    g.add_node("analysis.frame_statistics", node_id="stats")
    g.connect("capture.frames", "stats.frames")
    rep = g.execute()["stats"]["report"]
    # The default rig puts a white albedo-0.8 surface at ~65 % of full scale: nothing
    # saturates, and the brightest fringe frame reaches at most 0.8 * 1.02 of the range.
    assert rep["saturated_fraction_max"] == 0.0
    assert 0.3 < rep["used_range"] < 0.82
    assert rep["histogram_counts"].sum() == 320 * 256
    assert rep["bit_depth"] == 14


def test_plane_fit_and_profile_nodes():
    # A known plane with a known ripple: flatness = peak-to-valley of the ripple.
    # The ripple is even about the centre column (u = 30 of 0..60), so it is orthogonal
    # to the fitted tilt; over 6 whole periods plus one sample its mean is 0.02/61, which
    # only shifts the fitted offset. Sampled at integers it reaches exactly +-0.02.
    v, u = np.mgrid[0:50, 0:61].astype(float)
    z = 1000 + 0.1 * u + 0.02 * np.cos(2 * np.pi * (u - 30) / 10)
    pts = np.stack([u, v, z], axis=-1)
    from fringescan.plugins.builtin import PlaneFitNode, ProfileNode
    from fringescan.processing.progress import NullProgress

    rep = PlaneFitNode().run({"points": {"points": pts, "valid": np.ones(u.shape, bool)}},
                             {}, NullProgress())["report"]
    # The tilt is fitted away; the ripple is measured along the plane normal (cos of the
    # 0.1 slope), so the flatness is 2 x 0.02 x cos(atan 0.1) = 0.0398 mm (to the small
    # shear of measuring across rather than along z: < 1 %).
    assert rep["flatness_mm"] == pytest.approx(0.04 * np.cos(np.arctan(0.1)), rel=0.01)
    prof = ProfileNode().run({"map": z}, {"start": [0.0, 10.0], "end": [50.0, 10.0]},
                             NullProgress())["report"]
    # 51 samples over 50 px of a 10 px ripple: the spectrum peaks at 0.1 cycles/px to
    # within one frequency bin (1/51).
    f = prof["frequency_per_px"][np.argmax(prof["amplitude"][1:]) + 1]
    assert f == pytest.approx(0.1, abs=1 / 51)
