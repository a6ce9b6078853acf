"""Cameras OpenCV opens: UVC webcams, video files, image sequences (``cv2.VideoCapture``).

A webcam has no trigger: it streams, and its driver buffers a few frames. The
capture loop therefore shows a pattern, waits the projector's latency, calls
:meth:`OpenCVCamera.flush` (which drops ``flush_frames`` frames with
``grab()``, without decoding them) and then grabs. Colour frames are converted
to luminance (``cv2.COLOR_BGR2GRAY``: 0.299 R + 0.587 G + 0.114 B).

The same driver opens a video file or an image sequence (``frames/%04d.png``),
which is how its tests exercise the real library: with the ``images`` backend
(``CAP_IMAGES``) a 16-bit grayscale PNG sequence comes out as uint16 as it is,
while ``ffmpeg`` converts it to 8-bit colour.

Every call into OpenCV runs on one worker thread, so a read that hangs (an
unplugged camera, a stalled stream) ends in :class:`DeviceTimeout` after
``timeout_s`` instead of blocking the caller.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import pathlib
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

import numpy as np

from fringescan.devices.base import (
    Camera,
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    RigContext,
    Setting,
)

__all__ = ["OpenCVCamera", "BACKENDS", "to_gray"]

#: Setting value -> name of the ``cv2.CAP_*`` backend constant.
BACKENDS = {"any": "CAP_ANY", "v4l2": "CAP_V4L2", "ffmpeg": "CAP_FFMPEG", "images": "CAP_IMAGES"}

T = TypeVar("T")


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own log (failed probes print warnings) for the duration."""
    from cv2.utils import logging as cvlog

    level = cvlog.getLogLevel()
    cvlog.setLogLevel(cvlog.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cvlog.setLogLevel(level)


def to_gray(image: np.ndarray) -> np.ndarray:
    """A camera image as a 2-D uint8/uint16 luminance image.

    Parameters
    ----------
    image : (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA array, uint8 or uint16

    Returns
    -------
    (H, W) array of the same dtype

    Raises
    ------
    ValueError
        On another shape or dtype.

    Examples
    --------
    >>> bgr = np.zeros((1, 2, 3), np.uint8); bgr[0, 1] = (0, 0, 200)   # pure red
    >>> to_gray(bgr).tolist()
    [[0, 60]]
    """
    import cv2

    a = np.asarray(image)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frames must be uint8 or uint16, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    elif a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if a.ndim != 2:
        raise ValueError(f"frames must be (H, W) or (H, W, 1|3|4), got shape {a.shape}")
    return np.ascontiguousarray(a)


class OpenCVCamera(Camera):
    """A camera read through ``cv2.VideoCapture`` (no trigger: flush, then grab).

    Parameters
    ----------
    device : str
        A camera index (``"0"``), a device path (``/dev/video2``), a video file,
        an image sequence (``frames/%04d.png``) or a stream URL.
    width, height : int, optional
        Requested frame size (the camera may pick the nearest it supports; the
        size actually delivered is what :attr:`resolution` reports).
    exposure_ms : float, optional
        Manual exposure through ``CAP_PROP_EXPOSURE``. UVC units vary by backend:
        V4L2 takes 100 us steps (converted here); DirectShow/MSMF take
        log2(seconds) (converted here); others are passed milliseconds. Default:
        the camera's automatic exposure (frames then report a nominal 10 ms).
    flush_frames : int
        Frames :meth:`flush` drops after a pattern change.
    backend : {"any", "v4l2", "ffmpeg", "images"}
    timeout_s : float
        Longest wait for one OpenCV call (open, read, grab).
    bit_depth : int, optional
        Significant bits; default 8 for uint8 frames, 16 for uint16 ones.

    Examples
    --------
    >>> cam = OpenCVCamera("frames/%04d.png", backend="images", flush_frames=2)
    >>> cam.trigger_mode, cam.describe()["settings"]["flush_frames"]
    ('free-run', 2)
    """

    driver_name = "opencv"
    summary = "UVC webcams, video files and image sequences through OpenCV's VideoCapture"
    requires = ("cv2",)
    extra = ""
    settings = (
        Setting("device", "str", "0",
                description="camera index, device path, video file, image sequence or URL"),
        Setting("width", "int", None, range=(1, 16384), unit="px",
                description="requested frame width (default: the camera's)"),
        Setting("height", "int", None, range=(1, 16384), unit="px",
                description="requested frame height (default: the camera's)"),
        Setting("exposure_ms", "float", None, range=(0.01, 10000.0), unit="ms",
                description="manual exposure (CAP_PROP_EXPOSURE; UVC units vary by backend); "
                            "default automatic"),
        Setting("flush_frames", "int", 4, range=(0, 100),
                description="buffered frames dropped after each pattern change"),
        Setting("backend", "choice", "any", choices=tuple(BACKENDS),
                description="OpenCV video backend"),
        Setting("timeout_s", "float", 5.0, range=(0.01, 600.0), unit="s",
                description="longest wait for a frame"),
        Setting("bit_depth", "int", None, range=(1, 16),
                description="significant bits (default 8 for 8-bit frames, 16 for 16-bit)"),
    )

    def __init__(self, device: str | int = "0", width: int | None = None,
                 height: int | None = None, exposure_ms: float | None = None,
                 flush_frames: int = 4, backend: str = "any", timeout_s: float = 5.0,
                 bit_depth: int | None = None) -> None:
        self._settings = type(self).check_settings(dict(
            device=device, width=width, height=height, exposure_ms=exposure_ms,
            flush_frames=flush_frames, backend=backend, timeout_s=timeout_s,
            bit_depth=bit_depth))
        s = self._settings
        super().__init__((s["width"] or 1, s["height"] or 1), s["bit_depth"] or 8,
                         s["exposure_ms"] or 10.0, "free-run")
        self.timeout_s = float(s["timeout_s"])
        self.flush_frames = int(s["flush_frames"])
        self._cap: Any = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._wedged = False
        self._pending: np.ndarray | None = None
        self._frames_read = 0
        self._backend_name = ""

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], context: RigContext) -> OpenCVCamera:
        """Build from checked settings; a relative file path is taken from the rig file's folder."""
        s = dict(settings)
        dev, base = str(s.get("device", "0")), getattr(context, "base_dir", None)
        if base is not None and not dev.isdigit() and "://" not in dev \
                and not pathlib.Path(dev).is_absolute():
            s["device"] = str(pathlib.Path(base) / dev)
        return cls(**s)

    # --- discovery -------------------------------------------------------------
    @classmethod
    def detect(cls, max_index: int = 4) -> list[DetectedDevice]:
        """Cameras OpenCV can open now, probed quietly.

        On Linux only the ``/dev/video*`` nodes are probed (through V4L2, with
        their name from sysfs; metadata nodes that give no capture are skipped);
        elsewhere the indices ``0 .. max_index``.

        Returns
        -------
        list of DetectedDevice
            ``id`` is the index to put in ``device``.
        """
        import cv2

        if sys.platform.startswith("linux"):
            nodes = sorted(pathlib.Path("/dev").glob("video[0-9]*"),
                           key=lambda p: int(p.name[5:]))
            candidates = [(int(p.name[5:]), cv2.CAP_V4L2) for p in nodes]
        else:
            candidates = [(i, cv2.CAP_ANY) for i in range(max_index + 1)]
        out = []
        with _quiet_opencv():
            for index, api in candidates:
                cap = cv2.VideoCapture(index, api)
                try:
                    if not cap.isOpened():
                        continue
                    w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
                    h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
                    backend = cap.getBackendName()
                finally:
                    cap.release()
                name_file = pathlib.Path(f"/sys/class/video4linux/video{index}/name")
                name = name_file.read_text().strip() if name_file.is_file() else "camera"
                out.append(DetectedDevice(id=str(index), description=f"{name} ({backend})",
                                          details={"width": w, "height": h, "backend": backend,
                                                   "path": f"/dev/video{index}"
                                                   if api == cv2.CAP_V4L2 else ""}))
        return out

    # --- the worker thread -----------------------------------------------------
    def _name(self) -> str:
        return f"opencv camera {self._settings['device']!r}"

    def _call(self, fn: Callable[[], T], doing: str) -> T:
        """Run ``fn`` on the worker thread; DeviceTimeout after ``timeout_s``."""
        if self._wedged:
            raise DeviceError(f"{self._name()} hung in an earlier call; close and reopen it "
                              "(or unplug and replug the camera)")
        assert self._pool is not None
        future = self._pool.submit(fn)
        try:
            return future.result(timeout=self.timeout_s)
        except concurrent.futures.TimeoutError:
            self._wedged = True  # the thread is still inside OpenCV: the capture is unusable
            raise DeviceTimeout(f"{self._name()}: no answer within {self.timeout_s:g} s while "
                                f"{doing} (unplugged? raise timeout_s for a slow stream)") from None

    def _source(self) -> tuple[Any, int]:
        import cv2

        dev = self._settings["device"]
        api = getattr(cv2, BACKENDS[self._settings["backend"]])
        return (int(dev) if dev.isdigit() else dev), api

    # --- open / close ----------------------------------------------------------
    def _open(self) -> None:
        import cv2

        src, api = self._source()
        s = self._settings
        if isinstance(src, str) and "://" not in src and "%" not in src \
                and not src.startswith("/dev/") and not pathlib.Path(src).exists():
            raise DeviceError(f"{self._name()}: no such file (give a camera index like '0', "
                              "a video file or an image sequence like frames/%04d.png)")
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="opencv-camera")
        self._wedged = False
        self._pending = None
        self._frames_read = 0
        try:
            def create() -> Any:
                with _quiet_opencv():
                    return cv2.VideoCapture(src, api)

            self._cap = self._call(create, "opening")
            opened, self._backend_name = self._call(
                lambda: (self._cap.isOpened(), self._cap.getBackendName()
                         if self._cap.isOpened() else ""), "opening")
            if not opened:
                if isinstance(src, int):
                    seen = ", ".join(d.id for d in type(self).detect()) or "none"
                    raise DeviceError(f"no camera at index {src} (backend {s['backend']}); "
                                      f"cameras OpenCV can open: {seen}")
                raise DeviceError(f"OpenCV cannot open {src!r} with backend {s['backend']} "
                                  "(wrong path or pattern, or a format this backend lacks)")
            if s["width"] is not None:
                self._call(lambda: self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, s["width"]), "sizing")
            if s["height"] is not None:
                self._call(lambda: self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, s["height"]),
                           "sizing")
            if s["exposure_ms"] is not None:
                self._apply_exposure(s["exposure_ms"])
            # The first frame tells the size and depth; it is the first one grab() returns.
            first = self._read("reading the first frame")
            if first is None:
                raise DeviceError(f"{self._name()} opened but delivered no frame (an empty "
                                  "file, or a camera in use by another program?)")
            self._pending = first
            bits = s["bit_depth"] or (8 if first.dtype == np.uint8 else 16)
            if (bits <= 8) != (first.dtype == np.uint8):
                raise DeviceError(f"{self._name()} delivers {first.dtype} frames, which cannot "
                                  f"hold bit_depth {bits}; set bit_depth to "
                                  f"{'8' if first.dtype == np.uint8 else '9..16'}")
            self._set_format((first.shape[1], first.shape[0]), bits)
        except BaseException:
            self._release()
            raise

    def _apply_exposure(self, exposure_ms: float) -> None:
        import cv2

        backend = self._backend_name.upper()
        if backend == "V4L2":
            auto, value = 1.0, exposure_ms * 10.0  # V4L2_EXPOSURE_MANUAL; exposure_absolute 100 us
        elif backend in ("DSHOW", "MSMF"):
            auto, value = 0.25, math.log2(exposure_ms / 1000.0)  # manual; log2 seconds
        else:
            auto, value = 0.0, exposure_ms
        self._call(lambda: self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, auto), "setting exposure")
        if not self._call(lambda: self._cap.set(cv2.CAP_PROP_EXPOSURE, value), "setting exposure"):
            raise DeviceError(f"{self._name()} (backend {self._backend_name}) does not let "
                              "OpenCV set the exposure: leave exposure_ms out (set it with "
                              "v4l2-ctl or the camera's own tool)")

    def _set_exposure(self, exposure_ms: float) -> None:
        if getattr(self, "_cap", None) is not None and self.is_open:
            self._apply_exposure(exposure_ms)
            self._settings["exposure_ms"] = exposure_ms

    def _release(self) -> None:
        cap, pool, wedged = self._cap, self._pool, self._wedged
        self._cap, self._pool, self._pending = None, None, None
        if pool is None:
            return
        if cap is not None and not wedged:
            with contextlib.suppress(Exception):
                pool.submit(cap.release).result(timeout=self.timeout_s)
        # A wedged thread cannot be joined; it ends when OpenCV returns.
        pool.shutdown(wait=not wedged)

    def _close(self) -> None:
        self._release()

    # --- frames ----------------------------------------------------------------
    def _read(self, doing: str) -> np.ndarray | None:
        ok, image = self._call(self._cap.read, doing)
        if not ok or image is None:
            return None
        self._frames_read += 1
        try:
            return to_gray(image)
        except ValueError as exc:
            raise DeviceError(f"{self._name()}: {exc}") from None

    def _grab_image(self) -> np.ndarray:
        if self._pending is not None:
            image, self._pending = self._pending, None
            return image
        image = self._read("reading a frame")
        if image is None:
            what = ("returned no frame (unplugged, or in use by another program?)"
                    if isinstance(self._source()[0], int) else
                    f"reached the end of the stream after {self._frames_read} frames")
            raise DeviceError(f"{self._name()} {what}")
        return image

    def _frame_metadata(self) -> dict:
        return {"source": self._settings["device"], "backend": self._backend_name,
                "stream_index": self._frames_read - 1,
                "exposure_controlled": self._settings["exposure_ms"] is not None}

    def flush(self, frames: int | None = None) -> int:
        """Drop buffered frames with ``grab()`` (no decoding); returns how many were dropped.

        Parameters
        ----------
        frames : int, optional
            How many (default :attr:`flush_frames`); fewer only at the end of a file.

        Raises
        ------
        DeviceError, DeviceTimeout
            If the camera is not open, or a grab hangs past ``timeout_s``.
        """
        self._require_open()
        n = self.flush_frames if frames is None else int(frames)
        dropped = 0
        if n > 0 and self._pending is not None:
            self._pending = None
            dropped = 1
        while dropped < n:
            if not self._call(self._cap.grab, "flushing"):
                break
            self._frames_read += 1
            dropped += 1
        return dropped

    # --- manifest --------------------------------------------------------------
    def describe(self) -> dict:
        """Driver, source, backend and the settings in force (size and depth as delivered).

        Examples
        --------
        >>> OpenCVCamera("0").describe()["settings"]["backend"]
        'any'
        """
        s = dict(self._settings)
        out: dict[str, Any] = {"driver": self.driver_name, "model": "OpenCV VideoCapture",
                               "serial": None, "source": s["device"]}
        if self.is_open:
            s["width"], s["height"] = self.resolution
            s["bit_depth"] = self.bit_depth
            out["backend"] = self._backend_name
        out["settings"] = s
        return out
