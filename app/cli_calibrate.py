"""``fringescan calibrate ...``: camera, stereo, projector-camera and gamma calibration.

:func:`add_commands` adds the ``calibrate`` command with its sub-commands to
the main parser (``app/cli.py`` calls ``cli_calibrate.add_commands(sub)``).
Every sub-command prints one clear line ``fringescan: error: ...`` and returns
exit status 2 for bad input, never a traceback.

Examples
--------
>>> import argparse
>>> ap = argparse.ArgumentParser(prog="fringescan")
>>> add_commands(ap.add_subparsers(dest="command"))
>>> args = ap.parse_args(["calibrate", "camera", "a.png", "--board", "9x6", "--square-mm", "25"])
>>> args.board, args.square_mm
('9x6', 25.0)
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

EXIT_USAGE = 2
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")

__all__ = ["add_commands", "cmd_acceptance", "cmd_camera", "cmd_stereo", "cmd_procam",
           "cmd_check", "cmd_gamma", "cmd_virtual", "cmd_reference_plane", "cmd_turntable",
           "cmd_capture", "cmd_latency", "cmd_import", "measure_rig_response"]


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _guard(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run a command; turn bad-input errors into one line and exit status 2."""

    def run(args: argparse.Namespace) -> int:
        import cv2

        try:
            return int(fn(args) or 0)
        except (ValueError, OSError, cv2.error) as exc:  # SessionError is a ValueError
            text = str(exc).strip().splitlines()
            return _fail(text[0] if text else type(exc).__name__)

    run.__name__ = fn.__name__
    run.__doc__ = fn.__doc__
    return run


def _size(text: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"{what} must look like COLSxROWS (e.g. 9x6), got {text!r}") from None
    if a < 1 or b < 1:
        raise ValueError(f"{what} must be positive, got {text!r}")
    return a, b


def _board(args: argparse.Namespace):
    from fringescan.processing.calibration import Board

    return Board(_size(args.board, "--board"), args.square_mm, kind=args.kind)


def _read_images(paths: list[str]) -> tuple[list, list[str]]:
    from fringescan.processing.session import read_image

    files: list[Path] = []
    for p in paths:
        q = Path(p)
        if q.is_dir():
            files += sorted(f for f in q.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        else:
            files.append(q)
    if not files:
        raise ValueError("no images given (pass image files or folders of images)")
    return [read_image(f) for f in files], [f.name for f in files]


def _detect_kwargs(args: argparse.Namespace) -> dict:
    return {"refine": not args.no_subpix, "subpix_eps": args.subpix_eps}


# --------------------------------------------------------------------------- camera
def cmd_camera(args: argparse.Namespace) -> int:
    """Calibrate one camera from board images."""
    import cv2

    from fringescan.processing.calibration import (
        calibrate_camera_from_images,
        write_camera_calibration,
    )

    board = _board(args)
    images, names = _read_images(args.images)
    flags = cv2.CALIB_FIX_ASPECT_RATIO if args.fix_aspect_ratio else 0
    cal, dets = calibrate_camera_from_images(images, board, names=names, flags=flags,
                                             **_detect_kwargs(args))
    print(f"board found in {len(cal.names)} of {len(dets)} images")
    print(cal.summary())
    if args.per_view:
        for n, r in zip(cal.names, cal.per_view_rms, strict=True):
            print(f"  {n}: {r:.3f} px")
    if args.output:
        write_camera_calibration(args.output, cal, board=board)
        print(f"wrote {args.output}")
    return 0


def cmd_stereo(args: argparse.Namespace) -> int:
    """Calibrate two cameras and their relative pose from image pairs."""
    import cv2

    from fringescan.processing.calibration import calibrate_camera_from_images, calibrate_stereo

    board = _board(args)
    left, ln = _read_images(args.left)
    right, rn = _read_images(args.right)
    if len(left) != len(right):
        raise ValueError(f"{len(left)} left images but {len(right)} right images; give pairs")
    flags = cv2.CALIB_FIX_ASPECT_RATIO if args.fix_aspect_ratio else 0
    kw = _detect_kwargs(args)
    c1, d1 = calibrate_camera_from_images(left, board, names=ln, flags=flags, **kw)
    c2, d2 = calibrate_camera_from_images(right, board, names=rn, flags=flags, **kw)
    pairs = [(a, b) for a, b in zip(d1, d2, strict=True) if a.found and b.found]
    for a, b in zip(d1, d2, strict=True):
        if not (a.found and b.found):
            print(f"pair {a.name} / {b.name} left out: {a.reason or b.reason}")
    st = calibrate_stereo([board.object_points()] * len(pairs), [a.corners for a, _ in pairs],
                          [b.corners for _, b in pairs], c1, c2,
                          names=[a.name for a, _ in pairs])
    print(f"left: RMS {c1.rms:.3f} px, right: RMS {c2.rms:.3f} px")
    print(f"stereo: {len(pairs)} pairs, RMS {st.rms:.3f} px, baseline {st.baseline_mm:.2f} mm, "
          f"T = ({st.T[0]:.2f}, {st.T[1]:.2f}, {st.T[2]:.2f}) mm")
    return 0


# --------------------------------------------------------------------------- procam
def _procam_views(args: argparse.Namespace, board) -> tuple[list, tuple, tuple]:
    import numpy as np

    from fringescan.processing.calibration import decode_gray_code_pairs, make_procam_view

    wp, hp = _size(args.projector, "--projector")
    ncb, nrb = int(np.ceil(np.log2(wp))), int(np.ceil(np.log2(hp)))
    need = 2 * (ncb + nrb) + 2
    views, size = [], None
    for folder in args.captures:
        f = Path(folder)
        if not f.is_dir():
            raise ValueError(f"{f} is not a folder of captures")
        n_files = sum(1 for x in f.iterdir() if x.suffix.lower() in IMAGE_SUFFIXES)
        if n_files != need:
            raise ValueError(
                f"{f.name} holds {n_files} images, expected {need}: OpenCV GrayCodePattern "
                f"order for a {wp}x{hp} projector ({ncb} column + {nrb} row bits as "
                f"pattern/inverse pairs, then white, then black)")
        ims, _ = _read_images([str(f)])
        stack = np.stack(ims).astype(np.float64)
        if size is None:
            size = stack.shape[1:]
        elif stack.shape[1:] != size:
            raise ValueError(f"{f.name} images are {stack.shape[2]}x{stack.shape[1]} px, the "
                             f"first folder's are {size[1]}x{size[0]} px")
        dec = decode_gray_code_pairs(stack[:-2], n_col_bits=ncb, n_row_bits=nrb,
                                     projector_size=(wp, hp), white=stack[-2], black=stack[-1],
                                     white_threshold=args.white_threshold,
                                     black_threshold=args.black_threshold)
        views.append(make_procam_view(f.name, ims[-2], dec.u, dec.v, board,
                                      half_window=args.window, **_detect_kwargs(args)))
    return views, (size[1], size[0]), (wp, hp)


def cmd_procam(args: argparse.Namespace) -> int:
    """Calibrate camera, projector and their extrinsics from Gray-code captures."""
    from fringescan.processing.calibration import calibrate_procam, check_calibration
    from fringescan.processing.session import save_calibration

    board = _board(args)
    views, cam_size, prj_size = _procam_views(args, board)
    cal = calibrate_procam(views, board, cam_size, prj_size)
    print("camera:    " + cal.camera.summary().replace("\n", "\n           "))
    print("projector: " + cal.projector.summary().replace("\n", "\n           "))
    print(f"stereo: RMS {cal.stereo.rms:.3f} px, baseline {cal.stereo.baseline_mm:.2f} mm")
    skipped = sum(int((~v.mapped).sum()) for v in views)
    if skipped:
        print(f"{skipped} corners had too few decoded pixels around them and were left out")
    cam, prj = cal.models()
    print(check_calibration(cam, prj, views, board).report())
    if args.output:
        save_calibration(args.output, cal.to_calibration(
            f"fringescan calibrate procam: {len(views)} poses, board {args.board} "
            f"x {args.square_mm:g} mm"))
        print(f"wrote {args.output}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    """Check a calibration file against Gray-code captures of a board."""
    import cv2

    from fringescan.processing.calibration import check_calibration, read_opencv_procam_xml
    from fringescan.processing.session import load_calibration

    board = _board(args)
    path = Path(args.calibration)
    if not path.is_file():
        raise ValueError(f"calibration file is missing: {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):
        raise ValueError(f"{path} is not an OpenCV FileStorage file") from None
    procam_xml = fs.isOpened() and not fs.getNode("proj_int").empty()
    fs.release()
    views, cam_size, prj_size = _procam_views(args, board)
    if procam_xml:
        cam, prj, _ = read_opencv_procam_xml(path, prj_size)
        if cam.size != cam_size:
            raise ValueError(f"{path.name} is for a {cam.size[0]}x{cam.size[1]} camera, but "
                             f"the captures are {cam_size[0]}x{cam_size[1]}")
    else:
        c = load_calibration(path, camera_size=cam_size)
        cam, prj = c.camera, c.projector
    chk = check_calibration(cam, prj, views, board, tolerance=args.tolerance)
    print(chk.report())
    return 0 if chk.ok else 1


# --------------------------------------------------------------------------- virtual
def cmd_gamma(args: argparse.Namespace) -> int:
    """Measure the projector gamma with a rig (``--rig``), or demonstrate it on the virtual rig."""
    if args.rig:
        return _gamma_rig(args)
    if args.output:
        raise ValueError("--output needs --rig (the virtual demonstration saves nothing)")
    return _gamma_virtual(args)


def measure_rig_response(rig, n_levels: int = 18, *, progress=None):
    """Project a uniform gray ramp with an open rig and fit the camera-seen response.

    Each level is shown and grabbed through the capture loop's own step
    (:func:`fringescan.devices.capture._take`: latency, settle, flush, grab,
    :func:`~fringescan.devices.capture.check_frame`, retries).

    Parameters
    ----------
    rig : fringescan.devices.rig.Rig
        Opened.
    n_levels : int
        Ramp levels (>= 4) on the projector's own level grid.

    Returns
    -------
    (ProjectorResponse, (n_levels, H, W) float64 ramp images, (H, W) bool pixels used)

    Raises
    ------
    ValueError
        Too few levels, or no pixel lit well enough to fit (the fix in the message).
    fringescan.devices.capture.CaptureError
        A level's frame failed its checks (named).
    """
    from types import SimpleNamespace

    import numpy as np

    from fringescan.devices.capture import CaptureReport, _take, choose_exposure
    from fringescan.devices.virtual import frame_seed
    from fringescan.processing.gamma import fit_response, ramp_levels
    from fringescan.processing.patterns import projector_timing

    cam, proj = rig.camera, rig.projector
    pbits = min(int(proj.bit_depth), 16)
    levels = ramp_levels(n_levels, pbits)
    timing = SimpleNamespace(timing=lambda: projector_timing(min(pbits, 14)))
    cam.exposure_ms = choose_exposure(rig, timing)
    w, h = cam.resolution
    shape, bits = (int(h), int(w)), int(cam.bit_depth)
    seed = int((rig.spec.get("scene") or {}).get("seed", 0))
    pw, ph = proj.resolution
    report, previous, images = CaptureReport(), None, []
    for i, lv in enumerate(levels):
        kind = "black" if lv == 0 else "white" if lv == 1 else "gray"
        spec = SimpleNamespace(kind=kind, axis="x", period_px=None, step=None, shift_rad=None,
                               bit=None)
        # view index 100000: noise seeds apart from any session view's (virtual camera)
        frame, _, _ = _take(rig, np.full((ph, pw), lv), spec, frame_seed(seed, 100000, i),
                            "gamma", i, shape, bits, previous, report)
        previous = frame
        images.append(np.asarray(frame.image, np.float64))
        if progress is not None:
            progress(i + 1, len(levels), lv)
    ramp = np.stack(images)
    top = float((1 << bits) - 1)
    span = ramp[-1] - ramp[0]
    # Pixels lit at least a tenth as well as the brightest and never saturated: shadows and
    # the surround (read noise only) would drag the median response towards noise.
    use = (span > 0.1 * np.percentile(span, 99)) & (ramp.max(axis=0) < top)
    if use.sum() < 100:
        raise ValueError(f"only {int(use.sum())} pixels are lit by the projector without "
                         "saturating: aim it at a flat matte target filling the camera's view, "
                         "or change the exposure")
    return fit_response(levels, ramp, mask=use), ramp, use


def _gamma_rig(args: argparse.Namespace) -> int:
    from fringescan.devices.base import DeviceError

    try:
        return _gamma_rig_run(args)
    except DeviceError as exc:  # a failed frame or device: one line, named by the driver
        raise ValueError(str(exc)) from None


def _gamma_rig_run(args: argparse.Namespace) -> int:
    from fringescan.devices.rig import build_rig, load_rig_file
    from fringescan.processing.calibration_io import import_calibration, write_calibration

    rig_path = Path(args.rig)
    rig = build_rig(load_rig_file(rig_path), path=rig_path)
    target = Path(args.output) if args.output else rig.calibration_path
    with rig:
        resp, _, use = measure_rig_response(
            rig, args.levels, progress=lambda i, n, lv: print(f"level {i}/{n}: {lv:.4f}"))
        base = None
        if target is None or not Path(target).is_file():
            from fringescan.app.cli import session_calibration

            try:
                base = session_calibration(rig)
            except ValueError:
                base = None
    print(f"projector response from {args.levels} levels over {int(use.sum())} pixels: "
          f"fitted gamma {resp.gamma:.4f} (power-law RMS {resp.power_law_rms:.4f})")
    if resp.power_law_rms > 0.02:
        print("note: the response is not a power law (RMS above 0.02); the measured curve, "
              "not the exponent, is what the correction uses")
    if target is None:
        raise ValueError("the response was not saved: the rig file names no calibration; "
                         "give --output CALIBRATION.yml")
    if Path(target).is_file():
        cal = import_calibration(target, units="mm").calibration
    elif base is not None:
        cal = base
    else:
        raise ValueError(f"{target} does not exist and the rig has no models to put in it: "
                         "calibrate the rig first (`fringescan calibrate procam`)")
    write_calibration(target, cal, resp)
    print(f"wrote the projector response into {target} (keys projector_gamma, "
          "projector_response_levels, projector_response)")
    return 0


def _gamma_virtual(args: argparse.Namespace) -> int:
    """Measure and correct the projector gamma on the virtual rig (a demonstration)."""
    import numpy as np

    from fringescan.devices.virtual import RigConfig, VirtualRig
    from fringescan.processing.gamma import (
        correct_intensities,
        fit_response,
        phase_ripple,
        predistort_patterns,
        ramp_levels,
    )
    from fringescan.processing.patterns import fringe_patterns
    from fringescan.processing.phase import phase_from_equal_steps

    if args.steps < 3:
        raise ValueError(f"--steps must be at least 3, got {args.steps}")
    if not args.gamma > 0:
        raise ValueError(f"--gamma must be > 0, got {args.gamma}")
    cfg = RigConfig(camera_size=(320, 256), camera_f_px=2835.0 / 4, projector_gamma=args.gamma)
    rig = VirtualRig("plane", cfg, rng=args.seed)
    gt = rig.ground_truth()
    levels = ramp_levels(args.levels, cfg.projector_bits)
    blank = np.ones(cfg.projector_size[::-1])
    ramp = np.stack([rig.render(lv * blank) for lv in levels]).astype(np.float64)
    resp = fit_response(levels, ramp, mask=gt.mask)
    pats = fringe_patterns(args.period, args.steps, size=cfg.projector_size)
    true = 2 * np.pi * gt.projector_uv[..., 0] / args.period

    def ripple(images):
        return phase_ripple(phase_from_equal_steps(images).wrapped_phase, true, args.steps,
                            mask=gt.mask)

    raw = rig.render_sequence(pats).astype(np.float64)
    rows = [("uncorrected", ripple(raw)),
            ("pre-distorted patterns", ripple(rig.render_sequence(
                predistort_patterns(pats, resp)).astype(np.float64))),
            ("corrected intensities", ripple(np.nan_to_num(
                correct_intensities(raw, ramp[0], ramp[-1], resp))))]
    print(f"virtual projector gamma {args.gamma:g}: fitted gamma {resp.gamma:.4f} "
          f"(power-law RMS {resp.power_law_rms:.4f})")
    print(f"{'':<24}{'RMS phase error':>17}{f'{args.steps}x ripple':>14}  (rad)")
    for name, r in rows:
        print(f"{name:<24}{r['rms']:>17.5f}{r['harmonic']:>14.5f}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Convert a calibration from another tool to fringescan's calibration file."""
    from fringescan.processing.calibration_io import (
        import_calibration,
        parse_size,
        write_calibration,
    )

    prj = parse_size(args.projector, "--projector") if args.projector else None
    cam = parse_size(args.camera, "--camera") if args.camera else None
    imp = import_calibration(args.file, camera_size=cam, projector_size=prj, units=args.units,
                             projector_first=args.projector_first)
    c = imp.calibration
    for note in imp.notes:
        print(f"{Path(args.file).name}: {note}")
    print(f"camera {c.camera.size[0]}x{c.camera.size[1]} px, f {c.camera.K[0, 0]:.1f} px; "
          f"projector {c.projector.size[0]}x{c.projector.size[1]} px, f "
          f"{c.projector.K[0, 0]:.1f} px; T = ({c.projector.t[0]:.2f}, {c.projector.t[1]:.2f}, "
          f"{c.projector.t[2]:.2f}) mm")
    write_calibration(args.output, c, imp.response)
    print(f"wrote {args.output}")
    return 0


def _virtual_calibration(args: argparse.Namespace):
    import cv2
    import numpy as np

    from fringescan.devices.boards import board_poses, board_rig, capture_board_pose
    from fringescan.devices.virtual import RigConfig
    from fringescan.processing.calibration import Board, calibrate_procam, make_procam_view

    if not 3 <= args.poses <= 100:
        raise ValueError(f"--poses must lie in 3..100, got {args.poses}")
    board = Board((9, 7), 30.0)
    b = args.binning
    if b not in (1, 2, 4):
        raise ValueError(f"--binning must be 1, 2 or 4, got {b}")
    cfg = RigConfig(camera_size=(1280 // b, 1024 // b), camera_f_px=2835.0 / b)
    g = np.random.default_rng(args.seed)
    views = []
    for i, (R, t) in enumerate(board_poses(board, args.poses, rng=args.seed)):
        rig = board_rig(board, R, t, cfg, rng=g)
        cap = capture_board_pose(rig, n_steps=4)
        views.append(make_procam_view(f"pose {i}", cap["white"], cap["u"], cap["v"], board,
                                      subpix_eps=1e-3, subpix_iterations=100))
        print(f"pose {i}: board found, {int(views[-1].mapped.sum())} corners mapped")
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    cal = calibrate_procam(views, board, cfg.camera_size, cfg.projector_size,
                           camera_flags=flags, projector_flags=flags)
    return cfg, rig, cal


def cmd_virtual(args: argparse.Namespace) -> int:
    """Calibrate the virtual rig from rendered boards and compare with its true models."""
    import cv2
    import numpy as np

    from fringescan.processing.session import save_calibration

    cfg, rig, cal = _virtual_calibration(args)
    cam, prj = rig.camera_model(), rig.projector_model()
    dR = cal.stereo.R @ prj.R.T
    print(f"RMS camera {cal.rms['camera']:.4f}, projector {cal.rms['projector']:.4f}, stereo "
          f"{cal.rms['stereo']:.4f} px")
    print(f"camera f {cal.camera.K[0, 0]:.2f} px (true {cam.K[0, 0]:.2f}), projector f "
          f"{cal.projector.K[0, 0]:.2f} px (true {prj.K[0, 0]:.2f})")
    print(f"baseline {cal.stereo.baseline_mm:.3f} mm (true {np.linalg.norm(prj.t):.3f}), "
          f"rotation error {np.rad2deg(np.linalg.norm(cv2.Rodrigues(dR)[0])):.4f} deg")
    if args.output:
        save_calibration(args.output, cal.to_calibration(
            f"virtual rig, {args.poses} rendered boards"))
        print(f"wrote {args.output}")
    return 0


def _find_image(folder: Path, stem: str, required: bool = True):
    from fringescan.processing.session import read_image

    hits = sorted(f for f in folder.iterdir()
                  if f.stem.lower() == stem and f.suffix.lower() in IMAGE_SUFFIXES)
    if not hits:
        if required:
            raise ValueError(f"{folder}: no image named {stem}.<{'|'.join(IMAGE_SUFFIXES)}>")
        return None
    return read_image(hits[0])


def cmd_reference_plane(args: argparse.Namespace) -> int:
    """Reference-plane (Eq. 2.5) parameters from box-pattern images (thesis chapter 5)."""
    import json

    import numpy as np

    from fringescan.processing.refplane import anchor_pattern, calibrate_reference_plane

    s = args.square_px
    if s < 2:
        raise ValueError(f"--square-px must be >= 2, got {s}")
    truth = None
    if args.virtual:
        from fringescan.devices.virtual import RigConfig, VirtualRig
        from fringescan.processing.patterns import checker_pattern

        rig = VirtualRig("plane", RigConfig(), rng=args.seed)
        cam, prj = rig.camera_model(), rig.projector_model()
        psize = prj.size
        box = rig.render(checker_pattern(s, size=psize))
        anchor = rig.render(anchor_pattern(s, size=psize)[0])
        white = rig.render(np.ones((psize[1], psize[0])))
        cam_K, prj_K = cam.K, prj.K
        if args.baseline_mm is None and args.mm_per_px is None:
            args.baseline_mm = float(np.linalg.norm(rig.config.projector_center_mm))
        truth = rig.reference_plane_parameters(args.period_px)
    else:
        if not args.images:
            raise ValueError("give --images DIR (box.*, anchor.*, optional white.*) or --virtual")
        folder = Path(args.images)
        if not folder.is_dir():
            raise ValueError(f"--images {folder} is not a folder")
        if args.camera_f_px is None or args.projector_f_px is None:
            raise ValueError("real images need --camera-f-px and --projector-f-px (lens focal "
                             "length / pixel pitch; the thesis's projector: 15 mm)")
        box = _find_image(folder, "box")
        anchor = _find_image(folder, "anchor")
        white = _find_image(folder, "white", required=False)
        h, w = np.asarray(box).shape[:2]
        psize = _size(args.projector_size, "--projector-size")
        cam_K = np.array([[args.camera_f_px, 0, (w - 1) / 2], [0, args.camera_f_px, (h - 1) / 2],
                          [0, 0, 1.0]])
        prj_K = np.array([[args.projector_f_px, 0, (psize[0] - 1) / 2],
                          [0, args.projector_f_px, (psize[1] - 1) / 2], [0, 0, 1.0]])
        if (args.baseline_mm is None) == (args.mm_per_px is None):
            raise ValueError("give exactly one scale: --baseline-mm (tape-measured) or "
                             "--mm-per-px (a ruler on the plane, at the image centre)")
    params, report = calibrate_reference_plane(
        box, anchor, s, camera_K=cam_K, projector_K=prj_K, projector_size=psize,
        period_px=args.period_px, baseline_mm=args.baseline_mm,
        mm_per_camera_px=args.mm_per_px, white_image=white, model=args.model)
    print(f"{report['n_squares']} squares of {s} px ({report['n_rejected']} rejected), "
          f"rectifying RMS {report['rms_px']:.4f} px, spacing std "
          f"{report['spacing_std_px']:.4f} px (thesis 0.75 px)")
    print(f"L {params['L_mm']:.3f} mm, D {params['D_mm']:.3f} mm, f0 "
          f"{params['f0_per_mm']:.6f} /mm ({1 / params['f0_per_mm']:.3f} mm per "
          f"{args.period_px:g} px fringe), phase sign {params['phase_sign']}, "
          f"{params['mm_per_camera_px']:.4f} mm/px, projector distance "
          f"{params['projector_distance_mm']:.2f} mm")
    if truth is not None:
        print(f"virtual rig truth: L {truth['L_mm']:.3f} mm, D {truth['D_mm']:.3f} mm, f0 "
              f"{truth['f0_per_mm']:.6f} /mm, phase sign {truth['phase_sign']}")
    keys = ("L_mm", "D_mm", "f0_per_mm", "phase_sign", "source")
    ref = {k: params[k] for k in keys}
    if args.output:
        Path(args.output).write_text(json.dumps(params, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.output}")
    if args.session:
        from fringescan.processing.session import Session

        session = Session.open(args.session)
        session.manifest["reference_plane"] = ref
        session.save_manifest()
        print(f"wrote reference_plane into {args.session}/manifest")
    return 0


def cmd_turntable(args: argparse.Namespace) -> int:
    """Turntable axis (point, direction, their standard errors) from a board at several angles."""
    import numpy as np

    from fringescan.processing.calibration import (
        board_poses_from_corners,
        detect_board,
        estimate_turntable_axis,
    )
    from fringescan.processing.session import load_calibration, save_calibration

    board = _board(args)
    if args.virtual:
        from fringescan.devices.boards import board_rig
        from fringescan.devices.virtual import RigConfig

        angles = [float(a) for a in (args.angles or "-30,-15,0,15,30").split(",")]
        config = RigConfig()
        # The board faces the camera 50 mm in front of the rig's axis.
        centre = np.array([(board.pattern_size[0] - 1) / 2, (board.pattern_size[1] - 1) / 2, 0])
        t = np.array(config.turntable_axis_point_mm) - [0.0, 0.0, 50.0] - board.square_mm * centre
        rig = board_rig(board, np.eye(3), t, config, rng=args.seed)
        camera = rig.camera_model()
        images, names = [], []
        for a in angles:
            rig.set_turntable(a)
            images.append(rig.render(np.ones(config.projector_size[::-1])))
            names.append(f"{a:g} deg")
        truth = (np.array(config.turntable_axis_point_mm),
                 np.array(config.turntable_axis_direction))
    else:
        if not args.calibration:
            raise ValueError("give --calibration (a calibration.yml with the camera model) or "
                             "use --virtual")
        if not args.angles:
            raise ValueError("give --angles: the turntable angle of each image, in degrees, "
                             "comma-separated in the order of the images")
        images, names = _read_images(args.images)
        angles = [float(a) for a in args.angles.split(",")]
        if len(angles) != len(images):
            raise ValueError(f"{len(angles)} angles for {len(images)} images")
        camera = load_calibration(args.calibration).camera
        truth = None
    corners = []
    for img, name in zip(images, names, strict=True):
        det = detect_board(img, board, name=name, **_detect_kwargs(args))
        if not det.found:
            raise ValueError(f"{name}: {det.reason}")
        corners.append(det.corners)
    rv, tv = board_poses_from_corners(corners, board, camera)
    ax = estimate_turntable_axis(rv, tv, angles_deg=np.array(angles), board=board)
    print(f"turntable axis: point ({', '.join(f'{v:.3f}' for v in ax.point)}) mm "
          f"(std {ax.point_std_mm:.3f} mm across the axis), direction "
          f"({', '.join(f'{v:.5f}' for v in ax.direction)}) (std {ax.direction_std_deg:.4f} deg)")
    print(f"residual {ax.residual_mm:.3f} mm; measured angles relative to the first view: "
          + ", ".join(f"{a:.3f}" for a in ax.angles_deg) + " deg")
    if truth is not None:
        p, d = truth
        off = (ax.point - p) - np.dot(ax.point - p, d) * d
        err = np.rad2deg(np.arccos(np.clip(float(ax.direction @ d), -1.0, 1.0)))
        print(f"against the virtual rig's true axis: direction {err:.4f} deg, point "
              f"{np.linalg.norm(off):.3f} mm")
    if args.update:
        cal = load_calibration(args.update)
        cal.turntable_axis_point, cal.turntable_axis_direction = ax.point, ax.direction
        save_calibration(args.update, cal)
        print(f"wrote the axis into {args.update}")
    return 0


def cmd_acceptance(args: argparse.Namespace) -> int:
    """Calibrate the virtual rig from rendered boards, then run the VDI/VDE 2634-2 test."""
    from fringescan.devices.boards import acceptance_test
    from fringescan.processing.uncertainty import acceptance_table

    limits = {"PF": args.limit_pf, "PS": args.limit_ps, "SD": args.limit_sd, "F": args.limit_f}
    for k, v in limits.items():
        if not v > 0:
            raise ValueError(f"--limit-{k.lower()} must be > 0 mm, got {v}")
    cfg, _, cal = _virtual_calibration(args)
    print(f"calibrated from {args.poses} rendered boards: RMS camera {cal.rms['camera']:.3f}, "
          f"projector {cal.rms['projector']:.3f}, stereo {cal.rms['stereo']:.3f} px")
    cam, prj = cal.models()
    rows = acceptance_test(cam, prj, cfg, limits=limits, rng=args.seed)
    print(acceptance_table(rows))
    return 0 if all(r.passed for r in rows) else 1


# --------------------------------------------------------------------------- with a rig
def _load_rig(path: str):
    from fringescan.devices.rig import build_rig, load_rig_file

    return build_rig(load_rig_file(path), path=path)


def cmd_capture(args: argparse.Namespace) -> int:
    """Capture Gray-code board poses with a rig into folders ``calibrate procam`` reads."""
    from fringescan.devices.calibration_capture import capture_calibration, procam_command
    from fringescan.processing.progress import Cancelled

    board = _board(args)
    rig = _load_rig(args.rig)
    out = Path(args.output)

    def on_pose(event: str, index: int, message: str) -> None:
        print(message, file=sys.stderr if event == "rejected" else sys.stdout, flush=True)

    if rig.scene is not None:
        print(f"{rig.name}: virtual scene, the board poses are emulated (no prompts)")
    try:
        report = capture_calibration(rig, out, board=board, n_poses=args.poses,
                                     start=args.start, resume=args.resume, on_pose=on_pose)
    except (KeyboardInterrupt, Cancelled):
        from fringescan.devices.calibration_capture import finished_poses

        print(f"\ninterrupted: {len(finished_poses(out))} finished poses are kept in {out}; "
              "continue with --resume", file=sys.stderr)
        return 130
    print(report.summary())
    if len(report.poses) < 3:
        print(f"warning: {len(report.poses)} poses; calibrate procam needs at least 3 "
              "(continue with --resume)", file=sys.stderr)
    from fringescan.devices.calibration_capture import CalibrationPlan

    print("next: " + procam_command(out, CalibrationPlan(rig.projector.resolution), board))
    return 0


def cmd_latency(args: argparse.Namespace) -> int:
    """Measure the projector latency (pattern reported on screen to light seen by the camera)."""
    from fringescan.devices.calibration_capture import measure_latency

    rig = _load_rig(args.rig)
    res = measure_latency(rig, repeats=args.repeats, timeout_s=args.timeout_s)
    for i, v in enumerate(res.latencies_ms):
        print(f"repeat {i + 1}: {v:.1f} ms")
    print(res.summary())
    configured = float(getattr(rig.projector, "latency_ms", 0.0))
    print(f"suggested rig file setting: projector latency_ms: {res.suggested_latency_ms:g} "
          f"(now {configured:g})")
    return 0


# --------------------------------------------------------------------------- parser
def _board_args(p: argparse.ArgumentParser, board: str | None = None,
                square: float | None = None) -> None:
    p.add_argument("--board", required=board is None, default=board,
                   help="inner corners (chessboard) or circles as COLSxROWS, e.g. 9x6 (count "
                        "inner corners, not squares)" + (f"; default {board}" if board else ""))
    p.add_argument("--square-mm", type=float, required=square is None, default=square,
                   help="square edge (or circle spacing) in millimetres"
                        + (f"; default {square:g}" if square else ""))
    p.add_argument("--kind", default="chessboard",
                   choices=("chessboard", "circles", "acircles", "charuco"),
                   help="target type (default: chessboard; charuco: COLSxROWS inner corners, "
                        "markers 0.75 of the square, DICT_4X4_50; camera only)")
    p.add_argument("--no-subpix", action="store_true",
                   help="use the detector's corners without cornerSubPix refinement")
    p.add_argument("--subpix-eps", type=float, default=0.1,
                   help="cornerSubPix stopping step in pixels (default 0.1, OpenCV's sample)")


def _procam_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("captures", nargs="+",
                   help="one folder per board pose with the OpenCV GrayCodePattern sequence "
                        "(column then row bits, pattern/inverse pairs, MSB first), then a "
                        "white and a black capture, in file-name order")
    _board_args(p)
    p.add_argument("--projector", required=True,
                   help="projector resolution WIDTHxHEIGHT in pixels, e.g. 1024x768")
    p.add_argument("--white-threshold", type=float, default=5.0,
                   help="least |pattern - inverse| of a reliable bit, camera counts (default 5)")
    p.add_argument("--black-threshold", type=float, default=40.0,
                   help="least white - black of a lit pixel, camera counts (default 40)")
    p.add_argument("--window", type=int, default=8,
                   help="half size of the local-homography window in camera pixels (default 8)")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` and its sub-commands to the main parser's sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The result of ``parser.add_subparsers(...)`` of the ``fringescan`` parser.

    Notes
    -----
    Each sub-command sets ``func`` (taking the parsed namespace, returning the
    exit status: 0 success, 1 a failed check, 2 bad input).
    """
    c = subparsers.add_parser(
        "calibrate", help="calibrate cameras, the projector and its gamma; check a calibration",
        description="Calibration from board images. Lengths in millimetres, image positions "
                    "and errors in pixels, gray levels in camera counts.")
    sub = c.add_subparsers(dest="calibrate_command", metavar="WHAT")
    c.set_defaults(func=lambda a: (c.print_help(), EXIT_USAGE)[1])

    p = sub.add_parser("camera", help="camera intrinsics from board images",
                       description="Camera intrinsics (focal length and principal point in "
                                   "pixels, OpenCV distortion k1 k2 p1 p2 k3) from images of a "
                                   "planar board; prints per-view RMS reprojection errors "
                                   "(pixels) and every rejected image with the reason.")
    p.add_argument("images", nargs="+", help="board images, or folders of them")
    _board_args(p)
    p.add_argument("--fix-aspect-ratio", action="store_true", help="fx = fy (square pixels)")
    p.add_argument("--per-view", action="store_true", help="print every view's RMS (pixels)")
    p.add_argument("--output", help="write the intrinsics as OpenCV FileStorage YAML")
    p.set_defaults(func=_guard(cmd_camera))

    s = sub.add_parser("stereo", help="two cameras and their relative pose",
                       description="Calibrate two cameras from image pairs of a board, then "
                                   "their relative pose (rotation, translation in millimetres) "
                                   "with the intrinsics fixed.")
    s.add_argument("--left", nargs="+", required=True, help="images of camera 1 (or a folder)")
    s.add_argument("--right", nargs="+", required=True, help="images of camera 2, same order")
    _board_args(s)
    s.add_argument("--fix-aspect-ratio", action="store_true", help="fx = fy (square pixels)")
    s.set_defaults(func=_guard(cmd_stereo))

    q = sub.add_parser("procam", help="camera + projector (inverse camera) from Gray-code "
                                      "captures",
                       description="Camera, projector and camera-projector extrinsics from "
                                   "board poses under Gray code (Moreno-Taubin local "
                                   "homographies). Prints RMS reprojection errors in pixels and "
                                   "checks each board's triangulated depth (mm) against the "
                                   "camera's own estimate.")
    _procam_args(q)
    q.add_argument("--output", help="write the calibration (OpenCV FileStorage YAML)")
    q.set_defaults(func=_guard(cmd_procam))

    k = sub.add_parser("check", help="check a calibration file against board captures",
                       description="Triangulate the board corners of Gray-code captures with a "
                                   "calibration file (fringescan YAML or procam-calibration "
                                   "XML) and compare each board's depth (mm) with the "
                                   "camera-only solvePnP depth. Exit status 1 if it fails.")
    k.add_argument("calibration", help="calibration file")
    _procam_args(k)
    k.add_argument("--tolerance", type=float, default=0.005,
                   help="largest accepted relative depth difference (default 0.005 = 0.5 %%)")
    k.set_defaults(func=_guard(cmd_check))

    g = sub.add_parser("gamma", help="measure the projector response (gamma) with a rig",
                       description="With --rig: project a uniform gray ramp through the rig's "
                                   "projector onto a flat matte target, capture it with the "
                                   "rig's camera (the capture loop's checks), fit the response "
                                   "and save it in the calibration (--output, default the rig "
                                   "file's calibration); processing then linearises the frames "
                                   "(calibration.gamma_correct). Without --rig (or with "
                                   "--virtual): a demonstration on the virtual rig's plane, "
                                   "reporting the phase ripple (radians) before and after "
                                   "pre-distortion or intensity correction.")
    gsrc = g.add_mutually_exclusive_group()
    gsrc.add_argument("--rig", default=None, metavar="RIG_FILE",
                      help="measure with this rig (YAML or JSON rig file)")
    gsrc.add_argument("--virtual", action="store_true",
                      help="the virtual-rig demonstration (the default without --rig)")
    g.add_argument("--output", default=None, metavar="CALIBRATION",
                   help="calibration file to write the response into (with --rig; default: "
                        "the rig file's calibration; a new file gets a virtual rig's true "
                        "models)")
    g.add_argument("--gamma", type=float, default=2.2,
                   help="the virtual projector's gamma (default 2.2; demonstration only)")
    g.add_argument("--steps", type=int, default=3, help="phase steps (default 3)")
    g.add_argument("--period", type=float, default=32.0,
                   help="fringe period in projector pixels (default 32)")
    g.add_argument("--levels", type=int, default=18, help="gray levels of the ramp (default 18)")
    g.add_argument("--seed", type=int, default=0, help="noise seed")
    g.set_defaults(func=_guard(cmd_gamma))

    im = sub.add_parser(
        "import", help="convert a calibration from another tool to fringescan's format",
        description="Read a calibration written by fringescan, OpenCV (stereoCalibrate results "
                    "M1 D1 M2 D2 R T), SLMaster (M1 D1 M4 D4 Rlp Tlp) or procam-calibration "
                    "(cam_int ... translation), as OpenCV FileStorage or plain YAML/JSON, and "
                    "write fringescan's calibration.yml. R, T must map camera to projector "
                    "coordinates, X_p = R X_c + T (cv2.stereoCalibrate with the camera "
                    "first); T in millimetres unless --units m.")
    im.add_argument("file", help="the calibration file to import")
    im.add_argument("--output", required=True, help="fringescan calibration file to write")
    im.add_argument("--projector", default=None, metavar="WxH",
                    help="projector resolution, when the file does not state it")
    im.add_argument("--camera", default=None, metavar="WxH",
                    help="camera resolution, when the file does not state it (checked if it "
                         "does)")
    im.add_argument("--units", choices=("mm", "m"), default=None,
                    help="units of T (default mm; a baseline under 5 mm is refused as "
                         "probably metres unless you say which)")
    im.add_argument("--projector-first", action="store_true",
                    help="the file's device 1 is the projector (R, T map projector to camera): "
                         "swap the models and invert R, T")
    im.set_defaults(func=_guard(cmd_import))

    v = sub.add_parser("virtual", help="calibrate the virtual rig from rendered boards",
                       description="Render a 9x7 chessboard (30 mm squares) at several poses "
                                   "with the virtual rig, decode phase maps, calibrate, and "
                                   "compare focal lengths (pixels), baseline (mm) and rotation "
                                   "(degrees) with the rig's true models.")
    v.add_argument("--poses", type=int, default=12, help="board poses (default 12)")
    v.add_argument("--binning", type=int, default=2,
                   help="camera binning 1, 2 or 4 (default 2: 640x512 px, same field of view)")
    v.add_argument("--seed", type=int, default=0, help="pose and noise seed")
    v.add_argument("--output", help="write the calibration (OpenCV FileStorage YAML)")
    v.set_defaults(func=_guard(cmd_virtual))

    r = sub.add_parser(
        "reference-plane", help="Eq. 2.5 parameters (L, D, f0) from box patterns on a plane",
        description="Thesis chapter 5: segment the squares of a projected box pattern on a "
                    "flat plane, fit the camera-to-projector homography, check the spacing "
                    "regularity and derive L, D (mm), f0 (fringes/mm) for Eq. 2.5. Needs the "
                    "two focal lengths (px) and one physical scale (baseline or mm per pixel).")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--virtual", action="store_true",
                     help="capture the patterns from the virtual rig's plane")
    src.add_argument("--images", metavar="DIR",
                     help="folder with box.<ext> (checker of --square-px), anchor.<ext> (one "
                          "lit square, see processing.refplane.anchor_pattern), optional "
                          "white.<ext>")
    r.add_argument("--square-px", type=int, default=16,
                   help="projector square size, px (thesis: 8, 16 or 32; default 16)")
    r.add_argument("--period-px", type=float, default=16.0,
                   help="fringe period (projector px) for f0 (default 16: fft-single)")
    r.add_argument("--baseline-mm", type=float,
                   help="projector-camera distance, mm (virtual default: the rig's)")
    r.add_argument("--mm-per-px", type=float,
                   help="size of a camera pixel on the plane at the image centre, mm")
    r.add_argument("--camera-f-px", type=float, help="camera focal length, px")
    r.add_argument("--projector-f-px", type=float, help="projector focal length, px")
    r.add_argument("--projector-size", default="1920x1080", help="projector WxH px")
    r.add_argument("--model", choices=("homography", "homography+radial"), default="homography")
    r.add_argument("--seed", type=int, default=0, help="noise seed (virtual)")
    r.add_argument("--output", help="write all parameters as JSON")
    r.add_argument("--session", help="write manifest['reference_plane'] of this session")
    r.set_defaults(func=_guard(cmd_reference_plane))

    from fringescan.devices.boards import ACCEPTANCE_LIMITS_MM as lim

    tt = sub.add_parser("turntable", help="turntable axis from a board at several angles",
                        description="The turntable's rotation axis in the camera frame (a point "
                                    "in mm and a unit direction) with their standard errors, "
                                    "from images of a board standing on the turntable at "
                                    "several angles (degrees); seeds the stitching of views.")
    tt.add_argument("images", nargs="*", help="board images, one per angle, in angle order")
    tt.add_argument("--angles", default=None,
                    help="turntable angle of each image in degrees, comma-separated "
                         "(default with --virtual: -30,-15,0,15,30)")
    tt.add_argument("--calibration", default=None,
                    help="calibration.yml whose camera model (intrinsics, distortion) is used")
    tt.add_argument("--update", default=None, metavar="CALIBRATION",
                    help="write the axis into this calibration.yml (e.g. a session's)")
    tt.add_argument("--virtual", action="store_true",
                    help="render the board on the virtual rig's turntable instead of images")
    tt.add_argument("--seed", type=int, default=0, help="noise seed of the virtual rig")
    _board_args(tt, board="9x7", square=30.0)
    tt.set_defaults(func=_guard(cmd_turntable))

    a = sub.add_parser("acceptance", help="VDI/VDE 2634-2 style acceptance test (virtual rig)",
                       description="Calibrate the virtual rig from rendered boards (not from its "
                                   "true parameters), then measure a 100 mm sphere (probing "
                                   "errors of form PF and size PS), a 200 mm ball bar in 3 "
                                   "orientations (sphere spacing SD) and a 400 mm plane "
                                   "(flatness F); print each in mm against its limit. Exit "
                                   "status 1 if any fails.")
    a.add_argument("--poses", type=int, default=12, help="board poses (default 12)")
    a.add_argument("--binning", type=int, default=2,
                   help="camera binning 1, 2 or 4 (default 2: 640x512 px)")
    a.add_argument("--seed", type=int, default=0, help="pose and noise seed")
    for key in ("PF", "PS", "SD", "F"):
        a.add_argument(f"--limit-{key.lower()}", type=float, default=lim[key],
                       help=f"limit of {key} in mm (default {lim[key]:g})")
    a.set_defaults(func=_guard(cmd_acceptance))

    cc = sub.add_parser(
        "capture", help="capture Gray-code board poses with a rig (for calibrate procam)",
        description="Per board pose: ask you to place the board (a rig with a virtual scene "
                    "places it itself), project OpenCV's GrayCodePattern sequence for the "
                    "rig's projector and a white and a black frame, and write OUT/pose_NNN/ "
                    "(16- or 8-bit PNG as the camera gives) and OUT/capture.json. A pose "
                    "whose board is not found on the white frame, or whose decoded code does "
                    "not cover the board, is refused at once so you can retake it. Ctrl-C "
                    "keeps the finished poses; --resume continues.")
    cc.add_argument("output", metavar="OUT", help="capture folder (one pose_NNN per pose)")
    cc.add_argument("--rig", required=True, help="rig file (YAML or JSON)")
    cc.add_argument("--poses", type=int, default=10, help="board poses (default 10)")
    cc.add_argument("--start", type=int, default=0,
                    help="first pose index, the NNN of pose_NNN (default 0)")
    cc.add_argument("--resume", action="store_true",
                    help="continue a partial OUT: complete poses are kept")
    _board_args(cc, board="9x7", square=30.0)
    cc.set_defaults(func=_guard(cmd_capture))

    la = sub.add_parser(
        "latency", help="measure the projector latency with a rig",
        description="Show black, then white, and grab frames as fast as the camera allows "
                    "until the lit area is brighter than half way between black and white; "
                    "latency = start of that exposure - the time the projector reported "
                    "white on screen (ms). Prints each repeat, the median and the spread, "
                    "the resolution (the frame time) and a latency_ms for the rig file.")
    la.add_argument("--rig", required=True, help="rig file (YAML or JSON)")
    la.add_argument("--repeats", type=int, default=5, help="black-to-white repeats (default 5)")
    la.add_argument("--timeout-s", type=float, default=2.0,
                    help="longest wait for the light to change, s (default 2)")
    la.set_defaults(func=_guard(cmd_latency))
