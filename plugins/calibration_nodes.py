"""Calibration and metrology nodes: a calibration file as a source, gamma correction,
and the per-point uncertainty of a cloud.

Registered through the ``fringescan.nodes`` entry point ``calibration =
fringescan.plugins.calibration_nodes:NODES``. Each ``run`` calls one function of
:mod:`fringescan.processing` (imported inside ``run``).
"""

from __future__ import annotations

from fringescan.plugins.graph import Node, Param, Port
from fringescan.processing.progress import Progress, check_cancelled

__all__ = ["NODES", "CalibrationFileNode", "GammaCorrectNode", "PointUncertaintyNode"]


class CalibrationFileNode(Node):
    """A rig calibration read from an OpenCV FileStorage file (``save_calibration`` format)."""

    type_name = "source.calibration_file"
    version = 1
    category = "source"
    description = ("Read a camera-projector calibration (OpenCV FileStorage YAML written by "
                   "`fringescan calibrate`), optionally checking the camera image size.")
    outputs = (Port("calibration", "calibration", "camera and projector models"),)
    params = (
        Param("path", "str", "", description="calibration file (.yml)"),
        Param("camera_width", "int", None, range=(1, 100000), unit="px", optional=True,
              description="expected camera width (checked if given)"),
        Param("camera_height", "int", None, range=(1, 100000), unit="px", optional=True,
              description="expected camera height (checked if given)"),
    )
    cacheable = False  # reads a file

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.processing.session import load_calibration

        if not params["path"]:
            raise ValueError("the calibration path is empty; set the 'path' parameter of "
                             "source.calibration_file")
        size = None
        if params["camera_width"] is not None and params["camera_height"] is not None:
            size = (params["camera_width"], params["camera_height"])
        cal = load_calibration(params["path"], camera_size=size)
        return {"calibration": {"camera": cal.camera, "projector": cal.projector,
                                "rms": dict(cal.rms), "content_hash":
                                    _file_hash(params["path"])}}


def _file_hash(path: str) -> str:
    import hashlib
    from pathlib import Path

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class GammaCorrectNode(Node):
    """Linearise a view's fringe frames with the projector response of the calibration."""

    type_name = "calibration.gamma_correct"
    version = 2  # 2: keeps the bit depth and the count scale; response from the calibration
    category = "calibration"
    description = ("Undo the projector gamma: every fringe frame becomes what a linear "
                   "projector would have given, black + (white - black) f^-1((I - black) / "
                   "(white - black)), in the same camera counts and bit depth. The response f "
                   "is the one `fringescan calibrate gamma` saved in the session's calibration; "
                   "without one (and no 'gamma' set) the frames pass unchanged.")
    inputs = (
        Port("frames", "frames", "a view's frames with white and black captures"),
        Port("calibration", "calibration", "the session's calibration (its projector "
                                           "response, if it carries one)", optional=True),
    )
    outputs = (Port("frames", "frames", "the same frames, linearised"),)
    params = (
        Param("gamma", "float", None, range=(0.2, 5.0), optional=True,
              description="use this power law y = x**gamma instead of the calibration's "
                          "measured response"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        import numpy as np

        from fringescan.processing.gamma import ProjectorResponse, linearize_counts

        frames = inputs["frames"]
        resp, origin = None, ""
        if params["gamma"] is not None:
            resp = ProjectorResponse.power_law(params["gamma"])
            origin = f"power law gamma {params['gamma']:g} (node parameter)"
        else:
            resp, origin = _calibration_response(inputs.get("calibration"), frames)
        out = dict(frames)
        if resp is None:
            out["gamma_correction"] = "none: the calibration has no projector response"
            return {"frames": out}
        white, black = frames.get("white"), frames.get("black")
        if white is None or black is None:
            raise ValueError("gamma correction needs the view's white and black captures; "
                             "use a protocol that records them")
        white = np.asarray(white, np.float64)
        black = np.asarray(black, np.float64)
        stacks = {}
        for i, (key, stack) in enumerate(frames["stacks"].items()):
            check_cancelled(progress)
            progress.update(i / max(1, len(frames["stacks"])), f"stack {key}")
            stacks[key] = linearize_counts(stack, black, white, resp)
        out["stacks"] = stacks  # bit depth, shifts, white/black/gray frames: unchanged
        out["gamma_correction"] = f"{origin} (fitted gamma {resp.gamma:.4g})"
        if frames.get("content_hash"):
            digest = _array_digest(resp.levels, resp.response)
            out["content_hash"] = f"{frames['content_hash']}+gamma:{digest}"
        return {"frames": out}


def _array_digest(*arrays) -> str:
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _calibration_response(calibration: dict | None, frames: dict):
    """The projector response of the calibration port, else of the frames' session file."""
    if calibration is not None and calibration.get("projector_response") is not None:
        return calibration["projector_response"], "the calibration's projector response"
    path = frames.get("session_path")
    if not path:
        return None, ""
    import json
    from pathlib import Path

    from fringescan.processing.calibration_io import read_projector_response
    from fringescan.processing.session import CALIBRATION, MANIFEST

    root = Path(path)
    try:
        manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
        name = manifest.get("calibration", CALIBRATION)
    except (OSError, ValueError):
        name = CALIBRATION
    cal = root / str(name)
    if not cal.is_file():
        return None, ""
    return read_projector_response(cal), f"the projector response in {cal.name}"


class PointUncertaintyNode(Node):
    """Per-point standard deviation (mm) from the phase noise, attached to the cloud."""

    type_name = "geometry.point_uncertainty"
    version = 2
    category = "geometry"
    description = ("First-order propagation of the phase noise sqrt(2/N) sigma/b through the "
                   "triangulation; adds 'uncertainty' (mm) to the cloud, which is written "
                   "to the PLY.")
    inputs = (
        Port("points", "points", "organised cloud"),
        Port("projector_coord", "projector_coord", "projector coordinate, px"),
        Port("modulation", "modulation", "modulation of the finest period, counts"),
        Port("calibration", "calibration", "camera and projector models"),
        Port("frames", "frames", "the view's frames (to estimate the noise)", optional=True),
    )
    outputs = (Port("points", "points", "the cloud with per-point 'uncertainty' (mm)"),)
    params = (
        Param("n_steps", "int", None, range=(3, 256), optional=True,
              description="phase steps of the finest period; default: from the frames"),
        Param("period_px", "float", None, range=(1.0, 100000.0), unit="px", optional=True,
              description="finest fringe period; default: from the frames"),
        Param("noise_counts", "float", None, range=(0.0, 1e6), unit="counts", optional=True,
              description="intensity noise per frame; default: estimated from the residuals "
                          "of the finest stack (needs the frames input, N >= 4)"),
        Param("calibration_sigma_px", "float", 0.0, range=(0.0, 100.0), unit="px",
              description="projector-coordinate uncertainty of the calibration (e.g. its "
                          "projector RMS), added in quadrature"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        import numpy as np

        from fringescan.processing.uncertainty import noise_from_residuals, point_uncertainty

        cloud, pc, cal = inputs["points"], inputs["projector_coord"], inputs["calibration"]
        b = np.asarray(inputs["modulation"], np.float64)
        noise = params["noise_counts"]
        n_steps, period = params["n_steps"], params["period_px"]
        frames = inputs.get("frames")
        stack = None
        if frames is not None:
            keys = [k for k in frames["stacks"] if k[0] == pc["axis"]]
            if not keys:
                raise ValueError(f"the frames hold no stacks along axis {pc['axis']!r}")
            key = min(keys, key=lambda k: k[1])  # the finest period
            stack = np.asarray(frames["stacks"][key], np.float64)
            n_steps = stack.shape[0] if n_steps is None else n_steps
            period = float(key[1]) if period is None else period
        if n_steps is None or period is None:
            raise ValueError("set n_steps and period_px or connect the frames input")
        if noise is None:
            if stack is None:
                raise ValueError("set noise_counts or connect the frames input to estimate "
                                 "the intensity noise")
            from fringescan.processing.phase import phase_from_equal_steps

            r = phase_from_equal_steps(stack)
            s = noise_from_residuals(stack, r.wrapped_phase, r.modulation, r.background)
            from fringescan.processing.uncertainty import smoothed_noise

            # each pixel has only N - 3 degrees of freedom: pool 7 x 7 neighbours, as the root
            # of the mean variance (unbiased; the median of sigma read 0.67 sigma at 4 steps)
            noise = smoothed_noise(s, 7)
        check_cancelled(progress)
        valid = np.asarray(cloud.get("valid", np.ones(b.shape, bool)), bool)
        coord = np.where(valid, pc["coord"], np.nan)
        pu = point_uncertainty(cal["camera"], cal["projector"], coord, b, noise,
                               n_steps, period, axis=pc["axis"],
                               calibration_sigma_px=params["calibration_sigma_px"])
        out = dict(cloud)
        out["uncertainty"] = pu.sigma_mm
        return {"points": out}


NODES = [CalibrationFileNode, GammaCorrectNode, PointUncertaintyNode]
