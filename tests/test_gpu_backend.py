"""The array-module backend (processing/gpu.py), run on numpy through the same interface."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from fringescan.processing.gpu import array_backend, gpu_available

HAS_CUPY = importlib.util.find_spec("cupy") is not None


def wrap(x):
    return np.angle(np.exp(1j * x))


@pytest.fixture(params=["cpu"] + (["gpu"] if HAS_CUPY and gpu_available()[0] else []))
def backend(request):
    return array_backend(request.param)


def test_phase_from_shifts_matches_the_cpu_kernel(backend):
    from fringescan.processing.phase import phase_from_shifts

    rng = np.random.default_rng(0)
    shifts = np.array([0.0, 1.3, 2.2, 3.9, 5.1])
    omega = rng.uniform(-np.pi, np.pi, (40, 60))
    imgs = 0.5 + 0.3 * np.cos(omega[None] + shifts[:, None, None]) + rng.normal(0, 0.01,
                                                                                (5, 40, 60))
    ph, mod, bg = (backend.to_numpy(x) for x in backend.phase_from_shifts(imgs, shifts))
    ref = phase_from_shifts(imgs, shifts)
    # float32 normal equations on values ~1: the phase differs from float64 by ~1e-6 rad.
    assert np.abs(wrap(ph - ref.wrapped_phase)).max() < 2e-5
    np.testing.assert_allclose(mod, ref.modulation, atol=2e-6)
    np.testing.assert_allclose(bg, ref.background, atol=2e-6)


def test_unwrap_temporal_matches_the_cpu_kernel(backend):
    from fringescan.processing.unwrap import unwrap_temporal

    rng = np.random.default_rng(1)
    u = np.linspace(0, 1919, 480)[None, :] + np.zeros((20, 1))
    periods = [2048.0, 256.0, 32.0, 8.0]
    maps = [wrap(2 * np.pi * u / p + rng.normal(0, 0.02, u.shape)) for p in periods]
    ours = backend.to_numpy(backend.unwrap_temporal(maps, periods, extent_px=1920))
    ref = unwrap_temporal(maps, periods, extent_px=1920).unwrapped_phase
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    # and it is right: within the finest map's noise of the truth (3 sigma = 0.06 rad).
    assert np.abs(ours - 2 * np.pi * u / 8).max() < 0.1


def test_unwrap_refuses_a_relative_coarsest_period(backend):
    with pytest.raises(ValueError, match="not absolute; add a period >= 1920"):
        backend.unwrap_temporal([np.zeros((2, 2))] * 2, [512, 16], extent_px=1920)


def test_triangulation_against_the_virtual_rig_truth(backend):
    from fringescan.devices.virtual import RigConfig, VirtualRig
    from fringescan.processing.geometry import triangulate

    cfg = RigConfig(camera_size=(80, 64), camera_f_px=2835.0 / 16)
    rig = VirtualRig("sphere", cfg)
    truth = rig.ground_truth()
    u_p = np.where(truth.mask, truth.projector_uv[..., 0], np.nan)
    cam, prj = rig.camera_model(), rig.projector_model()
    pts = backend.to_numpy(backend.triangulate(cam, prj, u_p))
    ok = truth.mask
    # The exact projector column of the true point: the ray-plane solution is exact up to
    # rounding (float64; ~1e-9 mm at 1.1 m) and the ray caster's float32 (1e-4 mm).
    err = np.linalg.norm(pts[ok] - truth.points[ok], axis=1)
    assert err.max() < 1e-3
    assert np.isnan(pts[~ok]).all()
    ref = triangulate(cam, prj, u_p, mask=ok).points
    assert np.nanmax(np.abs(pts[ok] - ref[ok])) < 1e-3


def test_triangulation_refuses_a_distorted_projector(backend):
    from fringescan.processing.camera import PinholeModel

    cam = PinholeModel.from_fov((8, 6), 100.0)
    prj = PinholeModel.from_fov((8, 6), 100.0)
    prj.dist = np.array([0.1, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="undistorted projector"):
        backend.triangulate(cam, prj, np.zeros((6, 8)))


def test_ftp_analytic_matches_the_cpu_plan(backend):
    from fringescan.processing.ftp import ftp_phase

    u = np.arange(256)[None, :]
    omega = 2 * np.pi * u / 12 + 0.5 * np.sin(2 * np.pi * u / 200) + np.zeros((16, 1))
    img = 100 + 60 * np.cos(omega)
    c = backend.to_numpy(backend.ftp_analytic(img, (1 / 12, 0.0)))
    ref = ftp_phase(img, (1 / 12, 0.0)).wrapped_phase
    # The same plan and code: equal to float32 rounding (cuFFT and pocketfft round
    # differently, by ~1e-6 rad).
    assert np.abs(wrap(np.angle(c) - ref)).max() < 1e-5


@pytest.mark.skipif(HAS_CUPY and gpu_available()[0], reason="a GPU is here")
def test_gpu_refused_by_name_without_cupy():
    with pytest.raises(ValueError, match=r"backend 'gpu' is not available: .*pip install cupy"):
        array_backend("gpu")
    auto = array_backend("auto")
    assert auto.name == "cpu" and auto.note.startswith("auto: using the CPU")


def test_unknown_backend_refused():
    with pytest.raises(ValueError, match="backend must be 'cpu', 'gpu' or 'auto'"):
        array_backend("tpu")


def test_phase_refuses_degenerate_shifts():
    be = array_backend("cpu")
    with pytest.raises(ValueError, match="do not determine the phase"):
        be.phase_from_shifts(np.zeros((3, 2, 2)), [0.0, 0.0, 2 * np.pi])
    with pytest.raises(ValueError, match="got 3 frames but 2 shifts"):
        be.phase_from_shifts(np.zeros((3, 2, 2)), [0.0, 1.0])
