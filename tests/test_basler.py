"""BaslerCamera against pylon's own camera emulation (``PYLON_CAMEMU``).

pypylon 26.10 reads ``PYLON_CAMEMU`` at each enumeration (checked: 0, then 3,
then 1 cameras in one process), so a fixture sets it per test. The frames come
out of pylon's emulated transport layer; the image files it serves are written
here, so every pixel is checked against a known truth.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("pypylon", reason="pypylon (pip install 'fringescan[basler]') is absent")
cv2 = pytest.importorskip("cv2")

from fringescan.devices import basler  # noqa: E402
from fringescan.devices.base import DeviceError, DeviceTimeout, RigContext  # noqa: E402
from fringescan.devices.basler import BaslerCamera  # noqa: E402

# pypylon's SWIG bindings warn at import on Python 3.12; nothing to act on here.
pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__")


@pytest.fixture
def emu(monkeypatch):
    """Two emulated cameras, 0815-0000 and 0815-0001."""
    monkeypatch.setenv("PYLON_CAMEMU", "2")
    return ["0815-0000", "0815-0001"]


def _write_png(path, image):
    assert cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 0])


def test_available_and_detects_the_emulated_cameras(emu):
    assert BaslerCamera.availability() == (True, "ready")
    found = BaslerCamera.detect()
    assert [d.id for d in found] == emu
    assert all(d.details["device_class"] == "BaslerCamEmu" and d.details["emulated"]
               and d.details["model"] == "Emulation" and d.details["vendor"] == "Basler"
               for d in found)


def test_opens_by_serial_and_describes_itself(emu):
    with BaslerCamera(serial="0815-0001", width=320, height=240) as cam:
        d = cam.describe()
    assert (d["serial"], d["model"], d["emulated"]) == ("0815-0001", "Emulation", True)
    assert d["firmware"] and d["settings"]["width"] == 320 and d["settings"]["height"] == 240
    assert d["settings"]["pixel_format"] == "Mono12" and d["settings"]["bit_depth"] == 12


def test_first_camera_by_default(emu):
    with BaslerCamera(width=64, height=48) as cam:
        assert cam.serial == emu[0]


def test_wrong_serial_names_the_cameras_found(emu):
    cam = BaslerCamera(serial="12345678")
    with pytest.raises(DeviceError, match="12345678") as err:
        cam.open()
    assert all(s in str(err.value) for s in emu)
    assert not cam.is_open


def test_no_camera_is_a_device_error(monkeypatch):
    monkeypatch.setenv("PYLON_CAMEMU", "0")
    if BaslerCamera.detect():
        pytest.skip("a real Basler camera is connected")
    with pytest.raises(DeviceError, match="no Basler camera found.*PYLON_CAMEMU"):
        BaslerCamera().open()


@pytest.mark.parametrize("fmt, bits, dtype", [("Mono8", 8, np.uint8), ("Mono12", 12, np.uint16),
                                              ("Mono16", 16, np.uint16)])
def test_pixel_formats(emu, fmt, bits, dtype):
    with BaslerCamera(pixel_format=fmt, width=320, height=240) as cam:
        f = cam.grab()
    assert f.image.shape == (240, 320) and f.image.dtype == dtype
    assert f.metadata["bit_depth"] == bits and cam.bit_depth == bits
    # The emulator's test pattern is a ramp: it reaches the top of an 8-bit range at least.
    assert f.image.max() <= (1 << bits) - 1 and f.image.max() >= 255 and f.image.std() > 0


def test_exactly_one_frame_per_software_trigger(emu):
    with BaslerCamera(pixel_format="Mono8", width=128, height=96) as cam:
        blocks = []
        for _ in range(6):
            f = cam.grab()
            blocks.append(f.metadata["block_id"])
            assert f.metadata["dropped_frames"] == 0
            assert cam.flush() == 0  # nothing else was queued by the trigger
    assert blocks == list(range(blocks[0], blocks[0] + 6))
    assert "device_timestamp" in f.metadata and f.metadata["serial"] == emu[0]


def test_no_trigger_times_out(emu):
    # Hardware trigger on Line1, and nothing pulses it: the grab must time out, not hang.
    with BaslerCamera(trigger="hardware", timeout_ms=150, width=64, height=48) as cam:
        with pytest.raises(DeviceTimeout, match="0815-0000.*no frame within 150 ms.*Line1"):
            cam.grab()
        assert cam.describe()["settings"]["trigger_source"] == "Line1"


def test_free_run_flush_drops_queued_frames(emu):
    with BaslerCamera(trigger="free-run", pixel_format="Mono8", width=64, height=48) as cam:
        first = cam.grab().metadata["block_id"]
        time.sleep(0.3)  # the emulator streams meanwhile
        dropped = cam.flush()
        f = cam.grab()
    assert dropped >= 1 and f.metadata["block_id"] > first
    # Flushed frames are not counted as dropped (they were dropped on purpose).
    assert f.metadata["dropped_frames"] == 0


def test_image_source_served_in_name_order_bit_exact(emu, tmp_path):
    rng = np.random.default_rng(7)
    imgs = {name: rng.integers(0, 65536, (120, 160), dtype=np.uint16)
            for name in ("b.png", "c.png", "a.png")}  # written out of name order
    for name, img in imgs.items():
        _write_png(tmp_path / name, img)
    order = [imgs[n] for n in sorted(imgs)]
    with BaslerCamera(pixel_format="Mono16", image_source=str(tmp_path), width=160,
                      height=120) as cam:
        got = [cam.grab().image for _ in range(4)]
    for k, g in enumerate(got):
        assert np.array_equal(g, order[k % 3]), k  # wraps round after the last file
    with BaslerCamera(pixel_format="Mono12", image_source=str(tmp_path), width=160,
                      height=120) as cam:
        assert np.array_equal(cam.grab().image, order[0] >> 4)  # 16-bit file, top 12 bits


def test_image_source_relative_to_the_rig_file(emu, tmp_path):
    (tmp_path / "frames").mkdir()
    img = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 7
    _write_png(tmp_path / "frames" / "0.png", img)
    settings = BaslerCamera.check_settings({"pixel_format": "Mono16", "image_source": "frames",
                                            "width": 64, "height": 48})
    with BaslerCamera.from_settings(settings, RigContext(base_dir=tmp_path)) as cam:
        assert np.array_equal(cam.grab().image, img)


def test_image_source_refused(emu, tmp_path, monkeypatch):
    with pytest.raises(DeviceError, match="not a folder"):
        BaslerCamera(image_source=str(tmp_path / "missing")).open()
    # Treat the emulation as a real camera: the emulator-only setting must be refused.
    monkeypatch.setattr(basler, "EMULATOR_CLASS", "NoSuchClass")
    with pytest.raises(DeviceError, match="real camera; image_source is for pylon's emulation"):
        BaslerCamera(image_source=str(tmp_path)).open()


def test_exposure_and_gain_read_back(emu):
    with BaslerCamera(exposure_ms=2.5, gain_db=6.0, width=64, height=48) as cam:
        s = cam.describe()["settings"]
        assert s["exposure_ms"] == pytest.approx(2.5)
        assert s["gain_db"] == pytest.approx(6.0, abs=1e-3)  # the emulator rounds Gain to 2e-6 dB
        cam.exposure_ms = 7.25  # while grabbing
        assert cam.describe()["settings"]["exposure_ms"] == pytest.approx(7.25)
        assert cam.grab().metadata["exposure_ms"] == 7.25
    with BaslerCamera(gain_raw=300, width=64, height=48) as cam:
        assert cam.describe()["settings"]["gain_raw"] == 300


def test_refused_values_name_the_setting_and_the_range(emu):
    with pytest.raises(DeviceError, match=r"Width = 5000 \(setting 'width'\).*4096"):
        BaslerCamera(width=5000).open()
    with pytest.raises(DeviceError, match="trigger_source.*Line1"):
        BaslerCamera(trigger="hardware", trigger_source="Line9").open()
    with pytest.raises(ValueError, match="pixel_format"):
        BaslerCamera(pixel_format="RGB8")
    with pytest.raises(ValueError, match="bit_depth 14 exceeds"):
        BaslerCamera(pixel_format="Mono12", bit_depth=14)
    with pytest.raises(ValueError, match="no setting 'exposure'"):
        BaslerCamera.check_settings({"exposure": 3})


# --------------------------------------------------------------------------- the scene hook
def _scene_rig(size=(160, 128)):
    from fringescan.devices import virtual

    cfg = virtual.RigConfig(camera_size=size, camera_f_px=2835.0 * size[0] / 1280)
    rig = virtual.VirtualRig("plane", cfg, rng=0)
    proj, tt = virtual.VirtualProjector(rig), virtual.VirtualTurntable(rig)
    proj.open()
    tt.open()
    return virtual, RigContext(scene=rig, projector=proj, turntable=tt)


def _fringe(period_px, shift):
    u = np.arange(1920)
    row = 0.5 + 0.45 * np.cos(2 * np.pi * u / period_px + shift)
    return np.broadcast_to(row, (1080, 1920))


@pytest.mark.parametrize("fmt, drop", [("Mono16", 0), ("Mono12", 2)])
def test_scene_frames_come_through_pylon_bit_exact(emu, fmt, drop):
    virtual, ctx = _scene_rig()
    settings = BaslerCamera.check_settings({"pixel_format": fmt, "exposure_ms": 8.0})
    with BaslerCamera.from_settings(settings, ctx) as cam:
        assert cam.scene_fed and cam.resolution == (160, 128)
        assert cam.bit_depth == min(14, basler.PIXEL_FORMATS[fmt])  # the scene's 14-bit ADC
        frames = []
        for k, angle in enumerate((0.0, 0.0, 20.0)):
            ctx.turntable.rotate_to(angle)
            ctx.projector.show(_fringe(64, k * 2 * np.pi / 3), {"frame_key": [0, k]})
            f = cam.grab()
            # The same frame_key seeds the same noise: the truth is rendered again here.
            truth = virtual.scene_frame(ctx, 8.0) >> drop
            assert np.array_equal(f.image, truth), k
            assert f.metadata["pattern"]["frame_key"] == [0, k] and f.metadata["scene_fed"]
            frames.append(f.image)
    assert frames[0].std() > 100  # a lit, fringed plane, not a blank frame
    assert not np.array_equal(frames[0], frames[1]) and not np.array_equal(frames[1], frames[2])
    assert cam._scene_dir is None  # its temporary folder is gone after close


def test_scene_refuses_a_conflicting_size_or_source(emu, tmp_path):
    _, ctx = _scene_rig()
    with pytest.raises(DeviceError, match="differs from the virtual scene's camera"):
        BaslerCamera(width=200, context=ctx).open()
    with pytest.raises(DeviceError, match="remove one of them"):
        BaslerCamera(image_source=str(tmp_path), context=ctx).open()
    with pytest.raises(DeviceError, match="use trigger: software"):
        BaslerCamera(trigger="hardware", context=ctx).open()


# --------------------------------------------------------------------------- figures
@pytest.mark.slow
def test_print_software_trigger_rates(emu, tmp_path, capsys):
    """Frames/s of software-triggered 1280x1024 Mono16 grabs (printed with -s; no assertion)."""
    n = 50
    rng = np.random.default_rng(1)
    for k in range(10):
        _write_png(tmp_path / f"{k:03d}.png", rng.integers(0, 1 << 14, (1024, 1280), np.uint16))
    with BaslerCamera(pixel_format="Mono16", image_source=str(tmp_path), width=1280,
                      height=1024) as cam:
        cam.grab()
        t0 = time.perf_counter()
        blocks = [cam.grab().metadata["block_id"] for _ in range(n)]
        folder_s = (time.perf_counter() - t0) / n
    assert blocks == list(range(blocks[0], blocks[0] + n))

    virtual, ctx = _scene_rig((1280, 1024))
    with BaslerCamera(pixel_format="Mono16", context=ctx) as cam:
        ctx.projector.show(_fringe(64, 0.0), {"frame_key": [1, 0]})
        cam.grab()  # the ray casting of the view happens once, here
        t0 = time.perf_counter()
        for k in range(n):
            ctx.projector.show(_fringe(64, k), {"frame_key": [1, k]})
            cam.grab()
        scene_s = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for k in range(n):
            ctx.projector.show(_fringe(64, k), {"frame_key": [1, k]})
            virtual.scene_frame(ctx, cam.exposure_ms)
        render_s = (time.perf_counter() - t0) / n
    with capsys.disabled():
        print(f"\nbasler emulation 1280x1024 Mono16, software trigger, {n} frames:"
              f"\n  folder of PNGs: {1 / folder_s:.1f} frames/s ({folder_s * 1e3:.1f} ms/frame)"
              f"\n  scene hook: {1 / scene_s:.1f} frames/s ({scene_s * 1e3:.1f} ms/frame; "
              f"render {render_s * 1e3:.1f} ms, pylon path + file "
              f"{(scene_s - render_s) * 1e3:.1f} ms)")
