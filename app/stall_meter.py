"""How long the window's event loop was blocked, and by what: the GUI tests' and benchmarks' meter.

:class:`StallMeter` keeps the measure the GUI tests have always printed, the
largest gap between ticks of a 10 ms ``QTimer`` (a gap is what a user feels),
and says what the gap was made of, because on a loaded machine a stall caused
by another process looks the same as one caused by our code:

- the CPU time each thread of this process used during the longest gap (read
  from the kernel's per-thread clocks, ``/proc/self/task``; a thread that ended
  during the gap is counted as "(threads that ended)"): the GUI thread's
  own work, a Python worker thread that held the GIL meanwhile, llvmpipe's
  rasteriser threads; what the gap's wall time has beyond the process's CPU
  is time this process was not running (other processes on the cores, or a
  wait on the X server);
- the GUI thread's own CPU time during that gap, which load from other
  processes hardly lengthens (``benchmarks/bench_gui_stall.py --callbacks``
  also times the window's GUI-thread callbacks one by one);
- where the GUI thread was (its Python stack, sampled by a watchdog thread
  while the gap was open; ``exec`` means inside Qt/C++: a VTK render
  or upload from a paint, or a wait for the GIL).

Timings are for printing, never for asserting (tests must not depend on the
machine's load).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import QTimer

__all__ = ["StallMeter", "StallSummary", "thread_cpu_times"]

_TASKS = "/proc/self/task"


def _thread_clock(tid: int) -> int:
    """The kernel's CPU-time clock of thread ``tid`` (Linux ``MAKE_THREAD_CPUCLOCK``)."""
    return ((~tid) << 3) | 6


def thread_cpu_times() -> dict[int, float]:
    """CPU time (s) of every thread of this process, by native thread id (Linux; else ``{}``)."""
    try:
        tids = os.listdir(_TASKS)
    except OSError:
        return {}
    out = {}
    for t in tids:
        tid = int(t)
        try:
            out[tid] = time.clock_gettime(_thread_clock(tid))
        except OSError:  # ended meanwhile
            pass
    return out


_NAMES: dict[int, str] = {}


def _thread_name(tid: int) -> str:
    """A readable name: the Python thread's, else the kernel's (Qt names its threads)."""
    if tid in _NAMES:
        return _NAMES[tid]
    for t in threading.enumerate():
        if t.native_id == tid and not t.name.startswith("Dummy"):
            _NAMES[tid] = t.name
            return t.name
    if tid not in _NAMES:
        try:
            _NAMES[tid] = Path(f"{_TASKS}/{tid}/comm").read_text().strip() or str(tid)
        except OSError:
            _NAMES[tid] = str(tid)
    return _NAMES[tid]


def _stack_text(frame) -> str:
    """The innermost frame and up to three of ours (``fringescan`` or ``app/``) outside it."""
    stack = traceback.extract_stack(frame)
    ours = [f for f in stack if "fringescan" in f.filename or "/app/" in f.filename]
    return " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}"
                       for f in [stack[-1], *ours[::-1][:3]])


@dataclass
class StallSummary:
    """The figures of one measured phase (all times in seconds)."""

    gap: float = 0.0  #: longest gap between 10 ms ticks (what the user feels)
    gap_where: str = ""  #: the GUI thread's stack during it
    gap_cpu: dict[str, float] = field(default_factory=dict)  #: CPU per thread during it
    gui_cpu: float = 0.0  #: the GUI thread's CPU during it (its own blocking)
    process_cpu: float = 0.0  #: all threads of this process during it
    ticks: int = 0

    def others(self, n: int = 2) -> list[tuple[str, float]]:
        """The ``n`` threads other than the GUI thread that used most CPU during the gap."""
        items = [(k, v) for k, v in self.gap_cpu.items() if k != "GUI" and v >= 0.0005]
        return sorted(items, key=lambda kv: -kv[1])[:n]


class StallMeter:
    """Largest gap between ticks of a 10 ms QTimer: how long the event loop was blocked.

    A watchdog thread samples the GUI thread's stack while a gap is open, so
    :attr:`where` names the code that blocked longest; the module docstring
    lists the other figures (:meth:`summary`). Create, :meth:`start` and
    :meth:`stop` it on the GUI thread.
    """

    def __init__(self, interval_ms: int = 10) -> None:
        self.timer = QTimer()
        self.timer.setInterval(int(interval_ms))
        self.timer.timeout.connect(self._tick)
        self.last: float | None = None
        self.max_gap = 0.0
        self.ticks = 0
        self.where = ""
        self._running = False
        self._gui_thread = threading.get_ident()
        self._gui_tid = threading.get_native_id()
        self._cpu: dict[int, float] = {}
        self._proc = 0.0
        self._gap_cpu: dict[int, float] = {}
        self._gap_ended = 0.0  # CPU of threads that ended during the longest gap
        self._gap_where = ""  # sampled during the open gap, kept if it becomes the longest

    # ---------------------------------------------------------------- GUI thread
    def _tick(self) -> None:
        now = time.perf_counter()
        cpu = thread_cpu_times()
        proc = time.process_time()  # counts threads that ended, too
        if self.last is not None and now - self.last > self.max_gap:
            self.max_gap = now - self.last
            self._gap_cpu = {t: c - self._cpu.get(t, 0.0) for t, c in cpu.items()}
            self._gap_ended = max(0.0, proc - self._proc - sum(self._gap_cpu.values()))
            for t, c in self._gap_cpu.items():  # named now: a worker thread may end soon
                if c > 0.0005 and t != self._gui_tid:
                    _thread_name(t)
            self.where = self._gap_where
        self._gap_where = ""
        self._cpu, self._proc = cpu, proc
        self.last = now
        self.ticks += 1

    # ---------------------------------------------------------------- watchdog thread
    def _watch(self) -> None:
        while self._running:
            time.sleep(0.01)
            last = self.last
            gap = time.perf_counter() - last if last is not None else 0.0
            if gap > max(self.max_gap, 0.05):
                frame = sys._current_frames().get(self._gui_thread)
                if frame is not None:
                    self._gap_where = _stack_text(frame)

    def start(self) -> None:
        """Start ticking and watching (call on the GUI thread)."""
        self.last = time.perf_counter()
        self._cpu, self._proc = thread_cpu_times(), time.process_time()
        self.timer.start()
        self._running = True
        threading.Thread(target=self._watch, daemon=True, name="stall-watchdog").start()

    def stop(self) -> None:
        """Stop ticking (the figures stay)."""
        self.timer.stop()
        self._running = False

    # ---------------------------------------------------------------- figures
    def summary(self) -> StallSummary:
        """The figures of the measured phase (:class:`StallSummary`)."""
        named: dict[str, float] = {}
        for tid, c in self._gap_cpu.items():
            key = "GUI" if tid == self._gui_tid else _thread_name(tid)
            named[key] = named.get(key, 0.0) + c
        if self._gap_ended > 0.0005:
            named["(threads that ended)"] = self._gap_ended
        return StallSummary(gap=self.max_gap, gap_where=self.where, gap_cpu=named,
                            gui_cpu=named.get("GUI", 0.0),
                            process_cpu=sum(self._gap_cpu.values()) + self._gap_ended,
                            ticks=self.ticks)

    def report(self) -> str:
        """The longest stall in ms and where the GUI thread was then."""
        return f"{1000 * self.max_gap:.0f} ms" + (f" (in {self.where})" if self.where else "")

    def details(self) -> str:
        """What the longest stall was made of: CPU ms per thread of this process during it."""
        s = self.summary()
        others = ", ".join(f"{k} {1000 * v:.0f}" for k, v in s.others(3))
        return (f"during it, CPU ms: GUI thread {1000 * s.gui_cpu:.0f}"
                + (f", {others}" if others else "")
                + f"; the whole process {1000 * s.process_cpu:.0f} of {1000 * s.gap:.0f} "
                  "wall (the rest: the process was not running)")
