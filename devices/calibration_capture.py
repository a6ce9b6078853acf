"""Calibration captures with a rig (board poses under Gray code) and the projector latency.

``fringescan calibrate capture`` and the window's calibration dialog run the
same plan: per board pose the rig projects OpenCV's ``GrayCodePattern``
sequence for its projector (column bits then row bits, MSB first, each as
pattern then inverse, then white and black) and writes one folder per pose,
``OUT/pose_000/0000_col00.png ...``, which ``fringescan calibrate procam``
reads. Every frame goes through the session capture's show / settle / flush /
grab / check / retry step (:mod:`fringescan.devices.capture`). The white frame
is taken first, so a pose without a visible board is refused at once (the user
retakes it); a finished pose is also decoded and its board corners mapped to the
projector as ``calibrate procam`` will, so a pose the calibration cannot use is
refused before the board moves. A pose is written into ``pose_NNN.partial`` and
renamed when it is complete: an interrupted capture keeps only whole poses,
and ``--resume`` continues it.

With a virtual scene (the virtual rig, or an emulated rig) "moving the board"
is emulated: pose k replaces the scene by :func:`~fringescan.devices.boards.board_rig`
at the k-th of :func:`~fringescan.devices.boards.board_poses`, as the session
capture swaps in its reference plane, and nobody is asked.

:func:`measure_latency` times the projector: black, then white, frames as fast
as the camera gives them until the lit area is brighter than half way between
the black and white levels; the latency is the start of that frame's exposure
minus the time the projector reported white on screen.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from fringescan.devices.base import DeviceError, DeviceTimeout, Projector
from fringescan.devices.capture import CaptureReport, _sleep_ms, _take, choose_exposure
from fringescan.processing.patterns import FrameSpec

__all__ = [
    "CAPTURE_FORMAT",
    "CalibrationPlan",
    "CalibrationStep",
    "CalibrationCaptureReport",
    "DelayedProjector",
    "LatencyResult",
    "PoseRejected",
    "PoseResult",
    "capture_calibration",
    "capture_pose",
    "finished_poses",
    "measure_latency",
    "open_capture_folder",
    "pose_folder",
    "run_pose_job",
]

CAPTURE_FORMAT = "fringescan-calibration-capture"
CAPTURE_VERSION = 1
MANIFEST = "capture.json"


class PoseRejected(DeviceError):
    """A pose the calibration cannot use (no board, too little decoded): retake it."""


# --------------------------------------------------------------------------- the sequence
@dataclass(frozen=True)
class CalibrationStep:
    """One frame of the calibration sequence.

    Attributes
    ----------
    index : int
        Position in ``calibrate procam``'s file order.
    kind : {"gray", "white", "black"}
    axis : {"x", "y"}
        Column (x) or row (y) code of a Gray frame.
    bit : int or None
        Gray bit, 0 = MSB.
    inverse : bool
        The inverse of the bit's pattern.
    """

    index: int
    kind: str
    axis: str = "x"
    bit: int | None = None
    inverse: bool = False

    @property
    def name(self) -> str:
        """File stem: ``0000_col00``, ``0001_col00_inv``, ..., ``0044_white``, ``0045_black``."""
        if self.kind != "gray":
            return f"{self.index:04d}_{self.kind}"
        what = "col" if self.axis == "x" else "row"
        return f"{self.index:04d}_{what}{self.bit:02d}" + ("_inv" if self.inverse else "")

    @property
    def spec(self) -> FrameSpec:
        """The capture loop's frame description (the Gray code counts 1 px periods)."""
        if self.kind != "gray":
            return FrameSpec(self.kind)
        return FrameSpec("gray", axis=self.axis, period_px=1.0, bit=self.bit)


class CalibrationPlan:
    """OpenCV ``GrayCodePattern`` order for one projector, plus white and black.

    Parameters
    ----------
    projector_size : (int, int)
        ``(width, height)`` in pixels.

    Notes
    -----
    ``ceil(log2 W)`` column and ``ceil(log2 H)`` row bits of the reflected Gray
    code of the pixel index (1 px stripes at the LSB), MSB first, each bit as
    pattern then inverse: exactly ``cv2.structured_light.GrayCodePattern.generate()``
    (the tests compare them image by image), then white, then black, as
    ``calibrate procam --projector WxH`` expects. Patterns are made one at a
    time (46 full-HD float images would take 760 MB).

    Examples
    --------
    >>> plan = CalibrationPlan((1920, 1080))
    >>> plan.n_col_bits, plan.n_row_bits, len(plan.steps)
    (11, 11, 46)
    >>> [s.name for s in plan.steps[:2]] + [s.name for s in plan.steps[-3:]]
    ['0000_col00', '0001_col00_inv', '0043_row10_inv', '0044_white', '0045_black']
    >>> p = CalibrationPlan((8, 4))
    >>> p.pattern(p.steps[4])[0].tolist()  # column LSB: gray(u) & 1
    [0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0]
    """

    def __init__(self, projector_size: tuple[int, int]) -> None:
        from fringescan.processing.patterns import _gray_profile

        w, h = (int(v) for v in projector_size)
        if w < 2 or h < 2:
            raise ValueError(f"projector_size must be at least 2x2, got {projector_size!r}")
        self.projector_size = (w, h)
        self.n_col_bits = int(math.ceil(math.log2(w)))
        self.n_row_bits = int(math.ceil(math.log2(h)))
        # One profile per axis (bits x extent): a pattern is one of its rows, broadcast.
        self._profiles = {"x": _gray_profile(w, self.n_col_bits, 1.0, False),
                          "y": _gray_profile(h, self.n_row_bits, 1.0, False)}
        steps: list[CalibrationStep] = []
        for axis, n in (("x", self.n_col_bits), ("y", self.n_row_bits)):
            for b in range(n):
                for inv in (False, True):
                    steps.append(CalibrationStep(len(steps), "gray", axis, b, inv))
        steps.append(CalibrationStep(len(steps), "white"))
        steps.append(CalibrationStep(len(steps), "black"))
        self.steps: tuple[CalibrationStep, ...] = tuple(steps)

    @property
    def white(self) -> CalibrationStep:
        return self.steps[-2]

    @property
    def black(self) -> CalibrationStep:
        return self.steps[-1]

    def pattern(self, step: CalibrationStep) -> np.ndarray:
        """The ``(H, W)`` float64 pattern of one step (0 or 1)."""
        w, h = self.projector_size
        if step.kind == "white":
            return np.ones((h, w))
        if step.kind == "black":
            return np.zeros((h, w))
        row = self._profiles[step.axis][step.bit]
        if step.inverse:
            row = 1.0 - row
        if step.axis == "x":
            return np.broadcast_to(row[None, :], (h, w))
        return np.broadcast_to(row[:, None], (h, w))

    def to_dict(self) -> dict:
        """What ``capture.json`` records of the sequence."""
        w, h = self.projector_size
        return {"order": "opencv GrayCodePattern: column then row bits, MSB first, pattern "
                         "then inverse; then white, then black",
                "projector": [w, h], "n_col_bits": self.n_col_bits,
                "n_row_bits": self.n_row_bits, "frames": [s.name for s in self.steps]}

    def decode(self, stack: np.ndarray, *, white_threshold: float = 5.0,
               black_threshold: float = 40.0):
        """Decode a pose's ``(46, H, W)`` stack as ``calibrate procam`` does."""
        from fringescan.processing.calibration import decode_gray_code_pairs

        s = np.asarray(stack, np.float64)
        return decode_gray_code_pairs(s[:-2], n_col_bits=self.n_col_bits,
                                      n_row_bits=self.n_row_bits,
                                      projector_size=self.projector_size, white=s[-2],
                                      black=s[-1], white_threshold=white_threshold,
                                      black_threshold=black_threshold)


# --------------------------------------------------------------------------- the folder
def pose_folder(out: str | Path, index: int) -> Path:
    """``OUT/pose_NNN`` of pose ``index`` (0-based)."""
    return Path(out) / f"pose_{int(index):03d}"


def finished_poses(out: str | Path, plan: CalibrationPlan | None = None) -> list[int]:
    """Indices of the complete pose folders in ``out`` (every frame of the plan present)."""
    out = Path(out)
    if not out.is_dir():
        return []
    done = []
    for f in sorted(out.glob("pose_[0-9][0-9][0-9]")):
        if not f.is_dir():
            continue
        if plan is not None:
            names = {p.stem for p in f.glob("*.png")}
            if not all(s.name in names for s in plan.steps):
                continue
        done.append(int(f.name[5:]))
    return done


def _board_dict(board) -> dict:
    return {"pattern_size": list(board.pattern_size), "square_mm": float(board.square_mm),
            "kind": board.kind}


def _write_manifest(out: Path, manifest: Mapping) -> None:
    from fringescan.processing.session import atomic_write_text

    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=2, default=str) + "\n")


def open_capture_folder(out: str | Path, rig: Any, plan: CalibrationPlan, board: Any, *,
                        n_poses: int, resume: bool = False) -> dict:
    """Create ``out`` with its ``capture.json``, or check it for ``resume``; returns the manifest.

    Raises
    ------
    ValueError
        ``out`` already holds poses and ``resume`` is off, or ``resume`` finds
        a capture of another projector size, camera or board.
    """
    out = Path(out)
    path = out / MANIFEST
    w, h = plan.projector_size
    cam = rig.camera
    expect = {"projector": [w, h], "camera": [int(cam.resolution[0]), int(cam.resolution[1])],
              "board": _board_dict(board)}
    if resume:
        if not path.is_file():
            raise ValueError(f"{out} holds no {MANIFEST} to resume (start without --resume)")
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON: {exc}") from None
        for key, value in expect.items():
            if manifest.get(key) != value:
                raise ValueError(f"{out} was captured with {key} {manifest.get(key)}, this "
                                 f"capture has {value}: resume it with the same rig and board")
        manifest["n_poses"] = max(int(manifest.get("n_poses", 0)), int(n_poses))
        return manifest
    if out.exists() and (path.exists() or finished_poses(out)):
        raise ValueError(f"{out} already holds a calibration capture: pass --resume to "
                         "continue it, or choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": CAPTURE_FORMAT, "version": CAPTURE_VERSION, "rig": rig.describe(),
                "rig_file": str(rig.path) if rig.path else None, **expect,
                "camera_bit_depth": int(cam.bit_depth), "n_poses": int(n_poses),
                "sequence": plan.to_dict(), "poses": {},
                "procam_command": procam_command(out, plan, board)}
    _write_manifest(out, manifest)
    return manifest


def procam_command(out: str | Path, plan: CalibrationPlan, board: Any) -> str:
    """The ``fringescan calibrate procam`` line that calibrates the captured poses."""
    cols, rows = board.pattern_size
    w, h = plan.projector_size
    kind = "" if board.kind == "chessboard" else f" --kind {board.kind}"
    return (f"fringescan calibrate procam {Path(out) / 'pose_*'} --board {cols}x{rows} "
            f"--square-mm {board.square_mm:g}{kind} --projector {w}x{h} --output "
            "rig-calibration.yml")


# --------------------------------------------------------------------------- one pose
@dataclass
class PoseResult:
    """What one captured pose gave."""

    index: int
    folder: Path
    corners: int
    decoded_fraction: float
    white: np.ndarray
    report: CaptureReport
    started: float
    finished: float

    def to_dict(self) -> dict:
        return {"folder": self.folder.name, "corners": self.corners,
                "decoded_fraction": round(self.decoded_fraction, 4),
                "started": self.started, "finished": self.finished,
                "frames": self.report.frames, "retries": self.report.retries,
                "exposure_ms": self.report.exposure_ms,
                "median_overhead_ms": round(self.report.median_overhead_ms, 2)}


def _emulate_board(rig: Any, board: Any, index: int, n_poses: int,
                   poses: Sequence | None) -> Any:
    """Put the board at pose ``index`` in the rig's virtual scene; returns the rig's own scene."""
    from fringescan.devices.boards import board_poses, board_rig

    original = getattr(rig, "_own_scene", None) or rig.scene
    seed = int(getattr(original, "seed", 0))
    if poses is None:
        poses = board_poses(board, max(int(n_poses), index + 1), rng=seed)
    R, t = poses[index]
    new = board_rig(board, R, t, original.config, rng=[seed, 1000 + index])
    new.seed = seed
    return rig.set_scene(new)



def capture_pose(rig: Any, out: str | Path, index: int, *, plan: CalibrationPlan, board: Any,
                 n_poses: int, manifest: dict | None = None, poses: Sequence | None = None,
                 progress: Any = None,
                 on_frame: Callable[[CalibrationStep, np.ndarray], None] | None = None
                 ) -> PoseResult:
    """Capture one board pose into ``OUT/pose_NNN`` (the rig must be open).

    Parameters
    ----------
    rig : Rig
        Open; with a virtual scene the board is placed at pose ``index`` first.
    out : path
        The capture folder (:func:`open_capture_folder` made it).
    index : int
        Pose index (0-based; the folder ``pose_{index:03d}``).
    plan : CalibrationPlan
    board : Board
    n_poses : int
        Poses planned (the emulated poses depend on it).
    manifest : dict, optional
        ``capture.json``'s content: the pose is recorded in it and it is written.
    poses : sequence of (R, t), optional
        Emulated board poses instead of ``board_poses(board, n_poses, rng=seed)``.
    progress : Progress, optional
        Checked for cancellation before each frame.
    on_frame : callable, optional
        ``on_frame(step, image)`` after each frame is written.

    Returns
    -------
    PoseResult

    Raises
    ------
    PoseRejected
        The board is not found on the white frame (checked before the rest is
        taken), or the decoded Gray code does not cover its corners; the
        partial folder is removed.
    CaptureError
        A frame failed every retry (named), or a device failed.
    Cancelled
        From ``progress``; the partial folder is removed.
    """
    from fringescan.devices.virtual import frame_seed
    from fringescan.processing.calibration import detect_board, make_procam_view
    from fringescan.processing.progress import check_cancelled, ensure_progress
    from fringescan.processing.session import write_image

    progress = ensure_progress(progress)
    out = Path(out)
    final = pose_folder(out, index)
    partial = final.with_name(final.name + ".partial")
    human = f"pose {index + 1} of {n_poses} ({final.name})"
    if tuple(rig.projector.resolution) != plan.projector_size:
        raise DeviceError(f"the projector is {rig.projector.resolution[0]}x"
                          f"{rig.projector.resolution[1]} but the plan is for "
                          f"{plan.projector_size[0]}x{plan.projector_size[1]}")
    if rig.scene is not None:
        _emulate_board(rig, board, index, n_poses, poses)
    cam = rig.camera
    w, h = cam.resolution
    shape, bits = (int(h), int(w)), int(cam.bit_depth)
    report = CaptureReport()
    timing = SimpleNamespace(timing=lambda: _binary_timing(rig))
    report.exposure_ms = cam.exposure_ms = choose_exposure(rig, timing)
    seed = int((rig.spec.get("scene") or {}).get("seed", 0))
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    started = time.time()
    t0 = time.perf_counter()
    # The white frame first: a pose without the board is refused before 45 more frames.
    order = [plan.white] + [s for s in plan.steps if s is not plan.white]
    images: dict[int, np.ndarray] = {}
    previous = None
    try:
        for n, step in enumerate(order):
            check_cancelled(progress)
            key = frame_seed(seed, index, step.index)
            frame, stats, tries = _take(rig, plan.pattern(step), step.spec, key, index,
                                        step.index, shape, bits, previous, report)
            previous = frame
            write_image(partial / f"{step.name}.png", frame.image)
            images[step.index] = frame.image
            report.frames += 1
            if stats["saturated"] > 0:
                report.saturated_frames += 1
            if on_frame is not None:
                on_frame(step, frame.image)
            progress.update((n + 1) / len(order), f"{human}: frame {n + 1}/{len(order)}")
            if step is plan.white:
                det = detect_board(frame.image, board, name=human)
                if not det.found:
                    raise PoseRejected(f"board not found in {human}: retake it "
                                       f"({det.reason})")
        report.seconds = time.perf_counter() - t0
        stack = np.stack([images[s.index] for s in plan.steps])
        dec = plan.decode(stack)
        try:
            view = make_procam_view(final.name, stack[-2], dec.u, dec.v, board)
        except ValueError as exc:
            raise PoseRejected(f"{human} cannot be used: {exc}: retake it") from None
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)  # a retake replaces the old pose
    partial.rename(final)
    result = PoseResult(index, final, int(view.mapped.sum()), float(dec.valid.mean()),
                        stack[-2], report, started, time.time())
    if manifest is not None:
        manifest.setdefault("poses", {})[final.name] = result.to_dict()
        _write_manifest(out, manifest)
    return result


def _binary_timing(rig: Any):
    """Table 4.1 timing for ``capture.exposure_ms: table``: binary frames need one bit plane."""
    from fringescan.processing.patterns import projector_timing

    return projector_timing(1)


# --------------------------------------------------------------------------- the loop
@dataclass
class CalibrationCaptureReport:
    """What a calibration capture did."""

    out: Path
    captured: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    kept: list = field(default_factory=list)
    stopped: str = ""
    results: list = field(default_factory=list)

    @property
    def poses(self) -> list[int]:
        """Every complete pose in the folder now (kept from before and captured)."""
        return sorted(set(self.kept) | set(self.captured))

    def summary(self) -> str:
        frames = sum(r.report.frames for r in self.results)
        secs = sum(r.report.seconds for r in self.results)
        over = [o for r in self.results for o in r.report.overhead_ms]
        text = (f"{len(self.poses)} poses in {self.out} ({len(self.captured)} captured now, "
                f"{len(self.rejected)} rejected)")
        if frames and secs > 0:
            text += (f"; {frames} frames at {frames / secs:.1f} frames/s, median overhead "
                     f"{float(np.median(over)):.1f} ms per frame")
        return text


def console_ask(message: str) -> bool:
    """Ask on the terminal: Enter goes on, ``q`` finishes.

    Raises
    ------
    DeviceError
        When standard input is not a terminal.
    """
    import sys

    if not sys.stdin or not sys.stdin.isatty():
        raise DeviceError("calibrate capture asks you to move the board, but standard input "
                          "is not a terminal; run it in a terminal (or use the window)")
    return input(message + " ").strip().lower() not in ("q", "quit")


def capture_calibration(rig: Any, out: str | Path, *, board: Any, n_poses: int = 10,
                        start: int = 0, resume: bool = False,
                        ask: Callable[[str], bool] | None = None,
                        poses: Sequence | None = None, progress: Any = None,
                        on_pose: Callable[[str, int, str], None] | None = None,
                        on_frame: Callable[[CalibrationStep, np.ndarray], None] | None = None
                        ) -> CalibrationCaptureReport:
    """Capture board poses ``start .. n_poses - 1`` with a rig (opened here if it is not).

    Parameters
    ----------
    rig : Rig
    out : path
        Capture folder: ``pose_NNN`` folders and ``capture.json``.
    board : Board
    n_poses : int
        Poses to capture (the last index is ``n_poses - 1``).
    start : int
        First pose index.
    resume : bool
        Continue a partial ``out``: complete poses are kept, the rest captured.
    ask : callable, optional
        ``ask(message) -> bool`` before each pose of a real rig ("place the
        board ..."), False to finish. Default: :func:`console_ask`. Not called
        with a virtual scene (the board is placed by :func:`capture_pose`).
    poses : sequence of (R, t), optional
        Emulated board poses (virtual scene only).
    progress : Progress, optional
    on_pose : callable, optional
        ``on_pose(event, index, message)``, event ``"captured"`` or ``"rejected"``.
    on_frame : callable, optional
        As :func:`capture_pose`.

    Returns
    -------
    CalibrationCaptureReport

    Raises
    ------
    ValueError
        Bad ``n_poses``/``start``, or as :func:`open_capture_folder`.
    CaptureError, DeviceError
        A device failed; the finished poses stay.
    KeyboardInterrupt, Cancelled
        The finished poses stay (the pose in progress is removed).
    """
    if not 1 <= int(n_poses) <= 1000:
        raise ValueError(f"--poses must lie in 1..1000, got {n_poses}")
    if not 0 <= int(start) < int(n_poses):
        raise ValueError(f"--start must lie in 0..{int(n_poses) - 1}, got {start}")
    ask = console_ask if ask is None else ask
    out = Path(out)
    plan = CalibrationPlan(rig.projector.resolution)
    report = CalibrationCaptureReport(out)
    opened_here = not all(d.is_open for d in rig.devices())
    if opened_here:
        rig.open()
    try:
        manifest = open_capture_folder(out, rig, plan, board, n_poses=n_poses, resume=resume)
        report.kept = finished_poses(out, plan)
        index = int(start)
        while index < int(n_poses):
            if index in report.kept:
                index += 1
                continue
            human = f"pose {index + 1} of {n_poses}"
            if rig.scene is None and not ask(
                    f"Place the board in {human}, then press Enter; q to finish:"):
                report.stopped = "finished by the user"
                break
            try:
                res = capture_pose(rig, out, index, plan=plan, board=board, n_poses=n_poses,
                                   manifest=manifest, poses=poses, progress=progress,
                                   on_frame=on_frame)
            except PoseRejected as exc:
                report.rejected.append(index)
                if on_pose is not None:
                    on_pose("rejected", index, str(exc))
                if rig.scene is not None:
                    index += 1  # an emulated pose is the same when retaken
                continue
            report.captured.append(index)
            report.results.append(res)
            if on_pose is not None:
                on_pose("captured", index,
                        f"{human}: board found, {res.corners} corners mapped to the projector; "
                        f"saved in {res.folder}")
            index += 1
    finally:
        rig.restore_scene()
        if opened_here:
            rig.close()
    return report


def run_pose_job(rig_file: str, out: str, index: int, n_poses: int, board: Mapping,
                 progress: Any = None) -> dict:
    """Capture one pose from a rig file in a fresh process (the window's worker calls it).

    Builds and opens the rig, creates (or resumes) ``out``, captures pose
    ``index`` and closes the rig. Returns plain data: ``found`` (False when
    the pose was rejected), ``message``, ``white`` (the white frame's PNG, when
    found), ``poses`` (complete poses in ``out`` now).
    """
    from fringescan.devices.rig import build_rig, load_rig_file
    from fringescan.processing.calibration import Board

    b = Board(tuple(board["pattern_size"]), float(board["square_mm"]),
              kind=board.get("kind", "chessboard"))
    rig = build_rig(load_rig_file(rig_file), path=rig_file)
    plan = CalibrationPlan(rig.projector.resolution)
    with rig:
        try:
            resume = (Path(out) / MANIFEST).is_file()
            manifest = open_capture_folder(out, rig, plan, b, n_poses=n_poses, resume=resume)
            try:
                res = capture_pose(rig, out, index, plan=plan, board=b, n_poses=n_poses,
                                   manifest=manifest, progress=progress)
            except PoseRejected as exc:
                return {"found": False, "message": str(exc), "white": None,
                        "poses": finished_poses(out, plan)}
        finally:
            rig.restore_scene()
    return {"found": True, "index": index,
            "message": f"pose {index + 1} of {n_poses}: board found, {res.corners} corners "
                       f"mapped; saved in {res.folder.name}",
            "white": str(res.folder / f"{plan.white.name}.png"),
            "poses": finished_poses(out, plan), "summary": res.report.summary(),
            "procam": procam_command(out, plan, b)}


# --------------------------------------------------------------------------- latency
@dataclass
class LatencyResult:
    """A projector-latency measurement.

    Attributes
    ----------
    latencies_ms : list of float
        Per repeat: start of the first bright exposure minus ``presented_at``.
    frame_ms : float
        Median time between frames while waiting for the light: the resolution.
    exposure_ms : float
        The camera's exposure during the measurement.
    black_level, white_level : float
        Mean camera code over the lit area under black and under steady white.
    lit_pixels : int
        Pixels of the lit area.
    """

    latencies_ms: list
    frame_ms: float
    exposure_ms: float
    black_level: float
    white_level: float
    lit_pixels: int

    @property
    def median_ms(self) -> float:
        return float(np.median(self.latencies_ms))

    @property
    def spread_ms(self) -> float:
        """Largest minus smallest latency (ms)."""
        return float(np.ptp(self.latencies_ms))

    @property
    def suggested_latency_ms(self) -> float:
        """The rig file's ``latency_ms``: the slowest repeat plus one frame, rounded up to 5 ms.

        Zero when every repeat was within one frame of the presentation (the
        light is there when the projector says so).
        """
        worst = max(self.latencies_ms)
        if worst <= self.frame_ms:
            return 0.0
        return float(5 * math.ceil((worst + self.frame_ms) / 5.0))

    def summary(self) -> str:
        return (f"projector latency: median {self.median_ms:.1f} ms, spread "
                f"{self.spread_ms:.1f} ms over {len(self.latencies_ms)} repeats (resolution: "
                f"the frame time, {self.frame_ms:.1f} ms; exposure {self.exposure_ms:g} ms; "
                f"black {self.black_level:.0f}, white {self.white_level:.0f} counts over "
                f"{self.lit_pixels} lit pixels)")


def _exposure_start(frame) -> float:
    """When a frame's exposure began: the driver's report, else the grab call (the trigger)."""
    md = frame.metadata
    return float(md.get("exposure_start", md["timestamp"]))


def measure_latency(rig: Any, *, repeats: int = 5, timeout_s: float = 2.0,
                    progress: Any = None) -> LatencyResult:
    """Time from the projector reporting white on screen to the camera seeing it.

    Parameters
    ----------
    rig : Rig
        Opened here if it is not.
    repeats : int
        Black-to-white transitions measured (1..100).
    timeout_s : float
        Longest wait for the light to change (s).
    progress : Progress, optional

    Returns
    -------
    LatencyResult

    Raises
    ------
    DeviceError
        The camera sees no difference between black and white (it does not
        look at the projected area, or the exposure is wrong).
    DeviceTimeout
        The frames did not turn bright (or dark) within ``timeout_s``.

    Notes
    -----
    Reference levels: black and then white are shown and held for
    ``timeout_s`` before their frames are taken, so both are steady. The lit
    area is where white exceeds black by half the 99th percentile of the
    difference. Per repeat: black, frames until the lit area is dark, then
    white, frames as fast as the camera gives them (software triggers, or the
    free-running stream) until the lit area's mean exceeds half way between the
    levels, i.e. until more than half of an exposure saw the light. The
    exposure start is the driver's ``exposure_start`` metadata, else the time
    the grab was called.
    """
    from fringescan.processing.progress import check_cancelled, ensure_progress

    if not 1 <= int(repeats) <= 100:
        raise ValueError(f"--repeats must lie in 1..100, got {repeats}")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
    progress = ensure_progress(progress)
    opened_here = not all(d.is_open for d in rig.devices())
    if opened_here:
        rig.open()
    try:
        cam, proj = rig.camera, rig.projector
        wp, hp = proj.resolution
        black, white = np.zeros((hp, wp)), np.ones((hp, wp))
        name = f"camera '{cam.driver_name}' and projector '{proj.driver_name}'"

        def steady(pattern: np.ndarray, kind: str) -> np.ndarray:
            proj.show(pattern, {"kind": kind})
            _sleep_ms(1000.0 * timeout_s)
            cam.flush()
            return np.mean([cam.grab().image.astype(np.float64) for _ in range(2)], axis=0)

        progress.update(0.0, "reference levels")
        dark, lit_img = steady(black, "black"), steady(white, "white")
        diff = lit_img - dark
        top = float(np.percentile(diff, 99))
        if top <= 0 or top < 0.02 * cam.max_code:
            raise DeviceError(f"{name}: the camera sees no difference between the projector's "
                              "black and white: aim it at the projected area, open the lens, "
                              "lengthen the exposure")
        lit = diff > 0.5 * top
        b_level, w_level = float(dark[lit].mean()), float(lit_img[lit].mean())
        threshold = 0.5 * (b_level + w_level)

        def wait_for(bright: bool, since: float) -> tuple[Any, list]:
            stamps = []
            while True:
                frame = cam.grab()
                stamps.append(_exposure_start(frame))
                level = float(frame.image[lit].mean())
                if (level > threshold) == bright:
                    return frame, stamps
                if time.time() - since > timeout_s:
                    raise DeviceTimeout(
                        f"{name}: the lit area did not turn {'bright' if bright else 'dark'} "
                        f"within {timeout_s:g} s of the projector's report (mean {level:.0f}, "
                        f"threshold {threshold:.0f}): a longer --timeout-s for a slow display")

        latencies, gaps = [], []
        for r in range(int(repeats)):
            check_cancelled(progress)
            proj.show(black, {"kind": "black"})
            wait_for(False, time.time())
            cam.flush()
            proj.show(white, {"kind": "white"})
            presented = float(proj.presented_at)
            frame, stamps = wait_for(True, presented)
            latencies.append(1000.0 * (_exposure_start(frame) - presented))
            gaps += list(np.diff(stamps) * 1000.0)
            progress.update((r + 1) / int(repeats), f"repeat {r + 1}: {latencies[-1]:.1f} ms")
        # The frame time: between frames of one wait (one frame per wait gives no gap).
        frame_ms = float(np.median(gaps)) if gaps else _one_frame_ms(cam, lit)
        proj.show(black, {"kind": "black"})
        return LatencyResult(latencies, frame_ms, float(cam.exposure_ms), b_level, w_level,
                             int(lit.sum()))
    finally:
        if opened_here:
            rig.close()


def _one_frame_ms(cam: Any, lit: np.ndarray) -> float:
    """Frame time from a few back-to-back grabs (when every wait ended at its first frame)."""
    stamps = [_exposure_start(cam.grab()) for _ in range(4)]
    return float(np.median(np.diff(stamps)) * 1000.0)


class DelayedProjector(Projector):
    """A projector whose light lags its "on screen" report by ``delay_ms`` (a display pipeline).

    Wraps another projector: :meth:`show` passes the pattern on and reports it
    presented at once, but :attr:`current_pattern` (what a virtual camera
    renders) stays the previous pattern until ``delay_ms`` later. Put it in the
    rig's context (``rig.context.projector``) to emulate a projector latency on
    the virtual rig, e.g. to test :func:`measure_latency`.

    Examples
    --------
    >>> from fringescan.devices.virtual import RigConfig, VirtualProjector, VirtualRig
    >>> inner = VirtualProjector(VirtualRig("plane", RigConfig(camera_size=(8, 8))))
    >>> with DelayedProjector(inner, 50.0) as proj:
    ...     proj.show(np.ones((1080, 1920)))
    ...     before = proj.current_pattern
    ...     time.sleep(0.06)
    ...     after = proj.current_pattern
    >>> before is None, float(after.max())
    (True, 1.0)
    """

    driver_name = "delayed"
    summary = "a wrapper delaying another projector's light (latency emulation)"

    def __init__(self, inner: Projector, delay_ms: float) -> None:
        super().__init__(inner.resolution, inner.bit_depth)
        if not delay_ms >= 0:
            raise ValueError(f"delay_ms must be >= 0, got {delay_ms}")
        self.inner = inner
        self.delay_s = float(delay_ms) / 1000.0
        self._timeline: list[tuple[float, np.ndarray, dict]] = []

    def describe(self) -> dict:
        return {"driver": self.driver_name, "delay_ms": 1000.0 * self.delay_s,
                "inner": self.inner.describe()}

    def _open(self) -> None:
        self.inner.open()

    def _close(self) -> None:
        self.inner.close()

    def show(self, pattern: np.ndarray, metadata: Mapping[str, Any] | None = None) -> None:
        super().show(pattern, metadata)
        self.inner.show(pattern, metadata)
        now = time.time()
        self._timeline.append((self.presented_at + self.delay_s, self._current,
                               self._current_metadata))
        # Keep the entry lit now and the later ones.
        while len(self._timeline) > 1 and self._timeline[1][0] <= now:
            self._timeline.pop(0)

    def _lit(self) -> tuple[np.ndarray | None, dict]:
        now = time.time()
        shown: tuple[np.ndarray | None, dict] = (None, {})
        for t_on, p, md in self._timeline:
            if t_on <= now:
                shown = (p, md)
        return shown

    @property
    def current_pattern(self) -> np.ndarray | None:
        """The pattern whose light reaches the scene now (``delay_ms`` after its show)."""
        return self._lit()[0]

    @property
    def current_metadata(self) -> dict:
        return dict(self._lit()[1])

    def _show(self, pattern: np.ndarray) -> None:
        return None
