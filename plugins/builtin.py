"""The built-in node types: one thin adapter per algorithm of :mod:`fringescan.processing`.

Registered through the ``fringescan.nodes`` entry point ``builtin =
fringescan.plugins.builtin:NODES``. The processing modules are imported inside
``run`` so that the node palette loads even where an optional algorithm module
is missing or broken (the node then fails when it runs, naming the import).

Intensities are camera counts (frames are the stored 8/16-bit integers as
float64), phases radians, lengths millimetres, projector coordinates pixels.

:func:`builtin_graphs` builds the graphs shipped in ``resources/graphs``;
:func:`write_builtin_graphs` regenerates those files.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fringescan.plugins.graph import Graph, Node, Param, Port
from fringescan.processing.progress import Progress, check_cancelled

__all__ = [
    "NODES",
    "CleanCloudNode",
    "FFTPhaseNode",
    "FrameStatisticsNode",
    "FloodfillUnwrapNode",
    "GrayCodeUnwrapNode",
    "HeightFromPhaseNode",
    "PhaseSetNode",
    "PlaneFitNode",
    "ProfileNode",
    "ProjectorCoordinateNode",
    "QualityGuidedUnwrapNode",
    "RemovePlaneNode",
    "SessionViewNode",
    "SphereFitNode",
    "SubtractReferenceNode",
    "TemporalUnwrapNode",
    "TriangulateNode",
    "VirtualCaptureNode",
    "WritePlyNode",
    "apply_reference_plane",
    "builtin_graphs",
    "check_graph_outputs",
    "graph_needs_calibration",
    "process_view",
    "quality_problem",
    "quality_text",
    "session_calibration",
    "session_camera_noise",
    "session_projector_size",
    "view_quality",
    "write_graph_outputs",
    "open_session",
    "write_builtin_graphs",
]

# 2 % of a 14-bit camera's full scale (16383 counts): below this the fringe
# contrast is lost in read noise and quantisation (thesis Table 4.2 asks for the
# full dynamic range without saturation).
NO_CALIBRATION = ("this session has no calibration (its manifest says \"calibration\": null or "
                  "the calibration file is missing), so it cannot be triangulated: get the "
                  "wrapped and unwrapped phase and the projector coordinate with "
                  "`fringescan process SESSION --outputs phase`, or add a calibration.yml "
                  "(see `fringescan calibrate`)")
DEFAULT_MIN_MODULATION = 0.02  # fraction of the camera full scale (328 counts at 14 bits)
TWO_PI = 2.0 * np.pi


def open_session(path: str) -> Any:
    """Open a session folder (tests replace this with a fake).

    Examples
    --------
    >>> open_session("")
    Traceback (most recent call last):
    ...
    ValueError: the session path is empty; set the 'path' parameter of source.session_view
    """
    if not path:
        raise ValueError("the session path is empty; set the 'path' parameter of "
                         "source.session_view")
    from fringescan.processing.session import Session

    return Session.open(path)


def _equal_steps(shifts: np.ndarray | None, n: int) -> bool:
    if shifts is None:
        return True
    ideal = TWO_PI * np.arange(n) / n
    d = np.angle(np.exp(1j * (np.asarray(shifts, dtype=np.float64) - ideal)))
    return bool(np.all(np.abs(d) < 1e-9))


# --------------------------------------------------------------------------- sources
class SessionViewNode(Node):
    """One view of a capture session: its fringe stacks and the rig calibration."""

    type_name = "source.session_view"
    version = 1
    category = "source"
    description = "Read one view (or the reference plane) of a session folder."
    outputs = (
        Port("frames", "frames", "the view's fringe stacks, Gray-code and white/black frames"),
        Port("calibration", "calibration", "camera and projector models of the session"),
    )
    params = (
        Param("path", "str", "", unit="", description="session folder"),
        Param("view", "int", 0, range=(0, 100000), description="view index"),
        Param("reference", "bool", False,
              description="read the session's reference-plane view instead of 'view'"),
    )
    # reads files: always re-run; its frames carry the content hash of what it read
    cacheable = False

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        session = open_session(params["path"])
        check_cancelled(progress)
        view = "reference" if params["reference"] else params["view"]
        data = session.load_view(view)
        cal = session_calibration(session)
        manifest = getattr(session, "manifest", None) or {}
        files = _frame_files(manifest, view)
        port = _frames_port(data, view, os.fspath(params["path"]), frame_files=files,
                            projector_size=session_projector_size(session, cal),
                            camera_noise=session_camera_noise(manifest, data.bit_depth),
                            complementary_gray=bool(manifest.get("protocol", {}).get(
                                "complementary_gray", False)))
        return {"frames": port,
                "calibration": None if cal is None else {
                    "camera": cal.camera, "projector": cal.projector,
                    "projector_response": getattr(cal, "projector_response", None)}}


def session_calibration(session: Any) -> Any:
    """The session's :class:`~fringescan.processing.session.Calibration`, or None if it has none.

    A manifest with ``"calibration": null``, or without the file it names
    (default ``calibration.yml``), has none: such a session yields phase maps
    only (``fringescan process S --outputs phase``). A calibration file that is
    there but unreadable raises (with the reason).
    """
    manifest = getattr(session, "manifest", None)
    if manifest is None:  # a duck-typed session (tests): it always has one
        return session.calibration
    name = manifest.get("calibration", "calibration.yml")
    if name is None or not (Path(session.root) / name).is_file():
        return None
    return session.calibration


def session_projector_size(session: Any, calibration: Any = None) -> tuple[int, int] | None:
    """The projector's ``(width, height)`` px: the manifest's ``projector`` entry, else the
    calibration's projector size, else None (unknown)."""
    prj = (getattr(session, "manifest", None) or {}).get("projector") or {}
    if isinstance(prj.get("width"), int) and isinstance(prj.get("height"), int):
        return int(prj["width"]), int(prj["height"])
    if calibration is not None:
        return tuple(int(v) for v in calibration.projector.size)
    return None


def session_camera_noise(manifest: dict, bit_depth: int) -> dict | None:
    """The camera's noise model in counts: ``gain`` (counts per electron) and ``read`` (rms).

    From the manifest's ``camera.full_well_e`` and ``camera.read_noise_e``, or
    for a session of the virtual rig from its recorded configuration; None when
    unknown (the phase-fit residual then has no expected value to compare with).

    Examples
    --------
    >>> session_camera_noise({"camera": {"full_well_e": 16383, "read_noise_e": 2.0}}, 14)
    {'gain': 1.0, 'read': 2.0, 'source': 'camera.full_well_e, camera.read_noise_e'}
    """
    cam = manifest.get("camera") or {}
    full_scale = float(2 ** int(bit_depth) - 1)
    if cam.get("full_well_e"):
        gain = full_scale / float(cam["full_well_e"])
        return {"gain": gain, "read": gain * float(cam.get("read_noise_e") or 0.0),
                "source": "camera.full_well_e, camera.read_noise_e"}
    dev = manifest.get("device") or {}
    cfg = dev.get("config")
    if dev.get("kind") == "virtual-rig" and isinstance(cfg, dict) and "full_well_e" in cfg:
        gain = full_scale / float(cfg["full_well_e"])
        shot = bool(cfg.get("shot_noise", True))
        return {"gain": gain if shot else 0.0, "read": gain * float(cfg.get("read_noise_e", 0.0)),
                "source": "the virtual rig's sensor"}
    return None


def _frame_files(manifest: dict, view: Any) -> dict:
    """``{(axis, period_px): [file, ...]}`` of a view's fringe frames (for messages)."""
    entry = manifest.get("reference") if view == "reference" else next(
        (v for v in manifest.get("views", []) if v.get("index") == view), None)
    out: dict = {}
    for f in (entry or {}).get("frames", []):
        if f.get("kind") == "fringe":
            out.setdefault((f.get("axis"), float(f.get("period_px"))), []).append(f.get("file"))
    return out


def _frames_port(data: Any, view: Any, session_path: str | None, *,
                 frame_files: dict | None = None, projector_size: tuple | None = None,
                 camera_noise: dict | None = None, complementary_gray: bool = False) -> dict:
    """The ``frames`` port value of a view (a :class:`~fringescan.processing.session.ViewData`).

    ``complementary_gray``: the protocol's last Gray-code frame is the complementary
    (half-period) bit, as ``graycode-4step`` captures it.
    """
    return {
        "complementary_gray": bool(complementary_gray),
        "frame_files": frame_files or {},
        "projector_size": projector_size,
        "camera_noise": camera_noise,
        "view": view,
        "session_path": session_path,
        "stacks": data.stacks,
        "shifts": data.shifts,
        "white": data.white,
        "black": data.black,
        "gray": data.gray,
        "gray_axis": getattr(data, "gray_axis", None),
        "bit_depth": getattr(data, "bit_depth", None),
        "angle_deg": float(data.angle_deg),
        "content_hash": str(data.content_hash),
    }


class VirtualCaptureNode(Node):
    """Capture one view with the virtual rig, through the Camera/Projector/Turntable devices."""

    type_name = "device.virtual_capture"
    version = 1
    category = "device"
    description = ("Show a protocol's patterns on the virtual projector and grab each with the "
                   "virtual camera at a turntable angle; the rig's true calibration comes along.")
    outputs = (
        Port("frames", "frames", "the captured fringe stacks, Gray-code and white/black frames"),
        Port("calibration", "calibration", "the rig's true camera and projector models"),
    )
    params = (
        Param("object", "str", "bunny",
              description="built-in mesh (bunny, plane, sphere, cylinder, step_gauge, dome) or "
                          "a mesh file in mm"),
        Param("protocol", "str", "demo", description="pattern protocol (fringescan protocols)"),
        Param("angle_deg", "float", 0.0, range=(-3600.0, 3600.0), unit="deg",
              description="turntable angle"),
        Param("binning", "choice", "1", choices=("1", "2", "4"),
              description="camera binning: 1280x1024 divided by this (faster previews)"),
        Param("seed", "int", 0, range=(0, 2**31 - 1), description="camera noise seed"),
    )
    cacheable = False  # a device: every run captures anew

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.devices.virtual import RigConfig, open_virtual_rig
        from fringescan.processing.patterns import get_protocol
        from fringescan.processing.session import frame_spec_dict, group_frames

        protocol = get_protocol(params["protocol"])
        b = int(params["binning"])
        base = RigConfig()
        config = RigConfig(camera_size=(base.camera_size[0] // b, base.camera_size[1] // b),
                           camera_f_px=base.camera_f_px / b, projector_bits=protocol.bit_depth)
        camera, projector, turntable = open_virtual_rig(params["object"], config,
                                                        rng=params["seed"])
        try:
            turntable.rotate_to(params["angle_deg"])
            specs = protocol.frames()
            size = projector.resolution
            images = []
            for i, spec in enumerate(specs):
                check_cancelled(progress)
                projector.show(protocol.pattern(spec, size=size))
                images.append(camera.grab().image)
                progress.update((i + 1) / len(specs), f"frame {i + 1}/{len(specs)}")
            data = group_frames([frame_spec_dict(sp) for sp in specs], images,
                                angle_deg=params["angle_deg"], bit_depth=config.camera_bits)
            rig = camera.rig
            noise = {"gain": config.max_code / config.full_well_e,
                     "read": config.max_code / config.full_well_e * config.read_noise_e,
                     "source": "the virtual rig's sensor"}
            return {"frames": _frames_port(data, 0, None, projector_size=config.projector_size,
                                           camera_noise=noise,
                                           complementary_gray=protocol.complementary_gray),
                    "calibration": {"camera": rig.camera_model(),
                                    "projector": rig.projector_model()}}
        finally:
            for dev in (camera, projector, turntable):
                dev.close()


# --------------------------------------------------------------------------- phase
class PhaseSetNode(Node):
    """Wrapped phase of every period of one axis (N-step least squares), coarse to fine."""

    type_name = "phase.phase_set"
    version = 2  # 2: the quality output and the frame checks
    category = "phase"
    description = ("Wrapped phase, modulation and background of each fringe period "
                   "(phase_from_equal_steps / phase_from_shifts), the validity mask and the "
                   "quality figures of the capture.")
    inputs = (Port("frames", "frames", "a view's fringe stacks"),)
    outputs = (
        Port("phase_set", "phase_set", "wrapped phases coarse -> fine with periods"),
        Port("modulation", "modulation", "modulation of the finest period, counts"),
        Port("mask", "mask", "valid pixels: enough modulation in every period, not saturated"),
        Port("intensity", "image", "background (mean intensity) of the finest period, counts"),
        Port("quality", "report", "lit, saturated and dark fractions, median modulation and "
                                  "the phase-fit residual against the expected noise"),
    )
    params = (
        Param("axis", "choice", "x", choices=("x", "y"),
              description="fringe axis: x = vertical fringes (projector columns)"),
        Param("min_modulation", "float", DEFAULT_MIN_MODULATION, range=(0.0, 1.0),
              unit="fraction of full scale",
              description="least fringe modulation b of a valid pixel, as a fraction of the "
                          "camera's full scale 2**bit_depth - 1 (so one default serves 8- to "
                          "16-bit cameras)"),
        Param("reject_saturated", "bool", True,
              description="invalidate pixels saturated in any frame"),
        Param("saturation_level", "float", None, range=(0.0, 65535.0), unit="counts",
              optional=True, description="saturation level; default 2**bit_depth - 1"),
        Param("dark_level", "float", None, range=(0.0, 65535.0), unit="counts",
              optional=True,
              description="pixels at or below this level in any frame (clipped at black) "
                          "are invalid"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.phase import (
            clipped_pixels,
            phase_from_equal_steps,
            phase_from_shifts,
            validity_mask,
        )

        frames = inputs["frames"]
        axis = params["axis"]
        keys = sorted((k for k in frames["stacks"] if k[0] == axis), key=lambda k: -k[1])
        if not keys:
            raise ValueError(f"the frames hold no fringe stacks along axis {axis!r} "
                             f"(stacks: {sorted(frames['stacks'])})")
        _check_stack_sizes(frames, keys)
        bits = int(frames.get("bit_depth") or 16)
        full_scale = float(2 ** bits - 1)
        min_modulation = params["min_modulation"] * full_scale
        saturation = params["saturation_level"]
        if not params["reject_saturated"]:
            saturation = None
        elif saturation is None and frames.get("bit_depth"):
            saturation = full_scale
        noise = frames.get("camera_noise")
        wrapped, valid, result = [], None, None
        shape = frames["stacks"][keys[0]].shape[1:]
        saturated = np.zeros(shape, bool)
        rss = np.zeros(shape)  # sum of squared residuals of the N-step fits
        expected = np.zeros(shape)  # its expectation from the camera's noise model
        dof = 0
        for i, key in enumerate(keys):
            check_cancelled(progress)
            progress.update(i / len(keys), f"period {key[1]:g} px")
            images = frames["stacks"][key]
            shifts = frames.get("shifts", {}).get(key)
            n = images.shape[0]
            if _equal_steps(shifts, n):
                shifts = TWO_PI * np.arange(n) / n
                result = phase_from_equal_steps(images)
            else:
                result = phase_from_shifts(images, shifts)
            ok = validity_mask(images, result.modulation, min_modulation=min_modulation,
                               saturation_level=saturation, dark_level=params["dark_level"])
            valid = ok if valid is None else valid & ok
            wrapped.append(result.wrapped_phase)
            saturated |= clipped_pixels(images, full_scale)  # one pass, no boolean stack
            if n > 3:
                rss += _fit_residual_ss(images, result, np.asarray(shifts, dtype=np.float64))
                dof += n - 3
                if noise is not None:
                    expected += (n - 3) * _expected_variance(result.background, noise)
        if frames.get("white") is not None and frames.get("black") is not None:
            # a sinusoid 0.5 + 0.5 cos swings between black and white: b = (W - B) / 2
            lit = (frames["white"] - frames["black"]) >= 2.0 * min_modulation
            lit_source = "white - black"
        else:
            with np.errstate(invalid="ignore"):
                lit = result.modulation >= min_modulation
            lit_source = "modulation"
        extent = None
        size = frames.get("projector_size")
        if size is not None:
            extent = float(size[0] if axis == "x" else size[1])
        quality = _phase_quality(lit, lit_source, valid, saturated, result.modulation,
                                 full_scale, rss, expected, dof, noise)
        phase_set = {
            "wrapped": wrapped,
            "periods_px": [float(k[1]) for k in keys],
            "axis": axis,
            "modulation": result.modulation,
            "background": result.background,
            "valid": valid,
            "lit": lit,
            "projector_extent_px": extent,
        }
        return {"phase_set": phase_set, "modulation": result.modulation, "mask": valid,
                "intensity": result.background, "quality": quality}


def _check_stack_sizes(frames: dict, keys: list) -> None:
    """Refuse a period with fewer than 3 frames, naming its frames and every period found."""
    short = [k for k in keys if frames["stacks"][k].shape[0] < 3]
    if not short:
        return
    files = frames.get("frame_files") or {}

    def names(k: tuple) -> str:
        f = files.get(k)
        return f" ({', '.join(map(str, f))})" if f else ""

    found = "; ".join(f"{k[1]:g} px: {frames['stacks'][k].shape[0]} frames{names(k)}"
                      for k in keys)
    bad = ", ".join(f"{k[1]:g} px ({frames['stacks'][k].shape[0]}){names(k)}" for k in short)
    raise ValueError(f"a phase-shift set needs at least 3 frames per period, but period "
                     f"{bad} has fewer; periods found along {keys[0][0]!r}: {found}. Is a "
                     "'period_px' in session.json mistyped? Every frame of a set must carry "
                     "the same period_px")


def _fit_residual_ss(images: np.ndarray, result: Any, shifts: np.ndarray) -> np.ndarray:
    """Sum over the frames of (I_k - a - b cos(phi + alpha_k))^2, the N-step fit's residual."""
    from fringescan.processing.phase import phase_fit_residual

    # one pass over the stack (|I|^2 minus the fit's projection), not N passes of cosines
    return phase_fit_residual(images, result, shifts)


def _expected_variance(intensity: np.ndarray, noise: dict) -> np.ndarray:
    """Per-frame noise variance in counts^2: shot g I + read^2 + quantisation 1/12.

    Shot noise: a signal of I counts holds I / g electrons, of variance I / g,
    i.e. g I in counts^2; read noise is ``read`` counts rms; rounding to integer
    codes adds a uniform error of variance 1/12.
    """
    return noise["gain"] * np.maximum(intensity, 0.0) + noise["read"] ** 2 + 1.0 / 12.0


def _phase_quality(lit: np.ndarray, lit_source: str, valid: np.ndarray, saturated: np.ndarray,
                   modulation: np.ndarray, full_scale: float, rss: np.ndarray,
                   expected: np.ndarray, dof: int, noise: dict | None) -> dict:
    """The ``quality`` figures of :class:`PhaseSetNode` (plain JSON values)."""
    n_pix = int(lit.size)
    n_lit = int(lit.sum())
    use = lit & valid
    mod = modulation[lit & np.isfinite(modulation)]
    median_mod = float(np.median(mod)) if mod.size else 0.0
    q: dict[str, Any] = {
        "n_pixels": n_pix, "n_lit": n_lit, "lit_source": lit_source,
        "lit_fraction": n_lit / n_pix if n_pix else 0.0,
        "phase_valid_fraction": float(use.sum()) / n_lit if n_lit else 0.0,
        "saturated_fraction": float(saturated.mean()) if n_pix else 0.0,
        "dark_fraction": 1.0 - n_lit / n_pix if n_pix else 0.0,
        "median_modulation_counts": median_mod,
        "median_modulation_fraction": median_mod / full_scale,
        "full_scale_counts": full_scale,
        "residual_dof": int(dof), "residual_rms_counts": None, "residual_ratio": None,
        "residual_note": "",
    }
    if dof == 0:
        q["residual_note"] = "3-step sets leave no residual to check"
        return q
    if not use.any():
        q["residual_note"] = "no valid pixel"
        return q
    q["residual_rms_counts"] = float(np.sqrt(np.median(rss[use]) / dof))
    if noise is None:
        q["residual_note"] = ("camera noise unknown: add camera.full_well_e and "
                              "camera.read_noise_e (electrons) to session.json")
        return q
    from scipy.stats import chi2

    # Under the noise model rss / expected * dof ~ chi2(dof); its median is chi2.median(dof),
    # so the median over pixels, normalised by it, is 1 for a healthy capture and robust to
    # the few pixels a defect or an edge spoils.
    ratio = np.median(rss[use] / np.maximum(expected[use], 1e-12)) * dof / chi2.median(dof)
    q["residual_ratio"] = float(np.sqrt(ratio))
    q["residual_note"] = f"expected noise from {noise['source']}"
    return q


class FFTPhaseNode(Node):
    """Single-image Fourier-transform (Takeda) phase."""

    type_name = "phase.fft"
    version = 2
    category = "phase"
    description = "Wrapped phase of one fringe image by the Fourier-transform method (phase_fft)."
    inputs = (
        Port("frames", "frames", "a view; frame 'frame' of period 'period_px' is used",
             optional=True),
        Port("image", "image", "a fringe image (takes precedence over frames)", optional=True),
    )
    outputs = (
        Port("phase", "phase", "wrapped phase, rad"),
        Port("modulation", "modulation", "modulation, counts"),
    )
    params = (
        Param("axis", "choice", "x", choices=("x", "y"), description="fringe axis in frames"),
        Param("period_px", "float", 16.0, range=(2.0, 100000.0), unit="px",
              description="which period's stack to take from frames"),
        Param("frame", "int", 0, range=(0, 1000), description="which frame of that stack"),
        Param("method", "choice", "planned", choices=("planned", "2d"),
              description="planned: 1-D FFTs along the fringes in float32, the Butterworth "
                          "band precomputed per size (processing/ftp.py; video rate); 2d: the "
                          "2-D spectrum with the border correction (phase_fft; slower, exact "
                          "to the border, the window and high-pass below apply)"),
        Param("window", "choice", "butterworth", choices=("butterworth", "square"),
              description="carrier-lobe filter: Butterworth band-pass or square window"),
        Param("order", "int", 4, range=(1, 20), description="Butterworth order n (Eq. 3.9)"),
        Param("cutoff", "float", None, range=(0.0, 1.0e5), unit="bins", optional=True,
              description="D0 of the carrier window (frequency-grid bins); default half the "
                          "carrier's distance from DC"),
        Param("highpass_cutoff", "float", None, range=(0.0, 1.0e5), unit="bins",
              optional=True, description="D0 of the DC high-pass (Eq. 3.10); default = cutoff"),
        Param("remove_carrier", "bool", False,
              description="subtract the carrier ramp (leave off when a reference is subtracted)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.phase import phase_fft

        image = inputs.get("image")
        if image is None:
            frames = inputs.get("frames")
            if frames is None:
                raise ValueError("phase.fft needs its 'image' or its 'frames' input linked")
            key = (params["axis"], float(params["period_px"]))
            if key not in frames["stacks"]:
                raise ValueError(f"the frames hold no stack {key}; they hold "
                                 f"{sorted(frames['stacks'])}")
            stack = frames["stacks"][key]
            if params["frame"] >= stack.shape[0]:
                raise ValueError(f"frame {params['frame']} requested, the stack {key} has "
                                 f"{stack.shape[0]}")
            image = stack[params["frame"]]
        check_cancelled(progress)
        if params["method"] == "planned":
            from fringescan.processing.ftp import ftp_phase
            from fringescan.processing.phase import detect_carrier

            img = np.asarray(image, dtype=np.float64)
            f_u, f_v = detect_carrier(img)
            r = ftp_phase(img, (f_u, f_v), order=params["order"])
            ph = np.asarray(r.wrapped_phase, dtype=np.float64)
            if params["remove_carrier"]:
                v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]]
                ph = np.angle(np.exp(1j * (ph - 2 * np.pi * (f_u * u + f_v * v))))
            return {"phase": ph, "modulation": np.asarray(r.modulation, dtype=np.float64)}
        r = phase_fft(image, window=params["window"], order=params["order"],
                      cutoff=params["cutoff"], highpass_cutoff=params["highpass_cutoff"],
                      remove_carrier=params["remove_carrier"])
        return {"phase": r.wrapped_phase, "modulation": r.modulation}


# --------------------------------------------------------------------------- unwrapping
class TemporalUnwrapNode(Node):
    """Hierarchical temporal unwrapping, coarse to fine (Eq. 3.24)."""

    type_name = "unwrap.temporal"
    version = 2  # 2: extent_px from the session by default (v1's 1920 was the default)
    category = "unwrap"
    description = "Absolute phase of the finest period from a coarse-to-fine phase set."
    inputs = (Port("phase_set", "phase_set", "wrapped phases coarse -> fine"),)
    outputs = (
        Port("absolute_phase", "absolute_phase", "absolute phase of the finest period"),
        Port("mask", "mask", "valid and unambiguous pixels"),
        Port("quality", "report", "fraction of the valid pixels whose fringe order is "
                                  "ambiguous"),
    )
    params = (
        Param("extent_px", "float", None, range=(1.0, 1.0e6), unit="px", optional=True,
              description="projector extent along the fringe axis (coarsest must cover it); "
                          "default: the session's projector size (manifest or calibration)"),
        Param("eps", "float", None, range=(0.0, float(np.pi)), unit="rad", optional=True,
              description="phase error bound 3 sigma (Eq. 3.23); default from the algorithm"),
    )

    @classmethod
    def migrate(cls, params: dict, from_version: int) -> dict:
        """v1 files store the old default 1920 px, which was no choice: take the session's."""
        params = dict(params)
        if from_version < 2 and params.get("extent_px") == 1920.0:
            params.pop("extent_px")
        return params

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_temporal

        ps = inputs["phase_set"]
        mask = ps.get("valid")
        extent, source = _extent(params, ps, self.node_id)
        try:
            r = unwrap_temporal(ps["wrapped"], ps["periods_px"], extent_px=extent,
                                eps=params["eps"], mask=mask)
        except ValueError as exc:
            raise ValueError(f"{exc} (projector extent {extent:g} px from {source}; if that is "
                             f"not the projector's size along the fringes, set it: --set "
                             f"{self.node_id or 'NODE'}.extent_px=SIZE)") from None
        out = _absolute_phase_ports(r.unwrapped_phase, r.ambiguous, mask, ps)
        out["quality"] = _ambiguity_quality(r.ambiguous, mask, extent, source)
        return out


def _extent(params: dict, ps: dict, node_id: str) -> tuple[float, str]:
    """The projector extent along the fringe axis and where it came from."""
    if params.get("extent_px") is not None:
        return float(params["extent_px"]), f"the parameter {node_id or 'NODE'}.extent_px"
    if ps.get("projector_extent_px"):
        side = "width" if ps.get("axis", "x") == "x" else "height"
        return float(ps["projector_extent_px"]), f"the session's projector {side}"
    side = "width" if ps.get("axis", "x") == "x" else "height"
    raise ValueError(f"the projector's size is unknown (no 'projector' entry in session.json "
                     f"and no calibration): add \"projector\": {{\"width\": W, \"height\": H}} "
                     f"to session.json, or set the projector {side}: --set "
                     f"{node_id or 'NODE'}.extent_px=SIZE")


def _ambiguity_quality(ambiguous: np.ndarray | None, mask: np.ndarray | None,
                       extent: float | None, source: str) -> dict:
    m = np.ones(ambiguous.shape, bool) if mask is None else np.asarray(mask, bool)
    n = int(m.sum())
    amb = int((np.asarray(ambiguous, bool) & m).sum()) if ambiguous is not None else 0
    return {"n_unwrapped": n, "n_ambiguous": amb,
            "ambiguous_fraction": amb / n if n else 0.0,
            "extent_px": extent, "extent_source": source}


def _absolute_phase_ports(phase: np.ndarray, ambiguous: np.ndarray | None,
                          mask: np.ndarray | None, ps: dict) -> dict:
    """The ``absolute_phase`` and ``mask`` outputs: finite, unambiguous, valid pixels."""
    phase = np.asarray(phase, dtype=np.float64)
    ok = np.isfinite(phase)
    if ambiguous is not None:
        ok &= ~np.asarray(ambiguous, dtype=bool)
    if mask is not None:
        ok &= mask
    return {"absolute_phase": {"phase": np.where(ok, phase, np.nan),
                               "period_px": float(ps["periods_px"][-1]), "axis": ps["axis"]},
            "mask": ok}


_SPATIAL_INPUTS = (
    Port("phase", "phase", "wrapped phase, rad (or link 'phase_set')", optional=True),
    Port("phase_set", "phase_set", "an N-step phase set: one period of it is unwrapped "
                                   "('period_px'), its valid mask used", optional=True),
    Port("mask", "mask", "pixels to unwrap (default: the phase set's valid pixels)",
         optional=True),
)
_PERIOD_PARAM = Param("period_px", "float", None, range=(1.0e-3, 1.0e6), unit="px",
                      optional=True, description="which period of 'phase_set' to unwrap; "
                                                 "default the finest")


def _spatial_input(inputs: dict, params: dict) -> tuple[np.ndarray, np.ndarray | None, Any]:
    """The wrapped phase, mask and phase set (or None) a spatial unwrapper works on."""
    phase, ps, mask = inputs.get("phase"), inputs.get("phase_set"), inputs.get("mask")
    if (phase is None) == (ps is None):
        raise ValueError("link exactly one of the inputs 'phase' (a wrapped phase map) and "
                         "'phase_set' (an N-step set)" + (", not both" if ps is not None
                                                          else ""))
    if ps is not None:
        periods = [float(p) for p in ps["periods_px"]]
        want = periods[-1] if params.get("period_px") is None else float(params["period_px"])
        hits = [i for i, p in enumerate(periods) if abs(p - want) <= 1e-9 * max(1.0, want)]
        if not hits:
            raise ValueError(f"period_px = {want:g} px is not in the phase set (periods: "
                             f"{', '.join(f'{p:g}' for p in periods)} px)")
        phase = ps["wrapped"][hits[0]]
        if mask is None:
            mask = ps.get("valid")
    return np.asarray(phase, dtype=np.float64), mask, ps


def _spatial_quality(mask_in: np.ndarray | None, phase_in: np.ndarray,
                     unwrapped: np.ndarray) -> dict:
    m = np.isfinite(phase_in) if mask_in is None else np.asarray(mask_in, bool) & np.isfinite(
        phase_in)
    n_in = int(m.sum())
    n_out = int((np.isfinite(unwrapped) & m).sum())
    return {"n_input": n_in, "n_unwrapped": n_out,
            "unwrapped_fraction": n_out / n_in if n_in else 0.0}


class FloodfillUnwrapNode(Node):
    """HoloStudio-style flood-fill spatial unwrapping (Eq. 3.21-3.22)."""

    type_name = "unwrap.floodfill"
    version = 2  # 2: a phase-set input, the quality output
    category = "unwrap"
    description = ("Spatial unwrapping by growing groups below a phase-step threshold; takes a "
                   "wrapped phase map or one period of an N-step set.")
    inputs = _SPATIAL_INPUTS
    outputs = (
        Port("phase", "phase", "unwrapped phase (relative), rad; NaN where discarded"),
        Port("mask", "mask", "unwrapped pixels"),
        Port("quality", "report", "fraction of the input pixels unwrapped"),
    )
    params = (
        Param("threshold", "float", 1.0, range=(0.0, TWO_PI), unit="rad",
              description="largest phase step between neighbours of one group"),
        Param("min_group_size", "int", 50, range=(1, 10**9), unit="px",
              description="smaller groups are discarded"),
        Param("connectivity", "choice", "4", choices=("4", "8"),
              description="neighbourhood of the flood fill"),
        _PERIOD_PARAM,
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_floodfill

        check_cancelled(progress)
        phase, mask, _ = _spatial_input(inputs, params)
        r = unwrap_floodfill(phase, mask, threshold=params["threshold"],
                             min_group_size=params["min_group_size"],
                             connectivity=int(params["connectivity"]))
        return {"phase": r.unwrapped_phase, "mask": np.asarray(r.mask, dtype=bool),
                "quality": _spatial_quality(mask, phase, r.unwrapped_phase)}


class QualityGuidedUnwrapNode(Node):
    """Quality-guided spatial unwrapping (highest quality first)."""

    type_name = "unwrap.quality_guided"
    version = 2  # 2: a phase-set input, the quality output
    category = "unwrap"
    description = ("Spatial unwrapping along a quality map (default: modulation); takes a "
                   "wrapped phase map or one period of an N-step set.")
    inputs = _SPATIAL_INPUTS + (
        Port("quality", "modulation", "quality map (larger is better; default the phase "
                                      "set's modulation)", optional=True),
    )
    outputs = (
        Port("phase", "phase", "unwrapped phase (relative), rad"),
        Port("mask", "mask", "unwrapped pixels"),
        Port("quality", "report", "fraction of the input pixels unwrapped"),
    )
    params = (_PERIOD_PARAM,)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_quality_guided

        check_cancelled(progress)
        phase, mask, ps = _spatial_input(inputs, params)
        quality = inputs.get("quality")
        if quality is None and ps is not None:
            quality = ps.get("modulation")
        out = unwrap_quality_guided(phase, mask, quality=quality)
        return {"phase": out, "mask": np.isfinite(out),
                "quality": _spatial_quality(mask, phase, out)}


class GrayCodeUnwrapNode(Node):
    """Absolute phase from Gray-code period indices (then coarse -> fine if more periods)."""

    type_name = "unwrap.gray_code"
    version = 3  # 2: extent_px from the session by default; 3: complementary too
    category = "unwrap"
    description = ("Temporal unwrapping with Gray-code stripes (time multiplexing): "
                   "threshold_gray_code + unwrap_gray_code.")
    inputs = (
        Port("phase_set", "phase_set", "wrapped phases; the Gray code counts the coarsest"),
        Port("frames", "frames", "the Gray-code frames (and white/black for the threshold)"),
    )
    outputs = (
        Port("absolute_phase", "absolute_phase", "absolute phase of the finest period"),
        Port("mask", "mask", "valid (and, with several periods, unambiguous) pixels"),
    )
    params = (
        Param("complementary", "bool", None, optional=True,
              description="the last Gray frame is the complementary (half-period) bit; "
                          "default: as the session's protocol says"),
        Param("extent_px", "float", None, range=(1.0, 1.0e6), unit="px", optional=True,
              description="projector extent along the fringe axis; default: the session's "
                          "projector size (manifest or calibration)"),
        Param("eps", "float", None, range=(0.0, float(np.pi)), unit="rad", optional=True,
              description="phase error bound 3 sigma for the finer periods (Eq. 3.23)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import (
            threshold_gray_code,
            unwrap_gray_code,
            unwrap_temporal,
        )

        ps, frames = inputs["phase_set"], inputs["frames"]
        gray = frames.get("gray")
        if gray is None:
            raise ValueError("the frames hold no Gray-code images")
        if frames.get("gray_axis") not in (None, ps["axis"]):
            raise ValueError(f"Gray code along {frames['gray_axis']!r}, fringes along "
                             f"{ps['axis']!r}")
        if frames.get("white") is not None and frames.get("black") is not None:
            bits = threshold_gray_code(gray, white=frames["white"], black=frames["black"])
        else:  # the background of a sinusoid is its half level
            bits = threshold_gray_code(gray, threshold=ps["background"])
        extra = None
        complementary = params["complementary"]
        if complementary is None:
            complementary = bool(frames.get("complementary_gray", False))
        if complementary:
            if len(bits) < 2:
                raise ValueError("a complementary Gray code needs at least 2 Gray frames, "
                                 f"the view has {len(bits)}")
            bits, extra = bits[:-1], bits[-1]
        coarse = unwrap_gray_code(ps["wrapped"][0], bits, period_px=ps["periods_px"][0],
                                  complementary_bits=extra)
        mask = np.isfinite(coarse)
        if ps.get("valid") is not None:
            mask &= ps["valid"]
        phase, ambiguous = coarse, None
        if len(ps["periods_px"]) > 1:
            check_cancelled(progress)
            # the code made the coarsest map absolute; as the phase of a virtual period
            # m P0 >= extent (m >= 2 keeps the periods strictly decreasing) it heads the
            # temporal hierarchy for the finer ones
            extent, _ = _extent(params, ps, self.node_id)
            m = max(2.0, float(np.ceil(extent / ps["periods_px"][0])))
            r = unwrap_temporal([coarse / m, *ps["wrapped"]],
                                [m * ps["periods_px"][0], *ps["periods_px"]],
                                extent_px=extent, eps=params["eps"], mask=mask)
            phase, ambiguous = r.unwrapped_phase, r.ambiguous
        return _absolute_phase_ports(phase, ambiguous, mask, ps)

    @classmethod
    def migrate(cls, params: dict, from_version: int) -> dict:
        """v1: as the temporal node; v1-v2 stored the old default ``complementary`` False,
        which was no choice (a complementary session needs True): take the session's."""
        params = TemporalUnwrapNode.migrate(params, from_version)
        if from_version < 3 and params.get("complementary") is False:
            params.pop("complementary")
        return params


class SubtractReferenceNode(Node):
    """Object phase minus reference-plane phase."""

    type_name = "unwrap.subtract_reference"
    version = 1
    category = "unwrap"
    description = "Phase difference to a reference plane (removes the carrier)."
    inputs = (
        Port("phase", "phase", "object phase, rad"),
        Port("reference", "phase", "reference-plane phase, rad"),
    )
    outputs = (Port("phase", "phase", "phase difference, rad"),)
    params = (
        Param("rewrap", "bool", False,
              description="wrap the difference to (-pi, pi] (for wrapped inputs, before "
                          "spatial unwrapping)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import subtract_reference

        check_cancelled(progress)
        return {"phase": subtract_reference(inputs["phase"], inputs["reference"],
                                            rewrap=params["rewrap"])}


class RemovePlaneNode(Node):
    """Least-squares plane (carrier) removal."""

    type_name = "unwrap.remove_plane"
    version = 1
    category = "unwrap"
    description = "Subtract the best-fit plane a + b u + c v from a phase map."
    inputs = (
        Port("phase", "phase", "unwrapped phase, rad"),
        Port("mask", "mask", "pixels used for the fit", optional=True),
    )
    outputs = (Port("phase", "phase", "phase minus its plane, rad"),)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import remove_plane

        check_cancelled(progress)
        phase, _ = remove_plane(inputs["phase"], inputs.get("mask"))
        return {"phase": phase}


# --------------------------------------------------------------------------- geometry
class ProjectorCoordinateNode(Node):
    """Projector pixel coordinate from the absolute phase."""

    type_name = "geometry.projector_coordinate"
    version = 1
    category = "geometry"
    description = "u_p = Phi P / (2 pi) (projector_from_phase)."
    inputs = (Port("absolute_phase", "absolute_phase", "absolute phase with its period"),)
    outputs = (Port("projector_coord", "projector_coord", "projector coordinate, px"),)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.geometry import projector_from_phase

        a = inputs["absolute_phase"]
        coord = projector_from_phase(a["phase"], a["period_px"])
        return {"projector_coord": {"coord": coord, "axis": a["axis"]}}


class TriangulateNode(Node):
    """Organised point cloud by camera-ray / projector-plane intersection."""

    type_name = "geometry.triangulate"
    version = 1
    category = "geometry"
    description = "Points (mm, camera frame) from the projector coordinate and calibration."
    inputs = (
        Port("projector_coord", "projector_coord", "projector coordinate, px"),
        Port("calibration", "calibration", "camera and projector models"),
        Port("mask", "mask", "pixels to triangulate", optional=True),
        Port("modulation", "modulation", "attached to the cloud", optional=True),
        Port("intensity", "image", "attached to the cloud", optional=True),
    )
    outputs = (Port("points", "points", "organised cloud"),)
    params = (
        Param("iterations", "int", 3, range=(1, 50),
              description="fixed-point iterations for projector distortion"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.geometry import triangulate

        pc, cal = inputs["projector_coord"], inputs["calibration"]
        if cal is None:
            raise ValueError(NO_CALIBRATION)
        check_cancelled(progress)
        r = triangulate(cal["camera"], cal["projector"], pc["coord"], axis=pc["axis"],
                        mask=inputs.get("mask"), iterations=params["iterations"])
        return {"points": {"points": r.points, "valid": r.valid,
                           "modulation": inputs.get("modulation"),
                           "intensity": inputs.get("intensity")}}


class CleanCloudNode(Node):
    """Drop depth discontinuities and grazing points; attach normals."""

    type_name = "geometry.clean_cloud"
    version = 1
    category = "geometry"
    description = "discontinuity_mask + organized_normals."
    inputs = (Port("points", "points", "organised cloud"),)
    outputs = (Port("points", "points", "cleaned organised cloud with normals"),)
    params = (
        Param("max_jump_mm", "float", None, range=(0.0, 1.0e6), unit="mm", optional=True,
              description="largest 4-neighbour distance; default 5 x the median spacing"),
        Param("max_angle_deg", "float", 80.0, range=(1.0, 90.0), unit="deg",
              description="largest angle between normal and viewing ray"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.geometry import discontinuity_mask, organized_normals

        cloud = dict(inputs["points"])
        keep = discontinuity_mask(cloud["points"], max_jump_mm=params["max_jump_mm"],
                                  max_angle_deg=params["max_angle_deg"])
        valid = np.asarray(cloud["valid"], dtype=bool) & keep
        points = np.where(valid[..., None], cloud["points"], np.nan)
        check_cancelled(progress)
        cloud.update(points=points, valid=valid, normals=organized_normals(points))
        return {"points": cloud}


class HeightFromPhaseNode(Node):
    """Height above the reference plane from the phase difference (Eq. 2.5 / 2.6)."""

    type_name = "geometry.height_from_phase"
    version = 1
    category = "geometry"
    description = "Z = L Omega / (2 pi f0 D + Omega), or linear Z = L Omega / (2 pi f0 D)."
    inputs = (Port("phase", "phase", "object minus reference phase, rad"),)
    outputs = (Port("height", "height", "height above the reference plane, mm"),)
    # defaults: the thesis's setup of section 6.1 (L 114.3 cm, D 61.0 cm, 2.52 cm/fringe)
    params = (
        Param("L", "float", 1143.0, range=(1.0e-3, 1.0e6), unit="mm",
              description="projector pupil to reference plane"),
        Param("D", "float", 610.0, range=(1.0e-3, 1.0e6), unit="mm",
              description="projector-camera baseline"),
        Param("f0", "float", 1.0 / 25.2, range=(1.0e-6, 1.0e3), unit="fringes/mm",
              description="fringe frequency on the reference plane"),
        Param("linear", "bool", False, description="linear approximation (L >> Z)"),
        Param("phase_sign", "choice", "+1", choices=("+1", "-1"),
              description="sign that makes Omega grow towards the camera: -1 when the "
                          "projector sits on the +u side of the camera (the virtual rig)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.geometry import height_from_phase

        omega = inputs["phase"] if params["phase_sign"] == "+1" else -inputs["phase"]
        h = height_from_phase(omega, params["L"], params["D"], params["f0"],
                              linear=params["linear"])
        return {"height": h}


# --------------------------------------------------------------------------- analysis
class FrameStatisticsNode(Node):
    """Histogram and saturation of the raw frames (check before every measurement)."""

    type_name = "analysis.frame_statistics"
    version = 1
    category = "analysis"
    description = ("Histogram of the brightest fringe frame and the saturated fraction of "
                   "every frame (thesis Table 4.2: use the full range, never saturate).")
    inputs = (Port("frames", "frames", "a view's frames"),)
    outputs = (Port("report", "report", "counts, edges, saturated fractions, dynamic range"),)
    params = (Param("bins", "int", 256, range=(2, 65536), unit="bins",
                    description="histogram bins over the camera code range"),)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.analysis import histogram, saturated_fraction

        frames = inputs["frames"]
        bits = int(frames.get("bit_depth") or 16)
        stacks = [st for st in frames["stacks"].values()]
        if not stacks:
            raise ValueError("the frames hold no fringe images")
        all_frames = np.concatenate(stacks)
        sat = [saturated_fraction(f, bit_depth=bits) for f in all_frames]
        brightest = all_frames[int(np.argmax(all_frames.reshape(len(all_frames), -1)
                                             .mean(axis=1)))]
        counts, edges = histogram(brightest, bit_depth=bits, bins=params["bins"])
        return {"report": {"histogram_counts": counts, "histogram_edges": edges,
                           "saturated_fraction_max": float(max(sat)),
                           "saturated_fraction_per_frame": np.asarray(sat),
                           "used_range": float(np.percentile(brightest, 99.9) / (2**bits - 1)),
                           "bit_depth": bits}}


class PlaneFitNode(Node):
    """Flatness of a measured plane (form deviation)."""

    type_name = "analysis.plane_fit"
    version = 1
    category = "analysis"
    description = "Total least-squares plane: RMS residual and flatness (max - min), mm."
    inputs = (Port("points", "points", "organised cloud"),)
    outputs = (Port("report", "report", "normal, offset, rms, flatness (mm)"),)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.analysis import fit_plane

        fit = fit_plane(_valid_points(inputs["points"]))
        return {"report": {"normal": fit.normal, "offset_mm": float(fit.offset),
                           "rms_mm": float(fit.rms), "flatness_mm": float(fit.flatness)}}


class SphereFitNode(Node):
    """Diameter and form of a measured sphere."""

    type_name = "analysis.sphere_fit"
    version = 1
    category = "analysis"
    description = "Geometric least-squares sphere: centre, diameter and RMS residual, mm."
    inputs = (Port("points", "points", "organised cloud"),)
    outputs = (Port("report", "report", "centre, diameter, rms (mm)"),)

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.analysis import fit_sphere

        fit = fit_sphere(_valid_points(inputs["points"]))
        return {"report": {"center_mm": fit.center, "diameter_mm": 2.0 * float(fit.radius),
                           "rms_mm": float(fit.rms)}}


class ProfileNode(Node):
    """A cross-section of a map and its 1D noise spectrum (thesis Fig. 4.9)."""

    type_name = "analysis.profile"
    version = 1
    category = "analysis"
    description = "Line profile of a phase or height map between two pixels, and its spectrum."
    inputs = (Port("map", "any", "(H, W) map: phase (rad), height (mm) or image"),)
    outputs = (Port("report", "report", "distance (px), values, frequency, amplitude"),)
    params = (
        Param("start", "list[float]", [0.0, 0.0], unit="px", description="start (u, v)"),
        Param("end", "list[float]", [100.0, 0.0], unit="px", description="end (u, v)"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.analysis import line_profile, noise_spectrum

        image = np.asarray(inputs["map"], dtype=np.float64)
        if image.ndim != 2:
            raise ValueError(f"analysis.profile needs an (H, W) map, got shape {image.shape}")
        dist, values = line_profile(image, tuple(params["start"]), tuple(params["end"]))
        freq, amp = noise_spectrum(values)
        return {"report": {"distance_px": dist, "values": values, "frequency_per_px": freq,
                           "amplitude": amp}}


def _valid_points(cloud: dict) -> np.ndarray:
    pts = np.asarray(cloud["points"])
    valid = np.asarray(cloud.get("valid", np.ones(pts.shape[:2], bool)), bool)
    return pts[valid & np.all(np.isfinite(pts), axis=-1)]


# --------------------------------------------------------------------------- output
class WritePlyNode(Node):
    """Write the valid points of an organised cloud as binary PLY."""

    type_name = "io.write_ply"
    version = 2  # 2: the n_points output
    category = "io"
    description = ("Write points to an explicit path, or into the session's "
                   "view_NNN/results/<name>.ply.")
    inputs = (
        Port("points", "points", "organised cloud"),
        Port("frames", "frames", "tells the session folder and view when not set here",
             optional=True),
    )
    outputs = (Port("path", "path", "the file written"),
               Port("n_points", "any", "the number of points written (int)"))
    params = (
        Param("path", "str", "", description="explicit output file; empty: into the session"),
        Param("session", "str", "", description="session folder; empty: from the frames"),
        Param("view", "int", None, range=(0, 100000), optional=True,
              description="view index; empty: from the frames"),
        Param("name", "str", "points", description="result name inside the session"),
    )
    cacheable = False  # a side effect: always write

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        cloud = inputs["points"]
        if params["path"]:
            from fringescan.processing.session import write_cloud_ply

            n = write_cloud_ply(params["path"], cloud)
            return {"path": os.fspath(params["path"]), "n_points": int(n)}
        frames = inputs.get("frames") or {}
        session_path = params["session"] or frames.get("session_path", "")
        view = params["view"] if params["view"] is not None else frames.get("view")
        if not session_path or view is None:
            raise ValueError("io.write_ply needs 'path', or a session and view (set "
                             "'session'/'view' or link its 'frames' input)")
        session = open_session(session_path)
        written = {k: v for k, v in cloud.items() if v is not None}
        path = session.write_point_cloud(view, written, name=params["name"])
        return {"path": os.fspath(path), "n_points": _written_count(written)}


def _written_count(cloud: dict) -> int:
    """The points :func:`~fringescan.processing.session.write_cloud_ply` writes: valid, finite,
    with a finite normal where normals are given."""
    pts = np.asarray(cloud["points"])
    ok = np.all(np.isfinite(pts), axis=-1)
    if cloud.get("valid") is not None:
        ok &= np.asarray(cloud["valid"], bool)
    if cloud.get("normals") is not None:
        ok &= np.all(np.isfinite(np.asarray(cloud["normals"])), axis=-1)
    return int(ok.sum())


NODES: list[type[Node]] = [
    SessionViewNode,
    VirtualCaptureNode,
    FrameStatisticsNode,
    PlaneFitNode,
    SphereFitNode,
    ProfileNode,
    PhaseSetNode,
    FFTPhaseNode,
    TemporalUnwrapNode,
    FloodfillUnwrapNode,
    QualityGuidedUnwrapNode,
    GrayCodeUnwrapNode,
    SubtractReferenceNode,
    RemovePlaneNode,
    ProjectorCoordinateNode,
    TriangulateNode,
    CleanCloudNode,
    HeightFromPhaseNode,
    WritePlyNode,
]


# --------------------------------------------------------------------------- shipped graphs
def apply_reference_plane(graph: Graph, manifest: dict) -> None:
    """Set Eq. 2.5's L, D, f0 and phase sign from a session's ``reference_plane`` entry.

    ``fringescan scan --reference-plane`` (virtual rig) and ``fringescan calibrate
    reference-plane`` write that entry; every ``geometry.height_from_phase`` node of
    ``graph`` takes it. A manifest without it leaves the graph unchanged.
    """
    ref = manifest.get("reference_plane")
    if not ref:
        return
    for n in graph.node_ids:
        if graph.node_type(n) == "geometry.height_from_phase":
            for param, key in (("L", "L_mm"), ("D", "D_mm"), ("f0", "f0_per_mm"),
                               ("phase_sign", "phase_sign")):
                if key in ref:
                    graph.set_param(n, param, ref[key])


def _registry() -> Any:
    from fringescan.plugins.calibration_nodes import NODES as CALIBRATION_NODES
    from fringescan.plugins.registry import Registry

    reg = Registry()
    for cls in NODES:
        reg.register(cls, origin="builtin")
    for cls in CALIBRATION_NODES:  # the shipped graphs use geometry.point_uncertainty
        reg.register(cls, origin="calibration")
    from fringescan.plugins.heterodyne_nodes import NODES as HETERODYNE_NODES

    for cls in HETERODYNE_NODES:  # the `heterodyne` graph
        reg.register(cls, origin="heterodyne")
    return reg


def _triangulation_chain(phase_set: dict, clean: dict, unwrap: str = "unwrap.temporal"
                         ) -> Graph:
    g = Graph(registry=_registry())
    g.add_node("source.session_view", node_id="source")
    # The projector's measured response (`calibrate gamma`) linearises the frames when the
    # calibration has one; without, the frames pass unchanged (and the node says so).
    g.add_node("calibration.gamma_correct", node_id="gamma")
    g.add_node("phase.phase_set", phase_set, node_id="phase")
    g.add_node(unwrap, node_id="unwrap")
    g.add_node("geometry.projector_coordinate", node_id="projector")
    g.add_node("geometry.triangulate", node_id="triangulate")
    g.add_node("geometry.clean_cloud", clean, node_id="clean")
    g.add_node("geometry.point_uncertainty", node_id="uncertainty")
    g.add_node("io.write_ply", node_id="write")
    for src, dst in [
        ("source.frames", "gamma.frames"),
        ("source.calibration", "gamma.calibration"),
        ("gamma.frames", "phase.frames"),
        ("phase.phase_set", "unwrap.phase_set"),
        ("unwrap.absolute_phase", "projector.absolute_phase"),
        ("projector.projector_coord", "triangulate.projector_coord"),
        ("source.calibration", "triangulate.calibration"),
        ("unwrap.mask", "triangulate.mask"),
        ("phase.modulation", "triangulate.modulation"),
        ("phase.intensity", "triangulate.intensity"),
        ("triangulate.points", "clean.points"),
        ("clean.points", "uncertainty.points"),
        ("projector.projector_coord", "uncertainty.projector_coord"),
        ("phase.modulation", "uncertainty.modulation"),
        ("source.calibration", "uncertainty.calibration"),
        ("gamma.frames", "uncertainty.frames"),
        ("uncertainty.points", "write.points"),
        ("gamma.frames", "write.frames"),
    ]:
        g.connect(src, dst)
    g.add_output("uncertainty.points")
    g.add_output("write.path")
    return g


def builtin_graphs() -> dict[str, Graph]:
    """The graphs shipped as ``resources/graphs/<name>.json``.

    ``thesis-sculpture``: 16-step stacks at eight periods (section 7.2);
    ``fast-4step``: the same chain with defaults for 4-step captures (noisier
    phase: a higher modulation floor, a stricter grazing-angle limit);
    ``fft-single``: one 16 px/fringe frame per view through the FFT method,
    flood-fill unwrapping, subtraction of the reference plane's phase (a second
    source node reading the session's reference view) and phase-to-height.

    ``phase-only``: for captures without a calibration, the wrapped phase of
    every period, the absolute phase of the finest, its mask and the
    projector-coordinate map (float32 TIFF in ``results/``, no points).

    ``heterodyne``: the ``fast-4step`` chain with ``unwrap.heterodyne`` (beat
    chains of close periods, as the ``heterodyne-3f`` protocol captures).

    ``graycode``: the ``fast-4step`` chain with ``unwrap.gray_code`` (the period
    index from Gray-code stripes, as ``graycode-4step`` captures).

    ``thesis-session``: a whole session in one graph: ``session.views`` runs
    ``thesis-sculpture`` on every turntable view (the clouds keep their view,
    angle and prior pose), then registration, Poisson meshing and the
    session's ``model/`` files, with the parameters of ``fringescan stitch``
    and ``fringescan mesh``.

    Examples
    --------
    >>> sorted(builtin_graphs())  # doctest: +NORMALIZE_WHITESPACE
    ['fast-4step', 'fft-single', 'graycode', 'heterodyne', 'phase-only', 'thesis-sculpture',
     'thesis-session']
    """
    graphs = {
        "thesis-sculpture": _triangulation_chain({}, {}),
        # 4 steps instead of 16 doubles the phase noise (sigma ~ 1/sqrt(N)):
        # ask for twice the modulation and drop more grazing points
        "fast-4step": _triangulation_chain({"min_modulation": 2 * DEFAULT_MIN_MODULATION},
                                           {"max_angle_deg": 70.0}),
        # close periods (e.g. 64, 58, 53 fringes): beats instead of a single-fringe level
        "heterodyne": _triangulation_chain({"min_modulation": 2 * DEFAULT_MIN_MODULATION},
                                           {"max_angle_deg": 70.0}, unwrap="unwrap.heterodyne"),
        # the period index from Gray-code stripes (graycode-4step): 4 steps, as fast-4step
        "graycode": _triangulation_chain({"min_modulation": 2 * DEFAULT_MIN_MODULATION},
                                         {"max_angle_deg": 70.0}, unwrap="unwrap.gray_code"),
    }
    graphs["graycode"].connect("gamma.frames", "unwrap.frames")
    g = Graph(registry=_registry())
    # Subtract the wrapped phases first and unwrap the difference once: unwrapping the
    # object and the reference separately would leave an arbitrary 2 pi k between them.
    for prefix, ref in (("", False), ("reference_", True)):
        g.add_node("source.session_view", {"reference": ref}, node_id=f"{prefix}source")
        g.add_node("phase.fft", {"period_px": 16.0}, node_id=f"{prefix}fft")
        g.connect(f"{prefix}source.frames", f"{prefix}fft.frames")
    g.add_node("unwrap.subtract_reference", {"rewrap": True}, node_id="difference")
    g.add_node("unwrap.floodfill", node_id="unwrap")
    g.add_node("geometry.height_from_phase", node_id="height")
    g.connect("fft.phase", "difference.phase")
    g.connect("reference_fft.phase", "difference.reference")
    g.connect("difference.phase", "unwrap.phase")
    g.connect("unwrap.phase", "height.phase")
    g.add_output("height.height")
    graphs["fft-single"] = g
    g = Graph(registry=_registry())
    g.add_node("source.session_view", node_id="source")
    g.add_node("phase.phase_set", node_id="phase")
    g.add_node("unwrap.temporal", node_id="unwrap")
    g.add_node("geometry.projector_coordinate", node_id="projector")
    g.connect("source.frames", "phase.frames")
    g.connect("phase.phase_set", "unwrap.phase_set")
    g.connect("unwrap.absolute_phase", "projector.absolute_phase")
    for ref in ("phase.phase_set", "phase.modulation", "unwrap.absolute_phase", "unwrap.mask",
                "projector.projector_coord"):
        g.add_output(ref)
    graphs["phase-only"] = g
    from fringescan.plugins.session_nodes import NODES as SESSION_NODES
    from fringescan.plugins.stitching_nodes import NODES as STITCHING_NODES

    reg = _registry()
    for cls in STITCHING_NODES + SESSION_NODES:
        reg.register(cls, origin="builtin")
    g = Graph(registry=reg)
    g.add_node("session.views", node_id="views")
    # the defaults of `fringescan stitch` and `fringescan mesh` (the session panel's buttons)
    g.add_node("stitch.register_views", {"voxel_mm": 1.0, "min_fitness": 0.3, "seed": 0},
               node_id="register")
    g.add_node("mesh.poisson", {"depth": 8, "trim": 0.02, "voxel_mm": 0.5},
               node_id="mesh")
    g.add_node("session.save_model", node_id="model")
    for src, dst in [("views.views", "register.views"), ("views.views", "mesh.views"),
                     ("register.registration", "mesh.registration"),
                     ("views.views", "model.views"), ("register.registration",
                                                      "model.registration"),
                     ("mesh.mesh", "model.mesh")]:
        g.connect(src, dst)
    g.add_output("views.report")
    g.add_output("model.path")
    graphs["thesis-session"] = g
    return graphs


def default_graph_name(manifest: Mapping) -> str:
    """The built-in graph for a session, as ``fringescan process`` and the window choose it.

    By the protocol: the FFT method reads one frame (``fft-single``); a heterodyne
    protocol's close periods unwrap by their beats (``heterodyne``); Gray-code
    stripes give the period index (``graycode``); any other phase-shift protocol
    has a single-fringe level and unwraps temporally (``thesis-sculpture``).

    Examples
    --------
    >>> default_graph_name({"protocol": {"method": "fft"}})
    'fft-single'
    >>> default_graph_name({"protocol": {"name": "graycode-4step", "gray_bits": 6}})
    'graycode'
    """
    protocol = manifest.get("protocol", {}) or {}
    if protocol.get("method", "phase-shift") == "fft":
        return "fft-single"
    if str(protocol.get("name", "")).startswith("heterodyne"):
        return "heterodyne"  # close periods: beats, not a single-fringe level
    if int(protocol.get("gray_bits") or 0) > 0:
        return "graycode"
    return "thesis-sculpture"


def graphs_dir() -> Path:
    """The folder ``fringescan/resources/graphs``."""
    from fringescan import resources

    return Path(resources.__file__).resolve().parent / "graphs"


def write_builtin_graphs(directory: str | os.PathLike | None = None) -> list[Path]:
    """(Re)write the shipped graph files; returns their paths."""
    d = Path(directory) if directory is not None else graphs_dir()
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, g in builtin_graphs().items():
        p = d / f"{name}.json"
        g.save(p)
        paths.append(p)
    return paths


# --------------------------------------------------------------------------- processing a view
#: Port types a declared graph output is written as (beside the view's frames).
WRITABLE_OUTPUTS = ("image", "phase", "modulation", "height", "mask", "phase_set",
                    "absolute_phase", "projector_coord", "points", "path", "report")
#: Below this fraction of the lit area a view is an error (unless kept on purpose).
MIN_VALID_FRACTION = 0.05


def graph_needs_calibration(graph: Graph) -> bool:
    """True if a link leaves a ``source.session_view`` node's ``calibration`` port."""
    return any(graph.node_type(src.split(".")[0]) == "source.session_view"
               and src.endswith(".calibration") for src, _ in graph.links)


def check_graph_outputs(graph: Graph) -> list[str]:
    """Declared outputs that cannot be written as files, one sentence each (empty if none)."""
    problems = []
    for ref in graph.outputs:
        node_id, port = ref.split(".", 1)
        try:
            ptype = graph.node_class(node_id).output(port).type
        except (KeyError, ValueError) as exc:
            problems.append(f"graph output {ref!r}: {exc}")
            continue
        if ptype not in WRITABLE_OUTPUTS:
            problems.append(f"graph output {ref!r} is of type {ptype!r}, which cannot be written "
                            f"to a file (writable: {', '.join(WRITABLE_OUTPUTS)}); remove it "
                            "from the graph's outputs or feed it to a node that writes it")
    return problems


def _p(period: float) -> str:
    return f"{period:g}".replace(".", "p")


def write_graph_outputs(session: Any, view: Any, graph: Graph, results: dict) -> list[Path]:
    """Write every declared output of a run into ``view``'s ``results/`` folder.

    2-D maps as float32 TIFF (masks as 8-bit PNG 0/255); a phase set as one
    ``wrapped_phase_<axis>_P<period>.tiff`` per period; an absolute phase as
    ``unwrapped_phase_<axis>_P<period>.tiff``; a projector coordinate as
    ``projector_u.tiff`` (axis x) or ``projector_v.tiff``; a report as JSON; a
    cloud as PLY unless an ``io.write_ply`` node already wrote it; a path is
    listed. Returns the files. Raises ValueError for an output that is missing
    from ``results`` or of a type :func:`check_graph_outputs` refuses.
    """
    import json

    from fringescan.processing.session import write_image

    written: list[Path] = []
    results_dir = Path(session.results_dir(view))
    ply_inputs = {src for src, dst in graph.links
                  if graph.node_type(dst.split(".")[0]) == "io.write_ply"
                  and dst.endswith(".points")}
    for ref in graph.outputs:
        node_id, port = ref.split(".", 1)
        ptype = graph.node_class(node_id).output(port).type
        if port not in results.get(node_id, {}):
            raise ValueError(f"graph output {ref!r} was not produced by the run")
        value = results[node_id][port]
        name = f"{node_id}_{port}"
        if value is None:
            raise ValueError(f"graph output {ref!r} is empty (None): nothing to write")
        if ptype == "path":
            written.append(Path(value))
        elif ptype == "points":
            if ref not in ply_inputs:
                written.append(session.write_point_cloud(view, value, name=name))
        elif ptype == "report":
            path = results_dir / f"{name}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(value, indent=1, default=_jsonable))
            written.append(path)
        elif ptype == "mask":
            path = results_dir / f"{name}.png"
            write_image(path, np.asarray(value, bool).astype(np.uint8) * 255)
            written.append(path)
        elif ptype == "phase_set":
            for period, w in zip(value["periods_px"], value["wrapped"], strict=True):
                written.append(session.write_result_image(
                    view, f"wrapped_phase_{value['axis']}_P{_p(period)}", w))
        elif ptype == "absolute_phase":
            written.append(session.write_result_image(
                view, f"unwrapped_phase_{value['axis']}_P{_p(value['period_px'])}",
                value["phase"]))
        elif ptype == "projector_coord":
            side = "u" if value["axis"] == "x" else "v"
            written.append(session.write_result_image(view, f"projector_{side}", value["coord"]))
        elif ptype in ("image", "phase", "modulation", "height"):
            arr = np.asarray(value)
            if arr.ndim != 2:
                raise ValueError(f"graph output {ref!r} should be an (H, W) map, got shape "
                                 f"{arr.shape}")
            written.append(session.write_result_image(view, name, arr))
        else:
            raise ValueError(check_graph_outputs(graph)[0])
    return written


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return repr(v)


def view_quality(graph: Graph, results: dict) -> dict:
    """The quality figures of one view's run, gathered from its nodes' ``quality`` outputs.

    ``n_points`` (from ``io.write_ply``, None if the graph writes no cloud);
    the phase set's lit/saturated/dark fractions, median modulation and
    residual ratio; the temporal unwrapper's ambiguous fraction; and
    ``valid_fraction``: points per lit pixel, or (without points) the final
    unwrapped pixels inside the lit area.
    """
    q: dict[str, Any] = {"n_points": None}
    phase_q = unwrap_q = None
    lit = final = None
    for node_id in graph.node_ids:
        outs = results.get(node_id, {})
        t = graph.node_type(node_id)
        if t == "io.write_ply" and outs.get("n_points") is not None:
            q["n_points"] = int(outs["n_points"]) + int(q["n_points"] or 0)
        if t == "phase.phase_set" and phase_q is None:
            phase_q = outs.get("quality")
            lit = (outs.get("phase_set") or {}).get("lit")
        if t in ("unwrap.temporal", "unwrap.gray_code", "unwrap.floodfill",
                 "unwrap.quality_guided"):
            unwrap_q = outs.get("quality") or unwrap_q
            final = outs.get("mask")
    if phase_q:
        q.update(phase_q)
    if unwrap_q and "ambiguous_fraction" in unwrap_q:
        q["ambiguous_fraction"] = unwrap_q["ambiguous_fraction"]
        q["extent_px"] = unwrap_q.get("extent_px")
    n_lit = q.get("n_lit")
    if n_lit:
        if q["n_points"] is not None:
            q["valid_fraction"] = min(1.0, q["n_points"] / n_lit)
        elif final is not None and lit is not None:
            q["valid_fraction"] = float((np.asarray(final, bool) & lit).sum()) / n_lit
    elif n_lit == 0:
        q["valid_fraction"] = 0.0
    return q


def quality_text(q: dict) -> str:
    """One line of a view's quality figures (what ``fringescan process`` prints).

    Examples
    --------
    >>> print(quality_text({"n_points": 120, "valid_fraction": 0.9, "lit_fraction": 0.5,
    ...     "median_modulation_counts": 3000.0, "median_modulation_fraction": 0.183,
    ...     "saturated_fraction": 0.0, "dark_fraction": 0.5, "ambiguous_fraction": 0.0,
    ...     "residual_ratio": 1.02}))
    120 points, valid 90.0 % of the lit area (lit 50.0 % of the image), modulation 3000 counts \
(18.3 % of full scale), saturated 0.00 %, dark 50.0 %, ambiguous orders 0.000 %, phase-fit \
residual 1.02 x the expected noise
    """
    parts = []
    if q.get("n_points") is not None:
        parts.append(f"{q['n_points']} points")
    if q.get("valid_fraction") is not None:
        parts.append(f"valid {100 * q['valid_fraction']:.1f} % of the lit area"
                     + (f" (lit {100 * q['lit_fraction']:.1f} % of the image)"
                        if q.get("lit_fraction") is not None else ""))
    if q.get("median_modulation_counts") is not None:
        parts.append(f"modulation {q['median_modulation_counts']:.0f} counts "
                     f"({100 * q['median_modulation_fraction']:.1f} % of full scale)")
    if q.get("saturated_fraction") is not None:
        parts.append(f"saturated {100 * q['saturated_fraction']:.2f} %")
    if q.get("dark_fraction") is not None:
        parts.append(f"dark {100 * q['dark_fraction']:.1f} %")
    if q.get("ambiguous_fraction") is not None:
        parts.append(f"ambiguous orders {100 * q['ambiguous_fraction']:.3f} %")
    if q.get("residual_ratio") is not None:
        parts.append(f"phase-fit residual {q['residual_ratio']:.2f} x the expected noise")
    elif q.get("residual_rms_counts") is not None:
        parts.append(f"phase-fit residual {q['residual_rms_counts']:.1f} counts rms "
                     f"({q.get('residual_note', '')})")
    return ", ".join(parts) if parts else "no quality figures (the graph reports none)"


def quality_problem(q: dict, min_valid_fraction: float = MIN_VALID_FRACTION) -> str | None:
    """Why a view's result is empty or mostly invalid, or None if it is not.

    Examples
    --------
    >>> quality_problem({"n_points": 0})
    'no points: the result is empty'
    >>> quality_problem({"n_points": 10, "valid_fraction": 0.01, "n_lit": 1000})
    'only 1.0 % of the lit area is valid (at least 5 % expected)'
    >>> quality_problem({"n_points": 10, "valid_fraction": 0.5, "n_lit": 1000}) is None
    True
    """
    if q.get("n_points") == 0:
        return "no points: the result is empty"
    if q.get("n_lit") == 0:
        return ("no lit pixel: no fringe reaches the camera (check the exposure, the "
                "projector and camera.bit_depth)")
    vf = q.get("valid_fraction")
    if vf is not None and vf < min_valid_fraction:
        return (f"only {100 * vf:.1f} % of the lit area is valid (at least "
                f"{100 * min_valid_fraction:g} % expected)")
    return None


def process_view(graph: Graph, session_path: str | os.PathLike, view: int,
                 progress: Progress | None = None) -> dict:
    """Run ``graph`` on one view of a session, write its outputs and its quality.

    The graph's ``source.session_view`` nodes read ``session_path`` (the
    reference one its reference view). Every declared output is written
    (:func:`write_graph_outputs`); the quality figures (:func:`view_quality`)
    go into the manifest's view entry as ``results.quality``.

    Returns
    -------
    dict
        ``paths`` (files written), ``n_points`` (int or None), ``quality``
        (dict), ``problem`` (:func:`quality_problem`: str or None) and
        ``results`` (every node's outputs).
    """
    from fringescan.processing.session import Session

    for n in graph.node_ids:
        if graph.node_type(n) == "source.session_view":
            graph.set_param(n, "path", os.fspath(session_path))
            if not graph.params(n).get("reference"):
                graph.set_param(n, "view", int(view))
    results = graph.execute(progress=progress)
    session = Session.open(session_path)  # the write nodes saved the manifest: read it anew
    written = write_graph_outputs(session, view, graph, results)
    quality = view_quality(graph, results)
    problem = quality_problem(quality)
    session = Session.open(session_path)
    entry = next(v for v in session.views if v["index"] == view)
    stored = {k: v for k, v in quality.items() if isinstance(v, (int, float, str, type(None)))}
    if problem:
        stored["problem"] = problem
    entry.setdefault("results", {})["quality"] = stored
    session.save_manifest()
    paths = [Path(v) for outs in results.values() for k, v in outs.items()
             if k == "path" and v]
    paths += [p for p in written if p not in paths]
    return {"paths": paths, "n_points": quality["n_points"], "quality": quality,
            "problem": problem, "results": results}
