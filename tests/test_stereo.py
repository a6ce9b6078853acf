"""Two cameras and one projector: matching, rectification, sessions and measurements.

The truths: analytic phase rows for the matcher, points projected by known
pinhole models for the rectification, and the virtual rig with a second camera
(its mesh, its true models, its true projector column per camera pixel) for the
measurements, with each unwrapping scheme (temporal, Gray code, heterodyne). Quarter
resolution (320 x 256, the default field of view) for the fast tests; the accuracy
targets of the camera-projector path at full resolution in the slow ones.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.devices.virtual import RigConfig, VirtualRig, render_two_camera_session
from fringescan.processing.analysis import fit_cylinder, fit_sphere, radius_of_curvature
from fringescan.processing.camera import PinholeModel, look_at
from fringescan.processing.patterns import PROTOCOLS
from fringescan.processing.session import Session, SessionError, read_ply
from fringescan.processing.stereo import (
    absolute_phase,
    is_two_camera_manifest,
    load_two_camera_view,
    match_phase_rows,
    measure_two_camera,
    procam_agreement,
    process_stereo_view,
    process_two_camera_view,
    rectify,
    triangulate_rectified,
    two_camera_calibration,
)

SMALL = dict(camera_size=(320, 256), camera_f_px=2835.0 / 4)
SECOND = {"center_mm": [1200.0, 0.0, 0.0]}  # projector (600, 0, 0) between the cameras
SPHERE_CENTRE = np.array([0.0, 0.0, 1100.0])


# --------------------------------------------------------------------------- matching
def test_match_linear_phase_is_exact_and_curved_within_the_interpolation_bound():
    x = np.arange(200.0)
    shift = 7.3
    phi1 = np.tile(0.3 * x, (3, 1))
    phi2 = np.tile(0.3 * (x + shift), (3, 1))  # camera 2 sees phase phi at x - shift
    m = match_phase_rows(phi1, phi2)
    inside = (x >= shift) & (x <= 199)
    np.testing.assert_allclose(m.x2[0, inside], x[inside] - shift, atol=1e-9)
    assert not m.valid[0, ~inside].any()
    # curved g(x) = 0.3 x + 0.001 x^2 (rising): linear interpolation between samples errs by
    # at most h^2 max|g''| / (8 min|g'|) = 0.002 / (8 * 0.3) = 8.3e-4 px
    g = lambda t: 0.3 * t + 0.001 * t ** 2  # noqa: E731
    m = match_phase_rows(np.tile(g(x + shift), (2, 1)), np.tile(g(x), (2, 1)))
    ok = m.valid[0]
    assert ok.sum() > 150
    assert np.abs(m.x2[0, ok] - (x[ok] + shift)).max() < 0.002 / (8 * 0.3)


def test_falling_phase_rows_match_too():
    x = np.arange(50.0)
    m = match_phase_rows(np.tile(-0.4 * x, (1, 1)), np.tile(-0.4 * (x + 2.0), (1, 1)))
    np.testing.assert_allclose(m.x2[0, 2:], x[2:] - 2.0, atol=1e-9)


def test_gaps_are_not_bridged_and_folds_fail_the_left_right_check():
    x = np.arange(20.0)
    phi2 = 0.3 * x
    phi2[8:11] = np.nan  # a hole in camera 2
    m = match_phase_rows((0.3 * x)[None], phi2[None])
    # pixels 7 and 11 still have camera 2's samples on their side of the hole
    assert not m.valid[0, 8:11].any() and m.valid[0, 11:].all() and m.valid[0, :8].all()
    # camera 1's row folds back (0.6 then 0.45): the phases seen twice there have no
    # unique reverse match, so pixel 3 matches one way only
    phi1 = np.array([0.0, 0.3, 0.6, 0.45, 0.9, 1.2, 1.5])
    m = match_phase_rows(phi1[None], (0.3 * np.arange(7.0))[None])
    assert m.inconsistent[0, 3] and not m.valid[0, 3]
    assert m.valid[0, 5] and m.x2[0, 5] == pytest.approx(4.0, abs=1e-12)
    with pytest.raises(ValueError, match="one shape"):
        match_phase_rows(np.zeros((2, 3)), np.zeros((3, 2)))


# --------------------------------------------------------------------------- rectification
@pytest.fixture(scope="module", params=[1200.0, -600.0], ids=["right", "left"])
def converging_pair(request):
    """Camera 2 at x = 1200 mm (or -600 mm: on camera 1's left), both aimed at (0, 0, 1100),
    with lens distortion."""
    c1 = PinholeModel(K=np.array([[700.0, 0, 161], [0, 702, 127], [0, 0, 1]]), size=(320, 256),
                      dist=np.array([-0.1, 0.05, 0.001, -0.0005, 0.0]))
    R, t = look_at([request.param, 0.0, 0.0], [0.0, 0.0, 1100.0])
    c2 = PinholeModel(K=np.array([[690.0, 0, 158], [0, 691, 130], [0, 0, 1]]), size=(320, 256),
                      dist=np.array([0.08, -0.02, 0.0, 0.001, 0.0]), R=R, t=t)
    return c1, c2


def test_rectified_rows_correspond_and_triangulation_recovers_the_point(converging_pair):
    import cv2

    c1, c2 = converging_pair
    rect = rectify(c1, c2)
    rng = np.random.default_rng(3)
    X = rng.uniform([-80, -60, 1020], [80, 60, 1180], size=(200, 3))
    u1, u2 = c1.project(X), c2.project(X)
    r1 = cv2.undistortPoints(u1.reshape(-1, 1, 2), c1.K, c1.dist, R=rect.R1, P=rect.P1)
    r2 = cv2.undistortPoints(u2.reshape(-1, 1, 2), c2.K, c2.dist, R=rect.R2, P=rect.P2)
    r1, r2 = r1.reshape(-1, 2), r2.reshape(-1, 2)
    # undistortPoints iterates (5 rounds by default): ~1e-4 px with this distortion
    np.testing.assert_allclose(r1[:, 1], r2[:, 1], atol=2e-3)
    w, h = rect.size
    assert np.all((r1 >= 0) & (r1 <= [w - 1, h - 1])) and np.all((r2 >= 0) & (r2 <= [w - 1, h - 1]))
    # an exact rectified match gives back the point (float64 rounding)
    rays = np.stack([(np.arange(w) - rect.P1[0, 2]) / rect.P1[0, 0],
                     np.full(w, (40 - rect.P1[1, 2]) / rect.P1[1, 1]), np.ones(w)], 1)
    Xr = rays * 1100.0  # points at rectified depth 1100 along row 40
    x2 = (Xr @ rect.P2[:, :3].T + rect.P2[:, 3])
    grid = np.full((h, w), np.nan)
    grid[40] = x2[:, 0] / x2[:, 2]
    P = triangulate_rectified(rect, grid)
    np.testing.assert_allclose(P[40], Xr @ rect.R1, atol=1e-9)
    assert np.isnan(P[41]).all()


def test_rectify_refusals(converging_pair):
    c1, c2 = converging_pair
    with pytest.raises(ValueError, match="camera1 must be the world frame"):
        rectify(c2, c1)
    above = PinholeModel(K=c1.K, size=c1.size, t=np.array([0.0, -300.0, 0.0]))
    with pytest.raises(ValueError, match="above one another"):
        rectify(c1, above)


# --------------------------------------------------------------------------- sessions
@pytest.fixture(scope="module")
def sphere_session(tmp_path_factory):
    rig = VirtualRig("sphere", RigConfig(**SMALL, second_camera=SECOND), rng=0)
    root = tmp_path_factory.mktemp("stereo") / "sphere"
    render_two_camera_session(rig, root, PROTOCOLS["fast-4step"], seed=1)
    return rig, root


def test_two_camera_session_format(sphere_session):
    _, root = sphere_session
    s = Session.open(root)
    assert is_two_camera_manifest(s.manifest)
    assert s.manifest["cameras"] == [{"width": 320, "height": 256, "bit_depth": 14}] * 2
    cams = [f["camera"] for f in s.views[0]["frames"]]
    assert cams == [0] * 14 + [1] * 14
    v1, v2 = load_two_camera_view(s, 0)
    assert sorted(v1.stacks) == sorted(v2.stacks) == [("x", 32.0), ("x", 256.0), ("x", 2048.0)]
    assert v1.content_hash != v2.content_hash
    cal = two_camera_calibration(s)
    assert cal.baseline_mm == pytest.approx(1200.0, abs=1e-9)
    assert cal.projector is not None and cal.projector.size == (1920, 1080)


def test_frame_without_camera_is_refused_by_name(sphere_session, tmp_path):
    import shutil

    _, root = sphere_session
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    m = json.loads((copy / "session.json").read_text())
    del m["views"][0]["frames"][3]["camera"]
    (copy / "session.json").write_text(json.dumps(m))
    with pytest.raises(SessionError, match=r"views\[0\]\.frames\[3\] \(c0_0003_fringe_x_P2048"
                                           r"_s01\.png\): 'camera' must be 0 or 1"):
        load_two_camera_view(Session.open(copy), 0)


def test_one_camera_session_is_refused(tmp_path, capsys):
    from fringescan.processing.session import Calibration

    rig = VirtualRig("plane", RigConfig(camera_size=(64, 48)))
    out = tmp_path / "one"
    Session.create(out, protocol=PROTOCOLS["fast-4step"],
                   calibration=Calibration(rig.camera_model(), rig.projector_model()),
                   angles_deg=[0.0], camera_bit_depth=14)
    assert main(["stereo", "process", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: ") and "is a one-camera session" in err
    with pytest.raises(SessionError, match="is a one-camera session"):
        load_two_camera_view(Session.open(out), 0)


# --------------------------------------------------------------------------- measurement
@pytest.fixture(scope="module")
def sphere_result(sphere_session):
    rig, root = sphere_session
    s = Session.open(root)
    cal = two_camera_calibration(s)
    v1, v2 = load_two_camera_view(s, 0)
    return rig, cal, measure_two_camera(v1, v2, cal, extent_px=1920.0)


def test_sphere_quarter_resolution_against_the_truth(sphere_result):
    rig, cal, r = sphere_result
    q = r.quality
    assert q["n_points"] > 1500 and q["valid_fraction"] > 0.5
    assert q["ambiguous_share_camera1"] < 0.01 and q["ambiguous_share_camera2"] < 0.01
    pts = r.cloud["points"][r.cloud["valid"]]
    res = np.linalg.norm(pts - SPHERE_CENTRE, axis=1) - 50.0
    # Per point: phase noise ~0.014 rad (measured against the truth) over a phase slope of
    # ~0.5 rad/px is ~0.03 px of disparity, 1.42 mm/px at this size (Z^2 / (f B) =
    # 1100^2 / (709 * 1200)): ~0.04 mm; the median of ~2000 points is then good to ~0.002 mm,
    # and the mesh's facets sit 0.009 mm inside the sphere (median). 0.03 mm bounds the
    # remaining interpolation bias at quarter resolution (measured -0.01 mm).
    assert abs(np.median(res)) < 0.03
    assert np.percentile(np.abs(res), 99) < 0.5
    # (the scatter about the sphere, ~0.06 mm here, is mostly the interpolation across the
    # mesh's 2 mm facets at 1.5 mm pixels, not noise: see the uncertainty test)
    # the cloud is in camera 1's frame and faces it
    assert np.all(pts[:, 2] > 1040) and np.all(pts[:, 2] < 1110)


def test_stated_uncertainty_is_the_noise_of_a_repeated_measurement(sphere_session,
                                                                  sphere_result, tmp_path):
    """Two captures with independent noise differ by sqrt(2) sigma per point; systematics
    (facets, interpolation) are the same in both and cancel."""
    rig, _ = sphere_session
    _, cal, r1 = sphere_result
    render_two_camera_session(rig, tmp_path / "again", PROTOCOLS["fast-4step"], seed=2)
    s = Session.open(tmp_path / "again")
    r2 = measure_two_camera(*load_two_camera_view(s, 0), cal, extent_px=1920.0)
    both = r1.cloud["valid"] & r2.cloud["valid"]
    assert both.sum() > 1500
    d = np.linalg.norm(r1.cloud["points"][both], axis=1) - np.linalg.norm(
        r2.cloud["points"][both], axis=1)  # along camera 1's ray
    scatter = 1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2)
    sigma = np.median(np.sqrt((r1.cloud["uncertainty"][both] ** 2
                               + r2.cloud["uncertainty"][both] ** 2) / 2))
    print(f"\nrepeatability {scatter:.4f} mm per point, stated {sigma:.4f} mm")
    # measured 0.036 mm against 0.042 mm stated: the model ignores that the bicubic
    # resampling averages neighbouring samples (variance gain 0.52 ... 1 with the fraction),
    # and the 7x7 noise estimate (49 degrees of freedom) is itself good to ~10 %: a factor
    # 1.5 either way
    assert 1 / 1.5 < scatter / sigma < 1.5


def test_camera_projector_agreement(sphere_result):
    _, cal, r = sphere_result
    a = procam_agreement(r, cal)
    # the three triangulations see the same phases; each has ~0.04 mm of noise per point
    # (above), so the median difference of ~10^3 points is ~0.002 mm; facets and the
    # interpolation add a few 0.01 mm at quarter resolution
    for cam in ("camera1", "camera2"):
        assert a[cam]["n"] > 500, a
        assert abs(a[cam]["median_mm"]) < 0.03, a
        assert a[cam]["p95_mm"] < 0.5, a
    no_projector = type(cal)(cal.camera1, cal.camera2)
    with pytest.raises(ValueError, match="the calibration has no projector"):
        procam_agreement(r, no_projector)


def test_cli_scan_and_process_write_the_cloud_and_its_quality(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["stereo", "scan", str(out), "--object", "sphere", "--camera-size", "160x128",
                 "--protocol", "fast-4step", "--quiet"]) == 0
    assert main(["stereo", "process", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "view 0:" in printed and "camera1" in printed
    ply = read_ply(out / "view_000" / "results" / "points.ply")
    assert ply["x"].size > 200 and {"uncertainty", "nx", "row", "col"} <= set(ply)
    q = Session.open(out).views[0]["results"]["quality"]
    assert q["n_points"] >= ply["x"].size and "agreement_camera1_median_mm" in q


def test_cli_user_errors_and_an_empty_result(tmp_path, capsys):
    import cv2

    assert main(["stereo", "scan", str(tmp_path / "x"), "--second-camera", "1200,0"]) == 2
    assert "--second-camera expects X,Y,Z in mm" in capsys.readouterr().err
    assert main(["stereo", "scan", str(tmp_path / "x"), "--protocol", "fft-single"]) == 2
    assert "'fft-single' is not a phase-shift sequence" in capsys.readouterr().err
    out = tmp_path / "dark"
    assert main(["stereo", "scan", str(out), "--camera-size", "160x128", "--protocol",
                 "fast-4step", "--quiet"]) == 0
    # camera 2's lens cap left on: its frames are black, nothing can be matched
    for p in (out / "view_000").glob("c1_*.png"):
        cv2.imwrite(str(p), np.zeros((128, 160), np.uint16))
    capsys.readouterr()
    assert main(["stereo", "process", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: 1 of 1 views have an empty or mostly invalid")
    assert "no points: the result is empty" in err
    assert Session.open(out).views[0]["results"]["quality"]["n_points"] == 0


def test_gray_code_protocol(tmp_path):
    """Gray code (6 bits + the complementary one) counts the 32 px periods in each camera."""
    rig = VirtualRig("sphere", RigConfig(**SMALL, second_camera=SECOND), rng=0)
    render_two_camera_session(rig, tmp_path / "g", PROTOCOLS["graycode-4step"], seed=1)
    out = process_two_camera_view(tmp_path / "g", 0, agreement=False)
    pts = read_ply(out["path"])
    res = np.linalg.norm(np.stack([pts["x"], pts["y"], pts["z"]], 1) - SPHERE_CENTRE, axis=1) - 50
    assert out["quality"]["valid_fraction"] > 0.5
    # as the temporal test: a wrong period count would put points 32 px of projector
    # (~15 mm) off the sphere; the code's edges are where counts could slip
    assert abs(np.median(res)) < 0.03 and np.percentile(np.abs(res), 99) < 0.5


def test_graph_nodes(sphere_session):
    from fringescan.plugins.graph import Graph
    from fringescan.plugins.registry import Registry
    from fringescan.plugins.stereo_nodes import NODES

    _, root = sphere_session
    reg = Registry()
    for cls in NODES:
        assert reg.register(cls)
    g = Graph(registry=reg)
    g.add_node("source.two_camera_view", {"path": str(root), "view": 0}, node_id="src")
    g.add_node("stereo.measure", node_id="st")
    g.connect("src.frames", "st.frames")
    out = g.execute()
    q = out["st"]["quality"]
    assert q["n_points"] > 1500 and abs(q["agreement"]["camera1"]["median_mm"]) < 0.03
    pts = out["st"]["points"]["points"]
    assert pts.ndim == 3 and np.isfinite(pts[out["st"]["points"]["valid"]]).all()


# --------------------------------------------------------------------------- heterodyne
def _order_errors(ph, rig, camera: int) -> tuple[int, int, float]:
    """A camera's absolute phase against the rig's true projector column: (pixels compared,
    whole periods off, median |error| px). A wrong fringe order is a whole period off
    (36 px for heterodyne-3f); the phase noise is ~0.05 px, so P/2 separates them."""
    gt = rig.ground_truth(camera)
    ok = ph.valid & gt.mask
    d = np.abs(ph.phase * ph.period_px / (2 * np.pi) - gt.projector_uv[..., 0])[ok]
    return int(ok.sum()), int(np.sum(d > ph.period_px / 2)), float(np.median(d))


@pytest.fixture(scope="module")
def heterodyne_session(tmp_path_factory):
    rig = VirtualRig("sphere", RigConfig(**SMALL, second_camera=SECOND), rng=0)
    root = tmp_path_factory.mktemp("het") / "sphere"
    render_two_camera_session(rig, root, PROTOCOLS["heterodyne-3f"], seed=1)
    return rig, root


def test_heterodyne_phase_of_each_camera_has_no_order_error(heterodyne_session):
    """heterodyne-3f (64, 58, 53 fringes across 2304 px: 36 ... 43.5 px) unwrapped per camera
    through the beat chain 2304 -> 384 -> 36 px: against the rig's true projector column every
    valid pixel of both cameras has its fringe order, and none of the sphere is lost to it."""
    rig, root = heterodyne_session
    s = Session.open(root)
    v1, v2 = load_two_camera_view(s, 0)
    for cam, v in enumerate((v1, v2)):
        ph = absolute_phase(v, extent_px=1920.0, scheme="heterodyne")
        assert ph.scheme == "heterodyne"
        assert ph.beat_chain_px == pytest.approx((2304.0, 384.0, 36.0))
        n, wrong, med = _order_errors(ph, rig, cam)
        # camera 1 sees ~3000 lit sphere pixels at this size, camera 2 ~1400 (measured)
        assert n > 1000 and wrong == 0, (cam, n, wrong)
        # 4-step noise ~0.01 rad at 36 px is 0.06 px; 8-bit fringes add a few hundredths
        assert med < 0.5
        # every lit, unsaturated pixel got an order: nothing ambiguous at this noise (the
        # chain's worst residual is 14.4 x 0.01 rad, 20 sd inside the pi/4 margin)
        assert ph.ambiguous_share < 0.01
    # the temporal unwrapper cannot start from these periods: refused, not guessed
    with pytest.raises(ValueError, match="the period list cannot unwrap"):
        absolute_phase(v1, extent_px=1920.0, scheme="temporal")


def test_heterodyne_two_camera_sphere_against_the_truth(heterodyne_session):
    """The full path (process_stereo_view) on the heterodyne session: the sphere as the
    temporal test bounds it, the ambiguous share per camera in the quality and its line,
    and the camera-projector agreement of both cameras."""
    rig, root = heterodyne_session
    out = process_stereo_view(root, 0)
    q = out["quality"]
    assert out["problem"] is None and q["unwrapping"] == "heterodyne"
    assert q["beat_chain"] == "2304 -> 384 -> 36 px"
    assert q["ambiguous_share_camera1"] < 0.01 and q["ambiguous_share_camera2"] < 0.01
    assert "heterodyne unwrapping, ambiguous orders: camera 1 " in out["quality_text"]
    assert "camera 2 " in out["quality_text"]
    stored = Session.open(root).views[0]["results"]["quality"]
    assert stored["unwrapping"] == "heterodyne" and "ambiguous_share_camera2" in stored
    ply = read_ply(out["path"])
    pts = np.stack([ply["x"], ply["y"], ply["z"]], 1).astype(np.float64)
    # the temporal path's counts at this size (> 1500 points, over half the lit area); the PLY
    # drops the outline's points, whose normal is undefined (measured 1497 of 1655)
    assert q["n_points"] > 1500 and q["valid_fraction"] > 0.5
    assert pts.shape[0] > 0.8 * q["n_points"]
    res = np.linalg.norm(pts - SPHERE_CENTRE, axis=1) - 50.0
    # the bounds of test_sphere_quarter_resolution_against_the_truth (same rig and size; a
    # wrong order would put a point 36 px of projector, ~17 mm, off the sphere)
    assert abs(np.median(res)) < 0.03
    assert np.percentile(np.abs(res), 99) < 0.5
    for cam in ("camera1", "camera2"):
        a = out["agreement"][cam]
        assert a["n"] > 500 and abs(a["median_mm"]) < 0.03 and a["p95_mm"] < 0.5, a
        assert f"agreement_{cam}_median_mm" in q


def test_heterodyne_periods_that_cannot_unwrap_are_refused_by_name(heterodyne_session,
                                                                  tmp_path, capsys):
    import shutil

    _, root = heterodyne_session
    copy = tmp_path / "wide"
    shutil.copytree(root, copy)
    m = json.loads((copy / "session.json").read_text())
    m["projector"]["width"] = 5000  # the 2304 px beat of beats holds 2.17 fringes across it
    (copy / "session.json").write_text(json.dumps(m))
    before = (copy / "session.json").read_text()
    with pytest.raises(ValueError, match=r"cannot unwrap the 5000 px extent: the coarsest beat "
                                         r"\(2304 px\).*heterodyne unwrapping"):
        process_stereo_view(copy, 0)
    assert main(["stereo", "process", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: view 0: periods [43.4717, 39.7241, 36] px "
                          "cannot unwrap the 5000 px extent")
    assert (copy / "session.json").read_text() == before  # refused before anything is written
    # noise the chain would amplify past pi/2 (gains 13.49 and 14.4, so eps <= (pi/2) / 14.4 =
    # 0.109 rad): refused at its first step, 0.15 x 13.49 = 2.02 rad
    with pytest.raises(ValueError, match=r"the step from the 2304 px to the 384 px map "
                                         r"amplifies the noise 13.5 x.*eps <= 0.109 rad"):
        process_stereo_view(root, 0, eps=0.15)


def test_process_stereo_view_reports_progress_and_cancels(heterodyne_session):
    from fringescan.processing.progress import Cancelled, RecordingProgress

    _, root = heterodyne_session
    p = RecordingProgress()
    out = process_stereo_view(root, 0, p, agreement=False)
    fractions = [f for f, _ in p.updates]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    assert any("camera 2" in msg for _, msg in p.updates)
    assert set(out) == {"path", "paths", "n_points", "quality", "quality_text", "problem",
                        "agreement", "maps"}
    assert out["paths"] == [out["path"]] and out["agreement"] is None
    # each camera's maps for the window, the shape of its frames; the mask where the phase is
    m1, m2 = out["maps"]["cameras"]
    for m in (m1, m2):
        assert m["unwrapped"].dtype == np.float32 and m["mask"].dtype == bool
        assert m["unwrapped"].shape == m["mask"].shape == m["modulation"].shape
        assert np.isfinite(m["unwrapped"][m["mask"]]).all()
        w = m["wrapped"][m["mask"]]
        assert (np.abs(w) <= np.pi + 1e-6).all()
    with pytest.raises(Cancelled):
        process_stereo_view(root, 0, RecordingProgress(cancel_after=2))


@pytest.fixture(scope="module")
def scheme_sessions(tmp_path_factory):
    """One two-camera session per unwrapping scheme, and a one-camera session (160 x 128)."""
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    base = tmp_path_factory.mktemp("schemes")
    out = {}
    for name in ("fast-4step", "graycode-4step", "heterodyne-3f"):
        out[name] = base / name
        assert main(["stereo", "scan", str(out[name]), "--camera-size", "160x128",
                     "--protocol", name, "--quiet"]) == 0
    rig = base / "rig.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, {"camera_size": [160, 128],
                                                      "camera_f_px": 2835 / 8}))
    out["one-camera"] = base / "one"
    assert main(["scan", str(out["one-camera"]), "--rig", str(rig), "--views", "1",
                 "--protocol", "fast-4step", "--quiet"]) == 0
    assert main(["process", str(out["one-camera"]), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("name", ["fast-4step", "graycode-4step", "heterodyne-3f"])
def test_each_scheme_gives_the_camera_projector_paths_outputs(scheme_sessions, name, capsys):
    """Every scheme writes the PLY fields of the camera-projector path (points, normals,
    intensity, modulation, per-point uncertainty, the organised pixel), cleans with its
    defaults, states the ambiguous share per camera and compares with the projector."""
    from fringescan.plugins.builtin import CleanCloudNode

    assert main(["stereo", "process", str(scheme_sessions[name])]) == 0
    line = capsys.readouterr().out
    scheme = {"fast-4step": "temporal", "graycode-4step": "gray-code"}.get(name, "heterodyne")
    assert f"{scheme} unwrapping, ambiguous orders: camera 1 " in line
    assert "camera-projector minus two-camera depth" in line and "camera2 " in line
    ply = read_ply(scheme_sessions[name] / "view_000" / "results" / "points.ply")
    one = read_ply(scheme_sessions["one-camera"] / "view_000" / "results" / "points.ply")
    assert set(ply) == set(one), (sorted(ply), sorted(one))
    assert np.all(np.isfinite(ply["uncertainty"])) and np.all(ply["uncertainty"] > 0)
    # intensity is the finest period's background in both paths (counts of a 14-bit camera)
    assert 0 < np.median(ply["intensity"]) < 2 ** 14 and np.all(np.isfinite(ply["intensity"]))
    q = Session.open(scheme_sessions[name]).views[0]["results"]["quality"]
    # the temporal scheme's 0.37 at this size (the outline, lost to the left-right check and
    # the normals, is a larger share of 160 x 128 than of 320 x 256's 0.55)
    assert q["unwrapping"] == scheme and q["valid_fraction"] > 0.3, q
    for cam in ("camera1", "camera2"):
        assert q[f"agreement_{cam}_median_mm"] is not None
    # the same cleaning: the clean step's defaults
    defaults = {p.name: p.default for p in CleanCloudNode.params}
    import inspect

    sig = inspect.signature(measure_two_camera).parameters
    assert sig["max_angle_deg"].default == defaults["max_angle_deg"]
    assert sig["max_jump_mm"].default == defaults["max_jump_mm"]
    print(f"\n{name}: {line.strip()}")


@pytest.mark.parametrize("name", ["graycode-4step", "heterodyne-3f"])
def test_graph_nodes_unwrap_as_the_protocol_asks(scheme_sessions, name):
    """The graph's stereo.measure gives process_stereo_view's result for every scheme (the
    Gray code's complementary bit and the heterodyne beats come from the protocol)."""
    from fringescan.plugins.graph import Graph
    from fringescan.plugins.registry import Registry
    from fringescan.plugins.stereo_nodes import NODES

    reg = Registry()
    for cls in NODES:
        assert reg.register(cls)
    g = Graph(registry=reg)
    g.add_node("source.two_camera_view", {"path": str(scheme_sessions[name]), "view": 0},
               node_id="src")
    g.add_node("stereo.measure", {"agreement": False}, node_id="st")
    g.connect("src.frames", "st.frames")
    q = g.execute()["st"]["quality"]
    ref = process_stereo_view(scheme_sessions[name], 0, agreement=False)["quality"]
    assert q["unwrapping"] == ref["unwrapping"]
    assert q["n_points"] == ref["n_points"] and q["valid_fraction"] > 0.3


# --------------------------------------------------------------------------- accuracy targets
def _full_resolution(obj: str, tmp_path, seed: int = 1, protocol: str = "thesis-cylinder"):
    rig = VirtualRig(obj, RigConfig(second_camera=SECOND), rng=0)
    render_two_camera_session(rig, tmp_path / obj, PROTOCOLS[protocol], seed=seed)
    out = process_two_camera_view(tmp_path / obj, 0)
    ply = read_ply(out["path"])
    pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)
    if protocol.startswith("heterodyne"):
        # 0 order errors on the rendered scene: each camera's phase against the rig's truth
        v1, v2 = load_two_camera_view(Session.open(tmp_path / obj), 0)
        for cam, v in enumerate((v1, v2)):
            n, wrong, med = _order_errors(absolute_phase(v, extent_px=1920.0,
                                                         scheme="heterodyne"), rig, cam)
            print(f"\ncamera {cam + 1}: {n} pixels, {wrong} order errors, median "
                  f"|u - u_true| {med:.4f} px")
            assert n > 10000 and wrong == 0 and med < 0.5
        assert out["quality"]["ambiguous_share_camera1"] < 0.01
        assert out["quality"]["ambiguous_share_camera2"] < 0.01
    return pts, out


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["thesis-cylinder", "heterodyne-3f"])
def test_sphere_diameter_full_resolution(tmp_path, protocol):
    """The 100 mm sphere by two cameras: diameter within 0.05 mm (the camera-projector target).

    Measured 99.983 mm over 3.6e4 points (thesis-cylinder, seed 1; the camera-projector path
    on the same frames 99.982 mm), 99.987 mm over 3.6e4 points with heterodyne-3f; the
    mesh's facets alone make it 0.019 mm small. ~4e4 points at ~0.02 mm each fix the centre
    and radius of a cap to ~0.005 mm, so 0.05 mm leaves room for the facets and noise.
    """
    pts, out = _full_resolution("sphere", tmp_path, protocol=protocol)
    d = 2 * fit_sphere(pts).radius
    print(f"\ntwo-camera sphere ({protocol}): diameter {d:.4f} mm ({d - 100:+.4f} mm), "
          f"{pts.shape[0]} points, agreement {out['agreement']}")
    assert abs(d - 100.0) < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["thesis-cylinder", "heterodyne-3f"])
def test_cylinder_radius_full_resolution(tmp_path, protocol):
    """The thesis's 254 mm cylinder by two cameras: Eq. 6.1 radius within 0.05 %.

    The estimator and the bound of tests/test_measurement.py (0.064 mm = 0.05 % of 127 mm,
    degree-8 polynomial over +-60 mm about the apex, r(x) averaged over +-20 mm; a
    least-squares cylinder over every point within 0.01 mm). Measured: Eq. 6.1 126.974 mm
    (-0.021 %), cylinder fit 126.9986 mm over 4.3e5 points (thesis-cylinder, seed 1);
    heterodyne-3f 126.9905 mm (-0.0075 %), fit 126.9995 mm over 4.3e5 points: its 8-bit
    fringes, which bias the camera-projector radius by ~+0.1 % (patterns.py), do not show
    here (both cameras see the same distorted phase, so matching equal phase cancels it).
    """
    pts, out = _full_resolution("cylinder", tmp_path, protocol=protocol)
    apex_x = pts[np.argmin(pts[:, 2]), 0]
    sel = pts[np.abs(pts[:, 0] - apex_x) < 60.0]
    r61 = radius_of_curvature(sel[:, 0], sel[:, 2], degree=8, at=apex_x, average_over=20.0)
    fit = fit_cylinder(pts, axis_guess=np.array([0.0, 1.0, 0.0]))
    print(f"\ntwo-camera cylinder ({protocol}): Eq. 6.1 radius {r61:.4f} mm "
          f"({100 * (r61 / 127 - 1):+.4f} %), fit {fit.radius:.4f} mm (rms {fit.rms:.4f} mm, "
          f"{pts.shape[0]} points), agreement {out['agreement']}")
    assert abs(r61 - 127.0) / 127.0 < 0.0005
    assert abs(fit.radius - 127.0) < 0.01
