"""``fringescan stream``: live height maps from single fringe frames (the thesis's road mode).

Sources: ``--virtual-road`` (the moving-road scene of the virtual rig, with its
truth), ``--sequence DIR`` (recorded frames, PNG/TIFF, in name order) or
``--rig FILE`` (a rig file's camera, the projector showing one fringe pattern).
Each height map is printed as it comes (every ``--print-every`` frames) with
the achieved rate; ``--mosaic OUT`` registers the maps along the travel into
one long height map (``.npy`` or float32 ``.tiff``) with a JSON sidecar of its
offsets and, for the virtual road, its drift against the truth.

Exit status: 0 when every frame was processed and the maps are valid; 1 when
the stream could not keep up (frames dropped) or the maps are mostly invalid
(said on stderr); 2 for a user error, one line.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

EXIT_WARN = 1
EXIT_USAGE = 2
#: A height map with under this share of valid pixels is "mostly invalid".
MIN_VALID_SHARE = 0.5
_IMAGE_SUFFIXES = (".png", ".tif", ".tiff")


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"the frame must be at least 16x16 px, got {text!r}")
    return w, h


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path} is not a readable PNG/TIFF image")
    if img.ndim != 2:
        raise ValueError(f"{path} has {img.shape[2]} channels: give single-channel (mono) frames")
    return img


def _reference_plane(path: str | None) -> dict:
    if path is None:
        raise ValueError("--reference-plane PARAMS.json is needed for this source (L_mm, D_mm, "
                         "f0_per_mm, phase_sign: a session manifest or the output of "
                         "'fringescan calibrate reference-plane')")
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"--reference-plane {p}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--reference-plane {p} is not JSON: {exc}") from None
    if isinstance(data, dict) and "reference_plane" in data:
        data = data["reference_plane"]
    if not isinstance(data, dict):
        raise ValueError(f"--reference-plane {p} must hold an object with L_mm, D_mm, f0_per_mm")
    return data


def _virtual_source(args: argparse.Namespace):
    from fringescan.devices.virtual import RigConfig
    from fringescan.devices.virtual_road import RoadScene, RoadSurface

    w, h = args.size
    cfg = RigConfig(camera_size=(w, h), camera_f_px=2835.0 * w / 1280)
    n = args.frames
    speed_mm_s = args.speed_mph * 1609344.0 / 3600.0
    field_mm = h * 1100.0 / cfg.camera_f_px
    length = speed_mm_s / args.fps * n + field_mm + 80.0
    road = RoadScene(RoadSurface(length_mm=length, spacing_mm=max(1.0, 1100.0 / cfg.camera_f_px)),
                     cfg, speed_mph=args.speed_mph, fps=args.fps, period_px=args.period_px,
                     rng=args.seed)
    n = min(n, road.max_frames)
    print(f"rendering {n} frames of the virtual road ({w}x{h}, {args.speed_mph:g} mph, "
          f"{args.fps:g} fps, {road.shift_px_per_frame:.1f} px per frame) ...", flush=True)
    # Rendered before the stream starts, so the stream measures the processing, not the
    # renderer (a camera delivers frames at its rate whatever it costs to make them).
    frames = list(road.frames(n))
    ref = road.reference_frame()
    params = road.reference_plane_parameters()
    return frames, ref, params, road.shift_px_per_frame, road, road.f0_map()


def _sequence_source(args: argparse.Namespace):
    folder = Path(args.sequence)
    if not folder.is_dir():
        raise ValueError(f"--sequence {folder}: no such folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES
                   and not p.stem.lower().startswith("reference"))
    if not files:
        raise ValueError(f"--sequence {folder} holds no PNG or TIFF frames")
    ref_path = Path(args.reference) if args.reference else next(
        (p for p in folder.iterdir() if p.stem.lower() == "reference"
         and p.suffix.lower() in _IMAGE_SUFFIXES), None)
    if ref_path is None:
        raise ValueError(f"no reference-plane frame: put reference.png in {folder} or give "
                         "--reference IMAGE")
    ref = _read_image(ref_path)
    params = _reference_plane(args.reference_plane)
    files = files[: args.frames]
    frames = [_read_image(p) for p in files]  # in memory: the stream measures processing
    for p, f in zip(files, frames, strict=True):
        if f.shape != ref.shape:
            raise ValueError(f"{p} is {f.shape[1]}x{f.shape[0]} px but the reference is "
                             f"{ref.shape[1]}x{ref.shape[0]}: every frame must match it")
    return frames, ref, params, args.shift_px, None, None


class _RigFrames:
    """Frames grabbed from a rig's camera while its projector shows one fringe pattern."""

    def __init__(self, rig: Any, n: int, period_px: float) -> None:
        self.rig, self.n, self.period_px = rig, n, period_px

    def __iter__(self):
        from fringescan.processing.patterns import fringe_patterns

        w, h = self.rig.projector.resolution
        pattern = fringe_patterns(self.period_px, 1, size=(w, h))[0]
        with self.rig:
            self.rig.projector.show(pattern, {"period_px": self.period_px, "shift_rad": 0.0})
            for _ in range(self.n):
                yield self.rig.camera.grab().image


def _rig_source(args: argparse.Namespace):
    from fringescan.devices.rig import build_rig, load_rig_file

    if not args.reference:
        raise ValueError("--rig needs --reference IMAGE: a frame of the reference plane under "
                         f"the {args.period_px:g} px pattern")
    ref = _read_image(Path(args.reference))
    params = _reference_plane(args.reference_plane)
    rig = build_rig(load_rig_file(args.rig), path=args.rig)
    return _RigFrames(rig, args.frames, args.period_px), ref, params, args.shift_px, None, None


def _save_mosaic(path: Path, mosaic: Any, extra: dict) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npy":
        np.save(path, mosaic.height)
    elif path.suffix.lower() in (".tif", ".tiff"):
        if not cv2.imwrite(str(path), mosaic.height.astype(np.float32)):
            raise OSError(f"could not write {path}")
    else:
        raise ValueError(f"--mosaic {path}: use a .npy or .tiff file name")
    side = path.with_suffix(path.suffix + ".json")
    side.write_text(json.dumps({
        "shape": list(mosaic.height.shape),
        "offsets_px": mosaic.offsets_px.round(4).tolist(),
        "peaks": mosaic.peaks.round(4).tolist(),
        "dead_reckoning_fallbacks": mosaic.fallbacks,
        **extra}, indent=1))


def cmd_stream(args: argparse.Namespace) -> int:
    """Run the stream and print the height maps' quality as they come."""
    from fringescan.processing.stream import HeightMapper, run_stream

    sources = [s for s in (args.virtual_road, args.sequence, args.rig) if s]
    if len(sources) != 1:
        return _fail("give one source: --virtual-road, --sequence DIR or --rig FILE")
    if args.frames < 1:
        return _fail(f"--frames must be at least 1, got {args.frames}")
    if args.print_every < 1:
        return _fail(f"--print-every must be at least 1, got {args.print_every}")
    if not args.fps > 0:
        return _fail(f"--fps must be > 0, got {args.fps:g}")
    if args.mosaic and not args.virtual_road and args.shift_px is None:
        return _fail("--mosaic needs the dead-reckoning shift between frames for this source: "
                     "--shift-px PX (speed / frame rate / mm per pixel)")
    if args.mosaic and Path(args.mosaic).suffix.lower() not in (".npy", ".tif", ".tiff"):
        return _fail(f"--mosaic {args.mosaic}: use a .npy or .tiff file name")
    try:
        if args.virtual_road:
            frames, ref, params, shift, road, f0_map = _virtual_source(args)
        elif args.sequence:
            frames, ref, params, shift, road, f0_map = _sequence_source(args)
        else:
            frames, ref, params, shift, road, f0_map = _rig_source(args)
        mapper = HeightMapper(ref, params, f0_map=f0_map, workers=1 if args.workers > 1 else None)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    lo, hi = mapper.unambiguous_mm
    print(f"heights measurable from {lo:.1f} to {hi:.1f} mm without ambiguity; "
          f"{mapper.border_px} px dropped at each end of the rows")
    lock = threading.Lock()
    kept: dict[int, np.ndarray] = {}
    stats = {"invalid": 0, "ambiguous": 0, "errors": []}

    def on_result(i: int, item: Any, hm: Any) -> None:
        q = hm.quality
        with lock:
            if args.mosaic:
                kept[i] = hm.height
            if q["valid_share"] < MIN_VALID_SHARE:
                stats["invalid"] += 1
            if q["ambiguous_share"] > 0.01:
                stats["ambiguous"] += 1
            line = None
            if i % args.print_every == 0:
                h = hm.height
                fin = np.isfinite(h)
                rng = (f"{np.nanmin(h):.2f} .. {np.nanmax(h):.2f} mm" if fin.any()
                       else "no heights")
                line = (f"frame {i:5d}: valid {100 * q['valid_share']:5.1f} %, heights {rng}, "
                        f"ambiguous {100 * q['ambiguous_share']:.2f} %")
                truth = getattr(item, "height", None)
                if truth is not None:
                    e = h - truth
                    if np.isfinite(e).any():
                        rms = float(np.sqrt(np.nanmean(e * e)))
                        line += f", RMS against the truth {rms:.3f} mm"
            if line:
                print(line, flush=True)

    try:
        report = run_stream(frames, mapper, fps=args.fps, queue_size=args.queue,
                            workers=args.workers, on_result=on_result)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    print(report.message)
    status = 0
    for e in report.errors:
        print(f"fringescan: warning: {e}", file=sys.stderr)
        status = EXIT_WARN
    if not report.kept_up:
        print(f"fringescan: warning: {report.message}", file=sys.stderr)
        status = EXIT_WARN
    if report.processed == 0 or stats["invalid"] > report.processed / 2:
        print(f"fringescan: warning: {stats['invalid']} of {report.processed} height maps are "
              f"mostly invalid (under {100 * MIN_VALID_SHARE:.0f} % valid pixels): check the "
              "exposure, the focus and that the pattern is on", file=sys.stderr)
        status = EXIT_WARN
    if stats["ambiguous"]:
        print(f"fringescan: warning: {stats['ambiguous']} height maps have heights near the "
              f"unambiguous limit ({lo:.1f} .. {hi:.1f} mm): they may be off by a fringe; use a "
              "longer fringe period", file=sys.stderr)
    if args.mosaic:
        from fringescan.processing.mosaic import build_mosaic

        order = sorted(kept)
        if len(order) < 2:
            return _fail("the mosaic needs at least two height maps")
        if order != list(range(order[0], order[-1] + 1)):
            print("fringescan: warning: the mosaic skips the dropped frames (larger shifts)",
                  file=sys.stderr)
        gaps = np.diff(order).astype(float)
        try:
            mosaic = build_mosaic([kept[i] for i in order], gaps * float(shift))
        except ValueError as exc:
            return _fail(str(exc))
        extra = {"expected_shift_px": float(shift)}
        if road is not None:
            true = [frames[i].travel_px for i in order]
            drift = mosaic.drift_per_metre(true, road.mm_per_px)
            extra.update(drift_mm_per_m=drift, mm_per_px=road.mm_per_px)
            print(f"mosaic drift against the truth: {drift:.2f} mm per metre travelled")
        if mosaic.fallbacks:
            print(f"fringescan: warning: {len(mosaic.fallbacks)} pairs could not be registered "
                  "and kept the dead-reckoning shift", file=sys.stderr)
        _save_mosaic(Path(args.mosaic), mosaic, extra)
        print(f"mosaic {mosaic.height.shape[1]}x{mosaic.height.shape[0]} px written to "
              f"{args.mosaic}")
    return status


def add_commands(sub: Any) -> None:
    """Add ``stream`` to the ``fringescan`` sub-command parsers."""
    p = sub.add_parser("stream", help="live height maps from single fringe frames (road mode)",
                       description=__doc__.split("\n\n")[0])
    src = p.add_argument_group("source (one of)")
    src.add_argument("--virtual-road", action="store_true",
                     help="the virtual rig's moving road (bumps, ruts, cracks) with its truth")
    src.add_argument("--sequence", metavar="DIR", help="recorded frames (PNG/TIFF, name order); "
                     "DIR/reference.png is the reference plane unless --reference is given")
    src.add_argument("--rig", metavar="FILE", help="a rig file: its camera, its projector "
                     "showing one fringe pattern")
    p.add_argument("--reference", metavar="IMAGE", help="frame of the reference plane")
    p.add_argument("--reference-plane", metavar="JSON", help="L_mm, D_mm, f0_per_mm, "
                   "phase_sign (a session manifest works)")
    p.add_argument("--frames", type=int, default=60, help="frames to process (default 60)")
    p.add_argument("--fps", type=float, default=60.0, help="source rate (default 60)")
    p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                   help="virtual camera size (default 640x480)")
    p.add_argument("--speed-mph", type=float, default=16.8, help="virtual road speed (16.8)")
    p.add_argument("--period-px", type=float, default=32.0, help="fringe period on the "
                   "projector (default 32)")
    p.add_argument("--seed", type=int, default=0, help="virtual noise seed")
    p.add_argument("--shift-px", type=float, default=None,
                   help="dead-reckoning shift between frames (rows) for --mosaic")
    p.add_argument("--mosaic", metavar="OUT", help="write the registered mosaic (.npy/.tiff)")
    p.add_argument("--queue", type=int, default=4, help="frames that may wait (default 4)")
    p.add_argument("--workers", type=int, default=2, help="processing threads (default 2)")
    p.add_argument("--print-every", type=int, default=10, metavar="K",
                   help="print every K-th height map (default 10)")
    p.set_defaults(func=cmd_stream)
