"""A fake GRBL 1.1 controller on a pseudo-terminal pair (standard library only).

:class:`FakeGrbl` opens a pty pair with :func:`os.openpty` and answers on the
master side, from a thread, the way GRBL 1.1 answers on its serial port
(``doc/markdown/interface.md`` and ``commands.md`` of gnea/grbl):

* the welcome message ``Grbl 1.1h ['$' for help]`` after power-up and after
  every soft reset (Ctrl-X, 0x18), followed by ``[MSG:'$H'|'$X' to unlock]``
  while the controller is in ALARM;
* one ``ok`` or ``error:N`` per line; ``\\n`` and ``\\r`` each end a line, so
  ``"\\r\\n"`` is two (empty) lines and gets two ``ok``;
* the real-time characters ``?`` (status report), ``!`` (feed hold), ``~``
  (resume) and Ctrl-X, picked off wherever they arrive; two ``?`` before a
  report is generated give one report;
* ``<Idle|MPos:x,y,z|FS:0,0>`` status reports, ``WCO:`` in the first report
  after a reset, when it changes and every 10 (moving) or 30 reports;
* motion in real time at the feed (``G1 ... F``) or the axis's maximum rate
  (``G0``, ``$110``...), queued like the planner: the ``ok`` of a motion line
  comes at once and the cycle starts a little later (state ``Idle`` until
  then), ``G4 P<s>`` answers only when the planner is empty and the dwell is
  over;
* G-code locked in ALARM (``error:9``), unknown G-code or axis words
  (``error:20``), missing feed (``error:22``), ``$X`` unlock, ``$H`` homing
  (``error:5`` when ``$22=0``, ``ALARM:9`` when the switch is not found),
  a hard limit (``ALARM:1`` then ``[MSG:Reset to continue]``), reset while
  moving (``ALARM:3``), ``$$``, ``$I``, ``$G``, ``$#`` and ``$N=value``.

Only the subset of G-code a rotary stage needs is parsed (G0 G1 G4 G17 G20
G21 G53 G54 G90 G91 G92 G94, F P N and the axis words); every other G or M
word answers ``error:20``, where real GRBL accepts more. Time runs
``speedup`` times faster than real time so tests of long moves stay short.

Examples
--------
>>> import os, time
>>> fake = FakeGrbl()
>>> fd = os.open(fake.port, os.O_RDWR | os.O_NOCTTY)
>>> _ = os.write(fd, b"\\x18"); time.sleep(0.2)
>>> os.read(fd, 1000).split(b"\\r\\n")[1]
b"Grbl 1.1h ['$' for help]"
>>> _ = os.write(fd, b"G1 X10\\n"); time.sleep(0.2); os.read(fd, 100)
b'error:22\\r\\n'
>>> os.close(fd); fake.close()
"""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

__all__ = ["FakeGrbl", "DEFAULT_SETTINGS"]

#: ``$$`` of a stock 3-axis GRBL 1.1h with X set up as a turntable in degrees
#: (1.8 deg motor, 16 microsteps, 4:1 belt: 35.556 steps per degree).
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 1, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0,
    32: 0, 100: 35.556, 101: 250.0, 102: 250.0, 110: 7200.0, 111: 500.0, 112: 500.0,
    120: 360.0, 121: 10.0, 122: 10.0, 130: 720.0, 131: 200.0, 132: 200.0,
}
_INT_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
_REALTIME = {0x3F: "?", 0x21: "!", 0x7E: "~", 0x18: "\x18"}
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)")
_G_GROUPS = {0: "motion", 1: "motion", 4: "nonmodal", 53: "nonmodal", 92: "nonmodal",
             17: "plane", 20: "units", 21: "units", 90: "distance", 91: "distance",
             94: "feedmode", 54: "wcs"}
_LINE_MAX = 80  # GRBL's LINE_BUFFER_SIZE
_HOLD_DECEL_S = 0.05  # time a feed hold takes to stop (scaled by speedup)


@dataclass
class _Block:
    """One planned straight move in machine coordinates."""

    start: list[float]
    target: list[float]
    rate: float  # units/min
    duration: float  # simulated seconds
    elapsed: float = 0.0


class FakeGrbl:
    """A GRBL 1.1 controller simulated on a pty pair; connect to :attr:`port`.

    Parameters
    ----------
    axes : str
        ``"XYZ"`` (stock GRBL) or ``"XYZA"`` (a 4-axis build: ``$103`` etc.
        and four position values).
    speedup : float
        Simulated time runs this many times faster than real time (motion,
        dwell, homing, feed-hold deceleration).
    alarm_at_start : bool
        Power up in ALARM (homing enabled with the homing lock), as GRBL does.
    homing_fails : bool
        ``$H`` ends with ``ALARM:9`` (limit switch not found).
    homing_time_s : float
        Simulated duration of a homing cycle.
    limit_at : dict, optional
        ``{"X": 95.0}``: a hard limit trips when that axis reaches that
        machine position (``ALARM:1``, then only a reset is accepted).
    settings : dict, optional
        ``$`` settings overriding :data:`DEFAULT_SETTINGS` (``{22: 0}`` disables homing).
    cycle_start_delay_s : float
        Real seconds between the ``ok`` of a motion line and the start of the
        cycle (GRBL starts it once its serial buffer is empty): the state is
        ``Idle`` meanwhile, so a driver must not take ``Idle`` for "done".
    silent : bool
        Read everything and answer nothing (a port that is not a GRBL).
    version, build : str
        Reported by the banner and ``$I``.

    Attributes
    ----------
    port : str
        Path of the slave tty (``/dev/pts/N``).
    received : list of str
        Every line received, as sent (comments and spaces kept).
    realtime : list of str
        The real-time characters received other than ``?`` (``!``, ``~``, ``\\x18``).
    status_queries : int
        How many ``?`` were received.
    """

    def __init__(self, axes: str = "XYZ", speedup: float = 1.0, alarm_at_start: bool = False,
                 homing_fails: bool = False, homing_time_s: float = 2.0,
                 limit_at: dict[str, float] | None = None, settings: dict[int, float] | None = None,
                 cycle_start_delay_s: float = 0.02, silent: bool = False,
                 version: str = "1.1h", build: str = "20190830") -> None:
        if axes not in ("XYZ", "XYZA"):
            raise ValueError(f"axes must be 'XYZ' or 'XYZA', got {axes!r}")
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        self.axes = axes
        self.speedup = float(speedup)
        self.homing_fails = homing_fails
        self.homing_time_s = float(homing_time_s)
        self.limit_at = dict(limit_at or {})
        self.cycle_start_delay_s = float(cycle_start_delay_s)
        self.silent = silent
        self.version, self.build = version, build
        self.settings = dict(DEFAULT_SETTINGS)
        if axes == "XYZA":
            self.settings.update({103: 35.556, 113: 7200.0, 123: 360.0, 133: 720.0})
        self.settings.update(settings or {})
        self.received: list[str] = []
        self.realtime: list[str] = []
        self.status_queries = 0
        self._lock = threading.RLock()
        self._mpos = [0.0] * len(axes)
        self._state = "Alarm" if alarm_at_start else "Idle"
        self._critical = False  # after a hard limit only a reset is accepted
        self._reset_parser()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or CR/LF translation before a client sets the port up
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="FakeGrbl", daemon=True)
        self._thread.start()
        with self._lock:
            self._reset_messages(alarm_code=None)  # power-up banner (lost if nobody listens)

    # --- inspection ------------------------------------------------------------
    @property
    def state(self) -> str:
        """Machine state as a status report names it (``Idle``, ``Run``, ``Hold:0``...)."""
        with self._lock:
            return self._state

    @property
    def moving(self) -> bool:
        """Whether a move is running or queued."""
        with self._lock:
            return bool(self._queue)

    def position(self, axis: str = "X") -> float:
        """Machine position of one axis (units), on the step the stepper stands on now."""
        with self._lock:
            return self._steps(self._mpos)[self.axes.index(axis)]

    def work_position(self, axis: str = "X") -> float:
        """Work position (machine position minus the work offset) of one axis."""
        with self._lock:
            i = self.axes.index(axis)
            return self._mpos[i] - self._g54[i] - self._g92[i]

    def hang(self) -> None:
        """Stop answering from now on (a controller that froze or lost power)."""
        self.silent = True

    def close(self) -> None:
        """Stop the thread and close both ends of the pty."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> FakeGrbl:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the controller's loop ---------------------------------------------------
    def _reset_parser(self) -> None:
        n = len(self.axes)
        self._queue: deque[_Block] = deque()
        self._lines: deque[str] = deque()
        self._rx = bytearray()
        self._overflow = False
        self._motion = 0
        self._absolute = True
        self._inches = False
        self._feed: float | None = None
        self._g54 = getattr(self, "_g54", [0.0] * n)  # persistent (EEPROM)
        self._g92 = [0.0] * n  # cleared by a reset
        self._blocked: tuple | None = None  # ("dwell", seconds left) or ("home", seconds left)
        self._cycle_at: float | None = None
        self._hold_left = 0.0
        self._report = False
        self._reports_since_wco = 0
        self._wco_sent: list[float] | None = None
        self._last = time.monotonic()

    def _send(self, text: str) -> None:
        if self.silent:
            return
        data = (text + "\r\n").encode("ascii")
        while data:
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                time.sleep(0.001)
                continue
            except OSError:
                return
            data = data[n:]

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.002)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO while no client holds the slave: nothing to read
                    data = b""
                    time.sleep(0.002)
                with self._lock:
                    for b in data:
                        self._byte(b)
            with self._lock:
                self._tick()

    def _byte(self, b: int) -> None:
        if self.silent:
            if b not in _REALTIME and b not in (10, 13):
                self._rx.append(b)
            elif b in (10, 13) and self._rx:
                self.received.append(self._rx.decode("ascii", "replace"))
                self._rx.clear()
            return
        rt = _REALTIME.get(b)
        if rt == "?":
            self.status_queries += 1
            if not self._critical and not (self._blocked and self._blocked[0] == "home"):
                self._report = True  # one report per loop turn however many '?' came
            return
        if rt is not None:
            self.realtime.append(rt)
            {"!": self._feed_hold, "~": self._resume, "\x18": self._soft_reset}[rt]()
            return
        if b >= 0x80:  # override commands: accepted and ignored here
            return
        if b in (10, 13):
            text = self._rx.decode("ascii", "replace")
            self.received.append(text)
            self._lines.append("\x00" if self._overflow else text)
            self._rx.clear()
            self._overflow = False
        elif len(self._rx) >= _LINE_MAX:
            self._overflow = True
        else:
            self._rx.append(b)

    def _tick(self) -> None:
        now = time.monotonic()
        dt = (now - self._last) * self.speedup
        self._last = now
        if self._critical:
            return
        self._advance(now, dt)
        if self._blocked is not None:
            kind, left = self._blocked
            if kind == "dwell" and not self._queue:
                left -= dt
                if left <= 0:
                    self._blocked = None
                    self._send("ok")
                else:
                    self._blocked = (kind, left)
            elif kind == "home":
                left -= dt
                if left <= 0:
                    self._blocked = None
                    self._finish_homing()
                else:
                    self._blocked = (kind, left)
        while self._blocked is None and self._lines and not self._critical:
            self._line(self._lines.popleft())
        if self._report:
            self._report = False
            self._send(self._status())

    def _advance(self, now: float, dt: float) -> None:
        if self._state.startswith("Hold"):
            if self._state == "Hold:1":
                self._hold_left -= dt
                if self._hold_left <= 0:
                    self._state = "Hold:0"
            return
        if not self._queue:
            return
        if self._state == "Idle":
            if self._cycle_at is None:
                self._cycle_at = now + self.cycle_start_delay_s
            if now < self._cycle_at:
                return
            self._state = "Run"
            self._cycle_at = None
        if self._state != "Run":
            return
        while self._queue and dt > 0:
            blk = self._queue[0]
            step = min(dt, blk.duration - blk.elapsed)
            blk.elapsed += step
            dt -= step
            f = 1.0 if blk.duration <= 0 else blk.elapsed / blk.duration
            self._mpos = [s + (t - s) * f for s, t in zip(blk.start, blk.target, strict=True)]
            if self._check_limits():
                return
            if blk.elapsed >= blk.duration:
                self._mpos = list(blk.target)
                self._queue.popleft()
        if not self._queue:
            self._state = "Idle"

    def _check_limits(self) -> bool:
        for axis, where in self.limit_at.items():
            i = self.axes.index(axis)
            blk = self._queue[0]
            if (blk.start[i] - where) * (self._mpos[i] - where) <= 0 and blk.start[i] != where:
                self._mpos[i] = where
                self._queue.clear()
                self._blocked = None
                self._state = "Alarm"
                self._critical = True
                self._send("ALARM:1")
                self._send("[MSG:Reset to continue]")
                return True
        return False

    # --- real-time commands ----------------------------------------------------
    def _feed_hold(self) -> None:
        if self._state == "Run":
            self._state = "Hold:1"
            self._hold_left = _HOLD_DECEL_S
        elif self._state == "Idle" and self._queue:
            self._state = "Hold:0"  # a queued cycle held before it started

    def _resume(self) -> None:
        if self._state == "Hold:0":
            self._state = "Run" if self._queue else "Idle"

    def _soft_reset(self) -> None:
        moving = self._state in ("Run", "Hold:1") or (
            self._blocked is not None and self._blocked[0] == "home")
        code = None
        if moving:
            code = 6 if self._state == "Home" else 3
            self._state = "Alarm"
        elif self._state.startswith("Hold"):
            self._state = "Idle"
        self._critical = False
        self._reset_parser()
        self._reset_messages(alarm_code=code)

    def _reset_messages(self, alarm_code: int | None) -> None:
        if alarm_code is not None:
            self._send(f"ALARM:{alarm_code}")
        self._send("")
        self._send(f"Grbl {self.version} ['$' for help]")
        if self._state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

    # --- status report -----------------------------------------------------------
    def _fmt(self, values: list[float]) -> str:
        scale = 1 / 25.4 if int(self.settings[13]) else 1.0
        digits = 4 if int(self.settings[13]) else 3
        return ",".join(f"{v * scale:.{digits}f}" for v in values)

    def _steps(self, values: list[float]) -> list[float]:
        out = []
        for i, v in enumerate(values):
            spu = float(self.settings.get(100 + i, 250.0))
            out.append(round(v * spu) / spu)  # the steppers stand on whole steps
        return out

    def _status(self) -> str:
        pos = self._steps(self._mpos)
        wco = [a + b for a, b in zip(self._g54, self._g92, strict=True)]
        if int(self.settings[10]) & 1:
            fields = [self._state, "MPos:" + self._fmt(pos)]
        else:
            wpos = [p - w for p, w in zip(pos, wco, strict=True)]
            fields = [self._state, "WPos:" + self._fmt(wpos)]
        rate = self._queue[0].rate if self._state == "Run" and self._queue else 0.0
        fields.append(f"FS:{rate:.0f},0")
        self._reports_since_wco += 1
        every = 10 if self._state in ("Run", "Hold:0", "Hold:1", "Home") else 30
        if wco != self._wco_sent or self._reports_since_wco >= every:
            fields.append("WCO:" + self._fmt(wco))
            self._wco_sent = list(wco)
            self._reports_since_wco = 0
        return "<" + "|".join(fields) + ">"

    # --- lines -------------------------------------------------------------------
    def _line(self, raw: str) -> None:
        if raw == "\x00":
            self._send("error:11")
            return
        line = re.sub(r"\([^)]*\)", "", raw).split(";")[0]
        line = line.replace(" ", "").replace("\t", "").upper()
        if not line:
            self._send("ok")  # an empty line is valid, "for syncing purposes"
            return
        if line.startswith("$"):
            self._system(line)
            return
        if self._state == "Alarm":
            self._send("error:9")
            return
        err = self._gcode(line)
        if err is not None:
            self._send(f"error:{err}")

    def _system(self, line: str) -> None:
        idle_or_alarm = self._state in ("Idle", "Alarm")
        if line == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
        elif line == "$$":
            if not idle_or_alarm:
                return self._send("error:8")
            for k in sorted(self.settings):
                v = self.settings[k]
                self._send(f"${k}={int(v)}" if k in _INT_SETTINGS else f"${k}={v:.3f}")
        elif line == "$I":
            self._send(f"[VER:{self.version}.{self.build}:]")
            self._send("[OPT:V,15,128]")
        elif line == "$G":
            mode = f"G{self._motion} G54 G17 {'G20' if self._inches else 'G21'} " \
                   f"{'G90' if self._absolute else 'G91'} G94 M5 M9 T0 F{self._feed or 0:g} S0"
            self._send(f"[GC:{mode}]")
        elif line == "$#":
            self._send("[G54:" + self._fmt(self._g54) + "]")
            self._send("[G92:" + self._fmt(self._g92) + "]")
            self._send("[TLO:0.000]")
        elif line == "$X":
            if self._state == "Alarm":
                self._state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
        elif line == "$H":
            if not int(self.settings[22]):
                return self._send("error:5")
            if not idle_or_alarm:
                return self._send("error:8")
            self._state = "Home"
            self._blocked = ("home", self.homing_time_s)
            return  # the ok comes when the cycle ends
        elif re.fullmatch(r"\$\d+=[-+]?(\d+\.?\d*|\.\d+)", line):
            key, value = line[1:].split("=")
            if int(key) not in self.settings:
                return self._send("error:3")
            if not idle_or_alarm:
                return self._send("error:8")
            self.settings[int(key)] = float(value)
        else:
            return self._send("error:3")
        self._send("ok")

    def _finish_homing(self) -> None:
        if self.homing_fails:
            self._state = "Alarm"
            self._send("ALARM:9")
            self._send("ok")
            self._reset_parser()
            self._reset_messages(alarm_code=None)
            return
        pulloff = float(self.settings[27])
        # Homing towards +max without HOMING_FORCE_SET_ORIGIN leaves MPos at -pull-off.
        self._mpos = self._steps([-pulloff] * len(self.axes))
        self._state = "Idle"
        self._send("ok")

    def _gcode(self, line: str) -> int | None:
        words: dict[str, float] = {}
        gs: dict[str, int] = {}
        i = 0
        while i < len(line):
            letter = line[i]
            if not letter.isalpha():
                return 1
            m = _NUMBER.match(line, i + 1)
            if m is None:
                return 2
            value = float(m.group(0))
            i = m.end()
            if letter == "G":
                if value != int(value) or int(value) not in _G_GROUPS:
                    return 20
                group = _G_GROUPS[int(value)]
                if group in gs:
                    return 21
                gs[group] = int(value)
            elif letter in "FNP" or letter in self.axes:
                if letter in words:
                    return 25
                words[letter] = value
            else:
                return 20  # M, S, T and axes this build lacks are not handled here
        if "N" in words and not 1 <= words["N"] <= 9_999_999:
            return 27
        if "units" in gs:
            self._inches = gs["units"] == 20
        if "F" in words:
            if words["F"] < 0:
                return 4
            self._feed = self._to_mm(words["F"])
        if "distance" in gs:
            self._absolute = gs["distance"] == 90
        if "motion" in gs:
            self._motion = gs["motion"]
        axes = {a: words[a] for a in self.axes if a in words}
        nonmodal = gs.get("nonmodal")
        if nonmodal == 4:
            if "P" not in words:
                return 28
            if words["P"] < 0:
                return 4
            self._blocked = ("dwell", words["P"])
            return None  # ok once the planner is empty and the dwell is over
        if nonmodal == 92:
            if not axes:
                return 26
            end = self._planned_end()
            for a, v in axes.items():
                k = self.axes.index(a)
                self._g92[k] = end[k] - self._g54[k] - self._to_mm(v)
            self._send("ok")
            return None
        if axes:
            if self._motion == 1 and not self._feed:
                return 22
            self._plan(axes, machine=nonmodal == 53)
        self._send("ok")
        return None

    def _to_mm(self, v: float) -> float:
        return v * 25.4 if self._inches else v

    def _planned_end(self) -> list[float]:
        return list(self._queue[-1].target) if self._queue else list(self._mpos)

    def _plan(self, axes: dict[str, float], machine: bool) -> None:
        start = self._planned_end()
        target = list(start)
        for a, v in axes.items():
            k = self.axes.index(a)
            offset = 0.0 if machine else self._g54[k] + self._g92[k]
            target[k] = (offset + self._to_mm(v)) if self._absolute or machine \
                else start[k] + self._to_mm(v)
        moved = [k for k in range(len(target)) if target[k] != start[k]]
        if not moved:
            return
        max_rate = min(float(self.settings.get(110 + k, 500.0)) for k in moved)
        rate = max_rate if self._motion == 0 else min(float(self._feed or 0.0), max_rate)
        dist = math.dist(start, target)
        self._queue.append(_Block(start, target, rate, dist / rate * 60.0))
