"""Small device interfaces that real hardware and the virtual rig implement.

A :class:`Camera` grabs :class:`Frame` objects, a :class:`Projector` shows
patterns (float images in [0, 1]), a :class:`Turntable` turns the object about
a known axis. The base classes hold the state and validate every argument; a
driver implements only the few ``_open``/``_close``/``_grab_image``/``_show``/
``_rotate_to`` hooks. Every device is a context manager (``with cam: ...``).

Conventions (``docs/CONVENTIONS.md``): images are ``(H, W)``, resolutions are
``(width, height)``, lengths are millimetres in the camera (world) frame,
angles are degrees only where the name says ``_deg``.
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DeviceError",
    "DeviceTimeout",
    "Frame",
    "Setting",
    "DetectedDevice",
    "RigContext",
    "Device",
    "Camera",
    "Projector",
    "Turntable",
    "TRIGGER_MODES",
]

TRIGGER_MODES = ("software", "hardware", "free-run")


class DeviceError(RuntimeError):
    """A device is in the wrong state (not open, closed) or failed."""


class DeviceTimeout(DeviceError):
    """A device did not answer within its timeout (a frame, a move, a presentation)."""


_SETTING_TYPES = ("int", "float", "str", "bool", "choice")


@dataclass(frozen=True)
class Setting:
    """A declared driver setting (the way a node declares a ``Param``).

    Parameters
    ----------
    name : str
        Key in the rig file (``exposure_ms``, ``serial``, ``port``).
    type : {"int", "float", "str", "bool", "choice"}
    default : Any
        Value when the rig file leaves it out; ``None`` means "automatic"
        (the driver decides, e.g. the first camera found).
    range : (lo, hi), optional
        Inclusive bounds of an ``int``/``float``.
    unit : str
        ``"ms"``, ``"dB"``, ``"deg"``, ``"steps/deg"``, ... (``""`` for none).
    choices : tuple of str
        Allowed values of a ``choice``.
    description : str
        One line for ``fringescan devices --settings`` and the window's tooltips.

    Examples
    --------
    >>> s = Setting("exposure_ms", "float", 10.0, range=(0.01, 10000.0), unit="ms")
    >>> s.check(20)
    20.0
    >>> s.check(-1)
    Traceback (most recent call last):
    ...
    ValueError: setting 'exposure_ms' must lie in [0.01, 10000.0] ms, got -1
    """

    name: str
    type: str
    default: Any = None
    range: tuple[float, float] | None = None
    unit: str = ""
    choices: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        if self.type not in _SETTING_TYPES:
            raise ValueError(f"setting {self.name!r}: type must be one of {_SETTING_TYPES}")
        if self.type == "choice" and not self.choices:
            raise ValueError(f"setting {self.name!r}: a choice needs choices")
        if self.default is not None:
            self.check(self.default)

    def check(self, value: Any) -> Any:
        """``value`` converted to the declared type; ``ValueError`` naming the setting."""
        n, t = self.name, self.type
        if value is None:
            return None
        if t == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"setting {n!r} must be true or false, got {value!r}")
            return bool(value)
        if t == "str":
            if not isinstance(value, (str, int)) or isinstance(value, bool):
                raise ValueError(f"setting {n!r} must be text, got {value!r}")
            return str(value)
        if t == "choice":
            if str(value) not in self.choices:
                raise ValueError(f"setting {n!r} must be one of {', '.join(self.choices)}, "
                                 f"got {value!r}")
            return str(value)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise ValueError(f"setting {n!r} must be a number, got {value!r}")
        if t == "int":
            if float(value) != int(value):
                raise ValueError(f"setting {n!r} must be a whole number, got {value!r}")
            v: float = int(value)
        else:
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"setting {n!r} must be finite, got {value!r}")
        if self.range is not None and not (self.range[0] <= v <= self.range[1]):
            unit = f" {self.unit}" if self.unit else ""
            raise ValueError(f"setting {n!r} must lie in [{self.range[0]}, {self.range[1]}]"
                             f"{unit}, got {value!r}")
        return v

    def describe(self) -> str:
        """One line: name, type, unit, range or choices, default."""
        bits = [self.type]
        if self.unit:
            bits.append(self.unit)
        if self.range is not None:
            bits.append(f"{self.range[0]:g}..{self.range[1]:g}")
        if self.choices:
            bits.append("|".join(self.choices))
        default = "auto" if self.default is None else repr(self.default)
        return f"{self.name} ({', '.join(bits)}; default {default}): {self.description}"


@dataclass(frozen=True)
class DetectedDevice:
    """A device a driver can see now (``fringescan devices``).

    Attributes
    ----------
    id : str
        What to put in the rig file to select it (a serial number, a screen
        index, a port, a USB bus address).
    description : str
        Model and vendor in words.
    details : dict
        Anything else worth showing (resolution, firmware, interface).
    """

    id: str
    description: str
    details: dict = field(default_factory=dict)


@dataclass
class RigContext:
    """What a driver may need from the rest of the rig when it is built.

    Attributes
    ----------
    scene : object or None
        A :class:`~fringescan.devices.virtual.VirtualRig` when the rig file has a
        ``scene`` section: the virtual devices render it, and camera emulators
        (pylon's) are fed the frames it renders, so an emulated rig has a truth.
    camera, projector, turntable : Device or None
        The devices built so far (a camera driver is built after the projector
        and the turntable, so it can see what they show and where they are).
    base_dir : pathlib.Path or None
        Folder of the rig file (relative paths in settings are resolved from it).
    prompt : callable or None
        ``prompt(current_deg, target_deg) -> bool`` for a manual turntable (the
        terminal's by default; the window passes a dialog).
    """

    scene: Any = None
    camera: Any = None
    projector: Any = None
    turntable: Any = None
    base_dir: Any = None
    prompt: Any = None


@dataclass
class Frame:
    """One camera image and what is known about how it was taken.

    Parameters
    ----------
    image : (H, W) ndarray of uint8 or uint16
        Raw camera codes (``bit_depth`` significant bits, not rescaled).
    metadata : dict
        At least ``exposure_ms``, ``bit_depth``, ``timestamp`` (``time.time()``),
        ``frame_index`` and, where a projector is involved, ``pattern`` (the
        metadata passed to :meth:`Projector.show`).

    Raises
    ------
    ValueError
        If ``image`` is not a 2-D uint8/uint16 array.

    Examples
    --------
    >>> f = Frame(np.zeros((2, 3), np.uint16), {"exposure_ms": 10.0})
    >>> f.shape
    (2, 3)
    """

    image: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.image = np.asarray(self.image)
        if self.image.ndim != 2:
            raise ValueError(f"Frame.image must be 2-D (H, W), got shape {self.image.shape}")
        if self.image.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"Frame.image must be uint8 or uint16, got {self.image.dtype}")
        self.metadata = dict(self.metadata)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the image."""
        return self.image.shape  # type: ignore[return-value]


def _check_resolution(resolution: tuple[int, int]) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in resolution)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"resolution must be (width, height), got {resolution!r}") from exc
    if w <= 0 or h <= 0:
        raise ValueError(f"resolution must be positive (width, height), got {resolution!r}")
    return w, h


def _check_bits(bit_depth: int) -> int:
    b = int(bit_depth)
    if b != bit_depth or not 1 <= b <= 16:
        raise ValueError(f"bit_depth must be an integer in 1..16, got {bit_depth!r}")
    return b


class Device(abc.ABC):
    """Open/close state shared by every device; a context manager.

    Subclasses implement :meth:`_open` and :meth:`_close`. Opening an open
    device and closing a closed one are no-ops.
    """

    kind = "device"
    #: Name of the driver in rig files and ``fringescan devices`` (``"basler"``).
    driver_name: str = ""
    #: One line on what the driver drives.
    summary: str = ""
    #: Declared settings (rig-file keys), checked by :meth:`check_settings`.
    settings: tuple[Setting, ...] = ()
    #: Import names of the libraries the driver needs (imported inside the driver only).
    requires: tuple[str, ...] = ()
    #: The ``pip install 'fringescan[EXTRA]'`` extra that installs them.
    extra: str = ""

    def __init__(self) -> None:
        self._is_open = False

    # --- declaration ---------------------------------------------------------
    @classmethod
    def availability(cls) -> tuple[bool, str]:
        """``(usable, why)``: whether the driver's libraries import here.

        A library that raises anything at import (even ``SystemExit``) makes the
        driver unavailable, never the program fail.
        """
        import importlib

        for mod in cls.requires:
            try:
                importlib.import_module(mod)
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - a vendor SDK may raise anything
                hint = f": pip install 'fringescan[{cls.extra}]'" if cls.extra else ""
                if isinstance(exc, ModuleNotFoundError):
                    return False, f"{mod} is not installed{hint}"
                return False, f"{mod} fails to import ({type(exc).__name__}: {exc}){hint}"
        return True, "ready"

    @classmethod
    def detect(cls) -> list[DetectedDevice]:
        """The devices of this driver that are connected now (default: none known)."""
        return []

    @classmethod
    def check_settings(cls, settings: Mapping[str, Any] | None) -> dict:
        """Rig-file settings checked against :attr:`settings`, defaults filled in.

        Raises
        ------
        ValueError
            An unknown key (naming the known ones) or a value of the wrong type
            or outside its range.
        """
        given = dict(settings or {})
        known = {s.name: s for s in cls.settings}
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ValueError(f"{cls.kind} driver '{cls.driver_name}' has no setting "
                             f"{', '.join(repr(u) for u in unknown)} (its settings: "
                             f"{', '.join(known) or 'none'})")
        return {name: s.check(given.get(name, s.default)) for name, s in known.items()}

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], context: RigContext):
        """Build the device from checked rig-file settings (default: ``cls(**settings)``)."""
        return cls(**settings)

    def describe(self) -> dict:
        """What the manifest records of this device: driver, model, serial, settings."""
        return {"driver": self.driver_name or type(self).__name__}

    @property
    def is_open(self) -> bool:
        """Whether :meth:`open` succeeded and :meth:`close` was not called since."""
        return self._is_open

    def open(self) -> None:
        """Connect to the device (no-op when already open)."""
        if not self._is_open:
            self._open()
            self._is_open = True

    def close(self) -> None:
        """Release the device (no-op when already closed)."""
        if self._is_open:
            try:
                self._close()
            finally:
                self._is_open = False

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._is_open:
            raise DeviceError(
                f"{self.kind} is not open (call open() or use it as a context manager)")

    @abc.abstractmethod
    def _open(self) -> None:
        """Driver hook: connect."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Driver hook: disconnect."""


class Camera(Device):
    """A monochrome camera.

    Parameters
    ----------
    resolution : (int, int)
        ``(width, height)`` in pixels.
    bit_depth : int
        Significant bits per pixel (1..16); images are uint8 up to 8 bits, else uint16.
    exposure_ms : float
        Initial exposure time in milliseconds (> 0).
    trigger_mode : {"software", "hardware", "free-run"}

    Notes
    -----
    A driver implements ``_open``, ``_close`` and ``_grab_image() -> (H, W)``
    array; :meth:`grab` checks the state and the image and adds the metadata.

    Examples
    --------
    >>> class Dummy(Camera):
    ...     def _open(self): pass
    ...     def _close(self): pass
    ...     def _grab_image(self): return np.zeros((4, 6), np.uint16)
    >>> with Dummy((6, 4), 12) as cam:
    ...     frame = cam.grab({"note": "dark"})
    >>> frame.metadata["frame_index"], frame.metadata["bit_depth"], frame.metadata["note"]
    (0, 12, 'dark')
    """

    kind = "camera"

    def __init__(self, resolution: tuple[int, int], bit_depth: int, exposure_ms: float = 10.0,
                 trigger_mode: str = "software") -> None:
        super().__init__()
        self._resolution = _check_resolution(resolution)
        self._bit_depth = _check_bits(bit_depth)
        self._exposure_ms = 1.0
        self.exposure_ms = exposure_ms
        self._trigger_mode = "software"
        self.trigger_mode = trigger_mode
        self._frame_index = 0
        #: Longest wait for one frame, seconds (drivers pass it to their SDK).
        self.timeout_s = 5.0

    @property
    def resolution(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self._resolution

    @property
    def bit_depth(self) -> int:
        """Significant bits per pixel; the maximum code is ``2**bit_depth - 1``."""
        return self._bit_depth

    @property
    def max_code(self) -> int:
        """Largest pixel value, ``2**bit_depth - 1``."""
        return (1 << self._bit_depth) - 1

    @property
    def exposure_ms(self) -> float:
        """Exposure time in milliseconds (setter: finite and > 0)."""
        return self._exposure_ms

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        v = float(value)
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"exposure_ms must be finite and > 0, got {value!r}")
        self._set_exposure(v)
        self._exposure_ms = v

    @property
    def trigger_mode(self) -> str:
        """One of ``"software"``, ``"hardware"``, ``"free-run"``."""
        return self._trigger_mode

    @trigger_mode.setter
    def trigger_mode(self, mode: str) -> None:
        if mode not in TRIGGER_MODES:
            raise ValueError(f"trigger_mode must be one of {TRIGGER_MODES}, got {mode!r}")
        self._trigger_mode = mode

    def _set_exposure(self, exposure_ms: float) -> None:
        """Driver hook: apply a validated exposure (default: nothing to do)."""

    def _set_format(self, resolution: tuple[int, int], bit_depth: int) -> None:
        """For drivers: the image size and significant bits read from the device at open."""
        self._resolution = _check_resolution(resolution)
        self._bit_depth = _check_bits(bit_depth)

    def flush(self) -> int:
        """Drop frames the camera or its driver buffered (returns how many; default 0).

        The capture loop calls it after a new pattern is presented, so a camera
        without a trigger never hands over a frame exposed on the previous one.
        """
        return 0

    def _frame_metadata(self) -> dict:
        """Driver hook: extra metadata for the next frame (default: none)."""
        return {}

    @abc.abstractmethod
    def _grab_image(self) -> np.ndarray:
        """Driver hook: take one image ``(H, W)`` uint8/uint16."""

    def grab(self, metadata: Mapping[str, Any] | None = None) -> Frame:
        """Take one frame.

        Parameters
        ----------
        metadata : mapping, optional
            Extra entries merged into the frame's metadata (they override nothing
            the camera sets: ``exposure_ms``, ``bit_depth``, ``timestamp``,
            ``frame_index`` win).

        Returns
        -------
        Frame

        Raises
        ------
        DeviceError
            If the camera is not open, or the driver returned a wrong image.
        """
        self._require_open()
        timestamp = time.time()
        image = np.asarray(self._grab_image())
        w, h = self._resolution
        if image.shape != (h, w):
            raise DeviceError(f"camera returned an image of shape {image.shape}, expected {(h, w)}")
        if image.dtype not in (np.uint8, np.uint16):
            raise DeviceError(f"camera returned dtype {image.dtype}, expected uint8 or uint16")
        md = dict(metadata or {})
        md.update(self._frame_metadata())
        md.update(exposure_ms=self._exposure_ms, bit_depth=self._bit_depth, timestamp=timestamp,
                  frame_index=self._frame_index, trigger_mode=self._trigger_mode)
        self._frame_index += 1
        return Frame(image, md)


class Projector(Device):
    """A projector showing float patterns in [0, 1].

    Parameters
    ----------
    resolution : (int, int)
        ``(width, height)`` in pixels, e.g. ``(1920, 1080)`` for the thesis's DMD.
    bit_depth : int
        Gray-level bits the projector reproduces (1..16).

    Notes
    -----
    A driver implements ``_open``, ``_close`` and ``_show(pattern)``, where the
    pattern is already validated (float64, shape ``(H, W)``, finite, in [0, 1]).

    Examples
    --------
    >>> class Dummy(Projector):
    ...     def _open(self): pass
    ...     def _close(self): pass
    ...     def _show(self, pattern): pass
    >>> with Dummy((4, 2), 8) as proj:
    ...     shown = [k for k in proj.show_sequence(np.zeros((3, 2, 4)))]
    >>> shown, proj.current_metadata["sequence_index"]
    ([0, 1, 2], 2)
    """

    kind = "projector"

    def __init__(self, resolution: tuple[int, int], bit_depth: int = 8) -> None:
        super().__init__()
        self._resolution = _check_resolution(resolution)
        self._bit_depth = _check_bits(bit_depth)
        self._current: np.ndarray | None = None
        self._current_metadata: dict = {}
        #: ``time.time()`` when the current pattern was reported on screen.
        self.presented_at: float | None = None
        #: Time from "presented" to light that is steady on the object (ms): a display's
        #: pipeline, a DMD's sequence start. The capture loop waits it after each show.
        self.latency_ms = 0.0

    @property
    def resolution(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self._resolution

    @property
    def bit_depth(self) -> int:
        """Gray-level bits per pixel."""
        return self._bit_depth

    @property
    def current_pattern(self) -> np.ndarray | None:
        """The pattern shown now (float64 ``(H, W)``, read-only), ``None`` before any."""
        return self._current

    @property
    def current_metadata(self) -> dict:
        """The metadata passed with the current pattern (a copy)."""
        return dict(self._current_metadata)

    def _validate(self, pattern: np.ndarray) -> np.ndarray:
        p = np.asarray(pattern)
        w, h = self._resolution
        if p.shape != (h, w):
            raise ValueError(f"pattern must have shape (H, W) = {(h, w)}, got {p.shape}")
        if not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)
                or p.dtype == bool):
            raise ValueError(f"pattern must be a real array, got dtype {p.dtype}")
        # No copy of a float64 pattern, and one min and one max pass: NaN propagates through
        # both and inf is out of range, so no separate isfinite pass (38 -> ~4 ms at 1080p).
        p = p.astype(np.float64, copy=False).view()
        lo, hi = float(p.min()), float(p.max())
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError("pattern contains NaN or inf")
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"pattern values must lie in [0, 1], got [{lo}, {hi}]")
        p.setflags(write=False)  # read-only view; the caller's array keeps its flags
        return p

    def show(self, pattern: np.ndarray, metadata: Mapping[str, Any] | None = None) -> None:
        """Display one pattern.

        Parameters
        ----------
        pattern : (H, W) array in [0, 1]
            Relative intensity (0 black, 1 full white) per projector pixel.
        metadata : mapping, optional
            What the pattern is (period, shift, ...); frames grabbed while it is
            shown carry it as ``metadata["pattern"]`` (virtual rig).

        Raises
        ------
        DeviceError
            If the projector is not open.
        ValueError
            If the shape is not ``(H, W)`` or the values are not finite in [0, 1].
        """
        self._require_open()
        p = self._validate(pattern)
        presented = self._show(p)
        self.presented_at = float(presented) if presented is not None else time.time()
        self._current = p
        self._current_metadata = dict(metadata or {})

    def show_sequence(self, patterns: Iterable[np.ndarray],
                      metadata: Iterable[Mapping[str, Any]] | None = None) -> Iterator[int]:
        """Show patterns one after the other, yielding after each is displayed.

        Parameters
        ----------
        patterns : (n, H, W) array or iterable of (H, W) arrays
        metadata : iterable of mappings, optional
            One per pattern; ``sequence_index`` is added to each.

        Yields
        ------
        int
            The index of the pattern now shown (grab a frame, then continue).

        Raises
        ------
        DeviceError, ValueError
            As :meth:`show`; raised when the offending pattern is reached.
        """
        self._require_open()
        mds = iter(metadata) if metadata is not None else None
        for k, pattern in enumerate(patterns):
            md = dict(next(mds)) if mds is not None else {}
            md["sequence_index"] = k
            self.show(pattern, md)
            yield k

    @abc.abstractmethod
    def _show(self, pattern: np.ndarray) -> float | None:
        """Driver hook: display a validated pattern and return once it is on screen.

        Returns the ``time.time()`` at which it was presented, if the device
        reports it (else ``None``: the return time is taken).
        """


class Turntable(Device):
    """A rotation stage turning the object about a fixed axis.

    Parameters
    ----------
    axis_point : (3,) array
        A point of the rotation axis in the camera (world) frame, mm.
    axis_direction : (3,) array
        Direction of the axis (normalised here); positive angles turn
        counter-clockwise seen from the tip of this vector (right-hand rule).

    Notes
    -----
    A driver implements ``_open``, ``_close`` and ``_rotate_to(angle_deg)``.

    Examples
    --------
    >>> class Dummy(Turntable):
    ...     def _open(self): pass
    ...     def _close(self): pass
    ...     def _rotate_to(self, angle_deg): pass
    >>> with Dummy([0, 0, 1100], [0, -2, 0]) as tt:
    ...     tt.rotate_to(30)
    >>> tt.angle_deg, tt.axis_direction.tolist()
    (30.0, [0.0, -1.0, 0.0])
    """

    kind = "turntable"

    def __init__(self, axis_point: np.ndarray, axis_direction: np.ndarray) -> None:
        super().__init__()
        p = np.asarray(axis_point, dtype=np.float64).reshape(-1)
        d = np.asarray(axis_direction, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or d.shape != (3,):
            raise ValueError(
                f"axis_point and axis_direction must be (3,), got {p.shape}, {d.shape}")
        n = np.linalg.norm(d)
        if not (np.all(np.isfinite(p)) and np.isfinite(n) and n > 0):
            raise ValueError("axis_point must be finite and axis_direction finite and non-zero")
        self._axis_point = p
        self._axis_direction = d / n
        self._angle_deg = 0.0

    @property
    def angle_deg(self) -> float:
        """Current angle in degrees."""
        return self._angle_deg

    @property
    def axis_point(self) -> np.ndarray:
        """(3,) point of the axis, camera frame, mm (a copy)."""
        return self._axis_point.copy()

    @property
    def axis_direction(self) -> np.ndarray:
        """(3,) unit axis direction, camera frame (a copy)."""
        return self._axis_direction.copy()

    @property
    def is_virtual(self) -> bool:
        """Whether this is a simulated stage."""
        return False

    def rotate_to(self, angle_deg: float) -> None:
        """Turn to an absolute angle (degrees; blocks until there).

        Raises
        ------
        DeviceError
            If the turntable is not open.
        ValueError
            If the angle is not finite.
        """
        self._require_open()
        a = float(angle_deg)
        if not math.isfinite(a):
            raise ValueError(f"angle_deg must be finite, got {angle_deg!r}")
        self._rotate_to(a)
        self._angle_deg = a

    def rotate_by(self, delta_deg: float) -> None:
        """Turn by ``delta_deg`` degrees from the current angle."""
        self.rotate_to(self._angle_deg + float(delta_deg))

    def home(self) -> None:
        """Find the stage's reference position and call it 0 degrees (default: the
        current position is 0)."""
        self._require_open()
        self._home()
        self._angle_deg = 0.0

    def _home(self) -> None:
        """Driver hook: run the homing cycle (default: nothing to do)."""

    @abc.abstractmethod
    def _rotate_to(self, angle_deg: float) -> None:
        """Driver hook: move to a validated angle."""
