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
    "open_session",
    "write_builtin_graphs",
]

# 2 % of a 14-bit camera's full scale (16383 counts): below this the fringe
# contrast is lost in read noise and quantisation (thesis Table 4.2 asks for the
# full dynamic range without saturation).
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
        cal = session.calibration
        return {"frames": _frames_port(data, view, os.fspath(params["path"])),
                "calibration": {"camera": cal.camera, "projector": cal.projector}}


def _frames_port(data: Any, view: Any, session_path: str | None) -> dict:
    """The ``frames`` port value of a view (a :class:`~fringescan.processing.session.ViewData`)."""
    return {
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
            return {"frames": _frames_port(data, 0, None),
                    "calibration": {"camera": rig.camera_model(),
                                    "projector": rig.projector_model()}}
        finally:
            for dev in (camera, projector, turntable):
                dev.close()


# --------------------------------------------------------------------------- phase
class PhaseSetNode(Node):
    """Wrapped phase of every period of one axis (N-step least squares), coarse to fine."""

    type_name = "phase.phase_set"
    version = 1
    category = "phase"
    description = ("Wrapped phase, modulation and background of each fringe period "
                   "(phase_from_equal_steps / phase_from_shifts) and the validity mask.")
    inputs = (Port("frames", "frames", "a view's fringe stacks"),)
    outputs = (
        Port("phase_set", "phase_set", "wrapped phases coarse -> fine with periods"),
        Port("modulation", "modulation", "modulation of the finest period, counts"),
        Port("mask", "mask", "valid pixels: enough modulation in every period, not saturated"),
        Port("intensity", "image", "background (mean intensity) of the finest period, counts"),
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
        full_scale = float(2 ** int(frames.get("bit_depth") or 16) - 1)
        min_modulation = params["min_modulation"] * full_scale
        saturation = params["saturation_level"]
        if not params["reject_saturated"]:
            saturation = None
        elif saturation is None and frames.get("bit_depth"):
            saturation = float(2 ** int(frames["bit_depth"]) - 1)
        wrapped, valid, result = [], None, None
        for i, key in enumerate(keys):
            check_cancelled(progress)
            progress.update(i / len(keys), f"period {key[1]:g} px")
            images = frames["stacks"][key]
            shifts = frames.get("shifts", {}).get(key)
            if _equal_steps(shifts, images.shape[0]):
                result = phase_from_equal_steps(images)
            else:
                result = phase_from_shifts(images, shifts)
            ok = validity_mask(images, result.modulation, min_modulation=min_modulation,
                               saturation_level=saturation, dark_level=params["dark_level"])
            valid = ok if valid is None else valid & ok
            wrapped.append(result.wrapped_phase)
        phase_set = {
            "wrapped": wrapped,
            "periods_px": [float(k[1]) for k in keys],
            "axis": axis,
            "modulation": result.modulation,
            "background": result.background,
            "valid": valid,
        }
        return {"phase_set": phase_set, "modulation": result.modulation, "mask": valid,
                "intensity": result.background}


class FFTPhaseNode(Node):
    """Single-image Fourier-transform (Takeda) phase."""

    type_name = "phase.fft"
    version = 1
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
        r = phase_fft(image, window=params["window"], order=params["order"],
                      cutoff=params["cutoff"], highpass_cutoff=params["highpass_cutoff"],
                      remove_carrier=params["remove_carrier"])
        return {"phase": r.wrapped_phase, "modulation": r.modulation}


# --------------------------------------------------------------------------- unwrapping
class TemporalUnwrapNode(Node):
    """Hierarchical temporal unwrapping, coarse to fine (Eq. 3.24)."""

    type_name = "unwrap.temporal"
    version = 1
    category = "unwrap"
    description = "Absolute phase of the finest period from a coarse-to-fine phase set."
    inputs = (Port("phase_set", "phase_set", "wrapped phases coarse -> fine"),)
    outputs = (
        Port("absolute_phase", "absolute_phase", "absolute phase of the finest period"),
        Port("mask", "mask", "valid and unambiguous pixels"),
    )
    params = (
        Param("extent_px", "float", 1920.0, range=(1.0, 1.0e6), unit="px",
              description="projector extent along the fringe axis (coarsest must cover it)"),
        Param("eps", "float", None, range=(0.0, float(np.pi)), unit="rad", optional=True,
              description="phase error bound 3 sigma (Eq. 3.23); default from the algorithm"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_temporal

        ps = inputs["phase_set"]
        mask = ps.get("valid")
        r = unwrap_temporal(ps["wrapped"], ps["periods_px"], extent_px=params["extent_px"],
                            eps=params["eps"], mask=mask)
        return _absolute_phase_ports(r.unwrapped_phase, r.ambiguous, mask, ps)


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


class FloodfillUnwrapNode(Node):
    """HoloStudio-style flood-fill spatial unwrapping (Eq. 3.21-3.22)."""

    type_name = "unwrap.floodfill"
    version = 1
    category = "unwrap"
    description = "Spatial unwrapping by growing groups below a phase-step threshold."
    inputs = (
        Port("phase", "phase", "wrapped phase, rad"),
        Port("mask", "mask", "pixels to unwrap", optional=True),
    )
    outputs = (
        Port("phase", "phase", "unwrapped phase (relative), rad; NaN where discarded"),
        Port("mask", "mask", "unwrapped pixels"),
    )
    params = (
        Param("threshold", "float", 1.0, range=(0.0, TWO_PI), unit="rad",
              description="largest phase step between neighbours of one group"),
        Param("min_group_size", "int", 50, range=(1, 10**9), unit="px",
              description="smaller groups are discarded"),
        Param("connectivity", "choice", "4", choices=("4", "8"),
              description="neighbourhood of the flood fill"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_floodfill

        check_cancelled(progress)
        r = unwrap_floodfill(inputs["phase"], inputs.get("mask"), threshold=params["threshold"],
                             min_group_size=params["min_group_size"],
                             connectivity=int(params["connectivity"]))
        return {"phase": r.unwrapped_phase, "mask": np.asarray(r.mask, dtype=bool)}


class QualityGuidedUnwrapNode(Node):
    """Quality-guided spatial unwrapping (highest quality first)."""

    type_name = "unwrap.quality_guided"
    version = 1
    category = "unwrap"
    description = "Spatial unwrapping along a quality map (default: modulation)."
    inputs = (
        Port("phase", "phase", "wrapped phase, rad"),
        Port("mask", "mask", "pixels to unwrap", optional=True),
        Port("quality", "modulation", "quality map (larger is better)", optional=True),
    )
    outputs = (
        Port("phase", "phase", "unwrapped phase (relative), rad"),
        Port("mask", "mask", "unwrapped pixels"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.unwrap import unwrap_quality_guided

        check_cancelled(progress)
        phase = unwrap_quality_guided(inputs["phase"], inputs.get("mask"),
                                      quality=inputs.get("quality"))
        return {"phase": phase, "mask": np.isfinite(phase)}


class GrayCodeUnwrapNode(Node):
    """Absolute phase from Gray-code period indices (then coarse -> fine if more periods)."""

    type_name = "unwrap.gray_code"
    version = 1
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
        Param("complementary", "bool", False,
              description="the last Gray frame is the complementary (half-period) bit"),
        Param("extent_px", "float", 1920.0, range=(1.0, 1.0e6), unit="px",
              description="projector extent along the fringe axis"),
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
        if params["complementary"]:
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
            m = max(2.0, float(np.ceil(params["extent_px"] / ps["periods_px"][0])))
            r = unwrap_temporal([coarse / m, *ps["wrapped"]],
                                [m * ps["periods_px"][0], *ps["periods_px"]],
                                extent_px=params["extent_px"], eps=params["eps"], mask=mask)
            phase, ambiguous = r.unwrapped_phase, r.ambiguous
        return _absolute_phase_ports(phase, ambiguous, mask, ps)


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
    version = 1
    category = "io"
    description = ("Write points to an explicit path, or into the session's "
                   "view_NNN/results/<name>.ply.")
    inputs = (
        Port("points", "points", "organised cloud"),
        Port("frames", "frames", "tells the session folder and view when not set here",
             optional=True),
    )
    outputs = (Port("path", "path", "the file written"),)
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

            write_cloud_ply(params["path"], cloud)
            return {"path": os.fspath(params["path"])}
        frames = inputs.get("frames") or {}
        session_path = params["session"] or frames.get("session_path", "")
        view = params["view"] if params["view"] is not None else frames.get("view")
        if not session_path or view is None:
            raise ValueError("io.write_ply needs 'path', or a session and view (set "
                             "'session'/'view' or link its 'frames' input)")
        session = open_session(session_path)
        written = {k: v for k, v in cloud.items() if v is not None}
        return {"path": os.fspath(session.write_point_cloud(view, written, name=params["name"]))}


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
    return reg


def _triangulation_chain(phase_set: dict, clean: dict) -> Graph:
    g = Graph(registry=_registry())
    g.add_node("source.session_view", node_id="source")
    g.add_node("phase.phase_set", phase_set, node_id="phase")
    g.add_node("unwrap.temporal", node_id="unwrap")
    g.add_node("geometry.projector_coordinate", node_id="projector")
    g.add_node("geometry.triangulate", node_id="triangulate")
    g.add_node("geometry.clean_cloud", clean, node_id="clean")
    g.add_node("geometry.point_uncertainty", node_id="uncertainty")
    g.add_node("io.write_ply", node_id="write")
    for src, dst in [
        ("source.frames", "phase.frames"),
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
        ("source.frames", "uncertainty.frames"),
        ("uncertainty.points", "write.points"),
        ("source.frames", "write.frames"),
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

    Examples
    --------
    >>> sorted(builtin_graphs())
    ['fast-4step', 'fft-single', 'thesis-sculpture']
    """
    graphs = {
        "thesis-sculpture": _triangulation_chain({}, {}),
        # 4 steps instead of 16 doubles the phase noise (sigma ~ 1/sqrt(N)):
        # ask for twice the modulation and drop more grazing points
        "fast-4step": _triangulation_chain({"min_modulation": 2 * DEFAULT_MIN_MODULATION},
                                           {"max_angle_deg": 70.0}),
    }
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
    return graphs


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
