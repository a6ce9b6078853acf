"""Device-driver discovery through the ``fringescan.devices`` entry-point group.

Drivers are found the way processing nodes are (:mod:`fringescan.plugins.registry`).
A distribution declares, in its packaging metadata::

    [project.entry-points."fringescan.devices"]
    mycam = "my_package.camera:MyCamera"

The value resolves to a :class:`~fringescan.devices.base.Camera`,
:class:`~fringescan.devices.base.Projector` or
:class:`~fringescan.devices.base.Turntable` subclass with a ``driver_name``
(or a list of them). The built-in drivers (virtual rig, Basler, Aravis,
OpenCV, screen, LightCrafter 4500, GRBL, manual) use the same group, so
they are ordinary plugins. A driver module imports its vendor library only
inside its methods; a module that fails to import, whatever it raises
(``SystemExit`` included), is recorded in :attr:`DeviceRegistry.errors` and
skipped, never fatal.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

from fringescan.devices.base import Camera, DetectedDevice, Device, Projector, Turntable

__all__ = ["GROUP", "KINDS", "DeviceRegistry", "DriverStatus", "discover_drivers",
           "default_drivers"]

GROUP = "fringescan.devices"
KINDS = ("camera", "projector", "turntable")
log = logging.getLogger("fringescan.devices")
_BASES = {"camera": Camera, "projector": Projector, "turntable": Turntable}


@dataclass
class DriverStatus:
    """What ``fringescan devices`` prints for one driver."""

    kind: str
    name: str
    summary: str
    available: bool
    why: str
    devices: list[DetectedDevice] = field(default_factory=list)
    detect_error: str = ""
    origin: str = ""


class DeviceRegistry:
    """Driver classes by ``(kind, name)``, with the problems met while loading them.

    Examples
    --------
    >>> from fringescan.devices.manual import ManualTurntable
    >>> reg = DeviceRegistry()
    >>> reg.register(ManualTurntable, "builtin")
    True
    >>> reg.get("turntable", "manual") is ManualTurntable
    True
    >>> reg.get("camera", "manual")
    Traceback (most recent call last):
    ...
    KeyError: "no camera driver 'manual'; camera drivers: none"
    """

    def __init__(self) -> None:
        self._drivers: dict[tuple[str, str], type[Device]] = {}
        self._origins: dict[tuple[str, str], str] = {}
        self.errors: list[tuple[str, str]] = []

    def _error(self, origin: str, message: str) -> None:
        # Commands list these themselves (`fringescan devices`); a log line is for debugging.
        log.info("fringescan device plugin %r skipped: %s", origin, message)
        self.errors.append((origin, message))

    def register(self, cls: Any, origin: str = "") -> bool:
        """Add a driver class; False (and an error recorded) if it is refused."""
        origin = origin or getattr(cls, "__module__", "") or repr(cls)
        kind = next((k for k, b in _BASES.items()
                     if isinstance(cls, type) and issubclass(cls, b) and cls is not b), None)
        if kind is None:
            self._error(origin, f"{cls!r} is not a Camera, Projector or Turntable subclass")
            return False
        name = getattr(cls, "driver_name", "")
        if not name or not isinstance(name, str):
            self._error(origin, f"{cls.__name__} declares no driver_name")
            return False
        key = (kind, name)
        if key in self._drivers:
            if self._drivers[key] is cls:
                return True
            self._error(origin, f"duplicate {kind} driver {name!r} (already provided by "
                                f"{self._origins[key]!r}); the first one is kept")
            return False
        self._drivers[key] = cls
        self._origins[key] = origin
        return True

    def load_entry_point(self, ep: Any) -> int:
        """Load one entry point and register what it provides; returns how many drivers."""
        name = getattr(ep, "name", repr(ep))
        try:
            obj = ep.load()
        except BaseException as exc:  # noqa: BLE001 - even SystemExit/KeyboardInterrupt
            # raised by a plugin's import is that plugin's failure, never the program's
            self._error(name, f"{type(exc).__name__} at import: {exc}")
            return 0
        items = obj if isinstance(obj, (list, tuple)) else [obj]
        return sum(self.register(item, origin=name) for item in items)

    def get(self, kind: str, name: str) -> type[Device]:
        """The driver class (KeyError naming the drivers of that kind)."""
        try:
            return self._drivers[(kind, name)]
        except KeyError:
            known = ", ".join(self.names(kind)) or "none"
            raise KeyError(f"no {kind} driver {name!r}; {kind} drivers: {known}") from None

    def names(self, kind: str) -> list[str]:
        """Driver names of one kind, in registration order."""
        return [n for k, n in self._drivers if k == kind]

    def origin(self, kind: str, name: str) -> str:
        """The entry point that provided the driver."""
        self.get(kind, name)
        return self._origins[(kind, name)]

    def __len__(self) -> int:
        return len(self._drivers)

    def status(self, detect: bool = True) -> list[DriverStatus]:
        """Every driver, whether its library imports, and (``detect``) what it sees now.

        A driver whose detection raises is listed with the error, never fatal.
        """
        out = []
        for (kind, name), cls in self._drivers.items():
            try:
                ok, why = cls.availability()
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001
                ok, why = False, f"availability check failed: {type(exc).__name__}: {exc}"
            st = DriverStatus(kind, name, cls.summary, ok, why, origin=self._origins[(kind, name)])
            if ok and detect:
                try:
                    st.devices = list(cls.detect())
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:  # noqa: BLE001
                    st.detect_error = f"{type(exc).__name__}: {exc}"
            out.append(st)
        return out


def discover_drivers(group: str = GROUP) -> DeviceRegistry:
    """A new :class:`DeviceRegistry` filled from every entry point of ``group``.

    Examples
    --------
    >>> reg = discover_drivers()
    >>> "virtual" in reg.names("camera") and "manual" in reg.names("turntable")
    True
    """
    reg = DeviceRegistry()
    try:
        eps = metadata.entry_points(group=group)
    except Exception as exc:  # broken metadata of some distribution
        reg._error(group, f"cannot list entry points: {type(exc).__name__}: {exc}")
        return reg
    # Built-ins first: a third-party driver cannot replace one by sorting earlier.
    for ep in sorted(eps, key=lambda e: (not e.value.startswith("fringescan."), e.name)):
        reg.load_entry_point(ep)
    return reg


@functools.lru_cache(maxsize=1)
def default_drivers() -> DeviceRegistry:
    """The registry discovered once per process (``default_drivers.cache_clear()`` resets)."""
    return discover_drivers()
