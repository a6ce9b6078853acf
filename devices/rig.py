"""The rig file: which camera, projector and turntable drivers, their settings, the calibration.

A rig file (YAML or JSON, ``*.yml``/``*.yaml``/``*.json``) describes one
instrument::

    format: fringescan-rig
    version: 1
    name: bench rig, room 2
    camera:                      # one of `fringescan devices` cameras
      driver: basler
      serial: "40123456"
      pixel_format: Mono12
      exposure_ms: 20
    projector:
      driver: screen
      screen: 1
      latency_ms: 50
    turntable:                   # optional (no turntable: one view)
      driver: grbl-serial
      port: /dev/ttyUSB0
      units_per_degree: 1.0
      settle_ms: 500
    calibration: rig-calibration.yml   # relative to this file; optional
    capture:                     # the capture loop (devices/capture.py)
      trigger: software          # or hardware: the projector's trigger line fires the camera
      settle_ms: 0               # extra wait after each pattern is on screen
      retries: 2                 # a dropped or failed frame is taken again this often
      exposure_ms: camera        # camera (its setting) | table (Table 4.1 for the bit depth)
    scene:                       # optional: a virtual scene (virtual devices, emulators)
      object: bunny
      seed: 0

Every device section names its ``driver`` (``fringescan devices`` lists them)
and that driver's declared settings; an unknown key, a value of the wrong type
or out of range is refused with the section and the key named.
:func:`build_rig` turns the file into a :class:`Rig` of opened-on-demand
devices (scene, then turntable, projector, camera, so a camera emulator can
see what the projector shows).
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fringescan.devices.base import Camera, DeviceError, Projector, RigContext, Turntable

__all__ = [
    "RIG_FORMAT",
    "RIG_VERSION",
    "CaptureOptions",
    "Rig",
    "RigFileError",
    "build_rig",
    "load_rig_file",
    "save_rig_file",
    "validate_rig_spec",
    "virtual_rig_spec",
]

RIG_FORMAT = "fringescan-rig"
RIG_VERSION = 1
_TOP_KEYS = ("format", "version", "name", "camera", "projector", "turntable", "calibration",
             "capture", "scene", "notes")
_EXPOSURE_MODES = ("camera", "table")


class RigFileError(ValueError):
    """A rig file that cannot be read or describes an impossible rig (the key is named)."""


@dataclass(frozen=True)
class CaptureOptions:
    """How the capture loop drives the rig (the rig file's ``capture`` section).

    Attributes
    ----------
    trigger : {"software", "hardware"}
        software: the loop triggers each frame after the pattern is on screen;
        hardware: the projector's trigger line fires the camera for each pattern.
    settle_ms : float
        Extra wait after the projector reports a pattern on screen (on top of
        the projector's own ``latency_ms``), ms.
    retries : int
        How often a dropped or failed frame is taken again before the capture
        stops with the reason.
    exposure_ms : {"camera", "table"} or float
        ``camera``: the camera's own exposure setting; ``table``: the exposure
        of Table 4.1 for the protocol's projector bit depth (a DMD shows a
        b-bit gray level in ``2**b`` bit-plane slots, so the camera must
        integrate the whole frame); a number: that exposure in ms.
    dark_fraction : float
        A lit frame (white, fringe, Gray) whose brightest 0.1 % stays below this
        fraction of full scale is refused as all dark (projector off, lens cap).
    saturated_fraction : float
        A frame with more than this fraction of its pixels at the top code is
        refused as saturated (lower the exposure); 0.5 by default. Fewer
        saturated pixels are counted and reported.

    Examples
    --------
    >>> CaptureOptions.from_dict({"trigger": "hardware", "retries": 1}).retries
    1
    >>> try:
    ...     CaptureOptions.from_dict({"trigger": "always"})
    ... except RigFileError as exc:
    ...     print(exc)
    capture.trigger must be 'software' or 'hardware', got 'always'
    """

    trigger: str = "software"
    settle_ms: float = 0.0
    retries: int = 2
    exposure_ms: Any = "camera"
    dark_fraction: float = 0.02
    saturated_fraction: float = 0.5

    @classmethod
    def from_dict(cls, d: Mapping | None) -> CaptureOptions:
        """Checked options from a rig file's ``capture`` section."""
        d = dict(d or {})
        known = {"trigger", "settle_ms", "retries", "exposure_ms", "dark_fraction",
                 "saturated_fraction"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise RigFileError(f"capture: unknown keys {unknown} (known: {sorted(known)})")
        trig = d.get("trigger", "software")
        if trig not in ("software", "hardware"):
            raise RigFileError(f"capture.trigger must be 'software' or 'hardware', got {trig!r}")
        out: dict[str, Any] = {"trigger": trig}
        for key, lo, hi in (("settle_ms", 0.0, 600000.0), ("dark_fraction", 0.0, 1.0),
                            ("saturated_fraction", 0.0, 1.0)):
            if key in d:
                v = d[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                    raise RigFileError(f"capture.{key} must be a number in [{lo:g}, {hi:g}], "
                                       f"got {v!r}")
                out[key] = float(v)
        if "retries" in d:
            r = d["retries"]
            if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= 100:
                raise RigFileError(f"capture.retries must be a whole number 0..100, got {r!r}")
            out["retries"] = r
        if "exposure_ms" in d:
            e = d["exposure_ms"]
            ok = e in _EXPOSURE_MODES or (isinstance(e, (int, float)) and not isinstance(e, bool)
                                          and 0 < e < 1e6)
            if not ok:
                raise RigFileError("capture.exposure_ms must be 'camera', 'table' or a "
                                   f"positive number of ms, got {e!r}")
            out["exposure_ms"] = e if isinstance(e, str) else float(e)
        return cls(**out)

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return {"trigger": self.trigger, "settle_ms": self.settle_ms, "retries": self.retries,
                "exposure_ms": self.exposure_ms, "dark_fraction": self.dark_fraction,
                "saturated_fraction": self.saturated_fraction}


# --------------------------------------------------------------------------- file I/O
def load_rig_file(path: str | os.PathLike) -> dict:
    """Read and check a rig file (YAML or JSON by suffix); returns its spec dict.

    Raises
    ------
    RigFileError
        The file is missing, not YAML/JSON, or fails :func:`validate_rig_spec`.
    """
    p = Path(path)
    if not p.is_file():
        raise RigFileError(f"rig file not found: {p}")
    text = p.read_text(encoding="utf-8")
    try:
        if p.suffix.lower() == ".json":
            spec = json.loads(text)
        else:
            import yaml

            spec = yaml.safe_load(text)
    except Exception as exc:  # yaml.YAMLError, json.JSONDecodeError
        raise RigFileError(f"{p} is not valid {'JSON' if p.suffix == '.json' else 'YAML'}: "
                           f"{exc}") from None
    validate_rig_spec(spec, where=str(p))
    return spec


def save_rig_file(path: str | os.PathLike, spec: Mapping) -> None:
    """Write a rig spec as YAML (or JSON for ``*.json``), atomically, after checking it."""
    from fringescan.processing.session import atomic_write_text

    validate_rig_spec(spec, where=str(path))
    p = Path(path)
    if p.suffix.lower() == ".json":
        text = json.dumps(dict(spec), indent=2) + "\n"
    else:
        import yaml

        text = "# fringescan rig file (see README: Scanning with your own hardware)\n" + \
            yaml.safe_dump(_plain(spec), sort_keys=False)
    atomic_write_text(p, text)


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def validate_rig_spec(spec: Any, where: str = "rig file", registry: Any = None) -> None:
    """Check a rig spec: structure, drivers that exist, their settings.

    Raises
    ------
    RigFileError
        Naming the section and key (``camera.exposure_ms``), one line per problem.
    """
    if not isinstance(spec, Mapping):
        raise RigFileError(f"{where}: a rig file is a mapping (camera:, projector:, ...), "
                           f"got {type(spec).__name__}")
    if registry is None:
        from fringescan.devices.registry import default_drivers

        registry = default_drivers()
    problems = []
    if spec.get("format", RIG_FORMAT) != RIG_FORMAT:
        problems.append(f"format must be '{RIG_FORMAT}', got {spec.get('format')!r}")
    ver = spec.get("version", RIG_VERSION)
    if not isinstance(ver, int) or ver > RIG_VERSION:
        problems.append(f"version {ver!r}: this fringescan reads rig files up to version "
                        f"{RIG_VERSION}")
    unknown = sorted(set(spec) - set(_TOP_KEYS))
    if unknown:
        problems.append(f"unknown top-level keys {unknown} (known: {', '.join(_TOP_KEYS)})")
    for kind in ("camera", "projector", "turntable"):
        section = spec.get(kind)
        if section is None:
            if kind != "turntable":
                problems.append(f"'{kind}' section is missing (driver: ...)")
            continue
        if not isinstance(section, Mapping) or "driver" not in section:
            problems.append(f"{kind}: needs 'driver: NAME' (see `fringescan devices`)")
            continue
        try:
            cls = registry.get(kind, str(section["driver"]))
        except KeyError as exc:
            problems.append(f"{kind}.driver: {exc.args[0]}")
            continue
        try:
            cls.check_settings({k: v for k, v in section.items() if k != "driver"})
        except ValueError as exc:
            problems.append(f"{kind}: {exc}")
    try:
        CaptureOptions.from_dict(spec.get("capture"))
    except RigFileError as exc:
        problems.append(str(exc))
    cal = spec.get("calibration")
    if cal is not None and not isinstance(cal, str):
        problems.append(f"calibration must be a file path, got {cal!r}")
    scene = spec.get("scene")
    if scene is not None and not isinstance(scene, Mapping):
        problems.append("scene must be a mapping (object:, seed:, config:)")
    if problems:
        raise RigFileError(f"{where}:\n  - " + "\n  - ".join(problems))


def virtual_rig_spec(object: str = "bunny", seed: int = 0, config: Mapping | None = None,
                     turntable: str = "virtual", exposure_ms: float | None = None) -> dict:
    """The rig spec of the built-in virtual rig (what ``fringescan scan`` uses by default).

    Examples
    --------
    >>> spec = virtual_rig_spec("sphere", seed=3)
    >>> spec["camera"]["driver"], spec["scene"]["object"], spec["turntable"]["driver"]
    ('virtual', 'sphere', 'virtual')
    """
    cam: dict[str, Any] = {"driver": "virtual"}
    if exposure_ms is not None:
        cam["exposure_ms"] = float(exposure_ms)
    return {"format": RIG_FORMAT, "version": RIG_VERSION, "name": "virtual rig",
            "camera": cam, "projector": {"driver": "virtual"},
            "turntable": {"driver": turntable},
            "scene": {"object": str(object), "seed": int(seed), "config": dict(config or {})}}


# --------------------------------------------------------------------------- the rig
class Rig:
    """A camera, a projector and an optional turntable built from a rig spec.

    Use as a context manager (opens all devices, closes them in reverse order
    even after an error). ``calibration_path`` is the rig's calibration file
    (resolved against the rig file's folder), ``scene`` the virtual scene if
    the spec has one.
    """

    def __init__(self, spec: Mapping, camera: Camera, projector: Projector,
                 turntable: Turntable | None, context: RigContext,
                 path: Path | None = None) -> None:
        self.spec = copy.deepcopy(dict(spec))
        self.camera = camera
        self.projector = projector
        self.turntable = turntable
        self.context = context
        self.path = path
        self.capture = CaptureOptions.from_dict(spec.get("capture"))
        cal = spec.get("calibration")
        base = path.parent if path is not None else Path.cwd()
        self.calibration_path = None if cal is None else (base / cal).resolve()

    @property
    def scene(self):
        """The virtual scene (:class:`~fringescan.devices.virtual.VirtualRig`) or None."""
        return self.context.scene

    def set_scene(self, scene: Any) -> Any:
        """Put another virtual scene in front of the rig (the reference plane, a board pose);
        returns the rig's own scene, which :meth:`restore_scene` brings back."""
        current = self.context.scene
        if getattr(self, "_own_scene", None) is None:
            self._own_scene = current
        self.context.scene = scene
        for dev in self.devices():
            if getattr(dev, "rig", None) is current:  # the virtual devices render the scene
                dev.rig = scene
        return self._own_scene

    def restore_scene(self) -> None:
        """Bring back the scene the rig was built with (no-op if it was never replaced)."""
        own = getattr(self, "_own_scene", None)
        if own is not None:
            self.set_scene(own)
            self._own_scene = None

    @property
    def name(self) -> str:
        return str(self.spec.get("name") or (self.path.stem if self.path else "rig"))

    @property
    def is_virtual(self) -> bool:
        """True when every device is the virtual rig's."""
        return all(d is None or d.driver_name == "virtual"
                   for d in (self.camera, self.projector, self.turntable))

    def devices(self) -> list:
        return [d for d in (self.turntable, self.projector, self.camera) if d is not None]

    def open(self) -> None:
        opened = []
        try:
            for dev in self.devices():
                dev.open()
                opened.append(dev)
        except BaseException:
            for dev in reversed(opened):
                try:
                    dev.close()
                except Exception:  # the first error is the one to report
                    pass
            raise

    def close(self) -> None:
        errors = []
        for dev in reversed(self.devices()):
            try:
                dev.close()
            except Exception as exc:  # close every device even if one fails
                errors.append(f"{dev.kind}: {exc}")
        if errors:
            raise DeviceError("closing the rig: " + "; ".join(errors))

    def __enter__(self) -> Rig:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> dict:
        """The manifest's ``device`` entry: the rig spec and what each device reports."""
        d: dict[str, Any] = {"kind": "virtual-rig" if self.is_virtual else "rig",
                             "name": self.name, "rig": self.spec,
                             "rig_file": str(self.path) if self.path else None,
                             "capture": self.capture.to_dict()}
        for role, dev in (("camera", self.camera), ("projector", self.projector),
                          ("turntable", self.turntable)):
            if dev is not None:
                try:
                    d[f"{role}_device"] = dev.describe()
                except Exception as exc:  # describing must never stop a capture
                    d[f"{role}_device"] = {"driver": dev.driver_name, "error": str(exc)}
        scene = self.spec.get("scene")
        if scene is not None:
            # The virtual scene's truth, where the tests and the window look for it.
            from fringescan.devices.virtual import RigConfig

            d["object"] = scene.get("object", "bunny")
            d["seed"] = int(scene.get("seed", 0))
            d["config"] = RigConfig.from_dict(dict(scene.get("config") or {})).to_dict()
        return d


def build_rig(spec: Mapping, *, path: str | os.PathLike | None = None, registry: Any = None,
              prompt: Any = None) -> Rig:
    """Build the devices of a rig spec (not opened yet: use the :class:`Rig` as a context).

    Parameters
    ----------
    spec : mapping
        A rig file's content (:func:`load_rig_file`).
    path : path, optional
        The rig file (relative paths resolve against its folder).
    registry : DeviceRegistry, optional
        Default: the drivers discovered from the ``fringescan.devices`` group.
    prompt : callable, optional
        For a manual turntable: ``prompt(current_deg, target_deg) -> bool``.

    Raises
    ------
    RigFileError
        An invalid spec.
    DeviceError
        A driver that is not available here (its library is missing: the
        message says which extra to install) or fails to build.
    """
    if registry is None:
        from fringescan.devices.registry import default_drivers

        registry = default_drivers()
    where = str(path) if path is not None else "rig"
    validate_rig_spec(spec, where=where, registry=registry)
    p = Path(path).resolve() if path is not None else None
    context = RigContext(base_dir=p.parent if p else None, prompt=prompt)
    if spec.get("scene") is not None:
        from fringescan.devices.virtual import scene_from_settings

        try:
            context.scene = scene_from_settings(spec["scene"])
        except ValueError as exc:
            raise RigFileError(f"{where}: {exc}") from None
    built: dict[str, Any] = {}
    for kind in ("turntable", "projector", "camera"):
        section = spec.get(kind)
        if section is None:
            continue
        cls = registry.get(kind, str(section["driver"]))
        ok, why = cls.availability()
        if not ok:
            raise DeviceError(f"{kind} driver '{cls.driver_name}' is not available here: {why}")
        settings = cls.check_settings({k: v for k, v in section.items() if k != "driver"})
        try:
            dev = cls.from_settings(settings, context)
        except (DeviceError, ValueError):
            raise
        except Exception as exc:  # a driver's own failure, named
            raise DeviceError(f"{kind} driver '{cls.driver_name}' could not be set up: "
                              f"{type(exc).__name__}: {exc}") from exc
        built[kind] = dev
        setattr(context, kind, dev)
    return Rig(spec, built["camera"], built["projector"], built.get("turntable"), context, p)
