"""`fringescan process` reports each view's quality and refuses what cannot be right.

The sessions are rendered by the virtual rig at 320 x 256 px (the default field binned by 4,
so a 14-frame 'demo' view renders in well under a second) and compared with its ground truth.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.plugins.graph import Graph
from fringescan.processing.session import Session

SMALL = {"camera_size": [320, 256], "camera_f_px": 2835.0 / 4, "projector_bits": 8}


def _capture(root: Path, obj: str = "sphere", views: int = 2) -> Path:
    from fringescan.app.cli import session_calibration
    from fringescan.devices.capture import capture_session
    from fringescan.devices.rig import build_rig, virtual_rig_spec
    from fringescan.processing.patterns import get_protocol

    rig = build_rig(virtual_rig_spec(obj, seed=1, config=SMALL))
    with rig:
        s = Session.create(root, protocol=get_protocol("demo"),
                           calibration=session_calibration(rig),
                           angles_deg=[30.0 * i for i in range(views)],
                           camera_bit_depth=rig.camera.bit_depth, device=rig.describe())
        capture_session(s, rig)
    return root


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> Path:
    return _capture(tmp_path_factory.mktemp("q") / "sphere")


@pytest.fixture
def session(captured, tmp_path) -> Path:
    """A fresh copy of the rendered session (tests modify it)."""
    root = tmp_path / "s"
    shutil.copytree(captured, root)
    return root


def _truth(angle_deg: float = 0.0):
    from fringescan.devices.virtual import RigConfig, VirtualRig

    cfg = RigConfig(camera_size=tuple(SMALL["camera_size"]), camera_f_px=SMALL["camera_f_px"])
    rig = VirtualRig("sphere", cfg)
    rig.set_turntable(angle_deg)
    return rig, rig.ground_truth()


def _edit_manifest(root: Path, edit) -> None:
    p = root / "session.json"
    m = json.loads(p.read_text())
    edit(m)
    p.write_text(json.dumps(m))


# --------------------------------------------------------------------------- item 1
def test_per_view_quality_matches_the_rig(session, capsys):
    assert main(["process", str(session), "--quiet", "--views", "0"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("view 0:"))
    for word in ("points", "valid", "% of the lit area", "modulation", "saturated", "dark",
                 "ambiguous orders", "phase-fit residual"):
        assert word in line
    q = Session.open(session).views[0]["results"]["quality"]
    rig, truth = _truth(0.0)
    cfg = rig.config
    # lit = white - black >= 2 x the modulation floor; the rig lights truth.mask. They differ
    # only where the Lambert cosine is below ~0.05 (W - B = 13100 cos counts < 655): a thin
    # rim of the sphere; 1 percentage point of the image bounds it with room.
    assert abs(q["lit_fraction"] - truth.mask.mean()) < 0.01
    # median b = 0.5 (pattern amplitude) x g F albedo cos x the defocus attenuation of the
    # 16 px period, exp(-2 pi^2 s^2 / P^2) = 0.981; the remap's linear interpolation between
    # projector pixels loses at most (1 - cos(2 pi / 16)) / 8 = 1 % more.
    X, n = truth.points[truth.mask], truth.normals[truth.mask]
    to_p = np.asarray(cfg.projector_center_mm) - X
    cos = np.einsum("ij,ij->i", n, to_p) / np.linalg.norm(to_p, axis=1)
    gain = cfg.max_code / cfg.full_well_e
    atten = np.exp(-2 * np.pi**2 * cfg.defocus_px**2 / 16.0**2)
    b_true = 0.5 * gain * cfg.full_well_e * cfg.white_level * truth.albedo[truth.mask] * cos
    expected = float(np.median(b_true)) * atten
    assert expected * 0.98 < q["median_modulation_counts"] < expected * 1.005
    assert q["median_modulation_fraction"] == pytest.approx(
        q["median_modulation_counts"] / 16383.0)
    # a clean scan: no ambiguous order, no saturation (white level 81.6 % of full scale)
    assert q["ambiguous_fraction"] == 0.0 and q["saturated_fraction"] == 0.0
    # residual / expected shot+read+quantisation noise: 1 for the sensor alone; the 8-bit
    # projector adds a rounding error of 13100 / 255 / sqrt(12) = 15 counts rms per frame
    # against ~70 counts of shot noise (+2 % in rms). With ~2800 pixels of chi2(3) the
    # median's standard error is ~2 %: 0.93 ... 1.10 is 3 sigma around 1.02.
    assert 0.93 < q["residual_ratio"] < 1.10
    # points: the valid pixels inside the lit area, minus the cleaning (grazing > 80 deg, no
    # normal at the rim): > 85 % of the lit sphere
    assert q["valid_fraction"] > 0.85 and q["n_points"] == int(line.split()[2])
    assert q["extent_px"] == 1920.0  # from the session's projector, not a graph default


def test_black_frames_give_an_error_not_an_empty_success(session, capsys):
    s = Session.open(session)
    for i in range(len(s.views[0]["frames"])):
        cv2.imwrite(str(s.frame_path(0, i)), np.zeros((256, 320), np.uint16))
    # the checks before processing stop first, naming the frames
    assert main(["process", str(session), "--quiet", "--views", "0"]) == 2
    err = capsys.readouterr().err
    assert "fails its checks" in err and "view_000/frames/" in err and "Traceback" not in err
    # without them, the empty result is an error of its own
    assert main(["process", str(session), "--quiet", "--views", "0", "--no-check"]) == 2
    err = capsys.readouterr().err
    assert "view 0" in err and "--keep-invalid" in err and "Traceback" not in err
    q = Session.open(session).views[0]["results"]["quality"]
    assert q["n_points"] == 0 and "problem" in q
    # asked to keep it: exit 0, still reported
    assert main(["process", str(session), "--quiet", "--views", "0", "--keep-invalid",
                 "--no-check"]) == 0
    captured = capsys.readouterr()
    assert "0 points" in captured.out and "warning: view 0" in captured.err


def test_mostly_invalid_view_is_an_error(session, capsys):
    # A modulation floor of 50 % of full scale leaves no valid pixel (b is ~21 %) although
    # the white/black frames show a lit object: 0 % valid of the lit area.
    assert main(["process", str(session), "--quiet", "--views", "0", "--outputs", "phase",
                 "--set", "phase.min_modulation=0.5"]) == 2
    err = capsys.readouterr().err
    assert "of the lit area is valid" in err or "no lit pixel" in err


# --------------------------------------------------------------------------- items 2 and 5
def test_phase_outputs_without_calibration(session, capsys):
    (session / "calibration.yml").unlink()
    _edit_manifest(session, lambda m: m.update(calibration=None))
    assert main(["process", str(session), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "needs a calibration" in err and "--outputs phase" in err
    assert main(["process", str(session), "--quiet", "--outputs", "phase"]) == 0
    res = session / "view_000" / "results"
    names = {p.name for p in res.iterdir()}
    assert {"wrapped_phase_x_P2048.tiff", "wrapped_phase_x_P128.tiff",
            "wrapped_phase_x_P16.tiff", "unwrapped_phase_x_P16.tiff", "projector_u.tiff",
            "phase_modulation.tiff", "unwrap_mask.png"} <= names
    u = cv2.imread(str(res / "projector_u.tiff"), cv2.IMREAD_UNCHANGED)
    assert u.dtype == np.float32
    _, truth = _truth(0.0)
    ok = np.isfinite(u) & truth.mask
    err_px = np.abs(u[ok] - truth.projector_uv[..., 0][ok])
    # phase noise sigma = sigma_I / (b sqrt(N / 2)) = 70 / (3500 x 1.41) = 0.014 rad at 16 px
    # -> 16 / (2 pi) x 0.014 = 0.036 px; float32 at ~1000 px adds 6e-5 px. A median below
    # 0.06 px and every pixel below 8 sigma = 0.3 px (no order error of 16 px).
    assert ok.sum() > 0.9 * truth.mask.sum()
    assert np.median(err_px) < 0.06 and err_px.max() < 0.3


def test_undeclarable_output_is_refused(session, capsys, tmp_path):
    from fringescan.resources import graph_path

    doc = json.loads(graph_path("phase-only").read_text())
    doc["outputs"].append("source.calibration")
    p = tmp_path / "g.json"
    p.write_text(json.dumps(doc))
    assert main(["process", str(session), "--quiet", "--graph", str(p)]) == 2
    assert "'source.calibration' is of type 'calibration'" in capsys.readouterr().err


# --------------------------------------------------------------------------- item 3
def test_extent_comes_from_the_manifest(session, capsys):
    _edit_manifest(session, lambda m: m["projector"].update(width=3000))
    assert main(["process", str(session), "--quiet", "--outputs", "phase"]) == 2
    err = capsys.readouterr().err
    assert "cannot unwrap" in err and "3000" in err and "projector width" in err
    assert "--set unwrap.extent_px=SIZE" in err
    # the user's override wins over the session
    assert main(["process", str(session), "--quiet", "--outputs", "phase", "--views", "0",
                 "--set", "unwrap.extent_px=1920"]) == 0


def test_unknown_projector_size_says_how_to_give_it(session, capsys):
    (session / "calibration.yml").unlink()
    _edit_manifest(session, lambda m: (m.pop("projector"), m.update(calibration=None)))
    assert main(["process", str(session), "--quiet", "--outputs", "phase"]) == 2
    err = capsys.readouterr().err
    assert "projector's size is unknown" in err and "--set unwrap.extent_px=SIZE" in err


def test_period_typo_names_the_frame_and_the_periods(session, capsys):
    def typo(m):
        m["views"][0]["frames"][7]["period_px"] = 127.0  # one of the four 128 px frames

    _edit_manifest(session, typo)
    assert main(["process", str(session), "--quiet", "--views", "0"]) == 2
    err = capsys.readouterr().err
    assert "fails its checks" in err and "0007" in err and "128" in err  # the check's words
    assert main(["process", str(session), "--quiet", "--views", "0", "--no-check"]) == 2
    err = capsys.readouterr().err
    name = Session.open(session).views[0]["frames"][7]["file"]
    assert name in err and "127 px: 1 frames" in err and "128 px: 3 frames" in err
    assert "period_px" in err and "Traceback" not in err


# --------------------------------------------------------------------------- item 4
@pytest.mark.parametrize("unwrapper", ["unwrap.floodfill", "unwrap.quality_guided"])
def test_spatial_unwrappers_take_one_period_of_a_set(captured, unwrapper):
    g = Graph()
    g.add_node("source.session_view", {"path": str(captured), "view": 0}, node_id="source")
    g.add_node("phase.phase_set", node_id="phase")
    g.add_node(unwrapper, {"period_px": 128.0}, node_id="spatial")
    g.connect("source.frames", "phase.frames")
    g.connect("phase.phase_set", "spatial.phase_set")
    out = g.execute()["spatial"]
    _, truth = _truth(0.0)
    phi = out["phase"]
    ok = np.isfinite(phi) & truth.mask
    # a relative unwrap: phase - 2 pi u / P is one constant over the (connected) sphere
    d = phi[ok] - 2 * np.pi * truth.projector_uv[..., 0][ok] / 128.0
    d -= np.median(d)
    # noise 0.014 rad at 16 px is 0.014 rad at 128 px too (same b, N); 0.1 rad is 7 sigma,
    # far below the 2 pi of a wrong order
    assert np.mean(np.abs(d) < 0.1) > 0.999
    assert out["quality"]["unwrapped_fraction"] > 0.9
    with pytest.raises(Exception, match=r"period_px = 100 px is not in the phase set"):
        g.execute(overrides={"spatial": {"period_px": 100.0}})


# --------------------------------------------------------------------------- item 10
def test_schema_errors_name_the_path(session, capsys):
    def bad(m):
        m["views"][1]["frames"][3]["shift_rad"] = "0.5"
        m["views"][0]["angle_deg"] = float("nan")
        m["camera"]["bit_depth"] = "14"

    _edit_manifest(session, bad)
    assert main(["process", str(session), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert 'session.json: views[1].frames[3].shift_rad: expected a number (radians), got "0.5"' \
        in err
    assert "views[0].angle_deg: expected a finite number" in err
    assert 'camera.bit_depth: expected an integer, got "14"' in err
    assert "Traceback" not in err


def test_duplicate_view_index_is_refused(session, capsys):
    _edit_manifest(session, lambda m: m["views"][1].update(index=0))
    assert main(["process", str(session), "--quiet"]) == 2
    assert "views[1].index: 0 is also the index of views[0]" in capsys.readouterr().err


def test_graph_file_structure_errors_name_the_path(session, capsys, tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"format": "fringescan-graph", "version": 1,
                             "nodes": [{"type": "phase.phase_set"},
                                       {"id": "x", "type": "phase.phase_set", "params": 3}],
                             "links": [{"from": "x"}]}))
    assert main(["process", str(session), "--quiet", "--graph", str(p)]) == 2
    err = capsys.readouterr().err
    for fragment in ("bad.json is not a valid graph file", "nodes[0].id: required entry",
                     "nodes[1].params: expected an object", "links[0].to: required entry",
                     'links[0].from: expected a port reference "node.port", got "x"'):
        assert fragment in err
    assert "Traceback" not in err
