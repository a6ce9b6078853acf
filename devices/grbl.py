"""A turntable driven by a GRBL 1.1 G-code controller over a serial port (pyserial).

A rotary stage on a GRBL board (an Arduino with a CNC shield, most often the
X driver with ``$100`` set to steps per degree) is moved with ``G1 X<units>
F<units/min>`` in absolute millimetre mode (``G90 G21``). The driver speaks
GRBL's simple send-response protocol (``doc/markdown/interface.md`` of
gnea/grbl): one line at a time, ended by ``\\n`` only (``\\r`` would end a
second, empty line and its extra ``ok`` would desynchronise the stream), each
answered by ``ok`` or ``error:N``. A move is done when the ``ok`` of a ``G4
P0.01`` dwell sent after it arrives (GRBL answers a dwell only once its
planner is empty); meanwhile the real-time status report ``?`` is polled at
10 Hz to catch ``Alarm``, ``Hold`` and ``Door``, and afterwards the reported
position must equal the target within half a step. ``error:N`` and
``ALARM:N`` are reported with their documented meaning and what to do.

The port ``"emulator"`` starts :class:`~fringescan.devices.fake_grbl.FakeGrbl`
on a pseudo-terminal and connects to it through pyserial, so a rig file can be
tried without hardware.

Examples
--------
>>> import pytest; _ = pytest.importorskip("serial")
>>> with GrblTurntable("emulator", feed_deg_per_min=36000, settle_ms=0) as tt:
...     tt.rotate_to(30)
...     print(tt.angle_deg, tt.describe()["model"])
30.0 GRBL 1.1h
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from fringescan.devices.base import (
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    RigContext,
    Setting,
    Turntable,
)

__all__ = ["GrblTurntable", "ERROR_CODES", "ALARM_CODES", "parse_status"]

#: ``error:N`` meanings (GRBL 1.1 interface documentation).
ERROR_CODES: dict[int, str] = {
    1: "a G-code word has no letter",
    2: "a number is missing or badly formatted",
    3: "unknown or unsupported '$' system command",
    4: "negative value where a positive one is expected",
    5: "homing is not enabled in the settings ($22=0)",
    6: "minimum step pulse time must be greater than 3 us",
    7: "EEPROM read failed; settings restored to defaults",
    8: "'$' command refused unless the controller is idle",
    9: "G-code is locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing",
    11: "line too long (more than 80 characters); not executed",
    12: "a '$' setting would exceed the maximum step rate",
    13: "safety door opened",
    14: "build info or start-up line too long for the EEPROM",
    15: "jog target exceeds the machine travel",
    16: "invalid jog command",
    17: "laser mode needs PWM output",
    20: "unsupported or invalid G-code command (or an axis this firmware lacks)",
    21: "two G-code commands of the same modal group in one block",
    22: "feed rate not set",
    23: "G-code command needs an integer value",
    24: "two G-code commands in the block both need axis words",
    25: "a G-code word is repeated in the block",
    26: "no axis words in a block that needs them",
    27: "line number out of range",
    28: "a G-code command is missing its P or L value",
    29: "G59.x work coordinate systems are not supported",
    30: "G53 is allowed only with G0 and G1",
    31: "axis words in a block that does not use them",
    32: "G2/G3 arc without an in-plane axis word",
    33: "invalid motion target",
    34: "invalid arc radius",
    35: "G2/G3 arc without an in-plane offset word",
    36: "unused value words in the block",
    37: "G43.1 offset on an axis other than the tool-length axis",
    38: "tool number greater than the maximum",
}

#: ``ALARM:N`` meanings (GRBL 1.1 interface documentation).
ALARM_CODES: dict[int, str] = {
    1: "hard limit triggered; the position is likely lost, re-home",
    2: "soft limit: the target exceeds the machine travel ($130...); position kept",
    3: "reset while moving; the position is likely lost, re-home",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: the probe did not make contact",
    6: "homing fail: the homing cycle was reset",
    7: "homing fail: the safety door opened during homing",
    8: "homing fail: the pull-off did not clear the limit switch",
    9: "homing fail: the limit switch was not found within the search distance",
    10: "homing fail: the second switch of a dual axis did not trigger",
}

_ALARM_FIX = {
    1: "check the limit switch and its wiring, then home again (home() or home_on_open: true)",
    2: "keep the target within the travel ($130...) or disable soft limits ($20=0)",
    3: "home again (home() or home_on_open: true)",
    9: "check the home switch and its wiring, or increase the travel ($130...)",
}

_ERROR_FIX = {
    5: "enable homing with $22=1 if the turntable has a home switch, else set "
       "home_on_open: false",
    9: "home the controller (home_on_open: true or home()) or, without a home switch, "
       "unlock it with $X and disable homing ($22=0)",
    20: "check that the controller runs GRBL 1.1 and has the configured axis",
    22: "set feed_deg_per_min",
}

_BANNER = re.compile(r"^Grbl(?:HAL)?\s+(\d+\.\d+\w*)\s*\[", re.IGNORECASE)
_USB_VIDS = {0x2341: "Arduino", 0x2A03: "Arduino", 0x1A86: "WCH CH340", 0x0403: "FTDI",
             0x10C4: "Silicon Labs CP210x", 0x067B: "Prolific", 0x1EAF: "Maple/STM32",
             0x0483: "STMicroelectronics"}
_AXES = ("X", "Y", "Z", "A")
_POLL_S = 0.1  # GRBL recommends status queries at 5-10 Hz at most
_ANSWER_S = 2.0  # a non-motion line is answered within milliseconds; this is generous


def parse_status(line: str) -> dict[str, Any]:
    """Parse a GRBL 1.1 real-time status report.

    Parameters
    ----------
    line : str
        ``<State|MPos:x,y,z|FS:f,s|...>`` as received (fields in any order
        after the state).

    Returns
    -------
    dict
        ``state`` (``"Idle"``, ``"Run"``, ``"Hold:0"``...), and the fields
        present: ``MPos``/``WPos``/``WCO`` as lists of floats, others as text.

    Raises
    ------
    ValueError
        If the line is not a status report.

    Examples
    --------
    >>> parse_status("<Run|MPos:12.500,0.000,0.000|FS:1800,0|WCO:1.000,0.000,0.000>")
    {'state': 'Run', 'MPos': [12.5, 0.0, 0.0], 'FS': '1800,0', 'WCO': [1.0, 0.0, 0.0]}
    """
    s = line.strip()
    if not (s.startswith("<") and s.endswith(">")):
        raise ValueError(f"not a GRBL status report: {line!r}")
    fields = s[1:-1].split("|")
    out: dict[str, Any] = {"state": fields[0]}
    for f in fields[1:]:
        key, _, value = f.partition(":")
        if key in ("MPos", "WPos", "WCO"):
            try:
                out[key] = [float(v) for v in value.split(",")]
            except ValueError:
                raise ValueError(f"bad {key} in GRBL status report {line!r}") from None
        else:
            out[key] = value
    return out


class GrblTurntable(Turntable):
    """A rotary stage on a GRBL 1.1 controller, over a serial port.

    Parameters
    ----------
    port : str
        Serial device (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``COM3``) or
        ``"emulator"`` (the built-in fake controller on a pseudo-terminal).
    baud : int
        Baud rate of the firmware (GRBL 1.1: 115200).
    axis : {"X", "Y", "Z", "A"}
        Axis wired to the turntable's stepper; ``A`` needs a 4-axis build.
    units_per_degree : float
        G-code units per degree of table rotation (1 when ``$100`` is set to
        steps per degree; steps-per-mm / steps-per-degree otherwise).
    feed_deg_per_min : float or None
        Rotation speed (``G1 ... F``); None moves at the axis's maximum rate (``G0``).
    home_on_open : bool
        Run the homing cycle ``$H`` when opening (needs a home switch and ``$22=1``).
    settle_ms : float
        How long the object needs to stop swinging after a move; the capture
        loop (:mod:`fringescan.devices.capture`) waits this long after each
        :meth:`rotate_to`, which itself returns as soon as the move is over.
    timeout_s : float or None
        Longest a move may take; None: 1.5 x (distance / speed + acceleration
        time) + 2 s, from the controller's ``$110``/``$120``.
    axis_point_mm, axis_direction : (3,) arrays
        The rotation axis in the camera frame, from the turntable calibration.
    connect_timeout_s : float
        How long to wait for the welcome message after a soft reset.
    wake_s : float or None
        Pause after waking the controller (an Arduino reboots when the port
        opens); None: 2 s, 0.05 s for the emulator.
    homing_timeout_s : float
        Longest a homing cycle may take.
    emulator_options : dict, optional
        Keyword arguments of :class:`~fringescan.devices.fake_grbl.FakeGrbl`
        for ``port="emulator"``.

    Examples
    --------
    >>> s = GrblTurntable.check_settings({"port": "/dev/ttyUSB0", "axis": "A"})
    >>> s["baud"], s["axis"], s["feed_deg_per_min"]
    (115200, 'A', 1800.0)
    """

    driver_name = "grbl-serial"
    summary = "rotary stage on a GRBL 1.1 G-code controller (serial port, pyserial)"
    requires = ("serial",)
    extra = "serial"
    settings = (
        Setting("port", "str", None, description="serial port (/dev/ttyUSB0, COM3) or "
                "'emulator' for the built-in fake controller"),
        Setting("baud", "int", 115200, range=(1200, 2_000_000), unit="baud",
                description="baud rate of the firmware"),
        Setting("axis", "choice", "X", choices=_AXES,
                description="controller axis driving the turntable (A needs a 4-axis build)"),
        Setting("units_per_degree", "float", 1.0, range=(1e-6, 1e6), unit="units/deg",
                description="G-code units per degree (1 when $100 is steps per degree)"),
        Setting("feed_deg_per_min", "float", 1800.0, range=(1e-3, 1e7), unit="deg/min",
                description="rotation speed; empty: the axis's maximum rate (G0)"),
        Setting("home_on_open", "bool", False,
                description="run the homing cycle $H when opening (needs a home switch)"),
        Setting("settle_ms", "float", 250.0, range=(0.0, 60000.0), unit="ms",
                description="wait after each move before capturing (vibration)"),
        Setting("timeout_s", "float", None, range=(0.01, 86400.0), unit="s",
                description="longest a move may take; empty: from distance and speed"),
    )

    def __init__(self, port: str | None, baud: int = 115200, axis: str = "X",
                 units_per_degree: float = 1.0, feed_deg_per_min: float | None = 1800.0,
                 home_on_open: bool = False, settle_ms: float = 250.0,
                 timeout_s: float | None = None, *,
                 axis_point_mm: Any = (0.0, 0.0, 1100.0), axis_direction: Any = (0.0, -1.0, 0.0),
                 connect_timeout_s: float = 5.0, wake_s: float | None = None,
                 homing_timeout_s: float = 120.0,
                 emulator_options: Mapping[str, Any] | None = None) -> None:
        super().__init__(np.asarray(axis_point_mm, float), np.asarray(axis_direction, float))
        s = self.check_settings(dict(port=port, baud=baud, axis=axis,
                                     units_per_degree=units_per_degree,
                                     feed_deg_per_min=feed_deg_per_min, home_on_open=home_on_open,
                                     settle_ms=settle_ms, timeout_s=timeout_s))
        self._settings = s
        self.port: str | None = s["port"]
        self.baud: int = s["baud"]
        self.axis: str = s["axis"]
        self.units_per_degree: float = s["units_per_degree"]
        self.feed_deg_per_min: float | None = s["feed_deg_per_min"]
        self.home_on_open: bool = s["home_on_open"]
        self.settle_ms: float = s["settle_ms"]
        self.timeout_s: float | None = s["timeout_s"]
        self.connect_timeout_s = float(connect_timeout_s)
        self.wake_s = wake_s
        self.homing_timeout_s = float(homing_timeout_s)
        self.emulator_options = dict(emulator_options or {})
        self._ser: Any = None
        self._fake: Any = None
        self._buf = bytearray()
        self._reset_state()

    def _reset_state(self) -> None:
        self.model: str | None = None
        self.firmware: str | None = None
        self.controller_settings: dict[int, float] = {}
        self.homed = False
        self._zero_units = 0.0  # work position of 0 deg (the home position once homed)
        self._wco: list[float] | None = None
        self._status: dict[str, Any] = {}
        self._status_sent: float | None = None
        self._status_asked = float("-inf")  # when the last '?' of a move's polling went out
        self.log: list[str] = []  # the lines received, for diagnosis

    # --- declaration -----------------------------------------------------------------
    @classmethod
    def detect(cls) -> list[DetectedDevice]:
        """USB serial ports that look like a CNC controller, and the emulator."""
        from serial.tools import list_ports

        found = []
        for p in sorted(list_ports.comports(), key=lambda p: p.device):
            usb_like = p.vid is not None or re.search(r"ttyUSB|ttyACM|usbserial|usbmodem",
                                                      p.device or "")
            if not usb_like:
                continue
            chip = _USB_VIDS.get(p.vid or -1, "")
            details = {k: v for k, v in (("vid:pid", f"{p.vid:04x}:{p.pid:04x}"
                                          if p.vid is not None else None),
                                         ("serial", p.serial_number),
                                         ("manufacturer", p.manufacturer),
                                         ("chip", chip or None)) if v}
            found.append(DetectedDevice(p.device, p.description or "USB serial port", details))
        found.append(DetectedDevice("emulator", "built-in GRBL 1.1 emulator on a "
                                    "pseudo-terminal (no hardware)", {}))
        return found

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], context: RigContext) -> GrblTurntable:
        """Build from checked rig-file settings; the axis comes from the scene when there is one."""
        extra: dict[str, Any] = {}
        cfg = getattr(getattr(context, "scene", None), "config", None)
        if cfg is not None:
            extra = dict(axis_point_mm=cfg.turntable_axis_point_mm,
                         axis_direction=cfg.turntable_axis_direction)
        return cls(**dict(settings), **extra)

    def describe(self) -> dict:
        """Driver, model, serial, firmware, the settings in force and the controller's own."""
        axis_i = _AXES.index(self.axis)
        cs = self.controller_settings
        out = {"driver": self.driver_name, "model": self.model, "serial": None,
               "firmware": self.firmware, "settings": dict(self._settings),
               "emulated": self.port == "emulator", "homed": self.homed,
               "zero_units": self._zero_units,
               "axis_point_mm": self.axis_point.tolist(),
               "axis_direction": self.axis_direction.tolist()}
        if cs:
            out["controller"] = {
                "steps_per_unit": cs.get(100 + axis_i), "max_rate_units_per_min":
                cs.get(110 + axis_i), "acceleration_units_per_s2": cs.get(120 + axis_i),
                "homing_enabled": bool(cs.get(22, 0)), "report_inches": bool(cs.get(13, 0))}
        if self.port not in (None, "emulator"):
            try:
                from serial.tools import list_ports

                for p in list_ports.comports():
                    if p.device == self.port:
                        out["serial"] = p.serial_number
            except Exception:  # noqa: BLE001 - the manifest must not fail over a port listing
                pass
        return out

    # --- connection ------------------------------------------------------------------
    @property
    def _name(self) -> str:
        return f"GRBL turntable on {self.port}"

    def _open(self) -> None:
        import serial

        if self.port is None:
            ports = ", ".join(d.id for d in self.detect())
            raise DeviceError(f"GRBL turntable: no port set; set 'port' in the rig file "
                              f"(ports seen now: {ports})")
        path = self.port
        if self.port == "emulator":
            from fringescan.devices.fake_grbl import FakeGrbl

            opts = {"axes": "XYZA" if self.axis == "A" else "XYZ", **self.emulator_options}
            self._fake = FakeGrbl(**opts)
            path = self._fake.port
        self._reset_state()
        try:
            self._ser = serial.Serial(path, self.baud, timeout=0.02, write_timeout=_ANSWER_S)
        except (serial.SerialException, ValueError, OSError) as exc:
            self._teardown()
            raise DeviceError(f"{self._name}: cannot open the port ({exc}); check the name "
                              "('fringescan devices' lists the ports), that no other program "
                              "holds it, and the permission (Linux: the 'dialout' group)") from None
        try:
            self._connect()
        except BaseException:
            self._teardown()
            raise

    def _close(self) -> None:
        self._teardown()

    def _teardown(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001 - closing a dead port must not hide the cause
                pass
            self._ser = None
        if self._fake is not None:
            self._fake.close()
            self._fake = None

    def _connect(self) -> None:
        wake = self.wake_s if self.wake_s is not None else (
            0.05 if self.port == "emulator" else 2.0)
        self._write(b"\r\n\r\n")  # wake it up, as GRBL's simple_stream.py does
        time.sleep(wake)
        self._ser.reset_input_buffer()
        self._buf.clear()
        self._read_banner(self.connect_timeout_s, during="connecting")
        st = self._query_status()
        for line in self._command("$I", _ANSWER_S):
            m = re.match(r"^\[VER:([^:\]]+)", line)
            if m:
                self.firmware = m.group(1)
        self._read_settings()
        if st["state"] == "Alarm":
            if not self.home_on_open:
                raise DeviceError(
                    f"{self._name}: the controller is in ALARM at start-up (homing is enabled, "
                    "so it wants homing first); set home_on_open: true to home it, or without a "
                    "home switch unlock it with $X and disable homing ($22=0)")
        elif st["state"] != "Idle":
            raise DeviceError(f"{self._name}: the controller is in state {st['state']!r} after "
                              "a reset (Door: close the safety door); expected Idle")
        if self.home_on_open:
            self._home()
        else:
            self._command("G90 G21", _ANSWER_S)
            self._angle_deg = (self._work_position() - self._zero_units) / self.units_per_degree

    def _read_banner(self, timeout: float, during: str) -> None:
        """Soft-reset the controller and wait for its welcome message."""
        self._write(b"\x18")
        deadline = time.monotonic() + timeout
        heard: list[str] = []
        while True:
            line = self._readline(deadline)
            if line is None:
                what = (f"it sent {heard[-3:]!r}, not a GRBL welcome message (wrong baud rate, "
                        "or not GRBL firmware?)" if heard else "it sent nothing")
                raise DeviceTimeout(
                    f"{self._name}: no GRBL welcome message within {timeout:g} s while {during} "
                    f"at {self.baud} baud; {what}. Check the port ('fringescan devices'), the "
                    "baud rate (GRBL 1.1: 115200), the USB cable and the controller's power")
            m = _BANNER.match(line)
            if m:
                version = m.group(1)
                if version.startswith("0."):
                    raise DeviceError(f"{self._name}: GRBL {version} is not supported (its "
                                      "status reports differ); flash GRBL 1.1")
                self.model = f"GRBL {version}"
                return
            heard.append(line)

    def _read_settings(self) -> None:
        lines = self._command("$$", _ANSWER_S)
        cs = {}
        for line in lines:
            m = re.match(r"^\$(\d+)=([-+\d.]+)", line)
            if m:
                cs[int(m.group(1))] = float(m.group(2))
        self.controller_settings = cs
        i = _AXES.index(self.axis)
        if cs and 100 + i not in cs:
            raise DeviceError(f"{self._name}: the controller has no axis {self.axis} (no "
                              f"${100 + i} setting: stock GRBL 1.1 has X, Y and Z only); set "
                              "axis: X, Y or Z, or flash a 4-axis build")

    # --- the line protocol -------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        import serial

        try:
            self._ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"{self._name}: writing failed ({exc}); the controller was "
                              "unplugged or lost power: reconnect it and reopen") from None

    def _readline(self, deadline: float) -> str | None:
        """Next non-empty line before ``deadline`` (monotonic), else None."""
        import serial

        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                raw = bytes(self._buf[:i])
                del self._buf[:i + 1]
                line = raw.decode("ascii", "replace").strip()
                if not line:
                    continue
                self.log.append(line)
                del self.log[:-200]
                if line.startswith("<"):
                    self._note_status(line)
                return line
            if time.monotonic() >= deadline:
                return None
            try:
                self._buf += self._ser.read(max(1, self._ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"{self._name}: reading failed ({exc}); the controller was "
                                  "unplugged or lost power: reconnect it and reopen") from None

    def _note_status(self, line: str) -> None:
        try:
            st = parse_status(line)
        except ValueError:
            return
        self._status = st
        self._status_sent = None
        if "WCO" in st:
            self._wco = st["WCO"]

    def _handle_push(self, line: str, doing: str) -> None:
        """Raise for an alarm or an unexpected reset; ignore feedback messages."""
        if line.startswith("ALARM:"):
            code = int(line[6:]) if line[6:].isdigit() else -1
            meaning = ALARM_CODES.get(code, "undocumented alarm")
            fix = _ALARM_FIX.get(code, "see the GRBL 1.1 alarm table; home again afterwards")
            self.homed = False
            self._recover()
            raise DeviceError(f"{self._name}: ALARM:{code} while {doing} ({meaning}); {fix}")
        if _BANNER.match(line):
            self.homed = False
            raise DeviceError(f"{self._name}: the controller reset itself while {doing} (a power "
                              "dip, or another program on the port?); reopen the turntable")

    def _recover(self) -> None:
        """After an alarm: soft-reset (a hard limit waits for one) and drain what follows."""
        try:
            self._write(b"\x18")
            deadline = time.monotonic() + _ANSWER_S
            quiet = None
            while time.monotonic() < deadline:
                line = self._readline(min(deadline, time.monotonic() + 0.15))
                if line is None:
                    if quiet:
                        break
                    continue
                quiet = quiet or bool(_BANNER.match(line))
            self._ser.reset_input_buffer()
            self._buf.clear()
        except DeviceError:
            pass

    def _command(self, line: str, timeout: float, poll: bool = False) -> list[str]:
        """Send one line, return the lines before its ``ok``; ``poll`` queries ``?`` meanwhile."""
        self._write(line.encode("ascii") + b"\n")
        deadline = time.monotonic() + timeout
        out: list[str] = []
        while True:
            until = deadline
            if poll:
                now = time.monotonic()
                # At most one '?' pending (GRBL would drop the second) and at most one per
                # _POLL_S (GRBL recommends 5-10 Hz): an answered query does not allow the next
                # one at once, or a move drew thousands of queries (benchmarks/bench_capture.py).
                due = now - self._status_asked >= _POLL_S
                if (self._status_sent is None and due) or (
                        self._status_sent is not None and now - self._status_sent > 0.5):
                    self._write(b"?")
                    self._status_sent = self._status_asked = now
                until = min(deadline, now + _POLL_S)
            reply = self._readline(until)
            if reply is None:
                if time.monotonic() < deadline:
                    continue
                raise DeviceTimeout(f"{self._name}: no answer to {line!r} within {timeout:g} s; "
                                    "the controller stopped answering: check the USB cable and "
                                    "power, then reopen")
            if reply == "ok":
                return out
            if reply.startswith("error:"):
                code = int(reply[6:]) if reply[6:].isdigit() else -1
                meaning = ERROR_CODES.get(code, "undocumented error")
                fix = _ERROR_FIX.get(code, "see the GRBL 1.1 error table")
                raise DeviceError(f"{self._name}: {line!r} refused with error:{code} "
                                  f"({meaning}); {fix}")
            self._handle_push(reply, f"running {line!r}")
            if not reply.startswith("<"):
                out.append(reply)

    def _query_status(self, timeout: float = _ANSWER_S) -> dict[str, Any]:
        """A fresh status report (waits for the one already asked for, if any)."""
        if self._status_sent is None:
            self._write(b"?")
            self._status_sent = time.monotonic()
        deadline = time.monotonic() + timeout
        while True:
            line = self._readline(deadline)
            if line is None:
                self._status_sent = None
                raise DeviceTimeout(f"{self._name}: no status report within {timeout:g} s; the "
                                    "controller stopped answering: check the USB cable and "
                                    "power, then reopen")
            if line.startswith("<"):
                return self._status
            self._handle_push(line, "reading the status")

    def _work_position(self, status: dict[str, Any] | None = None) -> float:
        st = status or self._status
        i = _AXES.index(self.axis)
        inch = 25.4 if self.controller_settings.get(13, 0) else 1.0
        if "WPos" in st:
            pos = st["WPos"]
            wpos = pos[i] if i < len(pos) else None
        else:
            pos = st.get("MPos", [])
            wco = self._wco or [0.0] * len(pos)
            wpos = pos[i] - wco[i] if i < len(pos) and i < len(wco) else None
        if wpos is None:
            raise DeviceError(f"{self._name}: the status report {st!r} has no {self.axis} "
                              "position; set axis to one the controller reports")
        return wpos * inch

    # --- motion -------------------------------------------------------------------------
    def _move_timeout(self, distance: float, rate: float) -> float:
        if self.timeout_s is not None:
            return self.timeout_s
        accel = self.controller_settings.get(120 + _AXES.index(self.axis), 0.0)
        ramp = 2 * (rate / 60.0) / accel if accel > 0 else 1.0
        return 1.5 * (distance / rate * 60.0 + ramp) + 2.0

    def _rotate_to(self, angle_deg: float) -> None:
        target = self._zero_units + angle_deg * self.units_per_degree
        i = _AXES.index(self.axis)
        max_rate = self.controller_settings.get(110 + i) or float("inf")
        if self.feed_deg_per_min is None:
            cmd = f"G0 {self.axis}{target:.4f}"
            rate = max_rate if np.isfinite(max_rate) else 500.0
        else:
            feed = self.feed_deg_per_min * self.units_per_degree
            cmd = f"G1 {self.axis}{target:.4f} F{feed:.3f}"
            rate = min(feed, max_rate)
        start = self._angle_deg * self.units_per_degree + self._zero_units
        timeout = self._move_timeout(abs(target - start), rate)
        self._command(cmd, _ANSWER_S)  # queued in the planner: answered at once
        try:
            # GRBL answers a dwell once the planner is empty: the move is over.
            self._command("G4 P0.01", timeout, poll=True)
        except DeviceTimeout:
            self._halt()
            st = self._status.get("state", "?")
            hint = " (close the safety door)" if st.startswith("Door") else ""
            raise DeviceTimeout(
                f"{self._name}: the move to {angle_deg:g} deg did not finish within "
                f"{timeout:.3g} s (last state {st}{hint}, now at {self._angle_deg:g} deg); it "
                "was stopped with a feed hold. Raise timeout_s, or check feed_deg_per_min "
                f"against the controller's maximum rate (${110 + i})") from None
        except KeyboardInterrupt:
            self._halt()
            raise
        st = self._query_status()
        pos = self._work_position(st)
        steps = self.controller_settings.get(100 + i, 0.0)
        tol = max(0.51 / steps if steps > 0 else 0.0, 0.002) + 0.0011  # half a step + rounding
        if st["state"] != "Idle" or abs(pos - target) > tol:
            raise DeviceError(f"{self._name}: after the move to {angle_deg:g} deg the controller "
                              f"reports state {st['state']} at {self.axis}={pos:.4f}, expected "
                              f"Idle at {target:.4f}; check units_per_degree and the controller's "
                              "settings")
        # settle_ms is not slept here: the capture loop waits ``tt.settle_ms`` after each move.

    def _halt(self) -> None:
        """Feed hold, wait until stopped, then a soft reset that flushes the planner."""
        try:
            self._write(b"!")
            deadline = time.monotonic() + 3.0
            st = self._status.get("state", "")
            while time.monotonic() < deadline:
                self._status_sent = None
                st = self._query_status(1.0)["state"]
                if st in ("Hold:0", "Idle", "Alarm") or st.startswith("Door"):
                    break
                time.sleep(0.02)
            # A reset is safe once the hold is complete (GRBL: "Hold:0 ... ready to resume").
            self._status_sent = None
            self._read_banner(self.connect_timeout_s, during="stopping a move")
            st = self._query_status()
            self._angle_deg = (self._work_position(st) - self._zero_units) / self.units_per_degree
            self._command("G90 G21", _ANSWER_S)
        except DeviceError:
            pass  # the caller reports the original failure

    def _home(self) -> None:
        self._status_sent = None
        self._command("$H", self.homing_timeout_s)
        self._command("G90 G21", _ANSWER_S)
        self._zero_units = self._work_position(self._query_status())
        self.homed = True
