"""Basler cameras through pylon (``pypylon``), pylon's camera emulation included.

:class:`BaslerCamera` drives any pylon camera (USB3 Vision, GigE Vision, and
pylon's own emulation, device class ``BaslerCamEmu``) as a monochrome
:class:`~fringescan.devices.base.Camera`: Mono8/10/12/16 pixel formats (codes
LSB-aligned, as pylon delivers them), exposure, gain, an optional ROI and
three trigger modes:

``software``
    one ``ExecuteSoftwareTrigger`` per :meth:`~BaslerCamera.grab`, after
    ``WaitForFrameTriggerReady``: exactly one frame per trigger;
``hardware``
    ``TriggerSource`` (default ``Line1``, e.g. a DMD's trigger out); the grab
    waits up to ``timeout_ms`` for the frame;
``free-run``
    the camera streams; :meth:`~BaslerCamera.flush` drops what was queued
    before the pattern changed.

Emulation. With ``PYLON_CAMEMU=N`` in the environment pylon lists N emulated
cameras (serials ``0815-0000``, ...). Two emulator-only features feed them
real images:

* ``image_source``: a folder of 16-bit PNG/TIFF images the emulator serves in
  name order, one per frame (wrapping round);
* the rig's virtual scene: built with a :class:`~fringescan.devices.base.RigContext`
  whose ``scene`` is a :class:`~fringescan.devices.virtual.VirtualRig`, each grab
  renders the pattern the rig's projector shows now
  (:func:`fringescan.devices.virtual.scene_frame`), writes it as an uncompressed
  16-bit TIFF under a new name (the emulator caches files by name), points
  ``ImageFilename`` at it
  and grabs it through pylon, so the whole pylon path is exercised against a
  known truth.

The vendor library is imported only inside the methods: without ``pypylon``
this driver alone is unavailable (``pip install 'fringescan[basler]'``).
"""

from __future__ import annotations

import contextlib
import pathlib
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from fringescan.devices.base import (
    TRIGGER_MODES,
    Camera,
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    RigContext,
    Setting,
)

__all__ = ["BaslerCamera", "PIXEL_FORMATS", "EMULATOR_CLASS", "scene_to_emulator_image"]

#: Monochrome pixel formats and their significant bits (pylon delivers them LSB-aligned).
PIXEL_FORMATS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono16": 16}
#: pylon's device class of its camera emulation (``PYLON_CAMEMU``).
EMULATOR_CLASS = "BaslerCamEmu"


def _pylon():
    """``(pylon, genicam)`` modules, imported here only (a missing SDK disables this driver)."""
    from pypylon import genicam, pylon

    return pylon, genicam


def scene_to_emulator_image(image: np.ndarray, scene_bits: int, format_bits: int) -> np.ndarray:
    """The 16-bit image file content that makes the emulator deliver ``image``'s codes.

    pylon's emulation serves a 16-bit file as ``value >> (16 - N)`` in a MonoN
    format, so the scene's codes (``scene_bits`` significant bits) are first
    requantised to ``N = format_bits`` bits (dropping low bits when the scene has
    more) and then shifted up by ``16 - N``.

    Parameters
    ----------
    image : (H, W) uint16
        Scene codes in ``[0, 2**scene_bits - 1]``.
    scene_bits, format_bits : int
        Significant bits of the scene and of the pixel format (8, 10, 12 or 16).

    Returns
    -------
    (H, W) uint16

    Examples
    --------
    >>> img = np.array([[0, 1, 16383]], np.uint16)
    >>> scene_to_emulator_image(img, 14, 16).tolist()   # Mono16: the codes as they are
    [[0, 1, 16383]]
    >>> scene_to_emulator_image(img, 14, 12).tolist()   # Mono12 delivers 0, 0, 4095
    [[0, 0, 65520]]
    """
    codes = np.asarray(image, dtype=np.uint32)
    if scene_bits > format_bits:
        codes = codes >> (scene_bits - format_bits)
    return (codes << (16 - format_bits)).astype(np.uint16)


class BaslerCamera(Camera):
    """A Basler camera (or pylon's emulation) through pypylon.

    Parameters
    ----------
    serial : str, optional
        Serial number; default the first camera pylon lists.
    pixel_format : {"Mono8", "Mono10", "Mono12", "Mono16"}
    bit_depth : int, optional
        Significant bits of the codes (default: those of the pixel format, or
        the virtual scene's when one feeds the emulator and has fewer).
    exposure_ms : float
    gain_db : float, optional
        Analog gain in dB (``Gain`` or ``GainAbs``); ``gain_raw`` for cameras
        that only have ``GainRaw`` (device units). Auto gain/exposure are turned off.
    gain_raw : int, optional
    trigger : {"software", "hardware", "free-run"}
    trigger_source : str, optional
        Line for the hardware trigger (default ``Line1``).
    width, height : int, optional
        ROI size from the sensor's top-left corner (default: the full sensor).
    timeout_ms : int
        Longest wait for a trigger-ready state or a frame.
    image_source : str or path, optional
        Emulator only: a folder of images served in name order.
    context : RigContext, optional
        With a ``scene``, an emulated camera is fed the scene's renders.

    Raises
    ------
    ValueError
        On a setting of the wrong type or value (checked again by ``open``).

    Examples
    --------
    >>> cam = BaslerCamera(serial="0815-0001", pixel_format="Mono16", exposure_ms=2.0)
    >>> cam.bit_depth, cam.trigger_mode, cam.is_open
    (16, 'software', False)
    >>> cam.describe()["settings"]["serial"]
    '0815-0001'
    """

    driver_name = "basler"
    summary = "Basler cameras through pylon (pypylon), pylon's camera emulation included"
    requires = ("pypylon",)
    extra = "basler"
    settings = (
        Setting("serial", "str", None,
                description="serial number of the camera (default: the first one found)"),
        Setting("pixel_format", "choice", "Mono12", choices=tuple(PIXEL_FORMATS),
                description="monochrome pixel format (codes LSB-aligned in uint16 above 8 bits)"),
        Setting("bit_depth", "int", None, range=(1, 16),
                description="significant bits (default: those of the pixel format)"),
        Setting("exposure_ms", "float", 10.0, range=(0.001, 100000.0), unit="ms",
                description="exposure time (ExposureTime / ExposureTimeAbs)"),
        Setting("gain_db", "float", None, range=(-20.0, 60.0), unit="dB",
                description="analog gain (Gain or GainAbs); default: leave as is"),
        Setting("gain_raw", "int", None, range=(0, 100000),
                description="gain in device units, for cameras with only GainRaw"),
        Setting("trigger", "choice", "software", choices=TRIGGER_MODES,
                description="software: one frame per grab; hardware: a line; free-run: stream"),
        Setting("trigger_source", "str", None,
                description="input line of the hardware trigger (default Line1)"),
        Setting("width", "int", None, range=(1, 65535), unit="px",
                description="ROI width (default: the full sensor)"),
        Setting("height", "int", None, range=(1, 65535), unit="px",
                description="ROI height (default: the full sensor)"),
        Setting("timeout_ms", "int", 5000, range=(1, 600000), unit="ms",
                description="longest wait for a frame"),
        Setting("image_source", "str", None,
                description="emulator only: folder of 16-bit images served in name order"),
    )

    def __init__(self, serial: str | None = None, pixel_format: str = "Mono12",
                 bit_depth: int | None = None, exposure_ms: float = 10.0,
                 gain_db: float | None = None, gain_raw: int | None = None,
                 trigger: str = "software", trigger_source: str | None = None,
                 width: int | None = None, height: int | None = None,
                 timeout_ms: int = 5000, image_source: str | pathlib.Path | None = None,
                 *, context: RigContext | None = None) -> None:
        # Before Camera.__init__, which applies the exposure through _set_exposure.
        self._cam: Any = None
        self._info: Any = None
        self._scene_dir: pathlib.Path | None = None
        given = dict(serial=serial, pixel_format=pixel_format, bit_depth=bit_depth,
                     exposure_ms=exposure_ms, gain_db=gain_db, gain_raw=gain_raw,
                     trigger=trigger, trigger_source=trigger_source, width=width,
                     height=height, timeout_ms=timeout_ms,
                     image_source=None if image_source is None else str(image_source))
        self._settings = type(self).check_settings(given)
        s = self._settings
        if s["gain_db"] is not None and s["gain_raw"] is not None:
            raise ValueError("give gain_db or gain_raw, not both")
        self._format_bits = PIXEL_FORMATS[s["pixel_format"]]
        if s["bit_depth"] is not None and s["bit_depth"] > self._format_bits:
            raise ValueError(f"bit_depth {s['bit_depth']} exceeds the {self._format_bits} bits "
                             f"of {s['pixel_format']}")
        self._context = context
        size = (s["width"] or 1, s["height"] or 1)
        super().__init__(size, s["bit_depth"] or self._format_bits, s["exposure_ms"], s["trigger"])
        self.timeout_s = s["timeout_ms"] / 1000.0
        self._last_block: int | None = None
        self._grab_md: dict = {}
        self._scene_count = 0

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], context: RigContext) -> BaslerCamera:
        """Build from checked rig-file settings; ``image_source`` is resolved from the rig file."""
        s = dict(settings)
        src, base = s.get("image_source"), getattr(context, "base_dir", None)
        if src is not None and base is not None and not pathlib.Path(src).is_absolute():
            s["image_source"] = str(pathlib.Path(base) / src)
        return cls(**s, context=context)

    # --- discovery -----------------------------------------------------------
    @classmethod
    def detect(cls) -> list[DetectedDevice]:
        """The pylon cameras visible now (emulated ones when ``PYLON_CAMEMU`` is set).

        Returns
        -------
        list of DetectedDevice
            ``id`` is the serial number; details hold vendor, model, device class.
        """
        pylon, _ = _pylon()
        out = []
        for info in pylon.TlFactory.GetInstance().EnumerateDevices():
            out.append(DetectedDevice(
                id=info.GetSerialNumber(),
                description=f"{info.GetVendorName()} {info.GetModelName()}",
                details={"vendor": info.GetVendorName(), "model": info.GetModelName(),
                         "device_class": info.GetDeviceClass(),
                         "name": info.GetFriendlyName(),
                         "emulated": info.GetDeviceClass() == EMULATOR_CLASS}))
        return out

    # --- properties ----------------------------------------------------------
    @property
    def serial(self) -> str | None:
        """Serial number of the open camera (the requested one before open)."""
        return self._info.GetSerialNumber() if self._info is not None else self._settings["serial"]

    @property
    def is_emulated(self) -> bool:
        """Whether the open camera is pylon's emulation."""
        return self._info is not None and self._info.GetDeviceClass() == EMULATOR_CLASS

    @property
    def scene_fed(self) -> bool:
        """Whether each frame is rendered by the rig's virtual scene (emulation only)."""
        return self.is_emulated and getattr(self._context, "scene", None) is not None

    def _name(self) -> str:
        return f"Basler camera {self.serial or '(first found)'}"

    @contextlib.contextmanager
    def _vendor_errors(self, doing: str) -> Iterator[None]:
        """Turn pylon's exceptions into DeviceTimeout / DeviceError naming the camera."""
        _, genicam = _pylon()
        try:
            yield
        except genicam.TimeoutException as exc:
            raise DeviceTimeout(f"{self._name()}: timed out {doing} ({self.timeout_s * 1000:g} "
                                f"ms; raise timeout_ms or check the trigger): {exc}") from None
        except genicam.GenericException as exc:
            raise DeviceError(f"{self._name()}: failed {doing}: {exc}") from None

    # --- node helpers ----------------------------------------------------------
    def _node(self, name: str) -> Any:
        """The node if the camera has it and it is available now, else None."""
        _, genicam = _pylon()
        node = self._cam.GetNodeMap().GetNode(name)
        return node if node is not None and genicam.IsAvailable(node) else None

    def _set(self, name: str, value: Any, setting: str | None = None) -> None:
        """Write a node; a refused value names the setting and what the camera allows."""
        _, genicam = _pylon()
        node = self._node(name)
        if node is None or not genicam.IsWritable(node):
            raise DeviceError(f"{self._name()} has no writable {name} node"
                              + (f" (setting {setting!r})" if setting else ""))
        try:
            node.SetValue(value)
        except genicam.GenericException as exc:
            allowed = ""
            if hasattr(node, "Symbolics"):
                allowed = f"; it accepts {', '.join(node.Symbolics)}"
            elif hasattr(node, "GetMin"):
                allowed = f"; it accepts {node.GetMin():g} .. {node.GetMax():g}"
            raise DeviceError(f"{self._name()} refuses {name} = {value!r}"
                              + (f" (setting {setting!r})" if setting else "")
                              + f"{allowed}: {exc}") from None

    def _read(self, name: str) -> Any:
        _, genicam = _pylon()
        node = self._node(name)
        return node.GetValue() if node is not None and genicam.IsReadable(node) else None

    # --- open / close ----------------------------------------------------------
    def _open(self) -> None:
        pylon, genicam = _pylon()
        s = self._settings
        tl = pylon.TlFactory.GetInstance()
        infos = list(tl.EnumerateDevices())
        if not infos:
            raise DeviceError("no Basler camera found: check its cable and power (GigE: the "
                              "network settings in pylon IP Configurator); for pylon's "
                              "emulation set PYLON_CAMEMU=1 before starting")
        if s["serial"] is None:
            info = infos[0]
        else:
            match = [i for i in infos if i.GetSerialNumber() == s["serial"]]
            if not match:
                found = ", ".join(f"{i.GetSerialNumber()} ({i.GetModelName()})" for i in infos)
                raise DeviceError(f"no Basler camera with serial {s['serial']!r}; cameras "
                                  f"found: {found}")
            info = match[0]
        self._info = info
        emulated = info.GetDeviceClass() == EMULATOR_CLASS
        scene = getattr(self._context, "scene", None) if emulated else None
        if s["image_source"] is not None:
            if not emulated:
                raise DeviceError(f"{self._name()} ({info.GetModelName()}) is a real camera; "
                                  "image_source is for pylon's emulation only: remove it")
            if scene is not None:
                raise DeviceError(f"{self._name()}: image_source and the rig's scene both feed "
                                  "the emulator; remove one of them")
            if not pathlib.Path(s["image_source"]).is_dir():
                raise DeviceError(f"{self._name()}: image_source {s['image_source']!r} is not a "
                                  "folder")
        if scene is not None and s["trigger"] == "hardware":
            raise DeviceError(f"{self._name()}: an emulator fed by the virtual scene has no "
                              "trigger line; use trigger: software")
        try:
            self._cam = pylon.InstantCamera(tl.CreateDevice(info))
            self._cam.Open()
        except genicam.GenericException as exc:
            self._cam = None
            raise DeviceError(f"cannot open {self._name()} ({info.GetModelName()}); is it open "
                              f"in pylon Viewer or another program? {exc}") from None
        try:
            self._configure(scene)
        except BaseException:
            self._cam.Close()
            self._cam = None
            self._cleanup_scene_dir()
            raise

    def _configure(self, scene: Any) -> None:
        pylon, _ = _pylon()
        s = self._settings
        with self._vendor_errors("configuring"):
            self._set("PixelFormat", s["pixel_format"], "pixel_format")
            w, h = s["width"], s["height"]
            if scene is not None:
                sw, sh = scene.config.camera_size
                if (w or sw, h or sh) != (sw, sh):
                    raise DeviceError(f"{self._name()}: width x height {w}x{h} differs from the "
                                      f"virtual scene's camera ({sw}x{sh}); leave them out")
                w, h = sw, sh
            for off in ("OffsetX", "OffsetY"):  # offsets first, so the full size is allowed
                if self._node(off) is not None and self._read(off) != 0:
                    self._set(off, 0)
            if w is not None:
                self._set("Width", int(w), "width")
            if h is not None:
                self._set("Height", int(h), "height")
            for auto in ("ExposureAuto", "GainAuto"):
                if self._node(auto) is not None:
                    self._set(auto, "Off")
            self._apply_exposure(self.exposure_ms)
            self._apply_gain()
            self._configure_trigger()
            if self.is_emulated:
                feed = s["image_source"] is not None or scene is not None
                if feed:
                    self._set("TestImageSelector", "Off")
                    self._set("ImageFileMode", "On")
                if s["image_source"] is not None:
                    self._set("ImageFilename", str(pathlib.Path(s["image_source"]).resolve()),
                              "image_source")
            bits = s["bit_depth"]
            if bits is None:
                bits = self._format_bits
                if scene is not None:
                    bits = min(bits, int(scene.config.camera_bits))
            self._set_format((int(self._read("Width")), int(self._read("Height"))), bits)
            self._last_block = None
            if scene is not None:
                self._scene_dir = pathlib.Path(tempfile.mkdtemp(prefix="fringescan-pylon-"))
            else:
                self._cam.StartGrabbing(pylon.GrabStrategy_OneByOne)

    def _configure_trigger(self) -> None:
        s = self._settings
        sel = self._node("TriggerSelector")
        if sel is None:
            if s["trigger"] != "free-run":
                raise DeviceError(f"{self._name()} has no trigger; use trigger: free-run")
            return
        # Start triggers of acquisitions and bursts off: only FrameStart gates frames.
        for other in ("AcquisitionStart", "FrameBurstStart"):
            if other in sel.Symbolics:
                self._set("TriggerSelector", other)
                self._set("TriggerMode", "Off")
        self._set("TriggerSelector", "FrameStart")
        if self._node("AcquisitionMode") is not None:
            self._set("AcquisitionMode", "Continuous")
        if s["trigger"] == "free-run" and not self.scene_fed:
            self._set("TriggerMode", "Off")
            return
        self._set("TriggerMode", "On")
        if s["trigger"] == "hardware":
            self._set("TriggerSource", s["trigger_source"] or "Line1", "trigger_source")
        else:
            self._set("TriggerSource", "Software")

    def _apply_exposure(self, exposure_ms: float) -> None:
        _, genicam = _pylon()
        nodes = [n for n in ("ExposureTime", "ExposureTimeAbs")
                 if self._node(n) is not None and genicam.IsWritable(self._node(n))]
        if not nodes:
            raise DeviceError(f"{self._name()} has no writable ExposureTime node")
        # Some models (and the emulation) carry both the SFNC 2 and the GigE name: keep both equal.
        for n in nodes:
            self._set(n, exposure_ms * 1000.0, "exposure_ms")

    def _apply_gain(self) -> None:
        s = self._settings
        if s["gain_db"] is not None:
            name = next((n for n in ("Gain", "GainAbs") if self._node(n) is not None), None)
            if name is None:
                raise DeviceError(f"{self._name()} has gain only in device units (GainRaw): "
                                  "use gain_raw instead of gain_db")
            self._set(name, float(s["gain_db"]), "gain_db")
        elif s["gain_raw"] is not None:
            if self._node("GainRaw") is None:
                raise DeviceError(f"{self._name()} has no GainRaw: use gain_db instead")
            self._set("GainRaw", int(s["gain_raw"]), "gain_raw")

    def _set_exposure(self, exposure_ms: float) -> None:
        if self._cam is not None and self._cam.IsOpen():
            with self._vendor_errors("setting the exposure"):
                # Writable while grabbing on Basler cameras: it applies from the next frame.
                self._apply_exposure(exposure_ms)

    def _cleanup_scene_dir(self) -> None:
        if self._scene_dir is not None:
            shutil.rmtree(self._scene_dir, ignore_errors=True)
            self._scene_dir = None

    def _close(self) -> None:
        try:
            if self._cam is not None:
                with self._vendor_errors("closing"):
                    if self._cam.IsGrabbing():
                        self._cam.StopGrabbing()
                    self._cam.Close()
        finally:
            self._cam = None
            self._cleanup_scene_dir()

    # --- grabbing --------------------------------------------------------------
    def _timeout_ms(self) -> int:
        return max(1, int(round(self.timeout_s * 1000.0)))

    def _software_trigger(self) -> None:
        pylon, _ = _pylon()
        if not self._cam.WaitForFrameTriggerReady(self._timeout_ms(),
                                                  pylon.TimeoutHandling_Return):
            raise DeviceTimeout(f"{self._name()} was not ready for a trigger within "
                                f"{self._timeout_ms()} ms (a frame still exposing or stuck)")
        self._cam.ExecuteSoftwareTrigger()

    def _retrieve(self) -> np.ndarray:
        pylon, _ = _pylon()
        res = self._cam.RetrieveResult(self._timeout_ms(), pylon.TimeoutHandling_Return)
        if res is None or not res.IsValid():
            hint = {"hardware": f"no pulse on {self._settings['trigger_source'] or 'Line1'}? "
                                "check the trigger cable and the projector's trigger out",
                    "software": "the camera did not deliver the triggered frame",
                    "free-run": "the camera is not streaming (bandwidth? cable?)"}
            raise DeviceTimeout(f"{self._name()}: no frame within {self._timeout_ms()} ms "
                                f"(trigger {self.trigger_mode}: {hint[self.trigger_mode]}); "
                                "raise timeout_ms if the exposure is long")
        try:
            if not res.GrabSucceeded():
                raise DeviceError(f"{self._name()}: frame {res.GetBlockID()} failed "
                                  f"(error {res.GetErrorCode():#x}: {res.GetErrorDescription()}); "
                                  "GigE: check the packet size and the network bandwidth")
            w, h = self.resolution
            if (res.GetWidth(), res.GetHeight()) != (w, h):
                raise DeviceError(f"{self._name()} sent a {res.GetWidth()}x{res.GetHeight()} "
                                  f"frame, expected {w}x{h}")
            image = np.array(res.GetArray(), copy=True)  # the buffer returns to pylon on Release
            want = np.uint8 if self._format_bits == 8 else np.uint16
            if image.ndim != 2 or image.dtype != want:
                raise DeviceError(f"{self._name()} sent a {image.dtype} frame of shape "
                                  f"{image.shape} for {self._settings['pixel_format']}")
            block = int(res.GetBlockID())
            gap = 0
            if self._last_block is not None and block > self._last_block + 1:
                gap = block - self._last_block - 1
            self._last_block = block
            self._grab_md = {"block_id": block, "device_timestamp": int(res.GetTimeStamp()),
                             "dropped_frames": gap, "serial": self.serial}
            return image
        finally:
            res.Release()

    def _grab_image(self) -> np.ndarray:
        if self.scene_fed:
            return self._grab_scene_frame()
        with self._vendor_errors("grabbing"):
            if self.trigger_mode == "software":
                self._software_trigger()
            return self._retrieve()

    def _grab_scene_frame(self) -> np.ndarray:
        """Render the scene, hand it to the emulator as a new file, grab it through pylon."""
        import cv2

        from fringescan.devices import virtual

        pylon, _ = _pylon()
        scene = self._context.scene
        img = virtual.scene_frame(self._context, self.exposure_ms)
        data = scene_to_emulator_image(img, int(scene.config.camera_bits), self._format_bits)
        # Uncompressed TIFF: bit-exact like PNG, but 1.6 ms to write and 17 ms for pylon to
        # read at 1280x1024, against 26 + 26 ms for an uncompressed PNG (measured here).
        path = self._scene_dir / f"frame_{self._scene_count:06d}.tiff"
        self._scene_count += 1
        if not cv2.imwrite(str(path), data, [cv2.IMWRITE_TIFF_COMPRESSION, 1]):
            raise DeviceError(f"{self._name()}: cannot write the scene frame {path}")
        try:
            with self._vendor_errors("grabbing a scene frame"):
                # ImageFilename is read-only while grabbing: set it, then grab one frame.
                self._set("ImageFilename", str(path))
                self._cam.StartGrabbing(pylon.GrabStrategy_OneByOne)
                self._last_block = None  # BlockID restarts with each acquisition
                try:
                    self._software_trigger()
                    return self._retrieve()
                finally:
                    self._cam.StopGrabbing()
        finally:
            path.unlink(missing_ok=True)

    def _frame_metadata(self) -> dict:
        md, self._grab_md = self._grab_md, {}
        if self.scene_fed:
            md["scene_fed"] = True
            p = getattr(self._context, "projector", None)
            md["pattern"] = dict(p.current_metadata) if p is not None and p.is_open else {}
        return md

    def flush(self) -> int:
        """Drop the frames already queued (free-run); returns how many were dropped.

        Raises
        ------
        DeviceError
            If the camera is not open.
        """
        self._require_open()
        if self.scene_fed or not self._cam.IsGrabbing():
            return 0
        pylon, _ = _pylon()
        dropped = 0
        with self._vendor_errors("flushing"):
            while True:
                res = self._cam.RetrieveResult(0, pylon.TimeoutHandling_Return)
                if res is None or not res.IsValid():
                    break
                if res.GrabSucceeded():
                    self._last_block = int(res.GetBlockID())  # a flushed frame is no gap
                res.Release()
                dropped += 1
        return dropped

    # --- manifest --------------------------------------------------------------
    def describe(self) -> dict:
        """Driver, model, serial, firmware and the settings in force (read back when open).

        Examples
        --------
        >>> d = BaslerCamera(pixel_format="Mono8").describe()
        >>> d["driver"], d["settings"]["pixel_format"], d["settings"]["bit_depth"]
        ('basler', 'Mono8', 8)
        """
        s = dict(self._settings)
        s["bit_depth"] = self.bit_depth
        out: dict[str, Any] = {"driver": self.driver_name, "serial": self.serial}
        if self._info is not None:
            out.update(model=self._info.GetModelName(), vendor=self._info.GetVendorName(),
                       device_class=self._info.GetDeviceClass(), emulated=self.is_emulated,
                       scene_fed=self.scene_fed)
        if self._cam is not None and self._cam.IsOpen():
            with self._vendor_errors("reading its settings"):
                fw = self._read("DeviceFirmwareVersion")
                if fw is not None:
                    out["firmware"] = fw
                dv = self._read("DeviceVersion")
                if dv is not None:
                    out["device_version"] = dv
                exp = self._read("ExposureTime")
                exp = self._read("ExposureTimeAbs") if exp is None else exp
                s["exposure_ms"] = None if exp is None else exp / 1000.0
                for key, names in (("gain_db", ("Gain", "GainAbs")), ("gain_raw", ("GainRaw",))):
                    vals = [v for v in (self._read(n) for n in names) if v is not None]
                    if vals:
                        s[key] = vals[0]
                s["pixel_format"] = self._read("PixelFormat")
                s["width"], s["height"] = self.resolution
                if s["trigger"] == "hardware":
                    s["trigger_source"] = self._read("TriggerSource")
        out["settings"] = s
        return out
