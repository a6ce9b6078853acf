"""The built-in nodes end to end on a synthetic rig, and the shipped graph files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fringescan.plugins import builtin
from fringescan.plugins.graph import Graph, GraphError, ResultCache, content_hash
from fringescan.plugins.registry import Registry, discover
from fringescan.processing.camera import PinholeModel, look_at
from fringescan.processing.progress import RecordingProgress

session_mod = pytest.importorskip("fringescan.processing.session")
phase_mod = pytest.importorskip("fringescan.processing.phase")
unwrap_mod = pytest.importorskip("fringescan.processing.unwrap")
geometry_mod = pytest.importorskip("fringescan.processing.geometry")

GRAPH_NAMES = ("thesis-sculpture", "fast-4step", "fft-single", "phase-only", "heterodyne",
               "graycode", "thesis-session")

# --- the synthetic rig ---------------------------------------------------------------
# camera 64 x 48 (fx 80: half field tan 0.4 x 0.3) at the origin; projector 160 x 120
# (fx 100: half field tan 0.8 x 0.6) 100 mm to the right looking at (0, 0, 500): at
# z ~ 500 mm it lights +-400 mm around its axis, so it covers the camera's +-200 mm.
W, H = 64, 48
EXTENT = 160.0  # projector columns
CAMERA = PinholeModel.from_fov((W, H), 80.0)
_R, _T = look_at([100.0, 0.0, 0.0], [0.0, 0.0, 500.0])
PROJECTOR = PinholeModel.from_fov((160, 120), 100.0, R=_R, t=_T)
PERIODS = (256.0, 32.0, 8.0)  # coarse (>= extent: absolute) -> fine, ratio 8
N_STEPS = 8
A_COUNTS, B_COUNTS, NOISE = 2000.0, 1500.0, 5.0  # background, modulation, noise (counts)


def surface_points() -> np.ndarray:
    """Camera-ray intersections with z = 500 + 30 exp(-(x^2 + y^2) / (2 * 80^2)) mm."""
    d = CAMERA.rays(CAMERA.pixel_grid())
    t = np.full((H, W), 500.0)
    for _ in range(30):  # fixed point t = z(t d) / d_z; slope < 0.3 -> contraction
        x, y = t * d[..., 0], t * d[..., 1]
        t = (500.0 + 30.0 * np.exp(-(x**2 + y**2) / (2 * 80.0**2))) / d[..., 2]
    return t[..., None] * d


TRUTH = surface_points()
U_P = PROJECTOR.project(TRUTH)[..., 0]  # projector column lighting each camera pixel


def fringe_stack(period: float, n: int, rng: np.random.Generator, noise: float = NOISE,
                 u: np.ndarray = U_P) -> np.ndarray:
    shifts = 2 * np.pi * np.arange(n) / n
    stack = A_COUNTS + B_COUNTS * np.cos(2 * np.pi * u[None] / period + shifts[:, None, None])
    return np.round(stack + rng.normal(0.0, noise, stack.shape))  # stored as integers


class FakeSession:
    """Duck-types processing.session.Session for the source and write nodes."""

    def __init__(self, views: dict, tmp_path):
        self.views = views
        self.calibration = session_mod.Calibration(camera=CAMERA, projector=PROJECTOR)
        self.tmp_path = tmp_path
        self.written: list = []

    def load_view(self, view):
        stacks = self.views[view]
        shifts = {k: 2 * np.pi * np.arange(s.shape[0]) / s.shape[0] for k, s in stacks.items()}
        return session_mod.ViewData(index=view, angle_deg=0.0, stacks=stacks, shifts=shifts,
                                    white=None, black=None, gray=None, gray_axis=None,
                                    bit_depth=14, content_hash=content_hash(stacks))

    def write_point_cloud(self, view, cloud, name="points"):
        path = self.tmp_path / f"{view}_{name}.ply"
        pts = cloud["points"][cloud["valid"]]
        session_mod.write_ply(path, pts)
        self.written.append((view, name, path))
        return path


@pytest.fixture
def fake_session(monkeypatch, tmp_path):
    rng = np.random.default_rng(7)
    views = {0: {("x", p): fringe_stack(p, N_STEPS, rng) for p in PERIODS}}
    session = FakeSession(views, tmp_path)
    real = builtin.open_session
    monkeypatch.setattr(builtin, "open_session",
                        lambda path: session if path == "fake" else real(path))
    return session


def phase_sigma(n_steps: int, noise: float = NOISE, b: float = B_COUNTS) -> float:
    # N-step least squares with white noise sigma_I: sigma_phi = sigma_I / b * sqrt(2 / N)
    # (Eq. 3.20 differentiated; the rounding to integers adds 1/12 count^2, ~0.3 % here)
    return float(np.sqrt(noise**2 + 1 / 12) / b * np.sqrt(2.0 / n_steps))


# --- the shipped graphs --------------------------------------------------------------
@pytest.mark.parametrize("name", GRAPH_NAMES)
def test_shipped_graphs_load_validate_and_match_the_generator(name):
    path = builtin.graphs_dir() / f"{name}.json"
    g = Graph.load(path)
    assert g.validate() == []
    # the files are what builtin_graphs() builds (regenerate with write_builtin_graphs())
    assert json.loads(path.read_text()) == builtin.builtin_graphs()[name].to_dict()


def test_shipped_graph_chains():
    graphs = {n: Graph.load(builtin.graphs_dir() / f"{n}.json") for n in GRAPH_NAMES}
    chain = ["source.session_view", "calibration.gamma_correct", "phase.phase_set",
             "unwrap.temporal",
             "geometry.projector_coordinate", "geometry.triangulate", "geometry.clean_cloud",
             "geometry.point_uncertainty", "io.write_ply"]
    for n in ("thesis-sculpture", "fast-4step"):
        g = graphs[n]
        assert [g.node_type(i) for i in g.topological_order()] == chain
    assert graphs["thesis-sculpture"].links == graphs["fast-4step"].links
    g = graphs["graycode"]  # the same chain, the period index from the Gray-code frames
    assert [g.node_type(i) for i in g.topological_order()] == [
        "unwrap.gray_code" if t == "unwrap.temporal" else t for t in chain]
    assert set(g.links) - set(graphs["fast-4step"].links) == {("gamma.frames", "unwrap.frames")}
    assert g.params("phase") == graphs["fast-4step"].params("phase")
    assert (graphs["fast-4step"].params("phase")["min_modulation"]
            > graphs["thesis-sculpture"].params("phase")["min_modulation"])
    g = graphs["fft-single"]
    assert [g.node_type(i) for i in g.topological_order()] == [
        "source.session_view", "phase.fft", "source.session_view", "phase.fft",
        "unwrap.subtract_reference", "unwrap.floodfill", "geometry.height_from_phase"]
    assert g.params("difference")["rewrap"] is True
    assert g.params("reference_source")["reference"] is True
    assert g.params("fft")["period_px"] == 16.0


def test_builtin_entry_point_registers_every_node():
    reg = discover()
    assert reg.errors == []
    assert {cls.type_name for cls in builtin.NODES} <= set(reg.types())
    for cls in builtin.NODES:
        assert reg.origin(cls.type_name) == "builtin"
        for p in cls.params:  # every numeric parameter declares its unit
            if p.type in ("float", "int") and p.name not in ("view", "frame", "order",
                                                             "iterations", "seed"):
                assert p.unit, f"{cls.type_name}.{p.name} has no unit"


# --- end to end ------------------------------------------------------------------------
def test_thesis_chain_end_to_end(fake_session):
    g = Graph.load(builtin.graphs_dir() / "thesis-sculpture.json")
    progress = RecordingProgress()
    out = g.execute(progress=progress, overrides={"source": {"path": "fake"},
                                                  "unwrap": {"extent_px": EXTENT}})
    assert progress.updates[-1][0] == 1.0

    sigma = phase_sigma(N_STEPS)
    # 3072 pixels: P(|e| > 5.5 sigma) = 4e-8 per pixel, so 5.5 sigma bounds the maximum
    bound = 5.5 * sigma
    ps = out["phase"]["phase_set"]
    assert ps["periods_px"] == list(PERIODS) and ps["axis"] == "x"
    wrapped_err = np.angle(np.exp(1j * (ps["wrapped"][-1] - 2 * np.pi * U_P / PERIODS[-1])))
    assert np.abs(wrapped_err).max() < bound
    np.testing.assert_allclose(out["phase"]["modulation"], B_COUNTS, rtol=0,
                               atol=5.5 * np.sqrt(2 / N_STEPS) * NOISE)  # same noise on b
    assert out["phase"]["mask"].all()

    # temporal unwrapping: no 2 pi error anywhere (residual 8 * e0 - e1 << pi)
    absolute = out["unwrap"]["absolute_phase"]
    assert out["unwrap"]["mask"].all() and absolute["period_px"] == PERIODS[-1]
    assert np.abs(absolute["phase"] - 2 * np.pi * U_P / PERIODS[-1]).max() < bound
    coord = out["projector"]["projector_coord"]["coord"]
    sigma_u = sigma * PERIODS[-1] / (2 * np.pi)  # u_p = Phi P / (2 pi)
    assert np.abs(coord - U_P).max() < 5.5 * sigma_u

    # triangulation: the error is the projector-coordinate error times dX/du_p, taken from
    # the geometry itself by moving u_p one pixel
    cloud = out["triangulate"]["points"]
    assert cloud["valid"].all() and cloud["modulation"] is out["phase"]["modulation"]
    tri = geometry_mod.triangulate(CAMERA, PROJECTOR, U_P)
    tri_1 = geometry_mod.triangulate(CAMERA, PROJECTOR, U_P + 1.0)
    gain = np.linalg.norm(tri_1.points - tri.points, axis=-1)  # mm per projector px
    err = np.linalg.norm(cloud["points"] - TRUTH, axis=-1)
    # 1e-6 mm: the truth's fixed-point residual
    assert np.all(err < 5.5 * sigma_u * gain + 1e-6)

    # cleaning: a smooth bump seen head-on has no jumps and no grazing points
    clean = out["clean"]["points"]
    # (central differences: no normal on the one-pixel border)
    inside = (slice(1, -1), slice(1, -1))
    assert clean["valid"].all() and np.isfinite(clean["normals"][inside]).all()
    # the camera looks along +z, the surface normal faces it
    assert (clean["normals"][inside][..., 2] < 0).all()

    # written through the session, every valid point
    view, name, path = fake_session.written[-1]
    assert (view, name) == (0, "points") and out["write"]["path"] == str(path)
    assert session_mod.read_ply(path)["x"].size == W * H


def test_chain_cache_and_recapture(fake_session):
    g = Graph.load(builtin.graphs_dir() / "thesis-sculpture.json")
    g.set_param("source", "path", "fake")
    g.set_param("unwrap", "extent_px", EXTENT)
    cache = ResultCache()
    first = g.execute(cache=cache)
    again = g.execute(cache=cache)
    # every cacheable node (7 of 9: not the source and not the writer) is a hit
    assert cache.hits == 7
    assert again["clean"]["points"]["points"] is first["clean"]["points"]["points"]
    # a re-capture into the same session path: new frames -> new results downstream
    rng = np.random.default_rng(8)
    fake_session.views[0] = {("x", p): fringe_stack(p, N_STEPS, rng) for p in PERIODS}
    third = g.execute(cache=cache)
    assert cache.hits == 7
    assert not np.array_equal(third["phase"]["phase_set"]["wrapped"][-1],
                              first["phase"]["phase_set"]["wrapped"][-1])


def test_nodes_are_thin_adapters(fake_session):
    """Each node's output equals the processing function called by hand (exactly)."""
    g = Graph.load(builtin.graphs_dir() / "fast-4step.json")
    out = g.execute(overrides={"source": {"path": "fake"}, "unwrap": {"extent_px": EXTENT},
                               "clean": {"max_angle_deg": 60.0}})
    stacks = fake_session.views[0]
    keys = [("x", p) for p in PERIODS]
    results = [phase_mod.phase_from_equal_steps(stacks[k]) for k in keys]
    # fast-4step asks for 2 x 0.02 of full scale = 0.04 * 16383 counts at 14 bits;
    # saturation at 2**14 - 1 from the frames' bit depth
    masks = [phase_mod.validity_mask(stacks[k], r.modulation, min_modulation=0.04 * 16383,
                                     saturation_level=16383.0)
             for k, r in zip(keys, results, strict=True)]
    valid = masks[0] & masks[1] & masks[2]
    for got, r in zip(out["phase"]["phase_set"]["wrapped"], results, strict=True):
        np.testing.assert_array_equal(got, r.wrapped_phase)
    np.testing.assert_array_equal(out["phase"]["mask"], valid)
    t = unwrap_mod.unwrap_temporal([r.wrapped_phase for r in results], PERIODS,
                                   extent_px=EXTENT, mask=valid)
    np.testing.assert_array_equal(out["unwrap"]["absolute_phase"]["phase"], t.unwrapped_phase)
    u = geometry_mod.projector_from_phase(t.unwrapped_phase, PERIODS[-1])
    tri = geometry_mod.triangulate(CAMERA, PROJECTOR, u, axis="x", mask=valid & ~t.ambiguous)
    np.testing.assert_array_equal(out["triangulate"]["points"]["points"], tri.points)
    keep = geometry_mod.discontinuity_mask(tri.points, max_angle_deg=60.0) & tri.valid
    np.testing.assert_array_equal(out["clean"]["points"]["valid"], keep)


def test_fft_chain_end_to_end(monkeypatch, tmp_path):
    # 128 x 96 camera image, carrier 8 camera px per fringe along columns (16 cycles across)
    v, u = np.mgrid[0:96, 0:128].astype(float)
    omega = 3.0 * np.exp(-((u - 64) ** 2 + (v - 48) ** 2) / (2 * 20.0**2))  # rad
    ref_u, obj_u = u, u + omega * 8.0 / (2 * np.pi)  # as "projector columns" of period 8
    rng = np.random.default_rng(3)
    views = {1: {("x", 16.0): fringe_stack(16.0 / 2, 1, rng, noise=0.0, u=obj_u)},
             "reference": {("x", 16.0): fringe_stack(16.0 / 2, 1, rng, noise=0.0, u=ref_u)}}
    session = FakeSession(views, tmp_path)
    monkeypatch.setattr(builtin, "open_session", lambda path: session)
    g = Graph.load(builtin.graphs_dir() / "fft-single.json")
    params = {"L": 1143.0, "D": 610.0, "f0": 1 / 25.2}
    out = g.execute(overrides={"source": {"path": "s", "view": 1},
                               "reference_source": {"path": "s"}, "height": params})
    assert np.nanmax(np.abs(out["difference"]["phase"])) <= np.pi  # wrapped difference
    diff = out["unwrap"]["phase"]
    inner = (slice(16, -16), slice(16, -16))  # two carrier periods off the borders
    # The wrapped difference is unwrapped once from its largest group, the flat
    # background where the difference is ~0, so no 2 pi k offset remains (unwrapping
    # object and reference separately would leave an arbitrary one).
    offset = 2 * np.pi * np.round(np.nanmedian((diff - omega)[inner]) / (2 * np.pi))
    assert offset == 0.0
    err = np.abs(diff - omega)[inner]
    # noise-free: the FFT bias of a smooth bump (local frequency <= 3 / (20 sqrt(e)) rad/px
    # = 1.9 bins against a Butterworth D0 of 8 bins: (1.9 / 8)^8 ~ 1e-5 relative leakage)
    # stays far below 0.05 rad; a wrong lobe, carrier sign or 2 pi error would exceed pi
    assert np.isfinite(err).all() and err.max() < 0.05
    # the height node applies Eq. 2.5 with its parameters
    L, D, f0 = params["L"], params["D"], params["f0"]
    np.testing.assert_allclose(out["height"]["height"], L * diff / (2 * np.pi * f0 * D + diff),
                               rtol=1e-12, atol=1e-12)


def test_node_errors_name_the_node(fake_session):
    g = Graph.load(builtin.graphs_dir() / "thesis-sculpture.json")
    with pytest.raises(GraphError, match=r"node 'source' \(source.session_view\).*path is empty"):
        g.execute()
    # an extent (1920 px) longer than the coarsest period of this rig (256 px)
    with pytest.raises(GraphError, match=r"node 'unwrap' \(unwrap.temporal\).*"
                                         r"--set unwrap.extent_px=SIZE") as info:
        g.execute(overrides={"source": {"path": "fake"}, "unwrap": {"extent_px": 1920.0}})
    assert isinstance(info.value.__cause__, ValueError)
    with pytest.raises(GraphError, match="no fringe stacks along axis 'y'"):
        g.execute(overrides={"source": {"path": "fake"}, "phase": {"axis": "y"}})


def test_write_ply_to_explicit_path(fake_session, tmp_path):
    reg = Registry()
    from fringescan.plugins.calibration_nodes import NODES as CALIBRATION_NODES

    for cls in builtin.NODES + CALIBRATION_NODES:
        reg.register(cls)
    g = Graph.load(builtin.graphs_dir() / "thesis-sculpture.json", registry=reg)
    target = tmp_path / "cloud.ply"
    out = g.execute(overrides={"source": {"path": "fake"}, "unwrap": {"extent_px": EXTENT},
                               "write": {"path": str(target)}})
    ply = session_mod.read_ply(target)
    assert out["write"]["path"] == str(target) and fake_session.written == []
    # like Session.write_point_cloud: valid points that have a normal (not the border)
    cloud = out["clean"]["points"]
    valid = cloud["valid"] & np.isfinite(cloud["normals"]).all(axis=-1)
    assert ply["x"].size == int(valid.sum()) == (W - 2) * (H - 2)
    assert {"nx", "modulation", "intensity"} <= set(ply)
    # float32 in the file: relative rounding 2^-24 of ~500 mm
    np.testing.assert_allclose(ply["z"], out["clean"]["points"]["points"][valid][:, 2],
                               rtol=2.0**-23, atol=0)


def test_gray_code_node(fake_session):
    # 8 px fringes, Gray code of the 8 px period index k = floor(u / 8) (5 bits: 20 periods)
    rng = np.random.default_rng(11)
    period, n_bits = 8.0, 5
    k = np.floor(U_P / period).astype(int)
    g_code = k ^ (k >> 1)
    bits = np.stack([(g_code >> (n_bits - 1 - i)) & 1 for i in range(n_bits)])
    gray = np.round(A_COUNTS + B_COUNTS * (2 * bits - 1) + rng.normal(0, NOISE, bits.shape))
    frames = {"stacks": {("x", period): fringe_stack(period, N_STEPS, rng)},
              "shifts": {}, "white": None, "black": None, "gray": gray, "gray_axis": "x",
              "bit_depth": 14}
    ps = builtin.PhaseSetNode().run({"frames": frames}, builtin.PhaseSetNode.defaults(),
                                    RecordingProgress())["phase_set"]
    out = builtin.GrayCodeUnwrapNode().run({"phase_set": ps, "frames": frames},
                                           builtin.GrayCodeUnwrapNode.defaults(),
                                           RecordingProgress())
    phase = out["absolute_phase"]["phase"]
    truth = 2 * np.pi * U_P / period
    # away from code edges (where blur-free integer codes still meet the phase jump within
    # the phase noise) the absolute phase is exact up to the phase noise
    near_edge = np.abs(np.angle(np.exp(1j * truth))) > np.pi - 5.5 * phase_sigma(N_STEPS)
    err = np.abs(phase - truth)[~near_edge]
    assert err.max() < 5.5 * phase_sigma(N_STEPS)


def write_real_session(root, rng) -> session_mod.Session:
    from fringescan.processing.patterns import Protocol

    protocol = Protocol("synthetic", PERIODS, N_STEPS, bit_depth=8, white_black=False)
    calib = session_mod.Calibration(camera=CAMERA, projector=PROJECTOR)
    s = session_mod.Session.create(root, protocol=protocol, calibration=calib,
                                   angles_deg=[0.0], camera_bit_depth=14, exist_ok=True)
    stacks = {p: fringe_stack(p, N_STEPS, rng) for p in PERIODS}
    for i, spec in enumerate(protocol.frames()):
        s.write_frame(0, i, stacks[spec.period_px][spec.step].astype(np.uint16))
    s.mark_view_complete(0)
    return s


def test_real_session_folder_and_recapture(tmp_path):
    """source.session_view on a real session folder; a re-capture into it invalidates."""
    write_real_session(tmp_path / "s", np.random.default_rng(21))
    g = Graph.load(builtin.graphs_dir() / "thesis-sculpture.json")
    g.set_param("source", "path", str(tmp_path / "s"))
    g.set_param("unwrap", "extent_px", EXTENT)
    cache = ResultCache()
    out = g.execute(cache=cache)
    # the calibration came back through calibration.yml: the same models
    cal = out["source"]["calibration"]
    np.testing.assert_allclose(cal["projector"].R, PROJECTOR.R, atol=1e-12)
    sigma_u = phase_sigma(N_STEPS) * PERIODS[-1] / (2 * np.pi)
    gain = np.linalg.norm(geometry_mod.triangulate(CAMERA, PROJECTOR, U_P + 1.0).points
                          - geometry_mod.triangulate(CAMERA, PROJECTOR, U_P).points, axis=-1)
    err = np.linalg.norm(out["triangulate"]["points"]["points"] - TRUTH, axis=-1)
    assert np.all(err < 5.5 * sigma_u * gain + 1e-6)  # as in test_thesis_chain_end_to_end
    ply = tmp_path / "s" / "view_000" / "results" / "points.ply"
    assert out["write"]["path"] == str(ply) and ply.is_file()
    manifest = session_mod.Session.open(tmp_path / "s").manifest
    assert manifest["views"][0]["results"]["points"] == "results/points.ply"

    g.execute(cache=cache)
    assert cache.hits == 7  # same files: every cacheable node hit
    write_real_session(tmp_path / "s", np.random.default_rng(22))  # same folder, new frames
    again = g.execute(cache=cache)
    assert cache.hits == 7  # nothing stale reused
    assert not np.array_equal(again["triangulate"]["points"]["points"],
                              out["triangulate"]["points"]["points"])


def test_gray_code_node_takes_the_complementary_bit_from_the_session():
    # v1-v2 files stored complementary=False, the old default, which was no choice: a
    # complementary session (graycode-4step) needs True, so it now comes from the session
    node = builtin.GrayCodeUnwrapNode
    assert node.defaults()["complementary"] is None
    assert "complementary" not in node.migrate({"complementary": False}, 2)
    assert node.migrate({"complementary": True}, 2)["complementary"] is True
    assert node.migrate({"complementary": False}, 3)["complementary"] is False
    frames = {"gray": np.zeros((1, 4, 4)), "gray_axis": "x", "white": None, "black": None,
              "complementary_gray": True}
    ps = {"axis": "x", "background": np.ones((4, 4)), "wrapped": [np.zeros((4, 4))],
          "periods_px": [32.0]}
    with pytest.raises(ValueError, match="at least 2 Gray frames"):
        node().run({"phase_set": ps, "frames": frames}, node.defaults(), RecordingProgress())
