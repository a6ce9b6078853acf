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
    "Frame",
    "Device",
    "Camera",
    "Projector",
    "Turntable",
    "TRIGGER_MODES",
]

TRIGGER_MODES = ("software", "hardware", "free-run")


class DeviceError(RuntimeError):
    """A device is in the wrong state (not open, closed) or failed."""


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

    def __init__(self) -> None:
        self._is_open = False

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
        p = p.astype(np.float64)
        if not np.all(np.isfinite(p)):
            raise ValueError("pattern contains NaN or inf")
        if p.min() < 0.0 or p.max() > 1.0:
            raise ValueError(f"pattern values must lie in [0, 1], got [{p.min()}, {p.max()}]")
        p.setflags(write=False)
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
        self._show(p)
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
    def _show(self, pattern: np.ndarray) -> None:
        """Driver hook: display a validated pattern."""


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

    @abc.abstractmethod
    def _rotate_to(self, angle_deg: float) -> None:
        """Driver hook: move to a validated angle."""
