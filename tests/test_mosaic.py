"""The mosaic of consecutive height maps (processing/mosaic.py) against the moving road's truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig
from fringescan.devices.virtual_road import RoadScene, RoadSurface
from fringescan.processing.mosaic import build_mosaic, register_strips
from fringescan.processing.stream import HeightMapper

CFG = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4)
N_FRAMES = 10
#: The speedometer's error fed to the mosaic as its dead-reckoning prior (3 % is a
#: plausible wheel-speed error); dead reckoning alone then drifts by 30 mm per metre.
SPEED_ERROR = 0.03


@pytest.fixture(scope="module")
def road_maps():
    road = RoadScene(RoadSurface(length_mm=N_FRAMES * 125.3 + 500, seed=5), CFG, rng=1)
    mapper = HeightMapper(road.reference_frame(), road.reference_plane_parameters(),
                          f0_map=road.f0_map())
    frames = list(road.frames(N_FRAMES))
    assert len(frames) == N_FRAMES
    return road, frames, [mapper(f.image).height for f in frames]


@pytest.mark.slow
def test_mosaic_drift_per_metre_against_the_truth(road_maps):
    road, frames, maps = road_maps
    mosaic = build_mosaic(maps, road.shift_px_per_frame * (1 + SPEED_ERROR))
    true = np.array([f.travel_px for f in frames])
    drift = mosaic.drift_per_metre(true, road.mm_per_px)
    # Bound, worst case (no cancellation between pairs): each pair's shift is off by at
    # most the parallax of the heights, |h|max / L of the shift (the road's 8 mm bumps move
    # 0.7 % faster in the image than the plane: 0.59 px of 80.7), plus the correlation
    # peak's sub-pixel error, taken as 0.1 px for a parabola through a peak sampled at
    # 1 px whose width is the roughness's 8 mm correlation length (5 px). Per metre that
    # is (0.59 + 0.1) / 80.7 px per px travelled = 8.5 mm/m.
    hmax = float(np.nanmax(np.abs(np.concatenate([f.height.ravel() for f in frames]))))
    per_pair = hmax / road.L_mm * road.shift_px_per_frame + 0.1
    bound = per_pair / road.shift_px_per_frame * 1000.0
    print(f"\nmosaic of {len(maps)} frames: drift {drift:.2f} mm/m (bound {bound:.1f}, dead "
          f"reckoning with the {SPEED_ERROR:.0%} speed error {SPEED_ERROR * 1000:.0f})")
    assert drift < bound
    # Registration, not dead reckoning: the 3 % speed error is gone.
    assert drift < SPEED_ERROR * 1000.0 / 10
    assert not mosaic.fallbacks and np.all(mosaic.peaks > 0.5)
    np.testing.assert_allclose(mosaic.shifts_px[:, 0], np.diff(true), atol=per_pair)
    assert np.all(np.abs(mosaic.shifts_px[:, 1]) < 0.5)  # the road does not move sideways


@pytest.mark.slow
def test_mosaic_heights_against_the_truth_mosaic(road_maps):
    # The truth strips placed at the true offsets form the true long map; the measured
    # mosaic must match it to the single maps' own error (the stream's height RMS on this
    # road, which includes the FTP band's smoothing of the cracks and the roughness) plus
    # the misplacement of at most half a pixel of rounding and the drift above.
    road, frames, maps = road_maps
    mosaic = build_mosaic(maps, road.shift_px_per_frame)
    true = np.array([f.travel_px for f in frames])
    truth = build_mosaic([f.height for f in frames], np.diff(true))
    single = np.sqrt(np.nanmean([(m - f.height) ** 2 for m, f in zip(maps, frames,
                                                                       strict=True)]))
    # Misplacing by 1 px moves the height by its gradient times 1 px: the RMS gradient.
    gy, gx = np.gradient(truth.height)
    grad = float(np.sqrt(np.nanmean(gy**2)))
    rows = min(mosaic.height.shape[0], truth.height.shape[0])
    err = mosaic.height[:rows] - truth.height[:rows]
    rms = float(np.sqrt(np.nanmean(err**2)))
    assert rms < single + grad
    assert np.isfinite(mosaic.height).mean() > 0.9


def test_register_recovers_a_known_shift():
    # A smooth random surface (roughness of 2 px correlation): the parabola through the
    # correlation peak's neighbours finds a sub-pixel shift to 0.1 px.
    rng = np.random.default_rng(0)
    road = cv2.GaussianBlur(rng.standard_normal((600, 120)), (0, 0), 2.0)
    shifted = cv2.warpAffine(road, np.float32([[1, 0, 0], [0, 1, -40.4]]), (120, 600),
                             flags=cv2.INTER_CUBIC)
    dy, dx, peak = register_strips(road[:200], shifted[:200], 38.0)
    assert dy == pytest.approx(40.4, abs=0.1) and abs(dx) < 0.1 and peak > 0.9


def test_featureless_strips_keep_dead_reckoning_and_say_so():
    flat = np.zeros((100, 60))
    m = build_mosaic([flat, flat, flat], 30.0)
    assert m.fallbacks == [1, 2]
    np.testing.assert_allclose(m.offsets_px[:, 0], [0, 30, 60])


def test_nan_strips_are_merged_not_zeroed():
    a = np.full((50, 20), 2.0)
    b = np.full((50, 20), np.nan)
    m = build_mosaic([a, b], 10.0)
    assert np.nanmax(m.height) == 2.0 and np.isnan(m.height[-5:]).all()


def test_frames_too_far_apart_refused():
    with pytest.raises(ValueError, match="too far apart to register; raise the frame rate"):
        register_strips(np.zeros((64, 64)), np.zeros((64, 64)), 60.0)


def test_bad_inputs_refused():
    with pytest.raises(ValueError, match="at least 2 strips"):
        build_mosaic([np.zeros((5, 5))], 1.0)
    with pytest.raises(ValueError, match="one shape"):
        build_mosaic([np.zeros((5, 5)), np.zeros((6, 5))], 1.0)
    m = build_mosaic([np.zeros((40, 8)), np.zeros((40, 8))], 5.0)
    with pytest.raises(ValueError, match="one true offset per strip"):
        m.drift_per_metre([0.0], 1.0)
