"""GenICam cameras (GigE Vision, USB3 Vision) through Aravis.

`Aravis <https://github.com/AravisProject/aravis>`_ is the open-source
GenICam library: it discovers cameras, reads their GenICam description and
streams frames. It is reached through GObject introspection, either from the
``aravis-python`` wheel (which ships ``libaravis`` and its typelib; ``import
aravis`` points ``GI_TYPELIB_PATH`` at them) or from the distribution's
``gir1.2-aravis-0.8`` with PyGObject. Neither is imported until a method needs it,
so a machine without Aravis loses this driver only.

Acquisition runs continuously on an Aravis stream with ``buffers`` buffers;
:meth:`AravisCamera.grab` depends on the trigger mode:

* ``software``: drop anything buffered, send ``TriggerSoftware``, pop that one
  frame (``timeout_ms`` + exposure);
* ``hardware``: pop the next frame the trigger line produced, in order;
* ``free-run``: drop what is buffered, then take the first frame that arrived at
  least one exposure after the drop (so it was not being exposed before it).

Every buffer's status, size and pixel format is checked before it is copied
into a numpy array and handed back to the stream.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np

from fringescan.devices.base import (
    Camera,
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    RigContext,
    Setting,
)

__all__ = ["AravisCamera", "MONO_FORMATS", "load_aravis", "image_from_buffer"]

#: The monochrome, unpacked PFNC formats this driver reads: name -> (code, nominal bits).
MONO_FORMATS: dict[str, tuple[int, int]] = {
    "Mono8": (0x01080001, 8),
    "Mono10": (0x01100003, 10),
    "Mono12": (0x01100005, 12),
    "Mono16": (0x01100007, 16),
}

_ARAVIS: Any = None
_GLIB_ERROR: type[BaseException] | None = None
_LOAD_ERROR: str = ""
_SOURCE: str = ""


def load_aravis() -> Any:
    """Import Aravis (``aravis-python`` first, then the system typelib) once.

    Returns
    -------
    module
        ``gi.repository.Aravis``.

    Raises
    ------
    DeviceError
        Naming both ways of installing it when neither imports.
    """
    global _ARAVIS, _GLIB_ERROR, _LOAD_ERROR, _SOURCE
    if _ARAVIS is not None:
        return _ARAVIS
    if _LOAD_ERROR:
        raise DeviceError(_LOAD_ERROR)
    problems = []
    before = os.environ.get("GI_TYPELIB_PATH")
    try:
        import aravis  # noqa: F401 - loads the bundled libaravis and sets GI_TYPELIB_PATH
        from gi.repository import Aravis
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - a broken binding may raise anything
        problems.append(f"aravis-python: {type(exc).__name__}: {exc}")
        Aravis = None
    else:
        _SOURCE = "aravis-python"
    finally:
        # ``import aravis`` points the variable at its typelib; once loaded, restore the
        # user's, so child processes that pick the system typelib do not get the wheel's
        # typelib over the system libaravis (found: a 0.8.31 typelib on 0.8.26 garbles enums).
        if before is None:
            os.environ.pop("GI_TYPELIB_PATH", None)
        else:
            os.environ["GI_TYPELIB_PATH"] = before
    if Aravis is None:
        try:
            import gi

            gi.require_version("Aravis", "0.8")
            from gi.repository import Aravis

            _SOURCE = "system typelib"
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001
            problems.append(f"system typelib: {type(exc).__name__}: {exc}")
            _LOAD_ERROR = ("Aravis is not importable (" + "; ".join(problems) + "): pip install "
                           "'fringescan[aravis]', or apt install gir1.2-aravis-0.8 with PyGObject")
            raise DeviceError(_LOAD_ERROR) from None
    from gi.repository import GLib

    _ARAVIS, _GLIB_ERROR = Aravis, GLib.Error
    return Aravis


def image_from_buffer(buffer: Any, width: int, height: int, pixel_format: str) -> np.ndarray:
    """Copy the image of an Aravis buffer into a new ``(H, W)`` uint8/uint16 array.

    Parameters
    ----------
    buffer : Aravis.Buffer
        A popped buffer (its status is checked by the caller).
    width, height : int
        The size the camera was configured for, px.
    pixel_format : str
        One of :data:`MONO_FORMATS`; 10/12/16-bit formats are little-endian
        16-bit words (PFNC ``Mono10``/``Mono12``/``Mono16``).

    Returns
    -------
    (H, W) ndarray
        A writable copy; the buffer can be pushed back at once.

    Raises
    ------
    DeviceError
        If the buffer's size, pixel format or payload length is not the expected one.
    """
    code, bits = MONO_FORMATS[pixel_format]
    bw, bh = buffer.get_image_width(), buffer.get_image_height()
    bf = buffer.get_image_pixel_format()
    if (bw, bh) != (width, height):
        raise DeviceError(f"Aravis camera sent a {bw} x {bh} image, expected {width} x {height}; "
                          "the region changed behind the driver (reopen the camera)")
    if bf != code:
        raise DeviceError(f"Aravis camera sent pixel format 0x{bf:08x}, expected {pixel_format} "
                          f"(0x{code:08x}); another program changed it (reopen the camera)")
    bpp = 1 if bits == 8 else 2
    data = buffer.get_image_data() if hasattr(buffer, "get_image_data") else buffer.get_data()
    x_pad = int(buffer.get_image_padding()[0]) if hasattr(buffer, "get_image_padding") else 0
    stride = width * bpp + x_pad
    need = stride * (height - 1) + width * bpp
    if len(data) < need:
        raise DeviceError(f"Aravis camera sent {len(data)} bytes for a {width} x {height} "
                          f"{pixel_format} image (needs {need}); a truncated frame")
    wire = np.dtype("<u2") if bpp == 2 else np.dtype(np.uint8)
    native = np.uint16 if bpp == 2 else np.uint8
    if x_pad == 0:
        return np.frombuffer(data, wire, count=width * height).reshape(height, width) \
            .astype(native, copy=True)
    raw = np.frombuffer(data, np.uint8, count=need)
    # Rows ``stride`` bytes apart (x padding), little-endian words as PFNC defines them.
    rows = np.lib.stride_tricks.as_strided(raw, (height, width * bpp), (stride, 1))
    return np.array(rows.view(wire), dtype=native)


def _device_list(A: Any) -> list[dict]:
    A.update_device_list()
    out = []
    for i in range(A.get_n_devices()):
        out.append({"device_id": A.get_device_id(i) or "",
                    "serial": A.get_device_serial_nbr(i) or "",
                    "model": A.get_device_model(i) or "",
                    "vendor": A.get_device_vendor(i) or "",
                    "address": A.get_device_address(i) or "",
                    "physical_id": A.get_device_physical_id(i) or "",
                    "protocol": A.get_device_protocol(i) or ""})
    return out


def _listing(found: list[dict]) -> str:
    if not found:
        return "no camera found"
    return "cameras found: " + ", ".join(
        f"{d['device_id']} (serial {d['serial'] or '?'}, {d['address'] or d['protocol']})"
        for d in found)


_SETTINGS = (
    Setting("device_id", "str", None, description="Aravis device id, physical id or IP address "
            "(arv-tool-0.8 lists them); default: the first camera"),
    Setting("serial", "str", None, description="serial number of the camera to open; "
            "default: the first camera"),
    Setting("pixel_format", "choice", None, choices=tuple(MONO_FORMATS),
            description="monochrome format; default the deepest one the camera offers"),
    Setting("bit_depth", "int", None, range=(1, 16),
            description="significant bits per pixel; default from the pixel format"),
    Setting("exposure_ms", "float", 10.0, range=(0.001, 100000.0), unit="ms",
            description="exposure time (read back from the camera)"),
    Setting("gain_db", "float", None, range=(-100.0, 100.0), unit="dB",
            description="analog gain (the GenICam Gain node; GainRaw units on cameras "
                        "that only have that); default: leave the camera's"),
    Setting("trigger", "choice", "software", choices=("software", "hardware", "free-run"),
            description="software: one frame per grab; hardware: a trigger line; "
                        "free-run: the camera's own frame rate"),
    Setting("trigger_source", "str", None, description="trigger line for hardware triggering "
            "(default Line1)"),
    Setting("packet_size", "int", None, range=(576, 65535), unit="B",
            description="GigE Vision stream packet size; default: negotiated (largest "
                        "that passes)"),
    Setting("timeout_ms", "int", 2000, range=(1, 600000), unit="ms",
            description="longest wait for a frame beyond its exposure"),
    Setting("buffers", "int", 8, range=(2, 256), description="stream buffers"),
)


class AravisCamera(Camera):
    """A GenICam camera (GigE Vision or USB3 Vision) driven through Aravis.

    Parameters
    ----------
    device_id, serial : str, optional
        Which camera: an Aravis device id (``Aravis-Fake-GV01``), physical id or
        IP address, or a serial number. Default: the first one found.
    pixel_format : {"Mono8", "Mono10", "Mono12", "Mono16"}, optional
        Default: the deepest of them the camera offers.
    bit_depth : int, optional
        Significant bits (default: 8, 10, 12, 16 from the format).
    exposure_ms : float
        Exposure time; the value in force is read back from the camera.
    gain_db : float, optional
        Gain; default: leave the camera's.
    trigger : {"software", "hardware", "free-run"}
    trigger_source : str, optional
        Trigger line for ``hardware`` (default ``Line1``).
    packet_size : int, optional
        GigE Vision packet size in bytes; default: negotiated by Aravis.
    timeout_ms : int
        Longest wait for a frame, on top of its exposure.
    buffers : int
        Number of stream buffers (frames that can queue between two grabs).

    Examples
    --------
    >>> s = AravisCamera.check_settings({"serial": "GV01", "pixel_format": "Mono16"})
    >>> s["trigger"], s["timeout_ms"], s["buffers"]
    ('software', 2000, 8)
    >>> cam = AravisCamera.from_settings(s, RigContext())
    >>> cam.is_open, cam.describe()["settings"]["pixel_format"]
    (False, 'Mono16')
    """

    driver_name = "aravis"
    summary = "GenICam (GigE Vision, USB3 Vision) cameras through Aravis"
    settings = _SETTINGS
    requires = ("gi",)
    extra = "aravis"

    def __init__(self, device_id: str | None = None, serial: str | None = None,
                 pixel_format: str | None = None, bit_depth: int | None = None,
                 exposure_ms: float = 10.0, gain_db: float | None = None,
                 trigger: str = "software", trigger_source: str | None = None,
                 packet_size: int | None = None, timeout_ms: int = 2000,
                 buffers: int = 8) -> None:
        if pixel_format is not None and pixel_format not in MONO_FORMATS:
            raise ValueError(f"pixel_format must be one of {', '.join(MONO_FORMATS)}, "
                             f"got {pixel_format!r}")
        if int(buffers) < 2:
            raise ValueError(f"buffers must be >= 2, got {buffers!r}")
        if not float(timeout_ms) > 0:
            raise ValueError(f"timeout_ms must be > 0, got {timeout_ms!r}")
        self._camera: Any = None
        self._stream: Any = None
        self._readback_ms: float | None = None
        super().__init__((1, 1), 8 if bit_depth is None else bit_depth, exposure_ms, trigger)
        self._want = {"device_id": device_id, "serial": serial, "pixel_format": pixel_format,
                      "bit_depth": bit_depth, "gain_db": gain_db,
                      "trigger_source": trigger_source, "packet_size": packet_size}
        self.timeout_ms = int(timeout_ms)
        self.buffers = int(buffers)
        self.timeout_s = self.timeout_ms / 1000.0
        self._info: dict = {}
        self._pixel_format = pixel_format or ""
        self._trigger_source = trigger_source or ""
        self._gain: float | None = None
        self._packet_size: int | None = None
        self._last: dict = {}
        self._no_trigger = False
        self._pop_timeout: float | None = None

    # --- declaration ---------------------------------------------------------
    @classmethod
    def availability(cls) -> tuple[bool, str]:
        """``(usable, why)``: PyGObject and Aravis (the wheel or the system typelib) import."""
        ok, why = super().availability()
        if not ok:
            return ok, why
        try:
            A = load_aravis()
        except DeviceError as exc:
            return False, str(exc)
        return True, f"ready (Aravis {A._version} from {_SOURCE})"

    @classmethod
    def detect(cls) -> list[DetectedDevice]:
        """The GenICam cameras Aravis discovers now (id: the serial, else the device id)."""
        found = _device_list(load_aravis())
        return [DetectedDevice(d["serial"] or d["device_id"],
                               f"{d['vendor']} {d['model']}".strip(), dict(d)) for d in found]

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], context: RigContext) -> AravisCamera:
        """Build the (closed) camera from checked rig-file settings."""
        return cls(**settings)

    # --- helpers -------------------------------------------------------------
    @property
    def _name(self) -> str:
        d = self._info
        if d:
            return f"Aravis camera {d['device_id']} (serial {d['serial'] or '?'})"
        w = self._want
        return f"Aravis camera {w['serial'] or w['device_id'] or '(first found)'}"

    @contextmanager
    def _vendor(self, what: str, fix: str = "") -> Iterator[None]:
        """Turn an Aravis (GLib) error into a DeviceError naming the camera and the fix."""
        try:
            yield
        except Exception as exc:
            if _GLIB_ERROR is not None and isinstance(exc, _GLIB_ERROR):
                msg = getattr(exc, "message", str(exc))
                raise DeviceError(f"{self._name}: {what} failed: {msg}"
                                  + (f"; {fix}" if fix else "")) from None
            raise

    def _feature(self, name: str) -> str | None:
        """A GenICam string/enumeration node's value, None where the camera lacks it."""
        dev = self._camera.get_device()
        if dev.get_feature(name) is None:
            return None
        try:
            return dev.get_string_feature_value(name)
        except Exception as exc:
            if _GLIB_ERROR is not None and isinstance(exc, _GLIB_ERROR):
                return None
            raise

    # --- open / close ----------------------------------------------------------
    def _choose(self, found: list[dict]) -> dict:
        serial, dev_id = self._want["serial"], self._want["device_id"]
        if serial is not None:
            hits = [d for d in found if d["serial"] == serial]
            what = f"serial {serial!r}"
        elif dev_id is not None:
            hits = [d for d in found if dev_id in (d["device_id"], d["physical_id"],
                                                  d["address"], d["serial"])]
            what = f"device_id {dev_id!r}"
        else:
            hits, what = found[:1], "any camera"
        if not hits:
            raise DeviceError(f"Aravis found no camera with {what} ({_listing(found)}); check "
                              "the cable, the power and that the camera's IP address is in the "
                              "subnet of a network interface, then set serial or device_id to "
                              "one of those listed (arv-tool-0.8 lists them too)")
        return hits[0]

    def _open(self) -> None:
        A = load_aravis()
        with self._vendor("discovery"):
            found = _device_list(A)
        info = self._choose(found)
        self._info = info
        with self._vendor("opening", "close any other program using it (arv-viewer, a vendor "
                                     "viewer): a GigE camera takes one controller"):
            self._camera = A.Camera.new(info["device_id"])
        try:
            self._configure(A)
        except BaseException:
            self._release()
            raise

    def _configure(self, A: Any) -> None:
        cam = self._camera
        with self._vendor("reading the pixel formats"):
            offered = list(cam.dup_available_pixel_formats_as_strings())
        mono = [f for f in MONO_FORMATS if f in offered]
        fmt = self._want["pixel_format"] or (mono[-1] if mono else None)
        if fmt is None or fmt not in offered:
            usable = ", ".join(mono) or "none: it has no monochrome format fringescan reads"
            raise DeviceError(f"{self._name} does not offer pixel format "
                              f"{fmt or 'Mono8/10/12/16'} (it offers {', '.join(offered)}); set "
                              f"pixel_format to one of {usable}")
        nominal = MONO_FORMATS[fmt][1]
        bits = self._want["bit_depth"] or nominal
        if bits > nominal:
            raise DeviceError(f"{self._name}: bit_depth {bits} exceeds {fmt}'s {nominal} bits; "
                              f"set bit_depth <= {nominal} or a deeper pixel_format")
        with self._vendor(f"setting pixel format {fmt}"):
            cam.set_acquisition_mode(A.AcquisitionMode.CONTINUOUS)
            cam.set_pixel_format_from_string(fmt)
            region = cam.get_region()
        self._pixel_format = fmt
        self._set_format((region.width, region.height), bits)
        self._apply_exposure(self._exposure_ms)
        gain = self._want["gain_db"]
        if gain is not None:
            with self._vendor("reading the gain range"):
                available = cam.is_gain_available()
                lo, hi = cam.get_gain_bounds() if available else (0.0, 0.0)
            if not available:
                raise DeviceError(f"{self._name} has no gain control; leave gain_db out")
            if not lo <= gain <= hi:
                raise DeviceError(f"{self._name}: gain_db {gain:g} is outside the camera's "
                                  f"range [{lo:g}, {hi:g}]")
            with self._vendor("setting the gain"):
                cam.set_gain(float(gain))
        with self._vendor("reading the gain"):
            self._gain = float(cam.get_gain()) if cam.is_gain_available() else None
        if cam.is_gv_device():
            size = self._want["packet_size"]
            with self._vendor("setting the packet size", "lower packet_size (jumbo frames need "
                                                         "an MTU of 9000 on the interface)"):
                if size is None:
                    cam.gv_auto_packet_size()
                else:
                    cam.gv_set_packet_size(int(size))
                self._packet_size = int(cam.gv_get_packet_size())
        self._apply_trigger(self._trigger_mode)
        with self._vendor("creating the stream", "check that no firewall drops the UDP stream "
                                                 "and that the interface's MTU fits packet_size"):
            stream = cam.create_stream(None, None)
            if stream is None:
                raise DeviceError(f"{self._name}: Aravis could not create a stream")
            payload = cam.get_payload()
            for _ in range(self.buffers):
                stream.push_buffer(A.Buffer.new_allocate(payload))
            self._stream = stream
            cam.start_acquisition()

    def _apply_exposure(self, exposure_ms: float) -> None:
        cam = self._camera
        with self._vendor("reading the exposure range"):
            lo, hi = cam.get_exposure_time_bounds()
        us = exposure_ms * 1000.0
        if not lo <= us <= hi:
            raise DeviceError(f"{self._name}: exposure {exposure_ms:g} ms is outside the "
                              f"camera's range [{lo / 1000:g}, {hi / 1000:g}] ms")
        with self._vendor("setting the exposure"):
            cam.set_exposure_time(us)
            self._readback_ms = float(cam.get_exposure_time()) / 1000.0
        self._exposure_ms = self._readback_ms

    def _apply_trigger(self, mode: str) -> None:
        cam = self._camera
        with self._vendor("setting the trigger"):
            if mode == "free-run":
                cam.clear_triggers()
                self._trigger_source = ""
                return
            if mode == "software":
                if not cam.is_software_trigger_supported():
                    raise DeviceError(f"{self._name} has no software trigger; use trigger "
                                      "hardware or free-run")
                source = "Software"
            else:
                source = self._want["trigger_source"] or "Line1"
                lines = [s for s in cam.dup_available_trigger_sources() if s != "Software"]
                if source not in lines:
                    raise DeviceError(f"{self._name} has no trigger source {source!r}; set "
                                      f"trigger_source to one of {', '.join(lines) or 'none'}")
            cam.set_trigger(source)
        self._trigger_source = source

    def _release(self) -> None:
        cam, self._camera, self._stream = self._camera, None, None
        if cam is not None:
            try:
                cam.stop_acquisition()
            except Exception:  # noqa: BLE001 - the camera may be gone already; we are closing
                pass
        # Dropping the last references disposes the stream thread and releases control.
        del cam

    def _close(self) -> None:
        self._release()

    # --- settings while open --------------------------------------------------
    @property
    def exposure_ms(self) -> float:
        """Exposure time in ms; once open, the value the camera reports back."""
        return self._exposure_ms

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        Camera.exposure_ms.fset(self, value)  # type: ignore[attr-defined]
        if self._camera is not None and self._readback_ms is not None:
            self._exposure_ms = self._readback_ms

    def _set_exposure(self, exposure_ms: float) -> None:
        if self._camera is not None:
            self._apply_exposure(exposure_ms)

    @property
    def trigger_mode(self) -> str:
        """``"software"``, ``"hardware"`` or ``"free-run"``; setting it reconfigures the camera."""
        return self._trigger_mode

    @trigger_mode.setter
    def trigger_mode(self, mode: str) -> None:
        Camera.trigger_mode.fset(self, mode)  # type: ignore[attr-defined]
        if self._camera is not None:
            with self._vendor("stopping acquisition"):
                self._camera.stop_acquisition()
            self._apply_trigger(mode)
            self.flush()
            with self._vendor("starting acquisition"):
                self._camera.start_acquisition()

    # --- frames --------------------------------------------------------------
    def software_trigger(self) -> None:
        """Send one ``TriggerSoftware`` (trigger mode ``software``); pop it with :meth:`pop_frame`.

        Raises
        ------
        DeviceError
            If the camera is not open, not in software trigger mode, or refuses.
        """
        self._require_open()
        if self._trigger_mode != "software":
            raise DeviceError(f"{self._name} is in {self._trigger_mode} trigger mode; set "
                              "trigger_mode = 'software' to trigger it from the computer")
        with self._vendor("sending the software trigger"):
            self._camera.software_trigger()

    def flush(self) -> int:
        """Hand every frame waiting in the stream back to it, unread; returns how many."""
        if self._stream is None:
            return 0
        n = 0
        while True:
            buf = self._stream.try_pop_buffer()
            if buf is None:
                return n
            self._stream.push_buffer(buf)
            n += 1

    def pop_frame(self, timeout_ms: float | None = None,
                  metadata: Mapping[str, Any] | None = None):
        """The next frame the camera delivered, without triggering or flushing.

        Parameters
        ----------
        timeout_ms : float, optional
            Longest wait (default ``timeout_ms`` + exposure).
        metadata : mapping, optional
            As :meth:`grab`.

        Raises
        ------
        DeviceTimeout
            If no frame arrives in time.
        """
        self._no_trigger, self._pop_timeout = True, timeout_ms
        try:
            return self.grab(metadata)
        finally:
            self._no_trigger, self._pop_timeout = False, None

    def _pop(self, timeout_ms: float, not_before_ns: int = 0) -> np.ndarray:
        deadline = time.monotonic() + timeout_ms / 1000.0
        while True:
            left_us = int(max(0.0, deadline - time.monotonic()) * 1e6)
            buf = self._stream.timeout_pop_buffer(left_us) if left_us > 0 else None
            if buf is None:
                how = {"software": "the camera ignored the software trigger (check that "
                                   "TriggerMode took, and raise timeout_ms for long readouts)",
                       "hardware": f"check the trigger wiring to {self._trigger_source} and "
                                   "that the projector sends its trigger pulse",
                       "free-run": "the camera is not streaming (check the network and "
                                   "packet_size)"}[self._trigger_mode]
                raise DeviceTimeout(f"{self._name}: no frame within {timeout_ms:g} ms; {how}")
            try:
                if buf.get_system_timestamp() < not_before_ns:
                    continue
                status = buf.get_status()
                if status != load_aravis().BufferStatus.SUCCESS:
                    raise DeviceError(
                        f"{self._name}: frame {buf.get_frame_id()} arrived incomplete "
                        f"({status.value_nick}); lower packet_size, use a dedicated network "
                        "interface with jumbo frames, or raise the socket buffer size")
                w, h = self._resolution
                image = image_from_buffer(buf, w, h, self._pixel_format)
                self._last = {"frame_id": int(buf.get_frame_id()),
                              "device_timestamp_ns": int(buf.get_timestamp()),
                              "system_timestamp_ns": int(buf.get_system_timestamp())}
                return image
            finally:
                self._stream.push_buffer(buf)

    def _grab_image(self) -> np.ndarray:
        wait_ms = self.timeout_ms + self._exposure_ms
        if self._no_trigger:
            return self._pop(wait_ms if self._pop_timeout is None else float(self._pop_timeout))
        if self._trigger_mode == "software":
            self.flush()
            self.software_trigger()
            return self._pop(wait_ms)
        if self._trigger_mode == "hardware":
            return self._pop(wait_ms)
        self.flush()
        # A frame whose first packet came in under one exposure after the flush was
        # (partly) exposed before it: skip it.
        start = time.time_ns() + int(self._exposure_ms * 1e6)
        return self._pop(wait_ms + self._exposure_ms, not_before_ns=start)

    def _frame_metadata(self) -> dict:
        return dict(self._last, pixel_format=self._pixel_format)

    def describe(self) -> dict:
        """Driver, vendor, model, serial, firmware (where the nodes exist) and settings in force.

        Before :meth:`open` it holds the requested settings only.
        """
        out: dict[str, Any] = {"driver": self.driver_name}
        if self._camera is not None:
            info = self._info
            nodes = {"vendor": "DeviceVendorName", "model": "DeviceModelName",
                     "serial": "DeviceSerialNumber", "firmware": "DeviceFirmwareVersion",
                     "device_version": "DeviceVersion"}
            for key, node in nodes.items():
                value = self._feature(node)
                if value:
                    out[key] = value
            out.setdefault("vendor", info["vendor"])
            out.setdefault("model", info["model"])
            out.setdefault("serial", info["serial"])
            out.update(device_id=info["device_id"], address=info["address"],
                       protocol=info["protocol"], resolution=list(self._resolution))
        out["settings"] = {
            "device_id": self._want["device_id"], "serial": self._want["serial"],
            "pixel_format": self._pixel_format or self._want["pixel_format"],
            "bit_depth": self._bit_depth if self._camera is not None else self._want["bit_depth"],
            "exposure_ms": self._exposure_ms,
            "gain_db": self._gain if self._camera is not None else self._want["gain_db"],
            "trigger": self._trigger_mode,
            "trigger_source": self._trigger_source or self._want["trigger_source"],
            "packet_size": self._packet_size or self._want["packet_size"],
            "timeout_ms": self.timeout_ms, "buffers": self.buffers}
        return out
