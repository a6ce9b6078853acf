"""Two cameras and one projector: depth from the two cameras, the projector only marks points.

A binocular fringe rig (as SLMaster's binocular mode or two-camera heads such as
ZEISS ATOS) projects the same fringe sequence as a camera-projector rig, but
triangulates between the two cameras: every camera computes the absolute phase
of each pixel (:func:`absolute_phase`: temporal unwrapping,
:func:`~fringescan.processing.unwrap.unwrap_temporal`; Gray code; or the heterodyne
beat chain of close periods, :func:`~fringescan.processing.heterodyne.unwrap_heterodyne`,
as the protocol asks, :func:`unwrapping_scheme`),
the image pair is rectified (:func:`rectify`, ``cv2.stereoRectify``) so that
corresponding points share a row, a pixel of camera 1 is matched to the
sub-pixel position of equal phase in the same row of camera 2
(:func:`match_phase_rows`, with a left-right consistency check), and the
disparity becomes a point through the rectification's ``Q`` matrix
(:func:`triangulate_rectified`). The projector needs no calibration and its
nonlinearity cancels (both cameras see the same distorted phase); when it is
calibrated, each camera can also triangulate with it and :func:`procam_agreement`
reports how the depth maps agree.

The session format is the one-camera one (:mod:`fringescan.processing.session`)
with two additions: a top-level ``cameras`` list (one ``{width, height,
bit_depth}`` per camera; ``camera`` stays camera 1's, so every one-camera reader
still validates it), and ``camera: 0 | 1`` on every frame entry saying which
camera took it (:func:`create_two_camera_session`, :func:`load_two_camera_view`).
The calibration is a :class:`~fringescan.processing.calibration_io.TwoCameraCalibration`.

:func:`process_stereo_view` is one view's whole step (the command line's and the
window's worker's): measure, write ``results/points.ply`` (the camera-projector
path's fields) and the quality, with each camera's ambiguous share, into the manifest.

Frames: camera 1 is the world frame; the organised results are on the rectified
camera-1 grid (:attr:`Rectification.size`), their points in camera 1's frame.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fringescan.processing.calibration_io import (
    TwoCameraCalibration,
    read_two_camera_calibration,
    write_two_camera_calibration,
)
from fringescan.processing.camera import PinholeModel
from fringescan.processing.progress import Progress
from fringescan.processing.session import (
    CALIBRATION,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST,
    Session,
    SessionError,
    ViewData,
    _software_version,
    atomic_write_text,
    frame_spec_dict,
    group_frames,
    read_image,
    validate_manifest,
    write_image,
)

__all__ = [
    "is_two_camera_manifest",
    "create_two_camera_session",
    "write_two_camera_frame",
    "load_two_camera_view",
    "two_camera_calibration",
    "CameraPhase",
    "absolute_phase",
    "unwrapping_scheme",
    "SCHEMES",
    "Rectification",
    "rectify",
    "rectify_image",
    "PhaseMatch",
    "match_phase_rows",
    "triangulate_rectified",
    "StereoResult",
    "measure_two_camera",
    "procam_agreement",
    "process_two_camera_view",
    "process_stereo_view",
    "quality_line",
    "MIN_VALID_FRACTION",
    "DEFAULT_MIN_MODULATION",
    "LR_TOLERANCE_PX",
]

#: Smallest modulation, fraction of the camera's full scale (the camera-projector path's
#: default: 328 counts at 14 bits).
DEFAULT_MIN_MODULATION = 0.02
#: Left-right consistency: a match whose reverse match lands farther than this from the
#: pixel (camera px) is dropped. Both matches interpolate the same two phase rows linearly,
#: so on a smooth surface they agree to far below 0.01 px; 0.5 px only rejects folds and
#: matches across a gap.
LR_TOLERANCE_PX = 0.5
#: A view whose points cover less of camera 1's lit area than this is an error (the
#: camera-projector path's bound, ``plugins.builtin.MIN_VALID_FRACTION``).
MIN_VALID_FRACTION = 0.05


# --------------------------------------------------------------------------- session
def is_two_camera_manifest(manifest: dict) -> bool:
    """True when a session manifest describes two cameras (a ``cameras`` list of two).

    Examples
    --------
    >>> is_two_camera_manifest({"cameras": [{}, {}]}), is_two_camera_manifest({"camera": {}})
    (True, False)
    """
    cams = manifest.get("cameras") if isinstance(manifest, dict) else None
    return isinstance(cams, list) and len(cams) >= 2


def _frame_file(i: int, spec: dict, camera: int) -> str:
    kind = spec["kind"]
    if kind == "fringe":
        p = f"{spec['period_px']:g}".replace(".", "p")
        return f"c{camera}_{i:04d}_fringe_{spec['axis']}_P{p}_s{spec['step']:02d}.png"
    if kind == "gray":
        return f"c{camera}_{i:04d}_gray_{spec['axis']}_b{spec['bit']:02d}.png"
    return f"c{camera}_{i:04d}_{kind}.png"


def create_two_camera_session(root: str | os.PathLike, *, protocol,
                              calibration: TwoCameraCalibration, angles_deg,
                              camera_bit_depth: int | tuple[int, int],
                              projector_size: tuple[int, int] | None = None,
                              device: dict | None = None, exist_ok: bool = False) -> Session:
    """Create a two-camera session folder with the full frame plan in its manifest.

    Every pattern of ``protocol`` is planned once per camera (frames ``c0_...``
    and ``c1_...``, entry ``camera: 0|1``); the calibration is written as
    ``calibration.yml`` (:func:`write_two_camera_calibration`).

    Parameters
    ----------
    root : path-like
    protocol : fringescan.processing.patterns.Protocol
    calibration : TwoCameraCalibration
    angles_deg : iterable of float
        Turntable angle of each view.
    camera_bit_depth : int or (int, int)
        Bits of each camera's frames.
    projector_size : (int, int), optional
        ``(width, height)`` of the projector; needed (to unwrap) when the
        calibration has no projector model, else taken from it.
    device : dict, optional
    exist_ok : bool

    Returns
    -------
    Session

    Raises
    ------
    SessionError
        When ``root`` already holds a session and ``exist_ok`` is False, or the
        projector's size is nowhere.
    """
    root = Path(root)
    if (root / MANIFEST).exists() and not exist_ok:
        raise SessionError(f"{root} already holds a session (use resume or another folder)")
    bits = (camera_bit_depth, camera_bit_depth) if np.isscalar(camera_bit_depth) \
        else tuple(camera_bit_depth)
    specs = [frame_spec_dict(s) for s in protocol.frames()]
    frames = []
    for cam in (0, 1):
        for i, s in enumerate(specs):
            frames.append({**s, "camera": cam, "file": _frame_file(i, s, cam)})
    cams = [{"width": m.width, "height": m.height, "bit_depth": int(b)}
            for m, b in zip((calibration.camera1, calibration.camera2), bits, strict=True)]
    views = [{"index": i, "angle_deg": float(a), "folder": f"view_{i:03d}", "status": "missing",
              "frames": [dict(f) for f in frames]} for i, a in enumerate(angles_deg)]
    if projector_size is None and calibration.projector is None:
        raise SessionError("the projector's size is needed to unwrap (its extent along the "
                           "fringes): give projector_size=(width, height)")
    wp, hp = calibration.projector.size if projector_size is None else projector_size
    manifest = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "software": {"name": "fringescan", "version": _software_version()},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "device": device or {},
        "camera": dict(cams[0]),
        "cameras": cams,
        "projector": {"width": int(wp), "height": int(hp), "bit_depth": int(protocol.bit_depth)},
        "calibration": CALIBRATION,
        "protocol": protocol.to_dict(),
        "units": {"length": "mm", "angle": "deg", "exposure": "ms", "period": "projector px"},
        "views": views,
    }
    validate_manifest(manifest)
    root.mkdir(parents=True, exist_ok=True)
    write_two_camera_calibration(root / CALIBRATION, calibration)
    atomic_write_text(root / MANIFEST, json.dumps(manifest, indent=1))
    return Session.open(root)


def _check_two_camera(session: Session) -> list[dict]:
    if not is_two_camera_manifest(session.manifest):
        raise SessionError(f"{session.root} is a one-camera session (no 'cameras' list of two); "
                           "process it with `fringescan process`")
    return session.manifest["cameras"]


def write_two_camera_frame(session: Session, view: int, i: int, image: np.ndarray) -> Path:
    """Store frame ``i`` of ``view`` (its ``camera`` says whose size it must have), atomically.

    Raises
    ------
    SessionError
        A frame of the wrong size for its camera, or not 8/16-bit.
    """
    cams = _check_two_camera(session)
    f = session._view(view)["frames"][i]
    cam = cams[int(f["camera"])]
    image = np.asarray(image)
    if image.shape != (cam["height"], cam["width"]):
        raise SessionError(f"frame {i} of view {view} (camera {f['camera']}) is "
                           f"{image.shape[1]}x{image.shape[0]}, that camera is "
                           f"{cam['width']}x{cam['height']}")
    if image.dtype not in (np.uint8, np.uint16):
        raise SessionError(f"frames are stored as 8/16-bit integers, got {image.dtype}")
    p = session.frame_path(view, i)
    write_image(p, image)
    return p


def load_two_camera_view(session: Session, view: int) -> tuple[ViewData, ViewData]:
    """Read one view's frames, grouped per camera.

    Raises
    ------
    SessionError
        A one-camera session, a frame without ``camera: 0|1`` (named), missing
        frames, a frame of the wrong size, or a camera that took no frames.
    """
    cams = _check_two_camera(session)
    v = session._view(view)
    missing = session.missing_frames(view)
    if missing:
        names = ", ".join(p.name for p in missing[:5])
        raise SessionError(f"view {view} is incomplete: {len(missing)} frames missing "
                           f"({names}); rescan it or resume the capture")
    per: dict[int, tuple[list, list]] = {0: ([], []), 1: ([], [])}
    for i, f in enumerate(v["frames"]):
        cam = f.get("camera")
        if cam not in (0, 1):
            raise SessionError(f"views[{view}].frames[{i}] ({f.get('file')}): 'camera' must be 0 "
                               f"or 1 in a two-camera session, got {cam!r}; say which camera "
                               "took each frame")
        p = session.root / v["folder"] / f["file"]
        img = read_image(p)
        c = cams[cam]
        if img.shape != (int(c["height"]), int(c["width"])):
            raise SessionError(f"{p} is {img.shape[1]}x{img.shape[0]}, camera {cam} is "
                               f"{c['width']}x{c['height']} (manifest 'cameras')")
        per[cam][0].append(f)
        per[cam][1].append(img)
    out = []
    for cam in (0, 1):
        if not per[cam][0]:
            raise SessionError(f"view {view}: camera {cam} took no frames")
        out.append(group_frames(per[cam][0], per[cam][1], index=v["index"],
                                angle_deg=float(v.get("angle_deg") or 0.0),
                                bit_depth=int(cams[cam]["bit_depth"])))
    return out[0], out[1]


def two_camera_calibration(session: Session) -> TwoCameraCalibration:
    """The session's two-camera calibration, checked against the manifest's camera sizes."""
    cams = _check_two_camera(session)
    name = session.manifest.get("calibration", CALIBRATION)
    if name is None:
        raise SessionError(f"{session.root} has no calibration (calibration: null); a two-camera "
                           "measurement needs both cameras' models")
    return read_two_camera_calibration(
        session.root / name, camera_size=(int(cams[0]["width"]), int(cams[0]["height"])),
        camera2_size=(int(cams[1]["width"]), int(cams[1]["height"])))


# --------------------------------------------------------------------------- phase
class CameraPhase(NamedTuple):
    """Absolute phase of one camera (:func:`absolute_phase`).

    Attributes
    ----------
    phase : (H, W) float64
        Absolute phase of the finest period (rad), NaN where invalid.
    modulation, background : (H, W) float64
        Of the finest period (counts).
    valid : (H, W) bool
        Modulated, unsaturated and unambiguous.
    lit : (H, W) bool
        Modulated at all (the area a valid share is taken of).
    noise_sigma : (H, W) float64 or None
        Intensity noise per frame from the fit residuals (N >= 4), else None.
    period_px : float
        Finest period (projector px).
    n_steps : int
        Steps of the finest period.
    ambiguous_share : float
        Share of the lit pixels whose fringe order was ambiguous.
    scheme : str
        How the phase was unwrapped: ``"temporal"``, ``"gray-code"`` or ``"heterodyne"``.
    beat_chain_px : tuple of float
        Heterodyne: the periods of the beat chain, coarse to fine
        (:attr:`~fringescan.processing.heterodyne.HeterodynePlan.chain`); else empty.
    """

    phase: np.ndarray
    modulation: np.ndarray
    background: np.ndarray
    valid: np.ndarray
    lit: np.ndarray
    noise_sigma: np.ndarray | None
    period_px: float
    n_steps: int
    ambiguous_share: float
    scheme: str = "temporal"
    beat_chain_px: tuple = ()


#: The unwrapping schemes of :func:`absolute_phase`.
SCHEMES = ("temporal", "gray-code", "heterodyne")


def unwrapping_scheme(protocol: dict | None) -> str:
    """The unwrapping a session's protocol (its manifest entry) asks for.

    ``"heterodyne"`` for the close periods of a heterodyne protocol (named
    ``heterodyne...``, as ``fringescan process`` chooses its graph), ``"gray-code"``
    with Gray-code bits, else ``"temporal"``.

    Examples
    --------
    >>> from fringescan.processing.patterns import PROTOCOLS
    >>> [unwrapping_scheme(PROTOCOLS[n].to_dict())
    ...  for n in ("fast-4step", "graycode-4step", "heterodyne-3f")]
    ['temporal', 'gray-code', 'heterodyne']
    """
    protocol = protocol or {}
    if str(protocol.get("name", "")).startswith("heterodyne"):
        return "heterodyne"
    if protocol.get("gray_bits"):
        return "gray-code"
    return "temporal"


def absolute_phase(view: ViewData, *, extent_px: float, axis: str = "x",
                   min_modulation: float = DEFAULT_MIN_MODULATION,
                   complementary_gray: bool = False, scheme: str | None = None,
                   eps: float | None = None) -> CameraPhase:
    """Absolute phase of one camera's frames: temporal, Gray code or heterodyne (Eq. 3.18, 3.24).

    With Gray-code frames the code counts the periods of the coarsest fringes
    (:func:`~fringescan.processing.unwrap.unwrap_gray_code`), and any finer
    periods follow temporally, as the camera-projector graph's
    ``unwrap.gray_code`` node does. With ``scheme="heterodyne"`` the close
    periods are unwrapped through their beats
    (:func:`~fringescan.processing.heterodyne.unwrap_heterodyne`: its plan, its
    refusal of periods whose beats cannot span the extent, its beat-aware
    ambiguity flags), as the camera-projector graph's ``unwrap.heterodyne`` node does.

    Parameters
    ----------
    view : ViewData
        One camera's frames (:func:`load_two_camera_view`), fringe periods coarse
        to fine along ``axis``.
    extent_px : float
        Projector extent along the fringes (px); the coarsest period must cover it.
    axis : {"x", "y"}
    min_modulation : float
        Fraction of the full scale below which a pixel is invalid.
    complementary_gray : bool
        The last Gray frame is the complementary (half-period) bit.
    scheme : {"temporal", "gray-code", "heterodyne"}, optional
        Default: ``"gray-code"`` when the view has Gray frames, else ``"temporal"``.
    eps : float, optional
        Heterodyne: ``3 sigma`` of one wrapped map (rad), checked against the
        chain's noise amplification and setting the ambiguity margins
        (:func:`~fringescan.processing.heterodyne.unwrap_heterodyne`); None: margin
        ``pi / 4``, no check (the ``unwrap.heterodyne`` node's default).

    Returns
    -------
    CameraPhase

    Raises
    ------
    ValueError
        No fringes along ``axis``, an unknown scheme, Gray frames with
        ``"heterodyne"`` or none with ``"gray-code"``, or as
        :func:`unwrap_temporal` / :func:`~fringescan.processing.heterodyne.heterodyne_plan`
        (naming the periods that cannot unwrap the extent, and why).
    """
    from scipy.ndimage import uniform_filter

    from fringescan.processing.phase import phase_from_shifts, validity_mask
    from fringescan.processing.uncertainty import noise_from_residuals
    from fringescan.processing.unwrap import (
        threshold_gray_code,
        unwrap_gray_code,
        unwrap_temporal,
    )

    keys = sorted((k for k in view.stacks if k[0] == axis), key=lambda k: -k[1])
    if not keys:
        raise ValueError(f"view {view.index} has no fringe frames along axis {axis!r} "
                         f"(has {sorted(view.stacks)})")
    if scheme is None:
        scheme = "temporal" if view.gray is None else "gray-code"
    if scheme not in SCHEMES:
        raise ValueError(f"unknown unwrapping scheme {scheme!r}: use one of {SCHEMES}")
    if scheme == "gray-code" and view.gray is None:
        raise ValueError(f"view {view.index} has no Gray-code frames to unwrap by Gray code")
    if scheme == "heterodyne" and view.gray is not None:
        raise ValueError(f"view {view.index} has Gray-code frames: unwrap it by Gray code, "
                         "not by heterodyne beats")
    full = float(2 ** int(view.bit_depth) - 1)
    results = [phase_from_shifts(view.stacks[k], view.shifts[k]) for k in keys]
    fine = results[-1]
    stack = view.stacks[keys[-1]]
    all_frames = np.concatenate([view.stacks[k] for k in keys])
    lit = fine.modulation >= min_modulation * full
    ok = validity_mask(all_frames, fine.modulation, min_modulation=min_modulation * full,
                       saturation_level=full)
    for r in results[:-1]:
        ok &= r.modulation >= min_modulation * full
    periods = [k[1] for k in keys]
    wrapped = [x.wrapped_phase for x in results]
    if view.gray is not None:
        if view.gray_axis not in (None, axis):
            raise ValueError(f"view {view.index}: Gray code along {view.gray_axis!r}, fringes "
                             f"along {axis!r}")
        if view.white is not None and view.black is not None:
            bits = threshold_gray_code(view.gray, white=view.white, black=view.black)
        else:  # the background of a sinusoid is its half level
            bits = threshold_gray_code(view.gray, threshold=results[0].background)
        extra = None
        if complementary_gray:
            bits, extra = bits[:-1], bits[-1]
        coarse = unwrap_gray_code(wrapped[0], bits, period_px=periods[0],
                                  complementary_bits=extra)
        ok &= np.isfinite(coarse)
        # the absolute coarsest map heads the hierarchy as a virtual period m P0 >= extent
        m = max(2.0, float(np.ceil(extent_px / periods[0])))
        wrapped, periods = [coarse / m, *wrapped], [m * periods[0], *periods]
    chain: tuple = ()
    if scheme == "heterodyne":
        from fringescan.processing.heterodyne import unwrap_heterodyne

        try:
            r = unwrap_heterodyne(wrapped, periods, extent_px=extent_px, eps=eps, mask=ok)
        except ValueError as exc:
            raise ValueError(f"view {view.index}: {exc}") from None
        unwrapped, ambiguous = r.unwrapped_phase, r.ambiguous
        chain = tuple(float(b.period_px) for b in r.plan.chain)
    elif len(periods) > 1 or view.gray is None:
        r = unwrap_temporal(wrapped, periods, extent_px=extent_px, mask=ok)
        unwrapped, ambiguous = r.unwrapped_phase, r.ambiguous
    else:
        unwrapped, ambiguous = coarse, ~ok
    valid = ok & ~ambiguous & np.isfinite(unwrapped)
    phase = np.where(valid, unwrapped, np.nan)
    noise = None
    shifts = np.asarray(view.shifts[keys[-1]])
    n = len(shifts)
    equal = n >= 4 and np.allclose(np.mod(shifts - 2 * np.pi * np.arange(n) / n + np.pi,
                                          2 * np.pi) - np.pi, 0.0, atol=1e-6)
    if equal:
        res = noise_from_residuals(stack, fine.wrapped_phase, fine.modulation, fine.background)
        # each pixel's variance has N - 3 degrees of freedom: average the variance over 7x7
        # (unbiased; a median of sqrt(chi^2_1) would read 0.67 sigma at N = 4)
        fin = np.isfinite(res) & ok
        num = uniform_filter(np.where(fin, res ** 2, 0.0), size=7)
        den = uniform_filter(fin.astype(np.float64), size=7)
        with np.errstate(invalid="ignore", divide="ignore"):
            noise = np.where(den > 0, np.sqrt(num / den), np.nan)
    amb = float((ambiguous & ok & lit).sum() / max(int(lit.sum()), 1))
    return CameraPhase(phase, fine.modulation, fine.background, valid, lit, noise,
                       float(periods[-1]), n, amb, scheme, chain)


# --------------------------------------------------------------------------- rectify
@dataclass
class Rectification:
    """The rectification of a camera pair (``cv2.stereoRectify``).

    Attributes
    ----------
    R1, R2 : (3, 3)
        Rotations of camera 1 / camera 2 into the common rectified frame.
    P1, P2 : (3, 4)
        Projections of the rectified cameras (in rectified camera 1's frame).
    Q : (4, 4)
        Disparity-to-depth matrix: ``[X Y Z W] = Q [x y d 1]`` with ``d = x1 - x2``.
    size : (int, int)
        ``(width, height)`` of the rectified images.
    maps : tuple of four (H, W) float32
        ``cv2.initUndistortRectifyMap`` of camera 1 (x, y) and camera 2 (x, y).
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple[int, int]
    maps: tuple

    @property
    def baseline_mm(self) -> float:
        """Baseline of the rectified pair (mm)."""
        return float(abs(self.P2[0, 3] / self.P2[0, 0]))


def _rectified_extent(model: PinholeModel, R: np.ndarray) -> np.ndarray:
    """Normalised rectified coordinates (x/z, y/z) of a camera's image border."""
    import cv2

    w, h = model.size
    t = np.linspace(0.0, 1.0, 33)
    border = np.concatenate([np.stack([t * (w - 1), np.zeros_like(t)], 1),
                             np.stack([t * (w - 1), np.full_like(t, h - 1)], 1),
                             np.stack([np.zeros_like(t), t * (h - 1)], 1),
                             np.stack([np.full_like(t, w - 1), t * (h - 1)], 1)])
    return cv2.undistortPoints(border.reshape(-1, 1, 2), model.K, model.dist, R=R).reshape(-1, 2)


def rectify(camera1: PinholeModel, camera2: PinholeModel, *,
            max_size: tuple[int, int] | None = None) -> Rectification:
    """Rectify a camera pair so that corresponding points share a row.

    Parameters
    ----------
    camera1 : PinholeModel
        The world frame (``R = I, t = 0``).
    camera2 : PinholeModel
        ``X_2 = R X_1 + t``.
    max_size : (int, int), optional
        Largest rectified ``(width, height)``; default twice camera 1's. The
        rectified images keep camera 1's focal length (so its pixel density)
        and are as large as the larger of the two rectified fields.

    Returns
    -------
    Rectification

    Raises
    ------
    ValueError
        If camera 1 is not at the origin, or the cameras share a centre.

    Notes
    -----
    The rectified frame has its x axis along the baseline and its z axis the
    mean of the two optical axes (made orthogonal to x), so each camera turns
    by half the angle between them (Bouguet's split, as ``cv2.stereoRectify``
    makes it for parallel cameras; for the converging cameras of a binocular
    fringe rig OpenCV 5's ``stereoRectify`` turned only camera 2, by the whole
    angle, stretching its rectified image). ``stereoRectify``'s common
    principal point would also push the object out of both rectified images
    of converging cameras. Instead each camera gets its own
    ``cx`` so that its whole field lands inside the rectified image, with a
    common ``f`` and ``cy`` (rows must correspond), and
    ``Q = [[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1/Tx, (cx1 - cx2)/Tx]]``
    (OpenCV's form), so ``Z = f Tx / (cx1 - cx2 - d)``.

    Examples
    --------
    >>> c1 = PinholeModel.from_fov((64, 48), 80.0)
    >>> c2 = PinholeModel.from_fov((64, 48), 80.0, t=np.array([-100.0, 0, 0]))
    >>> r = rectify(c1, c2)
    >>> round(r.baseline_mm, 6), r.size
    (100.0, (64, 48))
    """
    import cv2

    if not (np.allclose(camera1.R, np.eye(3)) and np.allclose(camera1.t, 0)):
        raise ValueError("camera1 must be the world frame (R = I, t = 0)")
    if np.linalg.norm(camera2.t) == 0:
        raise ValueError("the cameras share one optical centre: nothing can be triangulated")
    c2 = camera2.center
    e1 = c2 / np.linalg.norm(c2)
    if abs(e1[0]) < np.sqrt(0.5):
        raise ValueError("the cameras are above one another, not side by side: rectified rows "
                         "would run down the images; turn both cameras (and use fringes along "
                         "'x' in the turned images)")
    e1 = e1 if e1[0] > 0 else -e1  # rows run left to right in both rectified images
    z = np.array([0.0, 0.0, 1.0]) + camera2.R.T @ [0.0, 0.0, 1.0]  # mean optical axis
    e3 = z - (z @ e1) * e1
    e3 /= np.linalg.norm(e3)
    Rn = np.stack([e1, np.cross(e3, e1), e3])  # world (camera 1) -> rectified
    R1, R2 = Rn, Rn @ camera2.R.T
    tx = -float((Rn @ c2)[0])  # X_rect2 = X_rect1 + (tx, 0, 0)
    f = float(camera1.K[0, 0])
    e1, e2 = _rectified_extent(camera1, R1), _rectified_extent(camera2, R2)
    lim = (2 * camera1.size[0], 2 * camera1.size[1]) if max_size is None else max_size
    y0 = min(e1[:, 1].min(), e2[:, 1].min())
    y1 = max(e1[:, 1].max(), e2[:, 1].max())
    widths = [f * (e[:, 0].max() - e[:, 0].min()) for e in (e1, e2)]
    # 1e-6 px: undistortPoints' rounding must not add a column to a field that fits exactly
    width = min(int(np.ceil(max(widths) - 1e-6)) + 1, int(lim[0]))
    height = min(int(np.ceil(f * (y1 - y0) - 1e-6)) + 1, int(lim[1]))
    cy = -f * y0 - max(0.0, (f * (y1 - y0) + 1 - height) / 2)
    cxs = []
    for e, wi in zip((e1, e2), widths, strict=True):
        # centre each field in the common width (crop both sides equally if it is wider)
        cxs.append(-f * e[:, 0].min() + (width - 1 - wi) / 2.0)
    cx1, cx2 = cxs
    P1 = np.array([[f, 0, cx1, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    P2 = np.array([[f, 0, cx2, f * tx], [0, f, cy, 0], [0, 0, 1, 0]])
    Q = np.array([[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f],
                  [0, 0, -1 / tx, (cx1 - cx2) / tx]])
    size = (width, height)
    m1 = cv2.initUndistortRectifyMap(camera1.K, camera1.dist, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(camera2.K, camera2.dist, R2, P2, size, cv2.CV_32FC1)
    return Rectification(R1, R2, P1, P2, Q, size, (m1[0], m1[1], m2[0], m2[1]))


def rectify_image(rect: Rectification, image: np.ndarray, camera: int, *,
                  cubic: bool = False) -> np.ndarray:
    """Resample camera ``camera``'s (0 or 1) float map onto the rectified grid.

    Bilinear, or bicubic with ``cubic`` (used for the phase: see Notes); a NaN
    spreads to every rectified pixel whose support (2x2, or 4x4) touches it,
    so a resampled phase never mixes valid and invalid pixels; outside the
    image NaN.

    Notes
    -----
    The phase of the converging second camera is resampled along lines
    oblique to its pixel grid, and the error of the interpolant biases the
    match one way on a convex surface. On the virtual rig's 100 mm sphere
    (1280 x 1024, true models, seed 1) bilinear resampling fits the diameter
    0.051 mm small, bicubic 0.014 mm (the camera-projector path on the same
    frames: 0.018 mm).
    """
    import cv2

    mx, my = rect.maps[2 * camera], rect.maps[2 * camera + 1]
    src = np.asarray(image, dtype=np.float64)
    return cv2.remap(src, mx, my, cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


# --------------------------------------------------------------------------- matching
class PhaseMatch(NamedTuple):
    """Result of :func:`match_phase_rows`.

    Attributes
    ----------
    x2 : (H, W) float64
        Sub-pixel column in rectified image 2 of equal phase, NaN where unmatched.
    valid : (H, W) bool
    inconsistent : (H, W) bool
        Matched one way but failed the left-right check.
    """

    x2: np.ndarray
    valid: np.ndarray
    inconsistent: np.ndarray


def _row_intervals(phase: np.ndarray, max_step: float):
    """Monotonic (rising) sample intervals of every row, as sortable keys."""
    h, w = phase.shape
    lo, hi = phase[:, :-1], phase[:, 1:]
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo) & (hi - lo < max_step)
    rows, cols = np.nonzero(ok)
    return rows, cols, lo[rows, cols], hi[rows, cols]


def _match_one_way(src: np.ndarray, dst: np.ndarray, max_step: float, base: float,
                   span: float) -> np.ndarray:
    """For every src pixel, the column of equal phase in the same row of dst (NaN if none)."""
    h, w = src.shape
    rows, cols, lo, hi = _row_intervals(dst, max_step)
    out = np.full(src.shape, np.nan)
    if rows.size == 0:
        return out
    klo = rows * span + (lo - base)
    order = np.argsort(klo, kind="stable")
    rows, cols, lo, hi, klo = rows[order], cols[order], lo[order], hi[order], klo[order]
    # a phase seen in two intervals of one row is a fold (occlusion): drop both
    same = rows[1:] == rows[:-1]
    overlap = same & (hi[:-1] > lo[1:])
    bad = np.zeros(rows.size, bool)
    bad[:-1] |= overlap
    bad[1:] |= overlap
    qr, qc = np.nonzero(np.isfinite(src))
    q = src[qr, qc]
    kq = qr * span + (q - base)
    j = np.searchsorted(klo, kq, side="right") - 1
    inside = j >= 0
    j = np.clip(j, 0, None)
    inside &= (rows[j] == qr) & (q <= hi[j]) & ~bad[j]
    x = cols[j] + (q - lo[j]) / (hi[j] - lo[j])
    out[qr[inside], qc[inside]] = x[inside]
    return out


def match_phase_rows(phase1: np.ndarray, phase2: np.ndarray, *, max_step_rad: float = np.pi,
                     lr_tolerance_px: float = LR_TOLERANCE_PX) -> PhaseMatch:
    """Match equal absolute phase along each rectified row, to sub-pixel, both ways.

    Parameters
    ----------
    phase1, phase2 : (H, W) arrays
        Rectified absolute phase of camera 1 and camera 2 (rad), NaN where invalid.
    max_step_rad : float
        Largest phase step between two neighbouring pixels that is interpolated
        across (a larger one is an edge or a gap). The default pi is half a
        period: a camera that samples its finest fringes at all (>= 2 px per
        period) never steps farther on a continuous surface.
    lr_tolerance_px : float
        Left-right consistency bound (see :data:`LR_TOLERANCE_PX`).

    Returns
    -------
    PhaseMatch

    Raises
    ------
    ValueError
        On maps of different shapes or not 2-D.

    Notes
    -----
    The phase rises (or falls) monotonically along a rectified row wherever
    the surface is seen by both cameras, so a phase value lies in exactly one
    interval ``[x, x + 1]`` of the other row: found by a sorted search, the
    column by linear interpolation ``x + (phi - phi_x) / (phi_{x+1} - phi_x)``.
    A phase found in two intervals of one row (a fold at an occlusion) is not
    matched. The reverse match (camera 2 to camera 1) must land back on the
    pixel within ``lr_tolerance_px``: it fails where camera 1's row folds, so
    its phase is not unique there.

    Examples
    --------
    >>> x = np.arange(10.0)
    >>> m = match_phase_rows(np.tile(0.3 * x, (2, 1)), np.tile(0.3 * (x + 2.5), (2, 1)))
    >>> m.x2[0, 4:7].round(6).tolist()
    [1.5, 2.5, 3.5]
    """
    p1 = np.asarray(phase1, dtype=np.float64)
    p2 = np.asarray(phase2, dtype=np.float64)
    if p1.ndim != 2 or p1.shape != p2.shape:
        raise ValueError(f"phase maps must be 2-D of one shape, got {p1.shape} and {p2.shape}")
    fin = np.concatenate([p1[np.isfinite(p1)], p2[np.isfinite(p2)]])
    empty = np.full(p1.shape, np.nan), np.zeros(p1.shape, bool), np.zeros(p1.shape, bool)
    if fin.size == 0:
        return PhaseMatch(*empty)
    # the phase rises along the row on one side of the projector, falls on the other
    d1 = np.diff(p1, axis=1)
    sign = 1.0 if np.nanmedian(d1) >= 0 or not np.any(np.isfinite(d1)) else -1.0
    p1, p2, fin = sign * p1, sign * p2, sign * fin
    base = float(fin.min())
    span = float(fin.max() - base) + 10.0  # rows apart in the sort key by more than any phase
    x12 = _match_one_way(p1, p2, max_step_rad, base, span)
    # The reverse match of x2 looks up phi2(x2), which the forward match made equal to
    # phi1(c): it is the unique position of phi1(c) in row 1, so matching row 1 with itself
    # is the right-to-left match (and needs no interpolation of reverse matches, which
    # would lose the last pixel before every gap).
    x11 = _match_one_way(p1, p1, max_step_rad, base, span)
    h, w = p1.shape
    r, c = np.nonzero(np.isfinite(x12))
    ok = np.abs(x11[r, c] - c) <= lr_tolerance_px  # NaN (no unique reverse match) fails
    valid = np.zeros((h, w), bool)
    valid[r[ok], c[ok]] = True
    inconsistent = np.zeros((h, w), bool)
    inconsistent[r[~ok], c[~ok]] = True
    return PhaseMatch(np.where(valid, x12, np.nan), valid, inconsistent)


def triangulate_rectified(rect: Rectification, x2: np.ndarray) -> np.ndarray:
    """Points (camera 1's frame, mm) of rectified camera-1 pixels matched to columns ``x2``.

    ``[X Y Z W] = Q [x y (x - x2) 1]`` in the rectified frame, turned back by
    ``R1^T`` (the rectification only rotates camera 1 about its centre).

    Returns
    -------
    (H, W, 3) float64
        NaN where ``x2`` is NaN.
    """
    h, w = x2.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = u - x2
    hom = np.stack([u, v, d, np.ones_like(u)], axis=-1) @ rect.Q.T
    X = hom[..., :3] / hom[..., 3:4]
    return X @ rect.R1  # row vectors: R1^T X


# --------------------------------------------------------------------------- measurement
@dataclass
class StereoResult:
    """A two-camera measurement of one view.

    Attributes
    ----------
    cloud : dict
        Organised cloud on the rectified camera-1 grid for
        :func:`~fringescan.processing.session.write_cloud_ply`: ``points``
        (H, W, 3) mm in camera 1's frame, ``valid``, ``normals``, ``intensity``
        (background of the finest period, counts, as the camera-projector path),
        ``modulation``, ``uncertainty`` (1-sigma along the ray, mm).
    quality : dict
        ``n_points``, ``n_lit``, ``valid_fraction`` (of camera 1's modulated
        area, as the camera-projector path names them),
        ``matched_share``, ``inconsistent_share``, ``ambiguous_share_camera1/2``,
        ``median_modulation``, ``median_uncertainty_mm``, ``baseline_mm``,
        ``unwrapping`` (the scheme) and, for heterodyne, ``beat_chain`` (its periods).
    rectification : Rectification
    phases : (CameraPhase, CameraPhase)
    """

    cloud: dict
    quality: dict
    rectification: Rectification
    phases: tuple


def _disparity_sigma(ph: CameraPhase, rect: Rectification, cam: int) -> np.ndarray | None:
    """Phase noise (rad) of a camera on the rectified grid, or None when unknown."""
    if ph.noise_sigma is None:
        return None
    from fringescan.processing.uncertainty import coordinate_sigma

    with np.errstate(invalid="ignore", divide="ignore"):
        s_px = coordinate_sigma(np.where(ph.valid, ph.modulation, np.nan), ph.noise_sigma,
                                ph.n_steps, ph.period_px)
    return rectify_image(rect, 2 * np.pi * s_px / ph.period_px, cam)


def measure_two_camera(view1: ViewData, view2: ViewData, calibration: TwoCameraCalibration, *,
                       extent_px: float, axis: str = "x",
                       min_modulation: float = DEFAULT_MIN_MODULATION,
                       max_jump_mm: float | None = None,
                       max_angle_deg: float = 80.0,
                       complementary_gray: bool = False,
                       scheme: str | None = None, eps: float | None = None,
                       progress: Progress | None = None) -> StereoResult:
    """Measure one view of a two-camera session: phase, rectify, match, triangulate, clean.

    Parameters
    ----------
    view1, view2 : ViewData
        The two cameras' frames of one view.
    calibration : TwoCameraCalibration
    extent_px : float
        Projector extent along the fringes (px).
    axis : {"x", "y"}
        Fringe axis; the rows of the rectified pair must cross the fringes, so
        with cameras side by side use vertical fringes (``"x"``).
    min_modulation : float
        Fraction of the full scale (as the camera-projector path).
    max_jump_mm, max_angle_deg
        :func:`~fringescan.processing.geometry.discontinuity_mask`.
    complementary_gray : bool
        :func:`absolute_phase` (Gray-code protocols).
    scheme : {"temporal", "gray-code", "heterodyne"}, optional
        Each camera's unwrapping (:func:`absolute_phase`; :func:`unwrapping_scheme`
        gives a session's).
    eps : float, optional
        Heterodyne: ``3 sigma`` of one wrapped map (rad), :func:`absolute_phase`.
    progress : Progress, optional
        Updated per stage; ``cancelled()`` checked between them.

    Returns
    -------
    StereoResult

    Notes
    -----
    Uncertainty: the matched column of camera 2 errs by
    ``sigma_x = sqrt(sigma_phi1^2 + sigma_phi2^2) / |dphi2/dx|`` (each
    camera's phase noise from its modulation and fit residual,
    :func:`~fringescan.processing.uncertainty.coordinate_sigma`; the phase
    gradient along the rectified row), and depth by
    ``sigma_Z = Z^2 sigma_x / (f B)``; the point moves along camera 1's ray, so
    its 1-sigma is ``sigma_Z |X| / Z``.
    """
    from fringescan.processing.geometry import discontinuity_mask, organized_normals
    from fringescan.processing.progress import check_cancelled, ensure_progress

    progress = ensure_progress(progress)
    kw = dict(extent_px=extent_px, axis=axis, min_modulation=min_modulation,
              complementary_gray=complementary_gray, scheme=scheme, eps=eps)
    progress.update(0.0, "absolute phase of camera 1")
    ph1 = absolute_phase(view1, **kw)
    check_cancelled(progress)
    progress.update(0.3, "absolute phase of camera 2")
    ph2 = absolute_phase(view2, **kw)
    check_cancelled(progress)
    progress.update(0.6, "rectifying and matching equal phase along the rows")
    rect = rectify(calibration.camera1, calibration.camera2)
    r1 = rectify_image(rect, ph1.phase, 0, cubic=True)
    r2 = rectify_image(rect, ph2.phase, 1, cubic=True)
    m = match_phase_rows(r1, r2)
    check_cancelled(progress)
    progress.update(0.8, "triangulating from the two cameras")
    pts = triangulate_rectified(rect, m.x2)
    valid = m.valid & np.all(np.isfinite(pts), axis=-1) & (pts[..., 2] > 0)
    pts = np.where(valid[..., None], pts, np.nan)
    keep = discontinuity_mask(pts, max_jump_mm=max_jump_mm, max_angle_deg=max_angle_deg) \
        if valid.any() else valid
    valid &= keep
    pts = np.where(valid[..., None], pts, np.nan)
    normals = organized_normals(pts) if valid.any() else np.full(pts.shape, np.nan)
    # the background of the finest period, as the camera-projector path's `intensity` (a white
    # frame, where there is one, is a + b, not a: the two paths' PLYs would differ in scale)
    intensity = rectify_image(rect, ph1.background, 0)
    modulation = rectify_image(rect, ph1.modulation, 0)
    s1, s2 = _disparity_sigma(ph1, rect, 0), _disparity_sigma(ph2, rect, 1)
    uncertainty = None
    if s1 is not None and s2 is not None:
        h, w = m.x2.shape
        rr, cc = np.nonzero(valid)
        gx = np.full((h, w), np.nan)
        s2x = np.full((h, w), np.nan)
        # the interval the match interpolated in: both ends are valid phase (and sigma)
        j = np.clip(np.floor(m.x2[rr, cc]).astype(np.int64), 0, w - 2)
        f = m.x2[rr, cc] - j
        gx[rr, cc] = r2[rr, j + 1] - r2[rr, j]  # rad per rectified camera-2 px
        s2x[rr, cc] = (1 - f) * s2[rr, j] + f * s2[rr, j + 1]
        f_px, B = float(rect.P1[0, 0]), rect.baseline_mm
        Z = pts[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            sx = np.sqrt(s1 ** 2 + s2x ** 2) / np.abs(gx)
            uncertainty = Z ** 2 * sx / (f_px * B) * np.linalg.norm(pts, axis=-1) / Z
        uncertainty = np.where(valid, uncertainty, np.nan)
    cloud = {"points": pts, "valid": valid, "normals": normals, "intensity": intensity,
             "modulation": modulation, "uncertainty": uncertainty}
    lit = rectify_image(rect, ph1.lit.astype(np.float32), 0) >= 0.5
    n_lit = max(int(lit.sum()), 1)
    n = int(valid.sum())
    quality = {
        "n_points": n,
        "n_lit": int(lit.sum()),
        "valid_fraction": round(float((valid & lit).sum() / n_lit), 4),
        "matched_share": round(float(m.valid.sum() / n_lit), 4),
        "inconsistent_share": round(float(m.inconsistent.sum() / n_lit), 4),
        "ambiguous_share_camera1": round(ph1.ambiguous_share, 4),
        "ambiguous_share_camera2": round(ph2.ambiguous_share, 4),
        "median_modulation": float(np.nanmedian(modulation[valid])) if n else float("nan"),
        "median_uncertainty_mm": (float(np.nanmedian(uncertainty[valid]))
                                  if n and uncertainty is not None else None),
        "baseline_mm": round(rect.baseline_mm, 3),
        "method": "two-camera phase matching",
        "unwrapping": ph1.scheme,
    }
    if ph1.beat_chain_px:
        quality["beat_chain"] = " -> ".join(f"{p:.4g}" for p in ph1.beat_chain_px) + " px"
    progress.update(1.0, f"{n} two-camera points")
    return StereoResult(cloud, quality, rect, (ph1, ph2))


def _row_sampler(rows: np.ndarray, x: np.ndarray, z: np.ndarray, max_gap: float):
    """Linear interpolation of ``z`` along each row between samples at columns ``x``.

    Not across a gap wider than ``max_gap`` times the median spacing of the samples.
    """
    order = np.lexsort((x, rows))
    rows, x, z = rows[order], x[order], z[order]
    span = float(np.nanmax(x)) + 10.0 if x.size else 1.0
    key = rows * span + x
    same = rows[1:] == rows[:-1]
    max_gap_px = max_gap * float(np.median(np.diff(x)[same])) if same.any() else 0.0

    def sample(qr: np.ndarray, qx: np.ndarray) -> np.ndarray:
        out = np.full(qr.shape, np.nan)
        if key.size < 2:
            return out
        j = np.searchsorted(key, qr * span + qx, side="right") - 1
        ok = (j >= 0) & (j < key.size - 1)
        j = np.clip(j, 0, key.size - 2)
        ok &= (rows[j] == qr) & (rows[j + 1] == qr) & (x[j + 1] - x[j] <= max_gap_px)
        f = (qx - x[j]) / np.where(x[j + 1] > x[j], x[j + 1] - x[j], 1.0)
        out[ok] = ((1 - f) * z[j] + f * z[j + 1])[ok]
        return out

    return sample


def procam_agreement(result: StereoResult, calibration: TwoCameraCalibration) -> dict:
    """Triangulate each camera with the projector and compare with the two-camera depth.

    Parameters
    ----------
    result : StereoResult
        Of :func:`measure_two_camera` (its phases are reused).
    calibration : TwoCameraCalibration
        Must include the projector.

    Returns
    -------
    dict
        Per camera (``camera1``, ``camera2``): ``n`` compared points and the
        ``median_mm``, ``rms_mm`` and ``p95_mm`` (of the absolute value) of the
        depth difference, camera-projector minus two-camera, along the common
        rectified z axis.

    Raises
    ------
    ValueError
        When the calibration has no projector.

    Notes
    -----
    Each camera-projector point is projected into that camera's rectified
    image; the two-camera depth there is interpolated linearly along the row
    between the two-camera points matched in that image (camera 1: its grid;
    camera 2: the matched columns), and between the two rows around it. So a
    point is compared only with two-camera points of the surface that camera
    sees (not one in front of it that hides it from the other camera), and
    not across a gap of more than 1.5 times the median spacing of those points.
    """
    from fringescan.processing.geometry import projector_from_phase, triangulate

    if calibration.projector is None:
        raise ValueError("the calibration has no projector: calibrate it to compare the "
                         "camera-projector depth with the two-camera depth")
    rect = result.rectification
    pts = result.cloud["points"]
    valid = result.cloud["valid"] & np.all(np.isfinite(pts), axis=-1)
    rr, cc = np.nonzero(valid)
    zr = (pts[rr, cc] @ rect.R1.T)[:, 2]
    # where each two-camera point lies in each rectified image (camera 2: the matched column)
    Xr = pts[rr, cc] @ rect.R1.T
    u2 = (Xr @ rect.P2[:, :3].T + rect.P2[:, 3])
    cols = (cc.astype(np.float64), u2[:, 0] / u2[:, 2])
    out = {}
    for cam, ph in enumerate(result.phases):
        key = f"camera{cam + 1}"
        pc = calibration.procam(cam)
        coord = projector_from_phase(ph.phase, ph.period_px)
        X = np.asarray(triangulate(pc.camera, pc.projector, coord).points).reshape(-1, 3)
        if cam == 1:  # camera 2's frame -> camera 1's: X_1 = R2^T (X_2 - T2)
            X = (X - calibration.camera2.t) @ calibration.camera2.R
        X = X[np.all(np.isfinite(X), axis=1)]
        Xq = X @ rect.R1.T
        P = rect.P1 if cam == 0 else rect.P2
        uvw = Xq @ P[:, :3].T + P[:, 3]
        ok = uvw[:, 2] > 0
        u, v, zq = uvw[ok, 0] / uvw[ok, 2], uvw[ok, 1] / uvw[ok, 2], Xq[ok, 2]
        sample = _row_sampler(rr, cols[cam], zr, 1.5)
        v0 = np.floor(v)
        fv = v - v0
        z0, z1 = sample(v0, u), sample(v0 + 1, u)
        diff = zq - ((1 - fv) * z0 + fv * z1)
        diff = diff[np.isfinite(diff)]
        if diff.size == 0:
            out[key] = {"n": 0, "median_mm": None, "rms_mm": None, "p95_mm": None}
            continue
        out[key] = {"n": int(diff.size), "median_mm": float(np.median(diff)),
                    "rms_mm": float(np.sqrt(np.mean(diff ** 2))),
                    "p95_mm": float(np.percentile(np.abs(diff), 95))}
    return out


def quality_line(view: int, quality: dict) -> str:
    r"""One line of a view's two-camera figures, as ``stereo process`` prints it.

    States the points, the valid share of camera 1's lit area, each camera's
    ambiguous share (the fringe orders its unwrapping could not decide: temporal,
    Gray code or heterodyne beats), the left-right rejections and the median
    uncertainty; and, when compared, the camera-projector agreement.

    Examples
    --------
    >>> line = quality_line(0, {"n_points": 10, "valid_fraction": 0.5,
    ...     "unwrapping": "heterodyne", "ambiguous_share_camera1": 0.0,
    ...     "ambiguous_share_camera2": 0.001, "inconsistent_share": 0.0,
    ...     "median_uncertainty_mm": 0.01})
    >>> print(line.replace("; ", ";\n"))
    view 0: 10 points, 50.0 % of the lit area;
    heterodyne unwrapping, ambiguous orders: camera 1 0.00 %, camera 2 0.10 %;
    left-right rejected 0.00 %;
    median uncertainty 0.01 mm
    """
    q = quality
    unc = q.get("median_uncertainty_mm")
    line = (f"view {view}: {q['n_points']} points, {100 * q['valid_fraction']:.1f} % of the lit "
            f"area; {q.get('unwrapping', 'temporal')} unwrapping, ambiguous orders: "
            f"camera 1 {100 * q['ambiguous_share_camera1']:.2f} %, "
            f"camera 2 {100 * q['ambiguous_share_camera2']:.2f} %; "
            f"left-right rejected {100 * q.get('inconsistent_share', 0.0):.2f} %; "
            f"median uncertainty {'unknown' if unc is None else f'{unc:.4g} mm'}")
    parts = []
    for cam in ("camera1", "camera2"):
        med, p95 = q.get(f"agreement_{cam}_median_mm"), q.get(f"agreement_{cam}_p95_mm")
        if med is not None and p95 is not None:
            parts.append(f"{cam} {med:+.4f} / {p95:.4f} mm")
    if parts:
        line += "; camera-projector minus two-camera depth (median / p95): " + ", ".join(parts)
    return line


def process_stereo_view(session_path: str | os.PathLike, view: int,
                        progress: Progress | None = None, *, agreement: bool = True,
                        axis: str | None = None, eps: float | None = None) -> dict:
    """Measure one view of a two-camera session, write ``results/points.ply`` and its quality.

    The two-camera counterpart of ``plugins.builtin.process_view`` (what the
    window's worker calls per view): it does not raise on an empty or mostly
    invalid result but returns the reason as ``problem`` (stored in the
    manifest too), so the caller can flag the view. The caller holds the
    session's lock (:func:`~fringescan.processing.locking.session_lock`), as
    for one camera.

    Parameters
    ----------
    session_path : path-like
        A two-camera session folder (manifest ``cameras``).
    view : int
        View index.
    progress : Progress, optional
        ``update(fraction, message)`` per stage; ``cancelled()`` is checked
        between stages (raises :class:`~fringescan.processing.progress.Cancelled`).
    agreement : bool
        Also triangulate each camera with the projector, when the calibration
        has it, and report the depth agreement (:func:`procam_agreement`).
    axis : {"x", "y"}, optional
        Fringe axis; default the protocol's.
    eps : float, optional
        Heterodyne protocols: ``3 sigma`` of one wrapped map (rad), checked
        against the beat chain and setting its ambiguity margins
        (:func:`absolute_phase`); None: margin ``pi / 4``, no check.

    Each camera is unwrapped as the protocol asks (:func:`unwrapping_scheme`:
    temporal, Gray code or heterodyne beats).

    Returns
    -------
    dict
        ``path`` (the PLY, a str, or None when empty), ``paths`` (list of str),
        ``n_points`` (int), ``quality`` (flat dict of numbers and strings, as
        stored in the manifest: :attr:`StereoResult.quality` plus
        ``agreement_cameraK_{median,rms,p95}_mm``), ``quality_text``
        (:func:`quality_line`), ``problem`` (str or None), ``agreement``
        (per camera, or None) and ``maps`` (``{"cameras": [maps of camera 1,
        of camera 2]}``: unwrapped and wrapped phase, modulation as float32,
        mask as bool; what the window's Images tab shows).

    Raises
    ------
    SessionError
        A one-camera session, missing frames or calibration, or no projector size.
    ValueError
        Periods that cannot unwrap the projector's extent (named, with the fix).
    Cancelled
        When ``progress.cancelled()``.
    """
    from fringescan.processing.progress import SubProgress, check_cancelled, ensure_progress

    progress = ensure_progress(progress)
    progress.update(0.0, "reading both cameras' frames")
    session = Session.open(session_path)
    cal = two_camera_calibration(session)
    v1, v2 = load_two_camera_view(session, view)
    check_cancelled(progress)
    proto = session.manifest.get("protocol") or {}
    axis = axis or str(proto.get("axis", "x"))
    extent = _session_extent(session, cal, axis)
    scheme = unwrapping_scheme(proto)
    try:
        result = measure_two_camera(v1, v2, cal, extent_px=float(extent), axis=axis,
                                    complementary_gray=bool(proto.get("complementary_gray")),
                                    scheme=scheme, eps=eps,
                                    progress=SubProgress(progress, 0.1, 0.8))
    except ValueError as exc:
        if "cannot unwrap" not in str(exc) and "amplifies the noise" not in str(exc):
            raise
        raise ValueError(f"{exc} (projector extent {extent:g} px along {axis!r}, from the "
                         "session's projector size; protocol "
                         f"{proto.get('name', '?')!r}, {scheme} unwrapping)") from None
    q = dict(result.quality)
    agree = None
    if agreement and cal.projector is not None and q["n_points"]:
        progress.update(0.8, "camera-projector agreement")
        agree = procam_agreement(result, cal)
        for cam, a in agree.items():
            for k in ("median_mm", "rms_mm", "p95_mm"):
                q[f"agreement_{cam}_{k}"] = None if a[k] is None else round(a[k], 5)
    check_cancelled(progress)
    path = None
    if q["n_points"]:
        progress.update(0.9, "writing results/points.ply")
        path = session.write_point_cloud(view, result.cloud)
    problem = None
    if q["n_points"] == 0:
        problem = "no points: the result is empty"
    elif q["valid_fraction"] < MIN_VALID_FRACTION:
        problem = (f"only {100 * q['valid_fraction']:.1f} % of camera 1's lit area has a "
                   f"two-camera point (at least {100 * MIN_VALID_FRACTION:g} % expected): do "
                   "both cameras see the lit object, and does the calibration fit the rig?")
    session = Session.open(session_path)
    entry = next(v for v in session.views if v["index"] == view)
    stored = {k: v for k, v in q.items() if isinstance(v, (int, float, str, type(None)))}
    if problem:
        stored["problem"] = problem
    entry.setdefault("results", {})["quality"] = stored
    session.save_manifest()
    progress.update(1.0, f"view {view}: {q['n_points']} points")
    return {"path": None if path is None else os.fspath(path),
            "paths": [] if path is None else [os.fspath(path)],
            "n_points": int(q["n_points"]), "quality": stored,
            "quality_text": quality_line(view, stored), "problem": problem,
            "agreement": agree,
            # each camera's maps for the window's Images tab, in float32 (half the bytes
            # through the worker's queue; 1e-7 relative is far below the phase noise)
            "maps": {"cameras": [
                {"unwrapped": ph.phase.astype(np.float32),
                 "wrapped": np.angle(np.exp(1j * ph.phase)).astype(np.float32),
                 "modulation": ph.modulation.astype(np.float32), "mask": ph.valid}
                for ph in result.phases]}}


def _session_extent(session: Session, cal: TwoCameraCalibration, axis: str) -> float:
    """The projector's extent along the fringes (px): the manifest's, else the calibration's."""
    prj = session.manifest.get("projector") or {}
    extent = prj.get("width" if axis == "x" else "height")
    if not extent:
        if cal.projector is None:
            raise SessionError(f"{session.root}: the manifest's projector has no "
                               f"{'width' if axis == 'x' else 'height'} and the calibration no "
                               "projector: the extent along the fringes is needed to unwrap")
        extent = cal.projector.size[0 if axis == "x" else 1]
    return float(extent)


def process_two_camera_view(session_path: str | os.PathLike, view: int, *,
                            agreement: bool = True, axis: str | None = None,
                            eps: float | None = None) -> dict:
    """Measure one view of a two-camera session and write ``results/points.ply``.

    :func:`process_stereo_view`, raising on an empty or mostly invalid result.

    Returns
    -------
    dict
        As :func:`process_stereo_view`.

    Raises
    ------
    SessionError
        As :func:`process_stereo_view`, and a result that is empty or covers
        less than :data:`MIN_VALID_FRACTION` of the lit area (the figures are
        stored first, so the reason can be read).
    """
    out = process_stereo_view(session_path, view, agreement=agreement, axis=axis, eps=eps)
    if out["problem"]:
        raise SessionError(f"view {view}: {out['problem']}")
    return out
