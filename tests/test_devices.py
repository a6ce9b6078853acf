"""Device interfaces (devices/base.py), the virtual devices, and the packaged meshes."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from fringescan.devices.base import Camera, DeviceError, Frame, Projector, Turntable
from fringescan.devices.virtual import (
    RigConfig,
    VirtualCamera,
    VirtualProjector,
    VirtualRig,
    VirtualTurntable,
    available_meshes,
    load_mesh,
    open_virtual_rig,
)
from fringescan.resources import graph_path, mesh_path, resource_path

# A small camera with the default field of view (f scaled with the size) keeps
# the ray casting of each test well under a second.
SMALL = dict(camera_size=(160, 128), camera_f_px=2835.0 / 8)
PROJ_SHAPE = (1080, 1920)


def quiet(**kw) -> RigConfig:
    """Noise-free rig configuration (deterministic renders)."""
    return RigConfig(**{**SMALL, "shot_noise": False, "read_noise_e": 0.0, **kw})


# --------------------------------------------------------------------------- interfaces
class _Cam(Camera):
    def _open(self):
        pass

    def _close(self):
        pass

    def _grab_image(self):
        return np.zeros((3, 4), np.uint16)


class _BadCam(_Cam):
    def _grab_image(self):
        return np.zeros((4, 3), np.uint16)  # transposed: the base class must notice


def test_grab_before_open_raises():
    cam = _Cam((4, 3), 12)
    with pytest.raises(DeviceError, match="camera is not open"):
        cam.grab()
    assert issubclass(DeviceError, RuntimeError)
    with cam:
        assert cam.is_open
        assert cam.grab().shape == (3, 4)
    assert not cam.is_open
    with pytest.raises(RuntimeError, match="not open"):
        cam.grab()


def test_driver_returning_wrong_shape_is_reported():
    with _BadCam((4, 3), 12) as cam, pytest.raises(DeviceError, match="shape"):
        cam.grab()


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf")])
def test_exposure_must_be_positive_and_finite(bad):
    cam = _Cam((4, 3), 12)
    with pytest.raises(ValueError, match="exposure_ms"):
        cam.exposure_ms = bad
    with pytest.raises(ValueError, match="exposure_ms"):
        _Cam((4, 3), 12, exposure_ms=bad)
    cam.exposure_ms = 2.5
    assert cam.exposure_ms == 2.5


def test_trigger_mode_and_construction_validation():
    cam = _Cam((4, 3), 12)
    for mode in ("software", "hardware", "free-run"):
        cam.trigger_mode = mode
        assert cam.trigger_mode == mode
    with pytest.raises(ValueError, match="trigger_mode"):
        cam.trigger_mode = "external"
    with pytest.raises(ValueError, match="resolution"):
        _Cam((0, 3), 12)
    with pytest.raises(ValueError, match="bit_depth"):
        _Cam((4, 3), 17)
    assert cam.max_code == 4095


def test_frame_validates_its_image():
    with pytest.raises(ValueError, match="2-D"):
        Frame(np.zeros((2, 2, 2), np.uint16))
    with pytest.raises(ValueError, match="uint8 or uint16"):
        Frame(np.zeros((2, 2), np.float32))


def test_metadata_present_and_frame_index_counts():
    cam, proj, tt = open_virtual_rig("plane", quiet(), rng=0)
    before = time.time()
    proj.show(np.full(PROJ_SHAPE, 0.5), {"period_px": 32, "step": 1})
    f0 = cam.grab({"user": "x"})
    f1 = cam.grab()
    after = time.time()
    md = f0.metadata
    for key in ("exposure_ms", "bit_depth", "timestamp", "frame_index", "pattern"):
        assert key in md
    assert md["exposure_ms"] == cam.exposure_ms == 10.0
    assert md["bit_depth"] == 14 and f0.image.dtype == np.uint16
    assert before <= md["timestamp"] <= f1.metadata["timestamp"] <= after
    assert (md["frame_index"], f1.metadata["frame_index"]) == (0, 1)
    assert md["pattern"] == {"period_px": 32, "step": 1} and md["user"] == "x"
    assert md["turntable_deg"] == 0.0
    for dev in (cam, proj, tt):
        dev.close()


class _Proj(Projector):
    def __init__(self):
        super().__init__((4, 2), 8)
        self.log = []

    def _open(self):
        pass

    def _close(self):
        pass

    def _show(self, pattern):
        self.log.append(pattern.copy())


def test_show_sequence_order_and_validation():
    proj = _Proj()
    pats = np.stack([np.full((2, 4), k / 4) for k in range(4)])
    with pytest.raises(DeviceError, match="projector is not open"):
        proj.show(pats[0])
    with proj:
        seen = []
        for k in proj.show_sequence(pats, metadata=[{"k": i} for i in range(4)]):
            # The pattern shown when the generator yields is the k-th, with its metadata.
            seen.append(k)
            assert np.array_equal(proj.current_pattern, pats[k])
            assert proj.current_metadata == {"k": k, "sequence_index": k}
        assert seen == [0, 1, 2, 3]
        assert [p[0, 0] for p in proj.log] == [0.0, 0.25, 0.5, 0.75]
        with pytest.raises(ValueError, match="shape"):
            proj.show(np.zeros((4, 2)))
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            proj.show(np.full((2, 4), 1.5))
        with pytest.raises(ValueError, match="NaN"):
            proj.show(np.full((2, 4), np.nan))
        # A sequence stops at the offending pattern, after showing the good ones.
        gen = proj.show_sequence([pats[1], np.full((2, 4), -1.0)])
        assert next(gen) == 0
        with pytest.raises(ValueError):
            next(gen)
        assert proj.current_pattern[0, 0] == 0.25


def test_virtual_frames_follow_the_projected_sequence():
    cam, proj, tt = open_virtual_rig("plane", quiet(), rng=0)
    levels = [0.0, 0.5, 1.0]
    means = []
    for k in proj.show_sequence([np.full(PROJ_SHAPE, v) for v in levels]):
        f = cam.grab()
        assert f.metadata["pattern"]["sequence_index"] == k
        means.append(f.image[cam.rig.ground_truth().mask].mean())
    # Brighter patterns, brighter frames (linear model, noise off).
    assert means[0] < means[1] < means[2]


class _Table(Turntable):
    def _open(self):
        pass

    def _close(self):
        pass

    def _rotate_to(self, angle_deg):
        pass


def test_turntable_interface():
    tt = _Table([0, 0, 1100], [0, -3, 0])
    with pytest.raises(DeviceError, match="turntable is not open"):
        tt.rotate_to(10)
    assert not tt.is_virtual
    np.testing.assert_array_equal(tt.axis_direction, [0, -1, 0])
    with tt:
        tt.rotate_to(10)
        tt.rotate_by(5)
        assert tt.angle_deg == 15.0
        with pytest.raises(ValueError, match="finite"):
            tt.rotate_to(float("nan"))
    with pytest.raises(ValueError):
        _Table([0, 0, 1100], [0, 0, 0])


def test_virtual_turntable_turns_the_rig():
    cam, proj, tt = open_virtual_rig("sphere", quiet(), rng=0)
    assert tt.is_virtual and isinstance(tt, VirtualTurntable)
    np.testing.assert_array_equal(tt.axis_point, [0, 0, 1100])
    tt.rotate_to(45.0)
    assert cam.rig.angle_deg == 45.0 == cam.grab().metadata["turntable_deg"]


def test_virtual_camera_exposure_scales_linearly():
    rig = VirtualRig("plane", quiet(), rng=0)
    proj = VirtualProjector(rig)
    cam = VirtualCamera(rig, proj)
    with proj, cam:
        proj.show(np.full(PROJ_SHAPE, 0.5))
        a = cam.grab().image.astype(float)
        cam.exposure_ms = 2 * cam.exposure_ms
        b = cam.grab().image.astype(float)
    m = rig.ground_truth().mask
    # Noise off, codes are round(x) and round(2x): |b - 2a| <= 0.5 + 2 * 0.5 = 1.5 codes.
    assert np.abs(b[m] - 2 * a[m]).max() <= 1.5
    assert a[m].min() > 1000  # a real signal, not an all-dark frame that passes trivially


def test_virtual_camera_without_pattern_sees_ambient_only():
    cam, proj, tt = open_virtual_rig("plane", quiet(), rng=0)
    img = cam.grab().image
    cfg = cam.rig.config
    gt = cam.rig.ground_truth()
    # Black pattern: e = F * albedo * ambient exactly, then rounded.
    expect = np.rint(cfg.full_well_e * cfg.white_level * 0.8 * cfg.ambient
                     * cfg.max_code / cfg.full_well_e)
    assert np.all(img[gt.hit] == expect)
    assert np.all(img[~gt.hit] == 0)


# --------------------------------------------------------------------------- config
def test_rig_config_round_trip_and_validation():
    cfg = RigConfig(camera_size=(640, 512), projector_gamma=2.2)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert RigConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown"):
        RigConfig.from_dict({"camera_sise": [1, 2]})
    for bad in (dict(camera_f_px=0), dict(camera_bits=17), dict(defocus_px=-1),
                dict(camera_size=(0, 10)), dict(turntable_axis_direction=(0, 0, 0))):
        with pytest.raises(ValueError):
            RigConfig(**bad)


def test_default_rig_models():
    rig = VirtualRig("plane", RigConfig(camera_size=(16, 16)))
    cam, proj = rig.camera_model(), rig.projector_model()
    np.testing.assert_allclose(cam.center, 0, atol=1e-12)
    np.testing.assert_allclose(proj.center, [600, 0, 0], atol=1e-9)
    # The projector's optical axis passes through (0, 0, 1100): it projects to its centre.
    np.testing.assert_allclose(proj.project([0, 0, 1100.0]), [959.5, 539.5], atol=1e-9)


# --------------------------------------------------------------------------- resources
def test_resource_paths():
    assert mesh_path("sphere") == resource_path("meshes", "sphere.ply")
    assert mesh_path("sphere").is_file()
    assert graph_path("x").parent.name == "graphs"
    with pytest.raises(ValueError):
        resource_path("..", "setup.cfg")
    attribution = resource_path("meshes", "ATTRIBUTION.txt").read_text()
    credit = "Stanford Bunny, Stanford Computer Graphics Laboratory, Stanford University"
    assert credit in attribution
    total = sum(p.stat().st_size for p in resource_path("meshes").glob("*"))
    assert total < 3_000_000


def test_every_builtin_mesh_loads_in_its_object_frame():
    assert {"plane", "sphere", "cylinder", "step_gauge", "bunny"} <= set(available_meshes())
    for name in available_meshes():
        m = load_mesh(name)
        v = np.asarray(m.vertices)
        assert len(m.triangles) > 0 and np.all(np.isfinite(v))
        lo, hi = v.min(axis=0), v.max(axis=0)
        # Centred vertically on the axis point: base at y = +h/2 (y down).
        assert abs(lo[1] + hi[1]) < 1e-9, name
    with pytest.raises(ValueError, match="no built-in mesh"):
        load_mesh("teapot")
    m = load_mesh("sphere", scale=2.0)
    assert np.abs(np.asarray(m.vertices)).max() == pytest.approx(100.0)


def _signed_volume(mesh) -> float:
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)


@pytest.mark.parametrize("name", ["sphere", "cylinder"])
def test_closed_meshes_are_watertight_and_outward(name):
    m = load_mesh(name)
    # Watertight: every edge shared by exactly two triangles, manifold vertices,
    # genus 0 (Euler characteristic 2); outward normals give a positive volume.
    assert m.is_edge_manifold(allow_boundary_edges=False)
    assert m.is_vertex_manifold()
    assert m.euler_poincare_characteristic() == 2
    assert _signed_volume(m) > 0


def test_sphere_and_cylinder_dimensions():
    s = load_mesh("sphere")
    assert len(s.triangles) >= 20_000
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.vertices), axis=1), 50.0, atol=1e-9)

    c = load_mesh("cylinder")
    v = np.asarray(c.vertices)
    ring = np.abs(np.abs(v[:, 1]) - 150.0) < 1e-9
    r = np.hypot(v[ring, 0], v[ring, 2])
    rim = r > 1.0  # the two cap centres sit on the axis
    # PLY stores doubles: the radius is 127 mm to float64 rounding (1e-9 mm).
    np.testing.assert_allclose(r[rim], 127.0, atol=1e-9)
    n_seg = rim.sum() // 2
    assert n_seg >= 2048
    sagitta = 127.0 * (1 - np.cos(np.pi / n_seg))
    assert sagitta < 0.0005 * 127.0 / 100  # 1 % of the 0.05 % radius tolerance
    np.testing.assert_allclose([v[:, 1].min(), v[:, 1].max()], [-150.0, 150.0])
    # Volume of the 2048-gon prism: (n/2) r^2 sin(2 pi/n) * h.
    prism = n_seg / 2 * 127.0**2 * np.sin(2 * np.pi / n_seg) * 300.0
    assert _signed_volume(c) == pytest.approx(prism, rel=1e-9)


def test_bunny_and_step_gauge_geometry():
    b = np.asarray(load_mesh("bunny").vertices)
    width = np.ptp(b[:, 0])
    # The Stanford bunny is 0.1555 m wide; x1.5 and m -> mm gives 233 mm.
    assert 225 < width < 240
    g = np.asarray(load_mesh("step_gauge").vertices)
    # Front faces at z = 0 (base) and -5, -10, -20, -40 mm (towards the camera).
    assert set(np.round(np.unique(g[:, 2]), 9)) == {20.0, 0.0, -5.0, -10.0, -20.0, -40.0}
    np.testing.assert_allclose([np.ptp(g[:, 0]), np.ptp(g[:, 1])], [300.0, 200.0])
