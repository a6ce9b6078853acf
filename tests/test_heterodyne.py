"""Multi-frequency heterodyne unwrapping (issue 16, item 1) against analytic phase and the
virtual rig's projector coordinates.

Order error: the absolute phase of the finest period is off the truth by more than pi (a
whole fringe), i.e. a wrong fringe order; the fine map's own noise never moves it that far.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fringescan.processing.heterodyne import (
    beat_phase,
    heterodyne_periods,
    heterodyne_plan,
    unwrap_heterodyne,
)
from fringescan.processing.patterns import PROTOCOLS
from fringescan.processing.unwrap import unwrap_temporal

EXTENT = 1920.0
HET = PROTOCOLS["heterodyne-3f"].periods_px  # 64, 58, 53 fringes across 2304 px
EXP = PROTOCOLS["fast-4step"].periods_px  # the exponential 4-step sequence 2048/256/32


def _wrap(x: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * x))


def _analytic(periods, sigma: float, rng: np.random.Generator, shape=(200, 1920)):
    """Columns 8 .. 1912 of the projector, Gaussian phase noise ``sigma`` on every map."""
    u = np.broadcast_to(np.linspace(8.0, 1912.0, shape[1])[None, :], shape)
    maps = [_wrap(2 * np.pi * u / p + rng.normal(0.0, sigma, shape)) for p in periods]
    return u, maps


def _order_errors(phase: np.ndarray, u: np.ndarray, period: float) -> np.ndarray:
    return np.abs(phase - 2 * np.pi * u / period) > np.pi


def test_the_64_58_53_plan_is_the_textbook_chain():
    plan = heterodyne_plan(heterodyne_periods([64, 58, 53], EXTENT), EXTENT)
    # Beats in fringe counts: 64 - 58 = 6, 58 - 53 = 5, 6 - 5 = 1 fringe across 1920 px.
    assert [b.period_px for b in plan.chain] == pytest.approx([1920.0, 320.0, 30.0])
    # coefficients in the order given (coarse first: 53, 58, 64 fringes): phi_64 - 2 phi_58 +
    # phi_53, then phi_64 - phi_58, then phi_64
    assert plan.chain[0].coefficients == (1, -2, 1)
    assert plan.chain[1].coefficients == (0, -1, 1) and plan.chain[2].measured
    # residual gains ||R c_A - c_B||: 6 (1, -2, 1) - (1, -1, 0) = (5, -11, 6) -> sqrt(182);
    # (32/3)(1, -1) - (1, 0) = (29/3, -32/3) -> sqrt(1865)/3
    assert plan.residual_gains == pytest.approx([math.sqrt(182), math.sqrt(1865) / 3])
    assert plan.max_eps == pytest.approx((math.pi / 2) / (math.sqrt(1865) / 3))
    assert plan.chain[0].noise_gain == pytest.approx(math.sqrt(6))


def test_beat_phase_is_the_wrapped_phase_of_the_equivalent_period():
    u = np.linspace(0.0, 1919.0, 5000)
    p1, p2 = 1920 / 64, 1920 / 58
    beat = beat_phase([_wrap(2 * np.pi * u / p1), _wrap(2 * np.pi * u / p2)], (1, -1))
    want = _wrap(2 * np.pi * u / (p1 * p2 / (p2 - p1)))
    # wrapped-phase comparison modulo 2 pi; float64 sums of three terms of <= 7 rad: 1e-12
    assert np.abs(_wrap(beat - want)).max() < 1e-12


def test_no_order_errors_at_the_noise_where_the_exponential_sequence_has_none():
    """sigma = 0.03 rad on each map (3x the virtual rig's 4-step noise, ~0.01 rad measured in
    test_virtual_rig_heterodyne_scan_matches_the_projector_coordinates), 384,000 pixels.

    Exponential 2048/256/32: residual sd sqrt(8^2 + 1) sigma = 0.24 rad, 13 sd from pi.
    Heterodyne-3f: worst residual sd sqrt(1865)/3 sigma = 0.43 rad, 7.3 sd from pi: P(error)
    ~ 3e-13 per pixel, so none expected in either; the top beat's cut margin
    pi (1 - 1920/2304) = 0.52 rad is 7 sd of its noise sqrt(6) sigma.
    """
    sigma = 0.03
    for periods in (EXP, HET):
        u, maps = _analytic(periods, sigma, np.random.default_rng(1))
        if periods is EXP:
            r = unwrap_temporal(maps, periods, extent_px=EXTENT, eps=3 * sigma)
        else:
            r = unwrap_heterodyne(maps, periods, extent_px=EXTENT, eps=3 * sigma)
        err = _order_errors(r.unwrapped_phase, u, min(periods))
        assert int(err.sum()) == 0, periods
        # nothing flagged either: the margins 5 s^2 / pi are 0.06 rad here, 10 sd of noise
        # away from the boundary
        assert float(np.mean(r.ambiguous)) < 1e-4, periods
        # the result's noise is the finest map's: max of 384k Gaussian draws < 6 sigma
        assert np.abs(r.unwrapped_phase - 2 * np.pi * u / min(periods)).max() < 6 * sigma


def test_noise_the_chain_cannot_take_is_refused_with_the_step_and_the_limit():
    # eps = 0.15 rad (sigma 0.05): 3 sd of the first step's residual is 0.15 sqrt(182) = 2.0
    # rad > pi/2; the limit is (pi/2) / (sqrt(1865)/3) = 0.109 rad
    with pytest.raises(ValueError) as exc:
        unwrap_heterodyne([np.zeros((2, 2))] * 3, HET, extent_px=EXTENT, eps=0.15)
    msg = str(exc.value)
    assert "the step from the 2304 px to the 384 px map amplifies the noise 13.5 x" in msg
    assert "> pi/2" in msg and "eps <= 0.109 rad" in msg


@pytest.mark.parametrize("periods, reason", [
    ([1920 / 64, 1920 / 58], "the coarsest beat (320 px) holds 6 fringes across it"),
    ([32.0, 30.0], "the coarsest beat (480 px) holds 4 fringes across it"),
    ([32.0, 32.0, 30.0], "repeat a period"),
    ([32.0], "needs at least two periods"),
])
def test_periods_that_cannot_unwrap_the_extent_are_refused_with_the_reason(periods, reason):
    with pytest.raises(ValueError) as exc:
        heterodyne_plan(periods, EXTENT)
    assert reason in str(exc.value)


def test_the_issue_case_refused_by_the_temporal_unwrapper_is_unwrapped_here():
    """Issue 16: the temporal unwrapper forced on close periods gave 75.7 % order errors; it
    refuses them (no single fringe), and the heterodyne chain unwraps them exactly."""
    u, maps = _analytic(HET, 0.0, np.random.default_rng(0), shape=(4, 1920))
    with pytest.raises(ValueError):
        unwrap_temporal(maps, HET, extent_px=EXTENT)
    r = unwrap_heterodyne(maps, HET, extent_px=EXTENT)
    assert not _order_errors(r.unwrapped_phase, u, 36.0).any() and not r.ambiguous.any()


def test_ambiguity_flags_catch_most_order_errors_at_high_noise():
    """sigma 0.08 rad without eps (margin pi/4, as unwrap_temporal): 1.2 % of the pixels get a
    wrong order (residual sd 1.15 rad); the flags must hold most of them (78 % measured at
    seed 0: the rest passed pi by more than the margin), and a flagged pixel is not taken."""
    u, maps = _analytic(HET, 0.08, np.random.default_rng(0))
    r = unwrap_heterodyne(maps, HET, extent_px=EXTENT)
    err = _order_errors(r.unwrapped_phase, u, 36.0)
    assert err.mean() > 1e-3  # the case really has errors
    assert (err & r.ambiguous).sum() >= 0.7 * err.sum()
    assert r.step_ambiguous[0] + r.step_ambiguous[1] >= r.ambiguous.sum() - (~np.isfinite(
        r.unwrapped_phase)).sum()


def test_mask_and_shapes():
    maps = [np.zeros((3, 4))] * 3
    mask = np.ones((3, 4), bool)
    mask[0, 0] = False
    r = unwrap_heterodyne(maps, HET, extent_px=EXTENT, mask=mask)
    assert np.isnan(r.unwrapped_phase[0, 0]) and r.ambiguous[0, 0]
    with pytest.raises(ValueError, match="3 wrapped maps for 2 periods"):
        unwrap_heterodyne(maps, HET[:2], extent_px=EXTENT)


def test_the_node_registers_and_unwraps_a_phase_set():
    from fringescan.plugins.heterodyne_nodes import NODES, HeterodyneUnwrapNode
    from fringescan.plugins.registry import Registry

    reg = Registry()
    assert all(reg.register(n) for n in NODES) and not reg.errors
    assert reg.get("unwrap.heterodyne") is HeterodyneUnwrapNode
    u, maps = _analytic(HET, 0.01, np.random.default_rng(2), shape=(8, 1920))
    ps = {"wrapped": maps, "periods_px": list(HET), "axis": "x", "valid": None,
          "projector_extent_px": EXTENT}
    node = HeterodyneUnwrapNode()
    out = node.run({"phase_set": ps}, {"extent_px": None, "eps": 0.03}, _Progress())
    phase = out["absolute_phase"]
    assert phase["period_px"] == 36.0
    assert not _order_errors(phase["phase"], u, 36.0).any()
    q = out["quality"]
    assert q["beat_chain_px"] == pytest.approx([2304.0, 384.0, 36.0])
    assert q["n_ambiguous"] == 0 and q["extent_source"] == "the session's projector width"
    with pytest.raises(ValueError, match="extent_px=SIZE"):
        node.run({"phase_set": {**ps, "periods_px": [40.0, 36.0, 30.0]}},
                 {"extent_px": None, "eps": None}, _Progress())


class _Progress:
    def update(self, fraction: float, message: str = "") -> None:
        self.last = (fraction, message)

    def cancelled(self) -> bool:
        return False


@pytest.mark.slow
def test_virtual_rig_heterodyne_scan_matches_the_projector_coordinates():
    """A plane on the virtual rig (320x256 camera, 8-bit projector, shot and read noise),
    captured with heterodyne-3f and with fast-4step: no order error in either, and the
    projector column within 0.5 px of the rig's truth (4-step noise ~0.01 rad at 36 px is
    0.06 px; 8-bit quantisation of the fringes adds a few hundredths)."""
    from fringescan.devices.virtual import RigConfig, VirtualRig
    from fringescan.processing.phase import phase_from_equal_steps

    cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_bits=8)
    rig = VirtualRig("plane", cfg, rng=0)
    gt = rig.ground_truth()
    size = cfg.projector_size
    for name in ("heterodyne-3f", "fast-4step"):
        p = PROTOCOLS[name]
        fringes = [f for f in p.frames() if f.kind == "fringe"]
        wrapped, mods = [], []
        for period in p.periods_px:
            stack = np.stack([rig.render(p.pattern(f, size)) for f in fringes
                              if f.period_px == period])
            res = phase_from_equal_steps(stack)
            wrapped.append(res.wrapped_phase)
            mods.append(res.modulation)
        valid = gt.mask & np.all(np.asarray(mods) > 0.02 * cfg.max_code, axis=0)
        assert valid.mean() > 0.5
        if name == "fast-4step":
            r = unwrap_temporal(wrapped, p.periods_px, extent_px=size[0], mask=valid)
        else:
            r = unwrap_heterodyne(wrapped, p.periods_px, extent_px=size[0], mask=valid)
        fine = min(p.periods_px)
        u_true = gt.projector_uv[..., 0]
        u = r.unwrapped_phase * fine / (2 * np.pi)
        d = np.abs(u - u_true)[valid]
        assert int(np.sum(d > fine / 2)) == 0, name  # no order error (a whole period off)
        assert np.median(d) < 0.5, name


@pytest.mark.slow
def test_a_heterodyne_session_processes_through_the_graph(tmp_path):
    """A virtual sphere session captured with heterodyne-3f runs the thesis-sculpture graph
    with unwrap.heterodyne in the temporal node's place: no order errors shown as a valid,
    non-empty cloud (the clean step drops outliers; a wrong order puts a point a whole 36 px
    fringe, ~20 mm in depth, away), and the temporal graph refuses the session by name."""
    import json

    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec
    from fringescan.plugins.builtin import process_view
    from fringescan.plugins.graph import Graph, GraphError
    from fringescan.plugins.heterodyne_nodes import NODES
    from fringescan.plugins.registry import discover
    from fringescan.resources import graph_path

    rig = tmp_path / "rig.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, {"camera_size": [320, 256],
                                                      "camera_f_px": 2835 / 4,
                                                      "projector_bits": 8}))
    s = tmp_path / "s"
    assert main(["scan", str(s), "--rig", str(rig), "--views", "1", "--protocol",
                 "heterodyne-3f", "--quiet"]) == 0
    reg = discover()
    for n in NODES:
        reg.register(n)
    doc = json.loads(graph_path("thesis-sculpture").read_text())
    for node in doc["nodes"]:
        if node["type"] == "unwrap.temporal":
            node["type"], node["version"] = "unwrap.heterodyne", 1
            node["params"]["eps"] = 0.09  # 3 sigma of ~0.01 rad measured on this rig, x3
    graph = Graph.from_dict(doc, registry=reg)
    out = process_view(graph, s, 0)
    assert out["problem"] is None, out["quality"]
    assert out["n_points"] > 1000
    unwrap_q = out["results"]["unwrap"]["quality"]
    assert unwrap_q["beat_chain_px"] == pytest.approx([2304.0, 384.0, 36.0])
    assert unwrap_q["ambiguous_fraction"] < 0.01, unwrap_q
    print(f"{out['n_points']} points, valid {out['quality'].get('valid_fraction')}, "
          f"ambiguous {unwrap_q['ambiguous_fraction']:.5f}")  # figures, with -s
    with pytest.raises((ValueError, GraphError), match="coarsest"):
        process_view(Graph.load(graph_path("thesis-sculpture"), registry=reg), s, 0)
