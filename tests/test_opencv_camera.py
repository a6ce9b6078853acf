"""OpenCVCamera through the real ``cv2.VideoCapture``: image sequences, a video, a FIFO.

Frames are written to a temporary folder with a code in their pixels, then read
back through OpenCV's own backends (``CAP_IMAGES``, ``CAP_FFMPEG``), so order,
flushing and the end of the stream are checked frame by frame.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from fringescan.devices.base import DeviceError, DeviceTimeout, RigContext  # noqa: E402
from fringescan.devices.opencv_camera import OpenCVCamera, to_gray  # noqa: E402

N = 10


def _frame16(k):
    """Frame k: a ramp plus k * 1000, so every frame and pixel differ."""
    return (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) + 1000 * k).astype(np.uint16)


@pytest.fixture
def seq16(tmp_path):
    for k in range(N):
        assert cv2.imwrite(str(tmp_path / f"f{k:04d}.png"), _frame16(k))
    return str(tmp_path / "f%04d.png")


def _bgr(k):
    f = np.zeros((48, 64, 3), np.uint8)
    f[..., 0], f[..., 1], f[..., 2] = 10 * k, np.arange(64, dtype=np.uint8)[None, :], 200 - k
    return f


def _luminance(bgr):
    b, g, r = (bgr[..., i].astype(np.float64) for i in range(3))
    return 0.299 * r + 0.587 * g + 0.114 * b


def test_available():
    assert OpenCVCamera.availability() == (True, "ready")


def test_16bit_sequence_in_order(seq16):
    with OpenCVCamera(seq16, backend="images") as cam:
        assert cam.resolution == (64, 48) and cam.bit_depth == 16
        for k in range(N):
            f = cam.grab()
            assert f.image.dtype == np.uint16 and np.array_equal(f.image, _frame16(k)), k
            assert f.metadata["stream_index"] == k and f.metadata["frame_index"] == k
        d = cam.describe()
    assert d["backend"] == "CV_IMAGES" and d["settings"]["width"] == 64
    assert f.metadata["trigger_mode"] == "free-run" and not f.metadata["exposure_controlled"]


def test_flush_drops_exactly_flush_frames(seq16):
    with OpenCVCamera(seq16, backend="images", flush_frames=4) as cam:
        assert cam.flush() == 4  # right after open: the frame read at open counts as one
        assert np.array_equal(cam.grab().image, _frame16(4))
        assert cam.flush() == 4
        assert np.array_equal(cam.grab().image, _frame16(9))
    with OpenCVCamera(seq16, backend="images", flush_frames=0) as cam:
        assert cam.flush() == 0 and np.array_equal(cam.grab().image, _frame16(0))
        assert cam.flush(2) == 2 and np.array_equal(cam.grab().image, _frame16(3))


def test_end_of_stream_names_the_device(seq16):
    with OpenCVCamera(seq16, backend="images") as cam:
        for _ in range(N - 2):
            cam.grab()
        assert cam.flush(5) == 2  # only two frames were left
        with pytest.raises(DeviceError, match=r"f%04d\.png.*end of the stream after 10 frames"):
            cam.grab()


def test_colour_frames_become_luminance(tmp_path):
    for k in range(3):
        assert cv2.imwrite(str(tmp_path / f"c{k:03d}.png"), _bgr(k))
    with OpenCVCamera(str(tmp_path / "c%03d.png"), backend="images") as cam:
        assert cam.bit_depth == 8
        for k in range(3):
            img = cam.grab().image
            assert img.dtype == np.uint8 and img.shape == (48, 64)
            # OpenCV's fixed-point conversion rounds to within one code of the formula.
            assert np.abs(img - _luminance(_bgr(k))).max() <= 1.0


def test_lossless_video_through_ffmpeg(tmp_path):
    path = str(tmp_path / "v.mkv")
    w = cv2.VideoWriter(path, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 10, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build cannot write FFV1 video")
    for k in range(5):
        w.write(_bgr(k))
    w.release()
    with OpenCVCamera(path, backend="ffmpeg", flush_frames=2) as cam:
        assert cam.describe()["backend"] == "FFMPEG"
        assert np.abs(cam.grab().image - _luminance(_bgr(0))).max() <= 1.0
        assert cam.flush() == 2
        assert np.abs(cam.grab().image - _luminance(_bgr(3))).max() <= 1.0
        cam.grab()
        with pytest.raises(DeviceError, match="end of the stream after 5 frames"):
            cam.grab()


def test_relative_path_from_the_rig_file(tmp_path):
    (tmp_path / "frames").mkdir()
    for k in range(2):
        assert cv2.imwrite(str(tmp_path / "frames" / f"{k}.png"), _frame16(k))
    s = OpenCVCamera.check_settings({"device": "frames/%d.png", "backend": "images"})
    with OpenCVCamera.from_settings(s, RigContext(base_dir=tmp_path)) as cam:
        assert np.array_equal(cam.grab().image, _frame16(0))


def test_clear_errors(tmp_path, seq16):
    with pytest.raises(DeviceError, match="no camera at index 57.*cameras OpenCV can open"):
        OpenCVCamera("57").open()
    with pytest.raises(DeviceError, match="no such file"):
        OpenCVCamera(str(tmp_path / "missing.avi")).open()
    with pytest.raises(DeviceError, match="OpenCV cannot open"):
        OpenCVCamera(str(tmp_path / "nope%04d.png"), backend="images").open()
    with pytest.raises(DeviceError, match="does not let OpenCV set the exposure"):
        OpenCVCamera(seq16, backend="images", exposure_ms=5.0).open()
    with pytest.raises(DeviceError, match="cannot hold bit_depth 8"):
        OpenCVCamera(seq16, backend="images", bit_depth=8).open()
    with pytest.raises(ValueError, match="backend"):
        OpenCVCamera(seq16, backend="dshow")


def test_a_hanging_open_times_out(tmp_path):
    # Opening a FIFO blocks until a writer appears: a real hang inside OpenCV.
    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs on this platform")
    fifo = tmp_path / "stream.avi"
    os.mkfifo(fifo)
    cam = OpenCVCamera(str(fifo), backend="ffmpeg", timeout_s=0.5)
    try:
        with pytest.raises(DeviceTimeout, match=r"stream\.avi.*no answer within 0\.5 s"):
            cam.open()
        assert not cam.is_open
    finally:
        # Unblock the worker thread: a writer that closes at once gives the reader EOF.
        t = threading.Thread(target=lambda: os.close(os.open(fifo, os.O_WRONLY)), daemon=True)
        t.start()
        t.join(5)


def test_detect_is_quiet(capfd):
    found = OpenCVCamera.detect()
    assert all(d.id.isdigit() for d in found)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_to_gray_refuses_odd_frames():
    with pytest.raises(ValueError, match="float32"):
        to_gray(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="shape"):
        to_gray(np.zeros((2, 2, 2), np.uint8))
