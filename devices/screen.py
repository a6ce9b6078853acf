"""Screen projector: a monitor or video projector showing patterns in a full-screen window.

The window belongs to a helper process, ``python -m fringescan.app.projector_window``
(Qt, PySide6), that the driver starts and talks to over pipes; this module
never imports Qt. Each :meth:`ScreenProjector.show` sends the pattern as 8-bit
gray levels (``floor(p*255 + 1/2)``, replicated to RGB by the window) and
returns when the helper reports it presented: drawn 1:1 into device pixels,
flushed to the X server and confirmed by a round trip (the helper module's
docstring says what that guarantees and what it does not: no vertical blank
on Xvfb, a display's own lag on real hardware, which ``latency_ms`` covers).

Protocol: the driver writes a JSON header line then the raw ``(H, W)`` uint8
bytes; the helper answers ``ready {...}``, ``presented <time.time()>`` or
``error <message>``, one line each. Every read has a timeout; a helper that
dies is a :class:`~fringescan.devices.base.DeviceError` quoting its stderr.

Choosing the screen: ``screen`` is the index in Qt's list of screens for the
``display``. With separate X screens (``Xvfb :N -screen 0 ... -screen 1 ...``,
display ``:N``) Qt lists every X screen of the connection, the display's
default screen first, so index ``k`` is X screen ``k``; with several monitors
on one X screen (RandR, Xinerama) it is Qt's order, and ``screen_name``
(``HDMI-1``) picks one by name. ``fringescan devices`` lists them
(:meth:`ScreenProjector.detect`).
"""

from __future__ import annotations

import collections
import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fringescan.devices.base import (
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    Projector,
    RigContext,
    Setting,
)

__all__ = ["HELPER_MODULE", "ScreenProjector", "list_screens", "to_gray8"]

#: The helper, run by module name (``devices/`` does not import ``fringescan.app``).
HELPER_MODULE = "fringescan.app.projector_window"
_STDERR_LINES = 30


def to_gray8(pattern: np.ndarray) -> np.ndarray:
    """Pattern in [0, 1] to the 8-bit gray levels the window shows (round half up).

    The same rounding as :func:`fringescan.processing.patterns.quantize`, so a
    pattern quantized to 8 bits is shown exactly.

    Examples
    --------
    >>> to_gray8(np.array([[0.0, 0.5, 1.0, 2 / 255]])).tolist()
    [[0, 128, 255, 2]]
    """
    q = np.asarray(pattern, dtype=np.float64) * 255.0
    q += 0.5  # in place: a 1080p pattern is 16 MB of float64
    np.floor(q, out=q)
    np.clip(q, 0, 255, out=q)
    return q.astype(np.uint8)


def _helper_env(display: str | None, env: Mapping[str, str] | None) -> dict[str, str]:
    out = dict(os.environ)
    if display is not None:
        out["DISPLAY"] = display
        out["QT_QPA_PLATFORM"] = "xcb"  # a display string names an X server
    out.update(env or {})
    return out


def _check_display(display: str | None, env: Mapping[str, str]) -> None:
    # Without a display Qt's xcb plugin aborts the helper with a core dump: say what to set.
    if (display is None and sys.platform.startswith("linux")
            and not any(env.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"))):
        raise DeviceError("screen projector: no display (DISPLAY is not set); set the rig "
                          "file's projector 'display' setting (e.g. ':0') or DISPLAY")


def list_screens(display: str | None = None, env: Mapping[str, str] | None = None,
                 timeout_s: float = 20.0) -> list[dict]:
    """The screens Qt sees on ``display`` (helper ``--list``), geometry in device pixels.

    Returns
    -------
    list of dict
        ``index``, ``name``, ``manufacturer``, ``model``, ``serial``, ``x``,
        ``y``, ``width``, ``height`` (device pixels), ``device_pixel_ratio``,
        ``depth``, ``refresh_hz``.

    Raises
    ------
    DeviceError
        No display, or the helper failed (its stderr is quoted); a
        :class:`~fringescan.devices.base.DeviceTimeout` past ``timeout_s``.
    """
    full_env = _helper_env(display, env)
    _check_display(display, full_env)
    cmd = [sys.executable, "-m", HELPER_MODULE, "--list"]
    try:
        res = subprocess.run(cmd, env=full_env, capture_output=True, timeout=timeout_s,
                             stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise DeviceTimeout(f"screen projector: listing the screens of display "
                            f"{full_env.get('DISPLAY')!r} took over {timeout_s:g} s") from exc
    tail = res.stderr.decode(errors="replace").strip()[-2000:]
    if res.returncode != 0:
        raise DeviceError(f"screen projector: the helper could not list the screens of display "
                          f"{full_env.get('DISPLAY')!r} (exit {res.returncode}): {tail}")
    try:
        return list(json.loads(res.stdout.decode().strip().splitlines()[-1])["screens"])
    except (ValueError, KeyError, IndexError) as exc:
        raise DeviceError(f"screen projector: the helper's screen list is unreadable: "
                          f"{res.stdout[:200]!r} {tail}") from exc


def _pick(screens: list[dict], screen: int, screen_name: str | None, where: str) -> dict:
    names = ", ".join(f"{s['index']}: {s['name']!r} {s['width']}x{s['height']}" for s in screens)
    if screen_name is not None:
        hits = [s for s in screens if s["name"] == screen_name]
        if len(hits) != 1:
            what = "no screen" if not hits else f"{len(hits)} screens"
            raise DeviceError(f"screen projector: {what} named {screen_name!r} on {where} "
                              f"(screens {names}); set 'screen' to an index instead")
        return hits[0]
    if not 0 <= screen < len(screens):
        raise DeviceError(f"screen projector: no screen {screen} on {where}; it has "
                          f"{len(screens)} ({names}): set 'screen' to one of these")
    return screens[screen]


class ScreenProjector(Projector):
    """A full-screen, borderless window on one screen, drawn in device pixels.

    Parameters
    ----------
    screen : int
        Index of the screen in Qt's list for ``display`` (see the module notes).
    screen_name : str, optional
        The screen's name (``HDMI-1``); overrides ``screen``.
    display : str, optional
        X display (``:0``, ``:1.1``); default the environment's ``DISPLAY``.
    width, height : int, optional
        The resolution expected; opening refuses a screen of another size. When
        not given, the screen is asked once at construction.
    latency_ms : float
        Time from "presented" to steady light (display pipeline, projector
        input lag); the capture loop waits it after each pattern.
    timeout_s : float
        Longest wait for the helper to start, or to present one pattern.
    env : mapping, optional
        Extra environment for the helper (``QT_QPA_PLATFORM``, ``QT_SCALE_FACTOR``).
    helper_args : sequence of str, optional
        Extra helper arguments (diagnostics).

    Notes
    -----
    Bit depth 8: ``show`` sends ``floor(p*255 + 1/2)``, which the window draws
    as the same gray level in R, G and B with no scaling, smoothing or colour
    management. The window is frameless, always on top, covers the screen and
    hides the cursor.
    """

    driver_name = "screen"
    summary = "a monitor or video projector on a display output: full-screen window (Qt helper)"
    requires = ("PySide6",)
    extra = "gui"
    settings = (
        Setting("screen", "int", 0, range=(0, 255),
                description="screen index as `fringescan devices` lists it (separate X screens "
                            ":N.0, :N.1: the X screen number)"),
        Setting("screen_name", "str", None,
                description="screen name (e.g. HDMI-1) instead of the index"),
        Setting("display", "str", None,
                description="X display, e.g. ':0' (default: the environment's DISPLAY)"),
        Setting("width", "int", None, range=(1, 16384), unit="px",
                description="expected width; a screen of another size is refused"),
        Setting("height", "int", None, range=(1, 16384), unit="px",
                description="expected height; a screen of another size is refused"),
        Setting("latency_ms", "float", 0.0, range=(0.0, 10000.0), unit="ms",
                description="wait after each pattern is presented (display and projector lag)"),
        Setting("timeout_s", "float", 10.0, range=(0.5, 600.0), unit="s",
                description="longest wait for the window to open or a pattern to be presented"),
    )

    def __init__(self, screen: int = 0, screen_name: str | None = None,
                 display: str | None = None, width: int | None = None,
                 height: int | None = None, latency_ms: float = 0.0, timeout_s: float = 10.0,
                 *, env: Mapping[str, str] | None = None,
                 helper_args: Sequence[str] = ()) -> None:
        self.screen = int(screen)
        self.screen_name = screen_name
        self.display = display
        self.timeout_s = float(timeout_s)
        self._env = dict(env or {})
        self._helper_args = [str(a) for a in helper_args]
        if (width is None) != (height is None):
            raise ValueError("screen projector: give both width and height, or neither")
        self._expected = None if width is None else (int(width), int(height))
        if self._expected is None:
            info = _pick(list_screens(display, self._env, self.timeout_s), self.screen,
                         screen_name, self._where())
            resolution = (info["width"], info["height"])
        else:
            resolution = self._expected
        super().__init__(resolution, 8)
        self.latency_ms = float(latency_ms)
        self.info: dict = {}
        self._proc: subprocess.Popen | None = None
        self._lines: queue.Queue = queue.Queue()
        self._stderr: collections.deque = collections.deque(maxlen=_STDERR_LINES)
        self._threads: list[threading.Thread] = []
        #: Seconds from sending each pattern to its "presented" reply (the last 1000).
        self.round_trips_s: collections.deque = collections.deque(maxlen=1000)

    # --- declaration -------------------------------------------------------------
    @classmethod
    def detect(cls) -> list[DetectedDevice]:
        """The screens of the environment's display (none without a display)."""
        try:
            _check_display(None, os.environ)
        except DeviceError:
            return []
        out = []
        for s in list_screens():
            desc = " ".join(v for v in (s["manufacturer"], s["model"]) if v) or "screen"
            out.append(DetectedDevice(
                str(s["index"]), f"{desc} {s['name']!r}, {s['width']}x{s['height']} px",
                {k: s[k] for k in ("name", "x", "y", "width", "height", "device_pixel_ratio",
                                   "refresh_hz", "serial")}))
        return out

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any],
                      context: RigContext | None = None) -> ScreenProjector:
        return cls(**settings)

    def describe(self) -> dict:
        """Driver, screen model and serial, geometry, and the settings in force.

        Examples
        --------
        >>> p = ScreenProjector(1, width=1920, height=1080, display=":5")
        >>> d = p.describe()
        >>> d["driver"], d["resolution"], d["bit_depth"], d["settings"]["screen"]
        ('screen', [1920, 1080], 8, 1)
        """
        i = self.info
        model = " ".join(v for v in (i.get("manufacturer"), i.get("model")) if v) or None
        return {
            "driver": self.driver_name,
            "model": model or (f"screen {i['name']!r}" if i else None),
            "serial": i.get("serial") or None,
            "firmware": None,
            "resolution": list(self.resolution),
            "bit_depth": self.bit_depth,
            "screen_geometry": ([i["x"], i["y"], i["width"], i["height"]] if i else None),
            "device_pixel_ratio": i.get("device_pixel_ratio"),
            "refresh_hz": i.get("refresh_hz"),
            "platform": i.get("platform"),
            "qt": i.get("qt"),
            "presented": "flushed to the window system and confirmed by a round trip "
                         "(not synchronised to the vertical blank)",
            "settings": {"screen": self.screen, "screen_name": self.screen_name,
                         "display": self.display,
                         "width": None if self._expected is None else self._expected[0],
                         "height": None if self._expected is None else self._expected[1],
                         "latency_ms": self.latency_ms, "timeout_s": self.timeout_s},
        }

    # --- helper process ----------------------------------------------------------
    def _where(self) -> str:
        env = _helper_env(self.display, self._env)
        return f"display {env.get('DISPLAY') or env.get('WAYLAND_DISPLAY')!r}"

    def _name(self) -> str:
        what = repr(self.screen_name) if self.screen_name is not None else self.screen
        return f"screen projector (screen {what} on {self._where()})"

    def _pump_stdout(self, stream) -> None:
        for line in iter(stream.readline, b""):
            self._lines.put(line.decode(errors="replace").rstrip("\n"))
        self._lines.put(None)

    def _pump_stderr(self, stream) -> None:
        for line in iter(stream.readline, b""):
            self._stderr.append(line.decode(errors="replace").rstrip())

    def _stderr_tail(self) -> str:
        for t in self._threads[1:]:
            t.join(0.5)  # let the stderr pump catch the helper's last words
        tail = " | ".join(line for line in self._stderr if line.strip())
        return f"; its stderr: {tail[-1500:]}" if tail else ""

    def _dead(self, doing: str) -> DeviceError:
        code = None if self._proc is None else self._proc.poll()
        if code is None and self._proc is not None:
            try:
                code = self._proc.wait(1.0)
            except subprocess.TimeoutExpired:
                code = None
        return DeviceError(f"{self._name()}: the window helper died while {doing} (exit {code})"
                           f"{self._stderr_tail()}; check the display and that PySide6 works "
                           f"(python -m {HELPER_MODULE} --list)")

    def _reply(self, doing: str, timeout_s: float) -> str:
        """The helper's next protocol line: raises on timeout, death or ``error``."""
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise DeviceTimeout(f"{self._name()}: no answer from the window helper within "
                                f"{timeout_s:g} s while {doing}; raise 'timeout_s' or check the "
                                f"display{self._stderr_tail()}") from None
        if line is None:
            raise self._dead(doing)
        if line.startswith("error "):
            raise DeviceError(f"{self._name()}: {line[6:]}")
        return line

    def _open(self) -> None:
        env = _helper_env(self.display, self._env)
        _check_display(self.display, env)
        cmd = [sys.executable, "-m", HELPER_MODULE, "--screen", str(self.screen),
               *self._helper_args]
        if self.screen_name is not None:
            cmd += ["--screen-name", self.screen_name]
        self._lines = queue.Queue()
        self._stderr.clear()
        try:
            self._proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as exc:
            raise DeviceError(f"{self._name()}: cannot start the window helper: {exc}") from exc
        self._threads = [threading.Thread(target=f, args=(s,), daemon=True,
                                          name=f"screen-projector-{n}")
                         for f, s, n in ((self._pump_stdout, self._proc.stdout, "out"),
                                         (self._pump_stderr, self._proc.stderr, "err"))]
        for t in self._threads:
            t.start()
        try:
            line = self._reply("opening the window", self.timeout_s)
            if not line.startswith("ready "):
                raise DeviceError(f"{self._name()}: unexpected answer from the helper: "
                                  f"{line[:200]!r}")
            self.info = json.loads(line[6:])
            size = (self.info["width"], self.info["height"])
            if size != self.resolution:
                raise DeviceError(
                    f"{self._name()}: the screen is {size[0]}x{size[1]} px, the rig file expects "
                    f"{self.resolution[0]}x{self.resolution[1]}: set the screen's mode to that "
                    "resolution, choose another screen, or correct 'width'/'height'")
        except BaseException:
            self._stop()
            raise

    def _send(self, data: bytes, doing: str) -> None:
        """Write to the helper's stdin within the timeout (a frozen helper cannot block us)."""
        proc = self._proc
        err: list[BaseException] = []

        def write() -> None:
            try:
                proc.stdin.write(data)
                proc.stdin.flush()
            except (OSError, ValueError) as exc:  # BrokenPipe: the helper has gone
                err.append(exc)

        t = threading.Thread(target=write, daemon=True, name="screen-projector-in")
        t.start()
        t.join(self.timeout_s)
        if t.is_alive():
            proc.kill()  # unblocks the writer
            raise DeviceTimeout(f"{self._name()}: the window helper took no input for "
                                f"{self.timeout_s:g} s while {doing}; it was killed")
        if err:
            raise self._dead(doing)

    def _show(self, pattern: np.ndarray) -> float:
        if self._proc is None or self._proc.poll() is not None:
            raise self._dead("showing a pattern")
        gray = to_gray8(pattern)
        h, w = gray.shape
        header = json.dumps({"cmd": "show", "width": w, "height": h}).encode() + b"\n"
        t0 = time.perf_counter()
        self._send(header + gray.tobytes(), "sending a pattern")
        line = self._reply("presenting a pattern", self.timeout_s)
        self.round_trips_s.append(time.perf_counter() - t0)
        if not line.startswith("presented "):
            raise DeviceError(f"{self._name()}: unexpected answer from the helper: "
                              f"{line[:200]!r}")
        return float(line.split()[1])

    def show_image(self, image: np.ndarray) -> float:
        """Show a uint8 image as it is: gray ``(H, W)`` or RGB ``(H, W, 3)`` (the frames a
        DMD board decodes into bit planes); returns the presentation time.

        Raises
        ------
        ValueError
            On a wrong size or dtype.
        DeviceError
            As :meth:`show`.
        """
        self._require_open()
        img = np.ascontiguousarray(image)
        w, h = self.resolution
        if img.dtype != np.uint8 or img.shape[:2] != (h, w) or img.ndim not in (2, 3) or (
                img.ndim == 3 and img.shape[2] != 3):
            raise ValueError(f"image must be uint8 ({h}, {w}) or ({h}, {w}, 3), got "
                             f"{img.dtype} {img.shape}")
        if self._proc is None or self._proc.poll() is not None:
            raise self._dead("showing an image")
        header = {"cmd": "show", "width": w, "height": h}
        if img.ndim == 3:
            header["channels"] = 3
        t0 = time.perf_counter()
        self._send(json.dumps(header).encode() + b"\n" + img.tobytes(), "sending an image")
        line = self._reply("presenting an image", self.timeout_s)
        self.round_trips_s.append(time.perf_counter() - t0)
        if not line.startswith("presented "):
            raise DeviceError(f"{self._name()}: unexpected answer from the helper: "
                              f"{line[:200]!r}")
        return float(line.split()[1])

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            try:
                proc.stdin.write(b'{"cmd": "quit"}\n')
                proc.stdin.flush()
            except (OSError, ValueError):
                pass
            try:
                proc.wait(min(self.timeout_s, 3.0))
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(2.0)
        for t in self._threads:
            t.join(1.0)  # the pumps end at the helper's end of file
        for s in (proc.stdin, proc.stdout, proc.stderr):
            try:
                s.close()
            except OSError:
                pass

    def _close(self) -> None:
        self._stop()

    def __del__(self) -> None:
        # A projector dropped without close() must not leave a window on the screen.
        try:
            self._stop()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


# --------------------------------------------------------------------------- virtual displays
def start_virtual_display(screens: Sequence[tuple[int, int]] = ((1280, 1024), (1920, 1080)),
                          timeout_s: float = 20.0) -> tuple[str, subprocess.Popen]:
    """Start a private Xvfb with these screens on a free display number.

    For the emulated rig and the tests: the screen projector on screen 1 of a
    display nobody looks at. ``-displayfd`` lets the server pick the number, so
    parallel runs never collide; it listens on no TCP port.

    Returns
    -------
    display, process
        ``":N"`` and the server (terminate it when done; :func:`stop_virtual_display`).

    Raises
    ------
    DeviceError
        Xvfb is not installed or did not start (its error output is named).
    """
    import select
    import shutil

    if shutil.which("Xvfb") is None:
        raise DeviceError("Xvfb is not installed (Debian: apt install xvfb)")
    read_fd, write_fd = os.pipe()
    cmd = ["Xvfb", "-displayfd", str(write_fd), "-nolisten", "tcp", "-noreset"]
    for k, (w, h) in enumerate(screens):
        cmd += ["-screen", str(k), f"{int(w)}x{int(h)}x24"]
    proc = subprocess.Popen(cmd, pass_fds=(write_fd,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    os.close(write_fd)
    number = b""
    deadline = time.monotonic() + timeout_s
    while not number.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([read_fd], [], [], 0.5)
        if ready:
            chunk = os.read(read_fd, 16)
            if not chunk:
                break
            number += chunk
    os.close(read_fd)
    if not number.strip():
        proc.kill()
        err = proc.communicate(timeout=5)[1][-500:]
        raise DeviceError(f"Xvfb did not start: {err!r}")
    return f":{int(number)}", proc


def stop_virtual_display(proc: subprocess.Popen) -> None:
    """Stop a server of :func:`start_virtual_display` (terminate, then kill)."""
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
