"""The window's longest event-loop stalls over several runs: capture, process, graph run, stitch.

Not a test: it prints a table. Each run drives a real ``MainWindow`` as
``tests/gui/test_window.py`` does (the virtual rig's bunny, ``--views`` views
of the demo protocol, 1280 x 1024 camera): capture, process and draw the view
clouds, run the default graph from the editor (a worker thread in this
process), stitch + mesh + texture and draw the textured mesh. Per phase it
prints what :class:`fringescan.app.stall_meter.StallMeter` measures:

- ``gap``: the longest gap between ticks of a 10 ms timer (what a user feels),
  and where the GUI thread was then (``exec``: inside Qt/C++);
- ``GUI cpu``: the GUI thread's own CPU time during that gap, and the other
  thread of this process that used most CPU during it (a worker holding the
  GIL shows here); ``proc``: all threads; what the gap has beyond ``proc`` is
  time the process did not run (load from other processes, X server waits);
- with ``--callbacks``, the slowest GUI-thread callback of the viewport and
  window (their wall time, one call).

A machine loaded by other processes lengthens ``gap`` but hardly ``GUI cpu``:
the load average is printed with each run so figures taken under load can be
told apart.

Run: ``python benchmarks/bench_gui_stall.py --runs 3`` (starts its own Xvfb
when ``DISPLAY`` is unset; ``--display :NN`` picks its number).
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PHASES = ("capture", "process+draw", "graph run", "stitch+mesh+draw")


def _settle(app, seconds: float = 0.3) -> None:
    """Run the event loop a moment: a tab switch draws its first frame before the next
    phase is measured, as a user clicks the tab and then the button."""
    t0 = time.perf_counter()
    _wait(app, lambda: time.perf_counter() - t0 > seconds, seconds + 5, "settling")


def _wait(app, done, timeout_s: float, what: str) -> None:
    """Run the event loop (``exec``, as a user's window does) until ``done()``, else fail."""
    from PySide6.QtCore import QEventLoop, QTimer

    if done():
        return
    loop = QEventLoop()
    poll = QTimer()
    poll.setInterval(20)
    poll.timeout.connect(lambda: done() and loop.quit())
    expired = []
    QTimer.singleShot(int(1000 * timeout_s), lambda: (expired.append(True), loop.quit()))
    poll.start()
    loop.exec()
    poll.stop()
    if not done():
        raise TimeoutError(f"{what}: not finished after {timeout_s:.0f} s")


class _Flag:
    """Records that a signal fired (and its arguments)."""

    def __init__(self, signal) -> None:
        self.args = None
        signal.connect(self._fired)

    def _fired(self, *args) -> None:
        self.args = args

    def __bool__(self) -> bool:
        return self.args is not None


class CallbackTimes:
    """Wall time of named GUI-thread callbacks: the longest single call per phase.

    With ``profile=True`` each call runs under ``cProfile`` and the profile of the
    slowest one is kept (its top functions are printed with the table).
    """

    def __init__(self, profile: bool = False) -> None:
        self.longest: dict[str, float] = {}
        self.profiles: dict[str, str] = {}
        self.profile = profile
        self._depth = 0

    def wrap(self, cls, name: str) -> None:
        fn = getattr(cls, name)
        label = f"{cls.__name__}.{name}"

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            prof = None
            if self.profile and self._depth == 0:  # the outermost callback only
                import cProfile

                prof = cProfile.Profile()
                prof.enable()
            self._depth += 1
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t
                self._depth -= 1
                if prof is not None:
                    prof.disable()
                if dt > self.longest.get(label, 0.0):
                    self.longest[label] = dt
                    if prof is not None:
                        self.profiles[label] = _top(prof)

        setattr(cls, name, timed)

    def take(self) -> tuple[str, float, str]:
        """The slowest callback since the last take (name, s, profile text), and reset."""
        name, dt = max(self.longest.items(), key=lambda kv: kv[1], default=("", 0.0))
        text = self.profiles.get(name, "")
        self.longest, self.profiles = {}, {}
        return name, dt, text


def _top(prof, n: int = 14) -> str:
    import io
    import pstats

    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(n)
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if "ncalls" in ln), 0)
    return "\n".join(lines[start:start + n + 1])


def _instrument(times: CallbackTimes) -> None:
    from pyvistaqt.rwi import QVTKRenderWindowInteractor

    from fringescan.app.gui import MainWindow
    from fringescan.app.image_views import ImageViews
    from fringescan.app.viewport import Viewport

    for name in ("_drain", "show_cloud", "show_mesh", "show_session", "show_model",
                 "_model_drawn", "reset_view", "remove"):
        times.wrap(Viewport, name)
    for name in ("_processed_view_read", "_graph_run_finished", "_view_processed",
                 "_show_results", "_process_finished", "_model_finished"):
        if hasattr(MainWindow, name):
            times.wrap(MainWindow, name)
    for name in ("set_maps", "refresh", "set_view"):
        if hasattr(ImageViews, name):
            times.wrap(ImageViews, name)
    times.wrap(QVTKRenderWindowInteractor, "paintEvent")


def _one_run(app, folder: Path, views: int, times: CallbackTimes | None) -> list[dict]:
    from PySide6.QtCore import QSettings

    from fringescan.app.gui import MainWindow
    from fringescan.app.stall_meter import StallMeter

    settings = QSettings(str(folder / "settings.ini"), QSettings.Format.IniFormat)
    w = MainWindow(settings=settings)
    w.show()
    from fringescan.app.graph_editor import kernels_preloaded

    _wait(app, lambda: w.viewport.plotter is not None and w.viewport.warmed, 60, "viewport")
    _wait(app, kernels_preloaded, 120, "the editor's kernel preload")
    panel = w.session_panel
    panel.set_settings(panel.settings().__class__(object="bunny", protocol="demo",
                                                  views=views, step_deg=360.0 / views))
    panel.folder.setText(str(folder / "bunny"))
    rows = []

    def phase(name: str, start, done, timeout_s: float) -> None:
        if times is not None:
            times.take()
        load = os.getloadavg()[0]
        meter = StallMeter()
        meter.start()
        start()
        _wait(app, done, timeout_s, name)
        meter.stop()
        _wait(app, lambda: not panel.is_busy and not w.editor.is_running, 10, name)
        rows.append({"phase": name, "summary": meter.summary(), "load": load,
                     "callback": times.take() if times is not None else ("", 0.0, "")})

    captured = _Flag(panel.capture_finished)
    failed = _Flag(panel.work_failed)
    phase("capture", panel.capture_button.click, lambda: captured or failed, 600)
    if failed:
        raise RuntimeError(f"capture failed: {failed.args[0]}")
    processed, drawn = _Flag(panel.process_finished), _Flag(w.viewport.clouds_shown)
    phase("process+draw", panel.process_button.click, lambda: (processed and drawn) or failed,
          900)
    if failed:
        raise RuntimeError(f"processing failed: {failed.args[0]}")
    w.tabs.setCurrentIndex(2)
    _settle(app)
    ran, run_failed = _Flag(w.editor.run_finished), _Flag(w.editor.run_failed)
    phase("graph run", w.editor.run_button.click, lambda: ran or run_failed, 300)
    if run_failed:
        raise RuntimeError(f"graph run failed: {run_failed.args[0]}")
    w.viewport.remove("graph_result")
    w.tabs.setCurrentIndex(0)
    _settle(app)
    meshed, shown = _Flag(panel.model_finished), _Flag(w.viewport.model_shown)
    phase("stitch+mesh+draw", panel.model_button.click, lambda: (meshed and shown) or failed,
          900)
    if failed:
        raise RuntimeError(f"stitch + mesh failed: {failed.args[0]}")
    w.close()
    w.deleteLater()
    app.processEvents()
    return rows


def _table(results: list[list[dict]], callbacks: bool) -> str:
    head = (f"{'run':>3} {'phase':<17} {'gap ms':>6} {'GUI cpu':>7} {'proc':>5} "
            f"{'busiest other thread':<24} {'load':>5}  where")
    lines = [head, "-" * len(head)]
    for k, rows in enumerate(results, 1):
        for r in rows:
            s = r["summary"]
            other = s.others(1)
            other_text = f"{other[0][0][:16]} {1000 * other[0][1]:.0f}" if other else "-"
            lines.append(
                f"{k:>3} {r['phase']:<17} {1000 * s.gap:>6.0f} {1000 * s.gui_cpu:>7.0f} "
                f"{1000 * s.process_cpu:>5.0f} {other_text:<24} "
                f"{r['load']:>5.2f}  {s.gap_where or '-'}")
            if callbacks and r["callback"][0]:
                name, dt, prof = r["callback"]
                lines.append(f"{'':>29}slowest callback: {name} {1000 * dt:.0f} ms")
                if prof:
                    lines.extend(f"{'':>33}{ln}" for ln in prof.splitlines())
    lines.append("")
    worst = {p: max(1000 * r["summary"].gap for rows in results for r in rows
                    if r["phase"] == p) for p in PHASES}
    lines.append("longest gap per phase over the runs (ms): "
                 + "; ".join(f"{p} {v:.0f}" for p, v in worst.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="runs of the four phases (default 3)")
    ap.add_argument("--views", type=int, default=12, help="turntable views (default 12)")
    ap.add_argument("--display", default=None,
                    help="X display for an Xvfb started here (default: $DISPLAY, else :97)")
    ap.add_argument("--callbacks", action="store_true",
                    help="also time the viewport's and window's GUI-thread callbacks")
    ap.add_argument("--profile", action="store_true",
                    help="with --callbacks: cProfile the slowest callback of each phase")
    ap.add_argument("--keep", default=None,
                    help="keep each run's session folder under this folder (run_N/bunny)")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.views < 2:
        ap.error("--runs must be at least 1 and --views at least 2")
    xvfb = None
    if args.display or not os.environ.get("DISPLAY"):
        if shutil.which("Xvfb") is None:
            ap.error("no DISPLAY and no Xvfb to start one (apt install xvfb)")
        display = args.display or ":97"
        xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1920x1080x24",
                                 "-nolisten", "tcp"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        os.environ["DISPLAY"] = display
        time.sleep(1.0)
    os.environ.setdefault("QT_API", "pyside6")
    try:
        from PySide6.QtWidgets import QApplication

        app = QApplication.instance() or QApplication([])
        times = CallbackTimes(args.profile) if args.callbacks else None
        if times is not None:
            _instrument(times)
        print(f"{os.cpu_count()} CPUs; {args.views} views; load average before: "
              f"{os.getloadavg()[0]:.2f}", flush=True)
        results = []
        for k in range(args.runs):
            with tempfile.TemporaryDirectory(prefix="fringescan-stall-") as tmp:
                folder = Path(tmp)
                if args.keep:
                    folder = Path(args.keep) / f"run_{k + 1}"
                    folder.mkdir(parents=True, exist_ok=True)
                t = time.perf_counter()
                results.append(_one_run(app, folder, args.views, times))
                print(f"run {k + 1}: {time.perf_counter() - t:.0f} s", flush=True)
        print(_table(results, args.callbacks))
    finally:
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
