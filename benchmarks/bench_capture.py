"""Speed of the capture loop against the device emulators: frames/s, overhead per frame, drops.

Not a test: it prints a table (and writes it as JSON with ``--json PATH``). Run with
``python benchmarks/bench_capture.py``; no ``xvfb-run`` needed: it starts its own
two-screen Xvfb (``-screen 0 1280x1024x24 -screen 1 1920x1080x24``, a free display
number chosen by ``-displayfd``) and stops it at the end, and sets ``PYLON_CAMEMU=1``.

Rows (each says what it measures in the output):

1. the capture loop (:func:`fringescan.devices.capture.capture_session`) with the
   all-virtual rig of ``examples/rigs/virtual.yml``: the reference, no driver at all
   (its per-frame time is the scene's render and the PNG write);
2. Basler camera through pypylon against pylon's emulation serving a folder of
   pre-rendered 1280x1024 16-bit TIFFs (``image_source``), virtual projector: the pylon
   path alone;
3. the emulated rig of ``examples/rigs/emulated.yml``: pylon emulation fed by the virtual
   scene, the screen projector on Xvfb screen 1, the GRBL emulator; with the split of the
   per-frame time into render / TIFF hand-off / pylon / screen / check / write;
4. the screen projector alone: ``show()`` of 1920x1080 patterns, presented round trip;
5. Aravis's fake GigE Vision camera (``arv-fake-gv-camera-0.8``), software trigger,
   512x512 Mono16, through the capture loop with a virtual projector, inside a private
   network namespace (``unshare -n``, loopback up) as ``tests/test_aravis_camera.py`` does;
6. the LightCrafter 4500 command layer on the fake DLPC350 pyusb backend: configure and
   validate a 24-pattern 1-bit sequence;
7. the GRBL emulator: the protocol overhead of a 30 deg move beyond its kinematic time.

Overhead per frame is the capture loop's own figure (``CaptureReport.overhead_ms``: the
time from ``show`` to a checked frame, minus the exposure); frames/s is frames over the
loop's whole time, turntable moves and pattern generation included. A row whose library,
binary or permission is missing is printed as skipped with the reason. No assertions.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PROTOCOL = "demo"
EXPOSURE_MS = 10.0


# --------------------------------------------------------------------------- the machine
def machine() -> dict:
    """CPU model and core count (from /proc/cpuinfo where there is one) and library versions."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    out: dict[str, Any] = {"cpu": cpu, "cores": os.cpu_count(), "usable_cores": usable,
                           "python": platform.python_version(), "numpy": np.__version__,
                           "system": f"{platform.system()} {platform.release()}"}
    import importlib.metadata as md

    for key, dists in (("pypylon", ("pypylon",)), ("aravis-python", ("aravis-python",)),
                       ("PySide6", ("PySide6", "PySide6-Essentials")), ("pyusb", ("pyusb",)),
                       ("pyserial", ("pyserial",)),
                       ("opencv", ("opencv-python", "opencv-python-headless",
                                   "opencv-contrib-python", "opencv-contrib-python-headless"))):
        for dist in dists:
            with contextlib.suppress(md.PackageNotFoundError):
                out[key] = md.version(dist)
                break
    return out


# --------------------------------------------------------------------------- Xvfb
@contextlib.contextmanager
def xvfb() -> Iterator[str | None]:
    """A private two-screen Xvfb on a free display number; yields ``:N`` (None if none)."""
    from fringescan.devices.base import DeviceError
    from fringescan.devices.screen import start_virtual_display, stop_virtual_display

    try:
        display, proc = start_virtual_display()
    except DeviceError:
        yield None
        return
    try:
        yield display
    finally:
        stop_virtual_display(proc)


# --------------------------------------------------------------------------- timers
class Stages:
    """Wall time of named calls (one list of seconds per stage), by wrapping callables."""

    def __init__(self) -> None:
        self.times: dict[str, list[float]] = {}

    def timed(self, name: str, fn: Callable, keep: Callable[..., bool] | None = None
              ) -> Callable:
        """``fn`` wrapped to record its duration under ``name`` (when ``keep(*args)``)."""
        lst = self.times.setdefault(name, [])

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if keep is None or keep(*args, **kwargs):
                    lst.append(time.perf_counter() - t0)

        return wrapper

    def wrap(self, obj: Any, attr: str, name: str) -> None:
        """Time ``obj.attr(...)`` calls (an instance attribute shadows the method)."""
        object.__setattr__(obj, attr, self.timed(name, getattr(obj, attr)))

    def ms(self) -> dict[str, dict]:
        """Per stage: calls, median and total milliseconds."""
        return {k: {"calls": len(v), "median_ms": 1e3 * float(np.median(v)) if v else 0.0,
                    "total_ms": 1e3 * float(np.sum(v))} for k, v in self.times.items()}


@contextlib.contextmanager
def patched(module: Any, attr: str, new: Any) -> Iterator[None]:
    """Replace a module attribute for the duration (benchmark instrumentation only)."""
    old = getattr(module, attr)
    setattr(module, attr, new)
    try:
        yield
    finally:
        setattr(module, attr, old)


# --------------------------------------------------------------------------- capture rows
def scene_calibration(scene: Any) -> Any:
    """The calibration a session starts with on a virtual scene (its true parameters)."""
    from fringescan.processing.session import Calibration

    cfg = scene.config
    return Calibration(scene.camera_model(), scene.projector_model(),
                       turntable_axis_point=np.asarray(cfg.turntable_axis_point_mm),
                       turntable_axis_direction=np.asarray(cfg.turntable_axis_direction),
                       source="virtual rig: true parameters")


def run_capture(rig: Any, folder: Path, angles: list[float], calibration: Any,
                stages: Stages | None = None) -> dict:
    """Create a session and capture it with ``rig`` (opened and closed here), timed by stage.

    Returns the row's figures from the loop's :class:`CaptureReport` and the stage times.
    """
    import cv2

    from fringescan.devices import capture, virtual
    from fringescan.processing.patterns import get_protocol
    from fringescan.processing.session import Session

    stages = stages or Stages()
    protocol = copy.copy(get_protocol(PROTOCOL))  # its pattern() gets a timer: not the shared one
    with rig:
        session = Session.create(folder, protocol=protocol, calibration=calibration,
                                 angles_deg=angles, camera_bit_depth=rig.camera.bit_depth,
                                 device=rig.describe())
        stages.wrap(protocol, "pattern", "pattern generation")
        stages.wrap(rig.projector, "show", "projector show")
        stages.wrap(rig.camera, "grab", "camera grab")
        stages.wrap(session, "write_frame", "session write (PNG)")
        if rig.turntable is not None:
            stages.wrap(rig.turntable, "rotate_to", "turntable move (per view)")
        # The Basler driver's scene frames go through virtual.scene_frame and cv2.imwrite
        # (TIFF); the session writes with cv2.imencode, so imwrite here is the hand-off only.
        render = stages.timed("  scene render", virtual.scene_frame)
        tiff = stages.timed("  TIFF hand-off to pylon", cv2.imwrite)
        check = stages.timed("frame check", capture.check_frame)
        with patched(virtual, "scene_frame", render), patched(cv2, "imwrite", tiff), \
                patched(capture, "check_frame", check):
            report = capture.capture_session(session, rig, protocol=protocol)
    ov = np.asarray(report.overhead_ms, float)
    # The first frame of each view also casts the view's rays (virtual scene) or follows a
    # move: its overhead is not the steady per-frame cost, so p95 is also given without it.
    steady = np.delete(ov, np.arange(0, ov.size, protocol.n_frames)) if ov.size else ov
    return {"p95_steady_ms": float(np.percentile(steady, 95)) if steady.size else None,
            "frames": report.frames, "seconds": report.seconds,
            "frames_per_second": report.frames_per_second, "exposure_ms": report.exposure_ms,
            "median_overhead_ms": float(np.median(ov)) if ov.size else None,
            "p95_overhead_ms": float(np.percentile(ov, 95)) if ov.size else None,
            "max_overhead_ms": float(ov.max()) if ov.size else None,
            "dropped": report.dropped, "retried": report.retries,
            "warnings": list(report.warnings), "stages": stages.ms()}


def row_virtual(tmp: Path, views: int) -> dict:
    from fringescan.devices.rig import build_rig, load_rig_file

    path = ROOT / "examples" / "rigs" / "virtual.yml"
    rig = build_rig(load_rig_file(path), path=path)
    rig.camera.exposure_ms = EXPOSURE_MS
    out = run_capture(rig, tmp / "virtual", [30.0 * k for k in range(views)],
                      scene_calibration(rig.scene))
    out["note"] = ("examples/rigs/virtual.yml: virtual camera, projector, turntable; per frame "
                   "the scene's render (remap + noise; rays cast on each view's first frame) and "
                   "the PNG write, no driver; the virtual camera spends no exposure time, so "
                   "its overhead is render + check - 10 ms")
    return out


def prerender(folder: Path, scene: Any, n_views: int = 1) -> int:
    """The protocol's frames of view 0 rendered by ``scene``, as 16-bit TIFFs in name order."""
    import cv2

    from fringescan.devices.basler import scene_to_emulator_image
    from fringescan.devices.virtual import frame_seed
    from fringescan.processing.patterns import get_protocol

    protocol = get_protocol(PROTOCOL)
    folder.mkdir(parents=True)
    w, h = scene.config.projector_size
    scene.set_turntable(0.0)
    for i, spec in enumerate(protocol.frames()):
        scene.rng = np.random.default_rng(frame_seed(0, 0, i))
        img = scene.render(protocol.pattern(spec, size=(w, h)), exposure_ms=EXPOSURE_MS)
        data = scene_to_emulator_image(img, int(scene.config.camera_bits), 16)
        cv2.imwrite(str(folder / f"frame_{i:03d}.tiff"), data, [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    return protocol.n_frames


def row_basler_folder(tmp: Path, views: int) -> dict:
    from fringescan.devices.base import RigContext
    from fringescan.devices.basler import BaslerCamera
    from fringescan.devices.rig import Rig
    from fringescan.devices.virtual import VirtualProjector, scene_from_settings

    scene = scene_from_settings({"object": "bunny", "seed": 0})
    folder = tmp / "basler_images"
    n = prerender(folder, scene)
    cam = BaslerCamera(serial="0815-0000", pixel_format="Mono16",
                       bit_depth=int(scene.config.camera_bits), exposure_ms=EXPOSURE_MS,
                       width=1280, height=1024, image_source=str(folder), context=RigContext())
    proj = VirtualProjector(scene)
    spec = {"name": "basler image_source + virtual projector",
            "capture": {"trigger": "software", "retries": 2}}
    rig = Rig(spec, cam, proj, None, RigContext(projector=proj, camera=cam))
    # No turntable: every view at 0 deg, so the served images match each view's patterns.
    out = run_capture(rig, tmp / "basler", [0.0] * views, scene_calibration(scene))
    out["note"] = (f"pylon emulation 0815-0000, Mono16, serving {n} pre-rendered 1280x1024 "
                   "16-bit TIFFs in turn (image_source); virtual projector (no render): "
                   "software trigger, retrieve, copy, check, PNG write")
    return out


def row_emulated(tmp: Path, display: str | None, views: int) -> dict:
    from fringescan.devices.rig import build_rig, load_rig_file

    if display is None:
        return {"skipped": "Xvfb is not installed or did not start (Debian: xvfb)"}
    path = ROOT / "examples" / "rigs" / "emulated.yml"
    spec = load_rig_file(path)
    rig = build_rig(spec, path=path)
    out = run_capture(rig, tmp / "emulated", [30.0 * k for k in range(views)],
                      scene_calibration(rig.scene))
    rt = list(getattr(rig.projector, "round_trips_s", []))
    if rt:
        out["stages"]["  screen round trip (pipe + present)"] = {
            "calls": len(rt), "median_ms": 1e3 * float(np.median(rt)),
            "total_ms": 1e3 * float(np.sum(rt))}
    out["note"] = ("examples/rigs/emulated.yml: pylon emulation fed by the scene (render, "
                   "TIFF, ImageFilename, one acquisition per frame), screen projector on "
                   f"Xvfb {display}.1 (1920x1080), GRBL emulator 30 deg between views")
    return out


# --------------------------------------------------------------------------- screen alone
def row_screen(display: str | None, n: int) -> dict:
    if display is None:
        return {"skipped": "Xvfb is not installed or did not start (Debian: xvfb)"}
    import importlib.util

    if importlib.util.find_spec("PySide6") is None:
        return {"skipped": "PySide6 is not installed (gui extra)"}
    from fringescan.devices.screen import ScreenProjector
    from fringescan.processing.patterns import get_protocol

    protocol = get_protocol(PROTOCOL)
    specs = [s for s in protocol.frames() if s.kind == "fringe"][:4]
    patterns = [protocol.pattern(s, size=(1920, 1080)) for s in specs]
    times = []
    with ScreenProjector(screen=1, display=display, width=1920, height=1080) as proj:
        proj.show(patterns[0])  # the first draw maps the window: not timed
        proj.round_trips_s.clear()
        t_all = time.perf_counter()
        for k in range(n):
            t0 = time.perf_counter()
            proj.show(patterns[k % len(patterns)])
            times.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_all
        rt = list(proj.round_trips_s)
    ms = 1e3 * np.asarray(times)
    return {"frames": n, "seconds": total, "frames_per_second": n / total, "exposure_ms": None,
            "median_overhead_ms": float(np.median(ms)), "p95_overhead_ms": float(
                np.percentile(ms, 95)), "max_overhead_ms": float(ms.max()),
            "dropped": None, "retried": None,
            "stages": {"show (validate + gray8 + pipe + present)": {
                "calls": n, "median_ms": float(np.median(ms)), "total_ms": float(ms.sum())},
                "  round trip (pipe + present)": {
                "calls": len(rt), "median_ms": 1e3 * float(np.median(rt)),
                "total_ms": 1e3 * float(np.sum(rt))}},
            "note": f"ScreenProjector.show() of 1920x1080 fringes on Xvfb {display}.1, {n} "
                    "shows after one untimed; overhead column = time per show (no camera), of "
                    f"which the pipe + present round trip is {1e3 * float(np.median(rt)):.1f} "
                    "ms (median); the rest is validation and the 8-bit conversion"}


# --------------------------------------------------------------------------- Aravis
def aravis_child(folder: str, n_views: int) -> None:
    """Inside the namespace: the fake camera, the capture loop, raw Aravis; prints RESULT."""
    fake = subprocess.Popen(["arv-fake-gv-camera-0.8", "-i", "127.0.0.1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out: dict[str, Any] = {}
    try:
        from fringescan.devices.aravis_camera import AravisCamera
        from fringescan.devices.base import RigContext
        from fringescan.devices.rig import Rig
        from fringescan.devices.virtual import RigConfig, VirtualProjector, VirtualRig

        deadline = time.monotonic() + 10
        while not AravisCamera.detect() and time.monotonic() < deadline:
            time.sleep(0.05)
        scene = VirtualRig("plane", RigConfig(camera_size=(512, 512)))
        cam = AravisCamera(pixel_format="Mono16", exposure_ms=EXPOSURE_MS, trigger="software")
        proj = VirtualProjector(scene)
        rig = Rig({"name": "aravis fake + virtual projector",
                   "capture": {"trigger": "software", "retries": 2}},
                  cam, proj, None, RigContext(projector=proj, camera=cam))
        out = run_capture(rig, Path(folder), [0.0] * n_views, scene_calibration(scene))
        # The same trigger-and-pop straight on Aravis, for the emulator's own frame time.
        with AravisCamera(pixel_format="Mono16", exposure_ms=EXPOSURE_MS) as raw:
            stream, acam = raw._stream, raw._camera
            dts = []
            for _ in range(30):
                t0 = time.perf_counter()
                acam.software_trigger()
                buf = stream.timeout_pop_buffer(2_000_000)
                if buf is not None:
                    stream.push_buffer(buf)
                    dts.append(time.perf_counter() - t0)
            out["raw_aravis_ms"] = 1e3 * float(np.median(dts)) if dts else None
            out["model"] = raw.describe().get("model")
    except Exception as exc:  # reported in the row, not a traceback
        out = {"failed": f"{type(exc).__name__}: {exc}"}
    finally:
        fake.terminate()
        fake.wait(5)
    print("RESULT " + json.dumps(out))


def row_aravis(tmp: Path, n_views: int) -> dict:
    try:
        from fringescan.devices.aravis_camera import AravisCamera
    except ImportError as exc:
        return {"skipped": f"the Aravis driver does not import: {exc}"}
    ok, why = AravisCamera.availability()
    if not ok:
        return {"skipped": f"Aravis unavailable: {why}"}
    for tool in ("arv-fake-gv-camera-0.8", "unshare", "ip"):
        if shutil.which(tool) is None:
            return {"skipped": f"{tool} not found (apt install aravis-tools util-linux iproute2)"}
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        return {"skipped": f"no private network namespace here (unshare -n): "
                           f"{probe.stderr.strip()[:200]}"}
    proc = subprocess.run(
        ["unshare", "-n", "bash", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable,
         str(Path(__file__).resolve()), "--aravis-child", str(tmp / "aravis"), str(n_views)],
        capture_output=True, text=True, timeout=180)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if not lines:
        return {"failed": f"child exit {proc.returncode}: {proc.stderr.strip()[-400:]}"}
    out = json.loads(lines[-1][len("RESULT "):])
    if "failed" not in out:
        out["note"] = (f"arv-fake-gv-camera-0.8 in unshare -n, 512x512 Mono16, software trigger, "
                       f"virtual projector (no render); raw Aravis trigger + pop "
                       f"{out.get('raw_aravis_ms') or float('nan'):.1f} ms per frame (the "
                       "fake's frame clock)")
    return out


# --------------------------------------------------------------------------- LightCrafter
def row_lightcrafter(n: int) -> dict:
    try:
        import usb  # noqa: F401
    except ImportError:
        return {"skipped": "pyusb is not installed (lightcrafter extra)"}
    from fringescan.devices.fake_dlpc350 import FakeDLPC350Backend
    from fringescan.devices.lightcrafter import LightCrafter4500

    backend = FakeDLPC350Backend()
    board = backend.board
    times, reports, validate = [], [], []
    with LightCrafter4500(mode="pattern", backend=backend, timeout_ms=1000) as lcr:
        for _ in range(n):
            r0 = len(board.reports)
            t0 = time.perf_counter()
            lcr.configure_sequence(24, 1, exposure_us=4000, period_us=4000)
            times.append(time.perf_counter() - t0)
            reports.append(len(board.reports) - r0)
            t0 = time.perf_counter()
            lcr.validate()
            validate.append(time.perf_counter() - t0)
        entries = len(board.lut_entries())
    ms = 1e3 * np.asarray(times)
    return {"frames": n, "seconds": float(np.sum(times)),
            "frames_per_second": n / float(np.sum(times)), "exposure_ms": None,
            "median_overhead_ms": float(np.median(ms)), "p95_overhead_ms": float(
                np.percentile(ms, 95)), "max_overhead_ms": float(ms.max()),
            "dropped": None, "retried": None,
            "stages": {"configure + validate": {"calls": n, "median_ms": float(np.median(ms)),
                                                "total_ms": float(ms.sum())},
                       "  validate alone": {"calls": n,
                                            "median_ms": 1e3 * float(np.median(validate)),
                                            "total_ms": 1e3 * float(np.sum(validate))}},
            "note": f"LightCrafter4500.configure_sequence(24 x 1-bit, 4000/4000 us) incl. "
                    f"validate, on FakeDLPC350Backend through pyusb: {int(np.median(reports))} "
                    f"OUT reports each, LUT read back ({entries} entries); operations, not frames"}


# --------------------------------------------------------------------------- GRBL
def row_grbl(n: int) -> dict:
    try:
        import serial  # noqa: F401
    except ImportError:
        return {"skipped": "pyserial is not installed (serial extra)"}
    from fringescan.devices.grbl import GrblTurntable

    # The turntable section of examples/rigs/emulated.yml.
    times, queries = [], []
    with GrblTurntable("emulator", units_per_degree=1.0, feed_deg_per_min=36000,
                       settle_ms=0) as tt:
        rate = min(36000.0, float(tt.controller_settings.get(110, np.inf)))
        kinematic_s = 30.0 / rate * 60.0  # the emulator moves at constant rate (no ramps)
        fake = tt._fake
        for k in range(n):
            q0 = fake.status_queries
            t0 = time.perf_counter()
            tt.rotate_to(30.0 if k % 2 == 0 else 0.0)
            times.append(time.perf_counter() - t0)
            queries.append(fake.status_queries - q0)
        delay = fake.cycle_start_delay_s
    total = np.asarray(times)
    over = 1e3 * (total - kinematic_s)
    return {"frames": n, "seconds": float(total.sum()), "frames_per_second": n / total.sum(),
            "exposure_ms": None, "median_overhead_ms": float(np.median(over)),
            "p95_overhead_ms": float(np.percentile(over, 95)), "max_overhead_ms": float(
                over.max()), "dropped": None, "retried": None,
            "stages": {"move 30 deg": {"calls": n, "median_ms": 1e3 * float(np.median(total)),
                                       "total_ms": 1e3 * float(total.sum())}},
            "note": f"GrblTurntable('emulator').rotate_to(+/-30 deg) over a pty: move {n} x, "
                    f"kinematic {kinematic_s * 1e3:.0f} ms at {rate:g} deg/min ($110 caps the "
                    f"feed) subtracted; the overhead includes the emulator's "
                    f"{delay * 1e3:.0f} ms cycle-start delay and the 10 ms G4 dwell; "
                    f"{int(np.median(queries))} status queries per move; operations = moves"}


# --------------------------------------------------------------------------- output
COLUMNS = ("row", "frames", "frames/s", "exposure ms", "overhead ms (median)", "p95 ms",
           "all-in ms", "dropped", "retried")


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def print_table(title: str, rows: list[tuple[str, dict]]) -> None:
    print(title)
    print("overhead: the loop's CaptureReport.overhead_ms (pattern, show, wait, trigger, "
          "transfer, check and PNG write, minus the exposure; the turntable's moves are outside "
          "it); all-in: loop time / frames (everything)")
    name_w = max(len(n) for n, _ in rows) + 2
    head = f"{COLUMNS[0]:<{name_w}}" + "".join(f"{c:>12}" for c in COLUMNS[1:3]) + \
        "".join(f"{c:>22}" if i == 1 else f"{c:>12}" for i, c in enumerate(COLUMNS[3:]))
    print(head)
    print("-" * len(head))
    for name, r in rows:
        if "skipped" in r or "failed" in r:
            why = r.get("skipped") or r.get("failed")
            print(f"{name:<{name_w}}{'skipped' if 'skipped' in r else 'FAILED'}: {why}")
            continue
        cells = [_fmt(r["frames"]), _fmt(r["frames_per_second"]), _fmt(r["exposure_ms"], "g"),
                 _fmt(r["median_overhead_ms"]), _fmt(r["p95_overhead_ms"]),
                 _fmt(1e3 * r["seconds"] / r["frames"]), _fmt(r["dropped"]), _fmt(r["retried"])]
        print(f"{name:<{name_w}}" + "".join(f"{c:>12}" for c in cells[:3]) +
              "".join(f"{c:>22}" if i == 1 else f"{c:>12}" for i, c in enumerate(cells[3:])))
    print()
    for name, r in rows:
        if "note" in r:
            print(f"  {name.split()[0]}. {r['note']}")
            if r.get("p95_steady_ms") is not None:
                print(f"     p95 without each view's first frame {r['p95_steady_ms']:.1f} ms, "
                      f"max {r['max_overhead_ms']:.1f} ms; loop time {r['seconds']:.1f} s")
            if r.get("warnings"):
                print(f"     warnings: {'; '.join(r['warnings'])}")


def print_split(name: str, r: dict) -> None:
    """Per-frame split of a capture row: median and share of the loop's time per stage."""
    if "stages" not in r or not r.get("frames"):
        return
    st = r["stages"]
    frames = r["frames"]
    loop_ms = 1e3 * r["seconds"]
    print(f"\nsplit of {name} ({frames} frames, {loop_ms / frames:.1f} ms per frame of loop "
          "time; stages indented are inside the one above):")
    print(f"  {'stage':<44}{'calls':>7}{'median ms':>11}{'ms/frame':>10}{'share':>8}")
    top = []
    order = ["pattern generation", "turntable move (per view)",
             "projector show", "  screen round trip (pipe + present)", "camera grab",
             "  scene render", "  TIFF hand-off to pylon", "frame check", "session write (PNG)"]
    for stage in sorted(st, key=lambda s: order.index(s) if s in order else len(order)):
        v = st[stage]
        if not v["calls"]:
            continue
        per = v["total_ms"] / frames
        print(f"  {stage:<44}{v['calls']:>7}{v['median_ms']:>11.1f}{per:>10.1f}"
              f"{100 * v['total_ms'] / loop_ms:>7.0f}%")
        if not stage.startswith(" "):
            top.append((v["total_ms"], stage))
    # A scene-fed camera's grab holds the render (and the Basler's TIFF): the rest is the
    # camera's own path (pylon, exposure included).
    grab, rend = st.get("camera grab", {}), st.get("  scene render", {})
    tiff = st.get("  TIFF hand-off to pylon", {})
    if grab.get("calls") and rend.get("calls"):
        cam_ms = grab["total_ms"] - rend["total_ms"] - tiff.get("total_ms", 0.0)
        label = ("pylon (grab - render - TIFF; exposure incl.)" if tiff.get("calls") else
                 "camera (grab - render)")
        print(f"  {'  ' + label:<44}{'':>7}{'':>11}"
              f"{cam_ms / frames:>10.1f}{100 * cam_ms / loop_ms:>7.0f}%")
        top += [(rend["total_ms"], "scene render"), (cam_ms, label.split(" (")[0])]
        top = [t for t in top if t[1] != "camera grab"]
    accounted = sum(v["total_ms"] for s, v in st.items() if not s.startswith(" "))
    rest = loop_ms - accounted
    print(f"  {'rest of the loop (sleeps, progress, manifest)':<44}{'':>7}{'':>11}"
          f"{rest / frames:>10.1f}{100 * rest / loop_ms:>7.0f}%")
    if top:
        worst = max(top)
        print(f"  dominant stage: {worst[1]} ({100 * worst[0] / loop_ms:.0f}% of the loop time)")
        r["dominant_stage"] = worst[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH", help="also write the table as JSON")
    ap.add_argument("--views", type=int, default=3,
                    help="views of the demo protocol (14 frames each) in rows 1-3 (default 3)")
    ap.add_argument("--shows", type=int, default=100, help="screen shows in row 4")
    ap.add_argument("--aravis-views", type=int, default=7,
                    help="views of 14 frames in row 5 (default 7: 98 frames)")
    ap.add_argument("--operations", type=int, default=20, help="LightCrafter configures, row 6")
    ap.add_argument("--moves", type=int, default=10, help="GRBL 30 deg moves, row 7")
    ap.add_argument("--rows", default="1,2,3,4,5,6,7", help="rows to run, e.g. 1,3")
    ap.add_argument("--aravis-child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.aravis_child:
        aravis_child(args.aravis_child[0], int(args.aravis_child[1]))
        return
    # Before pypylon is imported: pylon reads it when its transport layers load.
    os.environ["PYLON_CAMEMU"] = "1"
    wanted = {int(x) for x in args.rows.split(",") if x.strip()}
    info = machine()
    t_start = time.perf_counter()
    print(f"fringescan capture benchmark: {info['cpu']}, {info['cores']} cores "
          f"({info['usable_cores']} usable), {info['system']}, Python {info['python']}, "
          f"numpy {info['numpy']}, pypylon {info.get('pypylon', '-')}, aravis-python "
          f"{info.get('aravis-python', '-')}, PySide6 {info.get('PySide6', '-')}, protocol "
          f"'{PROTOCOL}' (14 frames per view), exposure {EXPOSURE_MS:g} ms")
    names = {1: "1 virtual rig (reference)", 2: "2 Basler emu, image folder",
             3: "3 emulated rig (pylon+screen+GRBL)", 4: "4 screen show 1920x1080",
             5: "5 Aravis fake GV, 512x512 Mono16", 6: "6 LightCrafter configure+validate",
             7: "7 GRBL 30 deg move"}
    results: list[tuple[str, dict]] = []
    with tempfile.TemporaryDirectory(prefix="fringescan-bench-") as tmpdir, xvfb() as display:
        tmp = Path(tmpdir)
        if display is not None:
            os.environ["DISPLAY"] = display
            os.environ["QT_QPA_PLATFORM"] = "xcb"
            os.environ.pop("WAYLAND_DISPLAY", None)
        runs: dict[int, Callable[[], dict]] = {
            1: lambda: row_virtual(tmp, args.views),
            2: lambda: row_basler_folder(tmp, args.views),
            3: lambda: row_emulated(tmp, display, args.views),
            4: lambda: row_screen(display, args.shows),
            5: lambda: row_aravis(tmp, args.aravis_views),
            6: lambda: row_lightcrafter(args.operations),
            7: lambda: row_grbl(args.moves),
        }
        for k in sorted(wanted & set(runs)):
            if k in (2, 3):
                import importlib.util

                if importlib.util.find_spec("pypylon") is None:
                    results.append((names[k], {"skipped": "pypylon is not installed "
                                                          "(basler extra)"}))
                    continue
            try:
                r = runs[k]()
            except Exception as exc:  # a row that fails is reported, the others still run
                r = {"failed": f"{type(exc).__name__}: {exc}"}
            results.append((names[k], r))
            print(f"  ... row {k} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)
    print()
    print_table("capture loop against the emulators (software trigger)", results)
    for name, r in results:
        if name.startswith(("1 ", "2 ", "3 ")):
            print_split(name, r)
    print(f"\ntotal benchmark time {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"machine": info, "protocol": PROTOCOL, "exposure_ms": EXPOSURE_MS,
             "rows": [{"row": n, **r} for n, r in results]}, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
