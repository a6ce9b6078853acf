"""Live height maps (processing/stream.py, app/cli_stream.py) against the moving road's truth."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig
from fringescan.devices.virtual_road import RoadScene, RoadSurface
from fringescan.processing.stream import HeightMap, HeightMapper, run_stream

# 320 x 256 at f = 2835/4 px: 1.55 mm per pixel at 1.1 m; a 32 px projector period is
# ~8 camera px per fringe, 80.7 px of travel per frame at 16.8 mph and 60 fps.
CFG = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4)
QUIET = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, shot_noise=False,
                  read_noise_e=0.0)


def smooth_road(config):
    # Bumps and ruts only: features the FTP band resolves (sigma >= 25 mm = 16 px, ruts
    # 120 mm wide), so the comparison with the truth is not about the band limit.
    return RoadScene(RoadSurface(length_mm=900, cracks=0, roughness_mm=0, bumps=8, seed=2),
                     config, rng=0)


@pytest.fixture(scope="module")
def smooth():
    road = smooth_road(CFG)
    return road, road.reference_frame(), [road.frame(i) for i in range(2)]


def _noise_sigma_mm(road, mapper, frame_mean_codes, modulation_codes, n_ref=8):
    """Height noise predicted from the sensor model (not measured).

    Camera codes are electrons * max_code / full_well; shot noise sqrt(e) plus read noise,
    so sigma_I = sqrt(mean_e + read^2) * gain. The band-pass passes sum|H|^2 / W of white
    noise into the lobe c (|c| = b/2), the triangle across the rows (two boxes of k) keeps
    sum(tri^2) of its variance, and the phase noise is sqrt(var/2)/|c|. The reference is
    averaged over n_ref frames. Eq. 2.5's slope dZ/dOmega = L / (2 pi f0 D) at Z = 0.
    """
    cfg = road.config
    gain = cfg.max_code / cfg.full_well_e
    e = frame_mean_codes / gain
    sigma_i = math.sqrt(e + cfg.read_noise_e**2) * gain
    band = np.abs(mapper.plan._band) ** 2
    box = np.ones(mapper.plan.across_px) / mapper.plan.across_px
    tri = np.convolve(box, box)
    sigma_c = sigma_i * math.sqrt(band.sum() / mapper.plan.length * np.sum(tri**2))
    sigma_phi = sigma_c / math.sqrt(2) / (modulation_codes / 2) * math.sqrt(1 + 1 / n_ref)
    slope = road.L_mm / (2 * math.pi * float(np.median(road.f0_map())) * road.rig.
                         reference_plane_parameters(road.period_px)["D_mm"])
    return sigma_phi * slope


@pytest.mark.slow
def test_height_rms_against_the_moving_road(smooth):
    road, ref, frames = smooth
    mapper = HeightMapper(ref, road.reference_plane_parameters(), f0_map=road.f0_map())
    # The deterministic part of the error (the band's truncation of the bumps, Eq. 2.5's
    # crossed-axes approximation) is what a noise-free render of the same road leaves.
    quiet = smooth_road(QUIET)
    qmap = HeightMapper(quiet.reference_frame(1), quiet.reference_plane_parameters(),
                        f0_map=quiet.f0_map())
    floor = []
    for f in frames:
        qf = quiet.frame(f.index)
        e = qmap(qf.image).height - qf.height
        floor.append(float(np.sqrt(np.nanmean(e**2))))
    for f in frames:
        hm = mapper(f.image)
        q = hm.quality
        # Valid: all but the 3 px dropped at each end of the rows (noise gain > 2).
        assert q["valid_share"] > 1 - 2 * (mapper.border_px + 1) / 320
        assert q["ambiguous_share"] == 0.0
        sigma = _noise_sigma_mm(road, mapper, float(f.image.mean()), q["modulation_median"])
        err = hm.height - f.height
        rms = float(np.sqrt(np.nanmean(err**2)))
        # Noise and the deterministic floor add in quadrature; 25 % allows for the noise
        # being not quite white after the defocus blur and for the RMS's sampling.
        tol = 1.25 * math.hypot(sigma, max(floor))
        print(f"height RMS {rms:.4f} mm, noise {sigma:.4f}, floor {max(floor):.4f}, tol {tol:.4f}")
        assert rms < tol, (rms, sigma, floor)
        # And the heights are real: the bumps reach several mm.
        assert np.nanmax(f.height) > 3.0


@pytest.mark.slow
def test_one_f0_scales_heights_by_the_fringe_pitch_spread(smooth):
    # Without the f0 map, Eq. 2.5's single f0 makes each height wrong by the local pitch's
    # relative error: measured - truth = truth * (f0_local / f0 - 1), to the noise.
    road, ref, frames = smooth
    mapper = HeightMapper(ref, road.reference_plane_parameters())
    f = frames[0]
    rel = road.f0_map() / road.reference_plane_parameters()["f0_per_mm"] - 1
    h = mapper(f.image).height
    model = f.height * (1 + rel)
    assert np.nanmax(np.abs(rel)) > 0.1  # the oblique projector: -17 % .. +22 % here
    plain = float(np.sqrt(np.nanmean((h - f.height) ** 2)))
    explained = float(np.sqrt(np.nanmean((h - model) ** 2)))
    assert explained < plain / 2


def test_heights_beyond_the_unambiguous_range_are_flagged():
    u = np.arange(256)[None, :]
    ref = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16), (32, 1))
    params = {"L_mm": 1000.0, "D_mm": 500.0, "f0_per_mm": 0.1, "phase_sign": "+1"}
    mapper = HeightMapper(ref, params)
    near_pi = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * u / 16 + 0.95 * np.pi), (32, 1))
    assert mapper(near_pi).quality["ambiguous_share"] > 0.99
    lo, hi = mapper.unambiguous_mm
    k = 2 * np.pi * 0.1 * 500
    assert hi == pytest.approx(1000 * np.pi / (k + np.pi))
    assert lo == pytest.approx(-1000 * np.pi / (k - np.pi))


def test_dark_frame_is_invalid_not_zero_height():
    u = np.arange(256)[None, :]
    ref = np.tile(1000 + 800 * np.cos(2 * np.pi * u / 16), (32, 1))
    mapper = HeightMapper(ref, {"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1})
    hm = mapper(np.full(ref.shape, 1000.0))
    assert hm.quality["valid_share"] == 0.0
    assert np.isnan(hm.height).all()


@pytest.mark.parametrize("params, message", [
    ({"L_mm": 1000, "D_mm": 500}, "lack f0_per_mm"),
    ({"L_mm": 1000, "D_mm": -5, "f0_per_mm": 0.1}, "D_mm must be finite and > 0"),
    ({"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1, "phase_sign": "minus"}, "phase_sign"),
])
def test_bad_reference_plane_parameters_refused(params, message):
    ref = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * np.arange(256) / 16), (32, 1))
    with pytest.raises(ValueError, match=message):
        HeightMapper(ref, params)


def test_reference_without_fringes_refused():
    with pytest.raises(ValueError, match="no carrier peak|shows no fringes"):
        HeightMapper(np.full((32, 256), 100.0), {"L_mm": 1, "D_mm": 1, "f0_per_mm": 1})


def test_wrong_frame_shape_refused():
    ref = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * np.arange(256) / 16), (32, 1))
    mapper = HeightMapper(ref, {"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1})
    with pytest.raises(ValueError, match=r"frame shape \(16, 256\) does not match"):
        mapper(np.zeros((16, 256)))


def _slow_mapper(delay_s):
    def mapper(frame):
        time.sleep(delay_s)
        return HeightMap(np.zeros((2, 2), np.float32), {"valid_share": 1.0})
    return mapper


def test_stream_drops_and_says_it_cannot_keep_up():
    # 40 ms per map on one worker against a 200 fps source: at most 25 maps/s can be
    # made, so of 40 frames in 0.2 s at most ~5 + queue (2) get through; the rest drop.
    frames = [np.zeros((2, 2))] * 40
    rep = run_stream(frames, _slow_mapper(0.04), fps=200.0, queue_size=2, workers=1)
    assert rep.frames == 40
    assert rep.dropped > 20
    assert rep.processed + rep.dropped == 40
    assert not rep.kept_up
    assert rep.message.startswith("cannot keep up")
    assert "dropped" in rep.message and "200 fps" in rep.message


def test_stream_keeps_up_with_a_slow_source():
    # 1 ms per map against 50 fps (20 ms apart) with room for 4 in the queue: nothing
    # drops unless the machine stalls for 80 ms (the CI's two cores are shared).
    frames = [np.zeros((2, 2))] * 10
    seen = []
    lock = threading.Lock()

    def on_result(i, item, hm):
        with lock:
            seen.append(i)

    rep = run_stream(frames, _slow_mapper(0.001), fps=50.0, queue_size=4, workers=2,
                     on_result=on_result)
    assert rep.kept_up and rep.dropped == 0 and rep.processed == 10
    assert sorted(seen) == list(range(10))
    assert rep.message.startswith("kept up")


def test_stream_reports_frames_it_could_not_process():
    ref = np.tile(0.5 + 0.4 * np.cos(2 * np.pi * np.arange(256) / 16), (32, 1))
    mapper = HeightMapper(ref, {"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1})
    rep = run_stream([ref, np.zeros((5, 5)), ref], mapper, workers=1)
    assert rep.processed == 2
    assert not rep.kept_up
    assert rep.errors and rep.errors[0].startswith("frame 1: frame shape (5, 5)")


def test_stream_reports_a_failing_source():
    def source():
        yield np.zeros((2, 2))
        raise OSError("camera unplugged")

    rep = run_stream(source(), _slow_mapper(0.0), workers=1)
    assert rep.processed == 1
    assert not rep.kept_up
    assert "camera unplugged" in rep.message


def test_stream_refuses_bad_rates():
    with pytest.raises(ValueError, match="fps must be finite and > 0"):
        run_stream([], _slow_mapper(0), fps=0)
    with pytest.raises(ValueError, match="queue_size and workers must be >= 1"):
        run_stream([], _slow_mapper(0), workers=0)


# --------------------------------------------------------------------------- command line
def _run(argv, capsys):
    from fringescan.app.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.slow
def test_cli_virtual_road_with_mosaic(tmp_path, capsys):
    out = tmp_path / "road.npy"
    code, stdout, stderr = _run(["stream", "--virtual-road", "--frames", "6", "--size",
                                 "240x192", "--fps", "30", "--print-every", "2",
                                 "--mosaic", str(out)], capsys)
    assert code == 0, stderr
    assert "frame     0: valid" in stdout and "RMS against the truth" in stdout
    assert "kept up with a 30 fps source" in stdout
    assert "mosaic drift against the truth" in stdout
    m = np.load(out)
    meta = json.loads((tmp_path / "road.npy.json").read_text())
    assert list(m.shape) == meta["shape"] and len(meta["offsets_px"]) == 6
    # 5 shifts of ~60 px on 192 rows: the mosaic is ~5 * 60 + 192 rows long.
    assert m.shape[0] == pytest.approx(5 * meta["expected_shift_px"] + 192, abs=6)
    assert meta["drift_mm_per_m"] < 8.5  # the bound derived in tests/test_mosaic.py


@pytest.mark.parametrize("argv, message", [
    (["stream"], "give one source"),
    (["stream", "--virtual-road", "--sequence", "x"], "give one source"),
    (["stream", "--virtual-road", "--fps", "0"], "--fps must be > 0"),
    (["stream", "--virtual-road", "--frames", "0"], "--frames must be at least 1"),
    (["stream", "--virtual-road", "--mosaic", "out.png"], "use a .npy or .tiff"),
    (["stream", "--sequence", "nowhere"], "--sequence nowhere: no such folder"),
    (["stream", "--sequence", ".", "--mosaic", "m.npy"], "--shift-px"),
])
def test_cli_user_errors(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, stderr = _run(argv, capsys)
    assert code == 2
    assert stderr.startswith("fringescan: error: ") and message in stderr
    assert "Traceback" not in stderr


def test_cli_sequence_folder(tmp_path, capsys):
    import cv2

    u = np.arange(256)[None, :]
    ref = np.tile(2000 + 1500 * np.cos(2 * np.pi * u / 16), (48, 1)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "reference.png"), ref)
    for i in range(3):
        f = np.tile(2000 + 1500 * np.cos(2 * np.pi * u / 16 - 0.3), (48, 1)).astype(np.uint16)
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), f)
    params = tmp_path / "manifest.json"
    params.write_text(json.dumps({"reference_plane": {"L_mm": 1000, "D_mm": 500,
                                                      "f0_per_mm": 0.1, "phase_sign": "-1"}}))
    code, stdout, stderr = _run(["stream", "--sequence", str(tmp_path), "--reference-plane",
                                 str(params), "--fps", "100", "--print-every", "1"], capsys)
    assert code == 0, stderr
    z = 1000 * 0.3 / (2 * np.pi * 0.1 * 500 + 0.3)  # Eq. 2.5 for Omega = 0.3
    assert f"heights {z:.2f} .. {z:.2f} mm" in stdout
    assert "3 height maps" in stdout


def test_cli_sequence_missing_pieces(tmp_path, capsys):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((32, 64), np.uint16))
    code, _, stderr = _run(["stream", "--sequence", str(tmp_path)], capsys)
    assert code == 2 and "no reference-plane frame: put reference.png" in stderr
    cv2.imwrite(str(tmp_path / "reference.png"), np.zeros((32, 64), np.uint16))
    code, _, stderr = _run(["stream", "--sequence", str(tmp_path)], capsys)
    assert code == 2 and "--reference-plane PARAMS.json is needed" in stderr
    (tmp_path / "p.json").write_text("{not json")
    code, _, stderr = _run(["stream", "--sequence", str(tmp_path), "--reference-plane",
                            str(tmp_path / "p.json")], capsys)
    assert code == 2 and "is not JSON" in stderr


def test_cli_mostly_invalid_maps_exit_nonzero(tmp_path, capsys):
    import cv2

    u = np.arange(256)[None, :]
    ref = np.tile(2000 + 1500 * np.cos(2 * np.pi * u / 16), (48, 1)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "reference.png"), ref)
    for i in range(2):  # the pattern is off: flat frames
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((48, 256), 2000, np.uint16))
    (tmp_path / "p.json").write_text(json.dumps({"L_mm": 1000, "D_mm": 500, "f0_per_mm": 0.1}))
    code, _, stderr = _run(["stream", "--sequence", str(tmp_path), "--reference-plane",
                            str(tmp_path / "p.json")], capsys)
    assert code == 1
    assert "2 of 2 height maps are mostly invalid" in stderr and "pattern is on" in stderr


def test_stream_says_when_the_source_itself_is_slow():
    def slow_source():
        for _ in range(4):
            time.sleep(0.05)  # a camera delivering 20 frames/s
            yield np.zeros((2, 2))

    rep = run_stream(slow_source(), _slow_mapper(0.0), fps=200.0, workers=1)
    assert rep.kept_up  # nothing dropped: the processing was never the limit
    assert "the source itself delivered only" in rep.message and "of the 200 asked" in rep.message
