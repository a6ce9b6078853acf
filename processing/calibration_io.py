"""Calibration files in every accepted form, read into one :class:`Calibration`.

fringescan writes one format (:func:`~fringescan.processing.session.save_calibration`:
OpenCV FileStorage YAML, keys ``camera_matrix ... R T``). Other tools write the
same numbers under other names; :func:`read_calibration` accepts

* ``fringescan``: fringescan's own keys (``camera_matrix``, ``camera_distortion``,
  ``camera_size``, ``projector_matrix``, ``projector_distortion``,
  ``projector_size``, ``R``, ``T``);
* ``opencv-stereo``: ``cv2.stereoCalibrate`` results under their usual names
  ``M1 D1 M2 D2 R T`` (device 1 the camera, device 2 the projector), with the
  image size under ``image_size``/``imageSize``/``S``/``image_width, image_height``
  where present;
* ``slmaster``: SLMaster's ``M1 D1`` (camera), ``M4 D4`` (projector), ``Rlp Tlp``,
  ``S`` (camera size);
* ``procam-calibration``: kamino410's ``cam_int cam_dist proj_int proj_dist
  rotation translation img_shape``;

each either as an OpenCV FileStorage file (``%YAML:1.0`` / XML) or as plain YAML
or JSON, whose sizes and matrices are plain sequences (``camera_size: [1280,
1024]``, ``M1: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` or nine numbers). Anything
else is refused with the reason and the key it concerns, never an OpenCV
assertion. What a file lacks (the projector size, mostly) is asked for by name.

Conventions: every accepted form states the projector pose as fringescan does,
``X_p = R X_c + T`` (camera frame to projector frame, the convention of
``cv2.stereoCalibrate(objectPoints, camera_points, projector_points)``), T in
millimetres. A file whose device 1 is the projector is read with
``projector_first=True`` (R, T are inverted). T in metres is converted only when
the caller says so (``units="m"``); a baseline under 5 mm with no units given is
refused: a procam rig working at ~1 m with a 5 mm baseline cannot triangulate, so
such a T is almost surely in metres.

Two-camera rigs (binocular: two cameras, one projector for texture) are read by
:func:`read_two_camera_calibration` into a :class:`TwoCameraCalibration`: either
fringescan's two-camera keys (the one-camera keys for camera 1 and, when the
projector is calibrated too, the projector, plus ``camera2_matrix``,
``camera2_distortion``, ``camera2_size``, ``R2``, ``T2`` with
``X_2 = R2 X_1 + T2``), or OpenCV's stereo results ``M1 D1 M2 D2 R T`` (device 2
a camera), in one file or as OpenCV's sample writes them, ``intrinsics.yml`` and
``extrinsics.yml``. A file with a projector part also reads as a
camera-projector calibration with :func:`import_calibration`.

The projector response (gamma) is kept beside the models under the keys
``projector_gamma``, ``projector_response_levels``, ``projector_response`` and
``projector_response_rms`` (:func:`write_calibration`, :func:`read_projector_response`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fringescan.processing.camera import PinholeModel
from fringescan.processing.gamma import ProjectorResponse
from fringescan.processing.session import (
    Calibration,
    SessionError,
    save_calibration,
)

__all__ = ["FORMS", "ImportedCalibration", "import_calibration", "read_calibration",
           "write_calibration", "read_projector_response", "parse_size", "MIN_BASELINE_MM",
           "TwoCameraCalibration", "read_two_camera_calibration",
           "write_two_camera_calibration", "is_two_camera_calibration"]

#: Smallest accepted |T| (mm) when no units are given: below it T is almost surely metres.
MIN_BASELINE_MM = 5.0

#: The accepted forms: name -> (camera K, camera dist, projector K, projector dist, R, T).
FORMS: dict[str, tuple[str, str, str, str, tuple[str, ...], str]] = {
    "fringescan": ("camera_matrix", "camera_distortion", "projector_matrix",
                   "projector_distortion", ("R",), "T"),
    "slmaster": ("M1", "D1", "M4", "D4", ("Rlp",), "Tlp"),
    "opencv-stereo": ("M1", "D1", "M2", "D2", ("R",), "T"),
    "procam-calibration": ("cam_int", "cam_dist", "proj_int", "proj_dist",
                           ("rotation", "roration"), "translation"),
}
_FORM_TEXT = ("fringescan (camera_matrix camera_distortion camera_size projector_matrix "
              "projector_distortion projector_size R T), OpenCV stereo (M1 D1 M2 D2 R T), "
              "SLMaster (M1 D1 M4 D4 Rlp Tlp), procam-calibration (cam_int cam_dist proj_int "
              "proj_dist rotation translation)")
#: Key names under which a camera's / the projector's (width, height) may be stored.
_CAMERA_SIZE_KEYS = ("camera_size", "image_size", "imageSize", "S", "cam_size")
_PROJECTOR_SIZE_KEYS = ("projector_size", "proj_size", "projectorSize")
_RESPONSE_KEYS = ("projector_gamma", "projector_response_levels", "projector_response",
                  "projector_response_rms")


@dataclass
class ImportedCalibration:
    """A calibration read from a file, with what was done to it.

    Attributes
    ----------
    calibration : Calibration
        Camera and projector models (``X_p = R X_c + T``, mm).
    form : str
        One of :data:`FORMS`.
    notes : list of str
        Conversions applied (units, inverted extrinsics, sizes taken from the caller).
    response : ProjectorResponse or None
        The projector response stored in the file, if any.
    """

    calibration: Calibration
    form: str
    notes: list[str] = field(default_factory=list)
    response: ProjectorResponse | None = None


def parse_size(text: str, what: str) -> tuple[int, int]:
    """``"1920x1080"`` -> ``(1920, 1080)``, or a ValueError naming ``what``.

    Examples
    --------
    >>> parse_size("1920x1080", "--projector")
    (1920, 1080)
    """
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"{what} must look like WIDTHxHEIGHT (e.g. 1920x1080), "
                         f"got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"{what} must be positive, got {text!r}")
    return w, h


# --------------------------------------------------------------------------- raw key access
class _Keys:
    """Uniform access to a file's top-level keys, FileStorage or plain YAML/JSON."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.name = path.name
        head = path.read_bytes()[:64].lstrip()
        self.values: dict[str, Any] = {}
        if head.startswith(b"%YAML") or head.startswith(b"<?xml") or head.startswith(b"<opencv"):
            self.dialect = "OpenCV FileStorage"
            self._read_filestorage()
        else:
            self.dialect = "plain YAML"
            self._read_yaml()

    def _read_filestorage(self) -> None:
        import cv2

        try:
            fs = cv2.FileStorage(str(self.path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:
            first = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
            raise SessionError(f"{self.name} is not a readable OpenCV FileStorage file "
                               f"({first.strip()})") from None
        if not fs.isOpened():
            raise SessionError(f"{self.name} is not a readable OpenCV FileStorage file")
        try:
            # a file written with FILE_STORAGE_APPEND holds several documents: read them all
            for i in range(16):
                root = fs.root(i)
                if root.empty() or not root.isMap():
                    break
                for key in root.keys():
                    self.values.setdefault(key, _fs_value(root.getNode(key)))
        finally:
            fs.release()

    def _read_yaml(self) -> None:
        import yaml

        try:
            data = yaml.safe_load(self.path.read_text(encoding="utf-8"))
        except UnicodeDecodeError:
            raise SessionError(f"{self.name} is neither OpenCV FileStorage nor YAML/JSON "
                               "text") from None
        except yaml.YAMLError as exc:
            where = getattr(exc, "problem_mark", None)
            at = f" at line {where.line + 1}" if where is not None else ""
            raise SessionError(f"{self.name} is not valid YAML{at}: "
                               f"{getattr(exc, 'problem', None) or exc}") from None
        if not isinstance(data, dict):
            raise SessionError(f"{self.name}: expected a mapping of keys (M1: ..., T: ...), got "
                               f"{type(data).__name__}")
        self.values = {str(k): v for k, v in data.items()}

    def has(self, key: str) -> bool:
        return key in self.values

    def array(self, key: str, what: str = "") -> np.ndarray:
        """The key's numbers as float64 (any nesting), or a SessionError naming it."""
        if key not in self.values:
            raise SessionError(f"{self.name}: key '{key}' ({what or 'required'}) is missing")
        v = self.values[key]
        if isinstance(v, dict) and {"rows", "cols", "data"} <= set(v):
            v = v["data"]  # an OpenCV matrix spelt out in plain YAML
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise SessionError(f"{self.name}: '{key}' must be numbers (a matrix or a sequence), "
                               f"got {str(v)[:60]!r}") from None
        if a.size == 0:
            raise SessionError(f"{self.name}: '{key}' is empty")
        if not np.all(np.isfinite(a)):
            raise SessionError(f"{self.name}: '{key}' holds NaN or infinite values; "
                               "recalibrate or fix the file")
        return a


def _fs_value(node) -> Any:
    """A FileStorage node as numpy array / list / number / str (no OpenCV assertions)."""
    if node.isMap():
        m = node.mat()
        if m is not None:
            return np.asarray(m, dtype=np.float64)
        return {k: _fs_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_fs_value(node.at(i)) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


# --------------------------------------------------------------------------- checks
def _matrix(keys: _Keys, key: str, what: str) -> np.ndarray:
    K = keys.array(key, what)
    if K.size != 9:
        raise SessionError(f"{keys.name}: '{key}' ({what}) has {K.size} values, expected a "
                           "3x3 matrix")
    K = K.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1], atol=1e-9)):
        raise SessionError(f"{keys.name}: '{key}' ({what}) is not a camera matrix "
                           "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def _distortion(keys: _Keys, key: str) -> np.ndarray:
    if not keys.has(key):
        return np.zeros(5)
    d = keys.array(key, "distortion").ravel()
    if d.size not in (4, 5, 8, 12, 14):
        raise SessionError(f"{keys.name}: '{key}' has {d.size} distortion coefficients; "
                           "OpenCV's have 4, 5, 8, 12 or 14")
    if d.size > 5 and np.any(d[5:] != 0):
        raise SessionError(f"{keys.name}: '{key}' uses OpenCV's rational or thin-prism model "
                           "(coefficients beyond k1 k2 p1 p2 k3 are non-zero); recalibrate with "
                           "the 5-coefficient model")
    return np.concatenate([d[:5], np.zeros(max(0, 5 - d.size))])


def _rotation(keys: _Keys, names: tuple[str, ...]) -> tuple[np.ndarray, str]:
    key = next((k for k in names if keys.has(k)), names[0])
    R = keys.array(key, "rotation camera -> projector")
    if R.size == 3:  # a Rodrigues vector, as solvePnP / some tools store it
        import cv2

        return cv2.Rodrigues(R.reshape(3, 1))[0], key
    if R.size != 9:
        raise SessionError(f"{keys.name}: '{key}' has {R.size} values, expected a 3x3 rotation "
                           "matrix (or a 3-value Rodrigues vector)")
    R = R.reshape(3, 3)
    # 1e-6 is far above the rounding of a matrix printed with 8+ digits, far below any real error
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 1e-6 or np.linalg.det(R) < 0:
        raise SessionError(f"{keys.name}: '{key}' is not a rotation (|R R^T - I| = {err:.2g}, "
                           f"det = {np.linalg.det(R):.4g}); is it a homography, or transposed "
                           "row data?")
    return R, key


def _size(keys: _Keys, names: tuple[str, ...], width_key: str, height_key: str,
          given: tuple[int, int] | None, what: str, option: str,
          notes: list[str]) -> tuple[int, int]:
    key = next((k for k in names if keys.has(k)), None)
    found = None
    if key is not None:
        s = keys.array(key, f"{what} size").ravel()
        if s.size != 2 or np.any(s != np.round(s)) or np.any(s < 1):
            raise SessionError(f"{keys.name}: '{key}' must be two positive integers "
                               f"[width, height], got {s.tolist()}")
        found, where = (int(s[0]), int(s[1])), f"'{key}'"
    elif keys.has(width_key) and keys.has(height_key):
        found = (int(keys.array(width_key).ravel()[0]), int(keys.array(height_key).ravel()[0]))
        where = f"'{width_key}', '{height_key}'"
    if found is None:
        if given is None:
            raise SessionError(f"{keys.name} does not say the {what} size (width x height in "
                               f"pixels): give it with {option} WxH")
        notes.append(f"{what} size {given[0]}x{given[1]} from {option}")
        return tuple(int(v) for v in given)
    if given is not None and tuple(given) != found:
        frames = "the frames are" if what == "camera" else "it is"
        raise SessionError(f"{keys.name} is for a {found[0]}x{found[1]} {what} ({where}), "
                           f"but {frames} {given[0]}x{given[1]}")
    return found


def _detect(keys: _Keys) -> str:
    for form, (ck, _, pk, _, rk, tk) in FORMS.items():
        if keys.has(ck) and keys.has(pk) and any(keys.has(k) for k in rk) and keys.has(tk):
            return form
    found = ", ".join(sorted(keys.values)[:12]) or "none"
    if keys.has("camera2_matrix"):
        raise SessionError(f"{keys.name} is a two-camera calibration (camera_matrix, "
                           "camera2_matrix) without a projector: it measures two-camera "
                           "sessions (fringescan.processing.stereo), not camera-projector ones; "
                           "calibrate the projector with `fringescan calibrate procam` to use "
                           "it for both")
    if keys.has("M1") and keys.has("M2"):
        raise SessionError(f"{keys.name} has the intrinsics M1 D1 M2 D2 but no extrinsics R, T "
                           "(OpenCV's stereo sample writes them to extrinsics.yml: merge the "
                           "two files)")
    if keys.has("camera_matrix") and not keys.has("projector_matrix"):
        raise SessionError(f"{keys.name} holds one camera (camera_matrix) but no projector: "
                           "calibrate the projector with `fringescan calibrate procam`")
    raise SessionError(f"{keys.name} is not a calibration fringescan knows (keys found: "
                       f"{found}); accepted: {_FORM_TEXT}")


# --------------------------------------------------------------------------- reading
def import_calibration(path: str | os.PathLike, *, camera_size: tuple[int, int] | None = None,
                       projector_size: tuple[int, int] | None = None, units: str | None = None,
                       projector_first: bool = False) -> ImportedCalibration:
    """Read a calibration in any accepted form (see the module docstring).

    Parameters
    ----------
    path : path-like
        The file.
    camera_size, projector_size : (int, int), optional
        ``(width, height)`` px. Where the file states a size it must agree;
        where it does not, this one is used (and is then required).
    units : {"mm", "m"}, optional
        Units of T. None: millimetres, but a |T| under :data:`MIN_BASELINE_MM`
        is refused as probably metres. ``"m"`` converts T to mm.
    projector_first : bool
        The file's device 1 is the projector (``M1`` the projector's matrix,
        ``R, T`` map projector to camera): the models are swapped and R, T
        inverted to ``X_p = R X_c + T``.

    Returns
    -------
    ImportedCalibration

    Raises
    ------
    SessionError
        (A ValueError.) Missing file, unreadable or unknown form, a missing key
        or size (named, with the option that gives it), non-finite values, a
        matrix that is not a camera matrix or a rotation, an improbable T.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "stereo.yml"
    >>> _ = p.write_text("M1: [1000, 0, 320, 0, 1000, 240, 0, 0, 1]\\n"
    ...                  "M2: [[1500, 0, 512], [0, 1500, 384], [0, 0, 1]]\\n"
    ...                  "R: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\\nT: [-200, 0, 0]\\n"
    ...                  "image_size: [640, 480]\\n")
    >>> imp = import_calibration(p, projector_size=(1024, 768))
    >>> imp.form, imp.calibration.projector.size, imp.calibration.projector.t.tolist()
    ('opencv-stereo', (1024, 768), [-200.0, 0.0, 0.0])
    """
    p = Path(path)
    if not p.is_file():
        raise SessionError(f"calibration file is missing: {p}")
    if units not in (None, "mm", "m"):
        raise ValueError(f"units must be 'mm' or 'm', got {units!r}")
    keys = _Keys(p)
    form = _detect(keys)
    ck, cd, pk, pd, rk, tk = FORMS[form]
    notes: list[str] = [f"{keys.dialect}, {form} keys"]
    K1, D1 = _matrix(keys, ck, "camera matrix"), _distortion(keys, cd)
    K2, D2 = _matrix(keys, pk, "projector matrix"), _distortion(keys, pd)
    R, rkey = _rotation(keys, rk)
    T = keys.array(tk, "translation camera -> projector").ravel()
    if T.size != 3:
        raise SessionError(f"{p.name}: '{tk}' has {T.size} values, expected 3 (a translation)")
    if projector_first:
        K1, D1, K2, D2 = K2, D2, K1, D1
        R, T = R.T, -R.T @ T  # X_c = R X_p + T  ->  X_p = R^T X_c - R^T T
        notes.append(f"device 1 is the projector: models swapped, {rkey}/{tk} inverted to "
                     "X_p = R X_c + T")
    if units == "m":
        T = T * 1000.0
        notes.append(f"'{tk}' converted from metres to millimetres")
    norm = float(np.linalg.norm(T))
    if norm == 0:
        raise SessionError(f"{p.name}: '{tk}' is zero: the projector would sit at the camera's "
                           "centre and nothing can be triangulated; the extrinsics are missing "
                           "or were never calibrated")
    if units is None and norm < MIN_BASELINE_MM:
        raise SessionError(
            f"{p.name}: '{tk}' has a baseline of {norm:.4g}, which in millimetres is too short "
            f"for any projector-camera rig: it is almost surely in metres. Convert it with "
            f"--units m (or say --units mm if {norm:.4g} mm is right)")
    notes.append(f"projector pose X_p = R X_c + T ('{rkey}', '{tk}'), baseline {norm:.2f} mm")
    if form == "procam-calibration" and keys.has("img_shape"):
        hw = keys.array("img_shape").ravel()  # kamino410 stores (rows, cols)
        keys.values.setdefault("camera_size", [hw[1], hw[0]])
    cam_keys = _CAMERA_SIZE_KEYS if form != "slmaster" else ("S",) + _CAMERA_SIZE_KEYS
    csize = _size(keys, cam_keys, "image_width", "image_height", camera_size, "camera",
                  "--camera", notes)
    psize = _size(keys, _PROJECTOR_SIZE_KEYS, "projector_width", "projector_height",
                  projector_size, "projector", "--projector", notes)
    try:
        camera = PinholeModel(K=K1, dist=D1, size=csize)
        projector = PinholeModel(K=K2, dist=D2, size=psize, R=R, t=T)
    except ValueError as exc:
        raise SessionError(f"{p.name}: {exc}") from None
    rms = {}
    for k in ("camera", "projector", "stereo"):
        if keys.has(f"rms_{k}"):
            rms[k] = float(keys.array(f"rms_{k}").ravel()[0])
    if form == "procam-calibration" and keys.has("rms"):
        rms["stereo"] = float(keys.array("rms").ravel()[0])
    axis_p = keys.array("turntable_axis_point").ravel() if keys.has(
        "turntable_axis_point") else None
    axis_d = keys.array("turntable_axis_direction").ravel() if keys.has(
        "turntable_axis_direction") else None
    src = keys.values.get("source")
    source = str(src) if form == "fringescan" and isinstance(src, str) else (
        f"imported from {p.name} ({form})")
    cal = Calibration(camera, projector, axis_p, axis_d, rms, source)
    return ImportedCalibration(cal, form, notes, _response(keys))


def read_calibration(path: str | os.PathLike, *, camera_size: tuple[int, int] | None = None,
                     projector_size: tuple[int, int] | None = None,
                     units: str | None = None) -> Calibration:
    """Read a calibration in any accepted form; the models only.

    Parameters and errors as :func:`import_calibration`; ``camera_size`` is
    checked against the file's (as :func:`~fringescan.processing.session.load_calibration`
    does) or fills it in.

    Examples
    --------
    >>> read_calibration("/nonexistent.yml")
    Traceback (most recent call last):
    ...
    fringescan.processing.session.SessionError: calibration file is missing: /nonexistent.yml
    """
    return import_calibration(path, camera_size=camera_size, projector_size=projector_size,
                              units=units).calibration


# --------------------------------------------------------------------------- gamma
def _response(keys: _Keys) -> ProjectorResponse | None:
    if not any(keys.has(k) for k in _RESPONSE_KEYS):
        return None
    g = float(keys.array("projector_gamma", "projector gamma").ravel()[0])
    if not 0.05 <= g <= 20:
        raise SessionError(f"{keys.name}: 'projector_gamma' = {g:g} is not a projector response "
                           "exponent (0.05 ... 20)")
    if keys.has("projector_response_levels") or keys.has("projector_response"):
        x = keys.array("projector_response_levels", "levels of the response").ravel()
        y = keys.array("projector_response", "the measured response").ravel()
        if x.size != y.size or x.size < 4:
            raise SessionError(f"{keys.name}: 'projector_response_levels' and "
                               f"'projector_response' must have one length >= 4, got {x.size} "
                               f"and {y.size}")
        if not (np.all(np.diff(x) > 0) and x[0] == 0 and x[-1] == 1 and np.all(np.diff(y) >= 0)
                and y[0] == 0 and y[-1] == 1):
            raise SessionError(f"{keys.name}: the projector response must rise from (0, 0) to "
                               "(1, 1); measure it again with `fringescan calibrate gamma`")
    else:
        x = np.linspace(0.0, 1.0, 257)
        y = x ** g
    rms = float(keys.array("projector_response_rms").ravel()[0]) if keys.has(
        "projector_response_rms") else 0.0
    return ProjectorResponse(x, y, g, rms)


def read_projector_response(path: str | os.PathLike) -> ProjectorResponse | None:
    """The projector response stored in a calibration file, or None if it has none.

    Raises
    ------
    SessionError
        The file is missing or unreadable, or its response keys are malformed.
    """
    p = Path(path)
    if not p.is_file():
        raise SessionError(f"calibration file is missing: {p}")
    return _response(_Keys(p))


def write_calibration(path: str | os.PathLike, calib: Calibration,
                      response: ProjectorResponse | None = None) -> None:
    """Write fringescan's calibration format, with the projector response if given.

    The models go through :func:`~fringescan.processing.session.save_calibration`;
    the response adds ``projector_gamma`` (power-law exponent), the measured
    ``projector_response_levels`` / ``projector_response`` (1 x n) and
    ``projector_response_rms``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from fringescan.processing.camera import PinholeModel
    >>> K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    >>> cal = Calibration(PinholeModel(K, size=(640, 480)),
    ...                   PinholeModel(K, size=(800, 600), t=np.array([-300.0, 0, 0])))
    >>> x = np.linspace(0, 1, 5)
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.yml"
    >>> write_calibration(p, cal, ProjectorResponse(x, x ** 2.2, 2.2, 0.0))
    >>> round(read_projector_response(p).gamma, 3), import_calibration(p).form
    (2.2, 'fringescan')
    """
    import tempfile

    import cv2

    path = Path(path)
    if response is None:
        save_calibration(path, calib)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.stem + ".", suffix=".yml", dir=path.parent)
    os.close(fd)
    try:  # models and response in a temporary file, renamed into place: never half written
        save_calibration(tmp, calib)
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_APPEND)
        try:
            fs.write("projector_gamma", float(response.gamma))
            fs.write("projector_response_levels",
                     np.asarray(response.levels, np.float64).reshape(1, -1))
            fs.write("projector_response",
                     np.asarray(response.response, np.float64).reshape(1, -1))
            fs.write("projector_response_rms", float(response.power_law_rms))
        finally:
            fs.release()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# --------------------------------------------------------------------------- two cameras
@dataclass
class TwoCameraCalibration:
    """Two cameras (and optionally the projector) of a binocular rig, in camera 1's frame.

    Attributes
    ----------
    camera1 : PinholeModel
        ``R = I, t = 0`` (the world frame).
    camera2 : PinholeModel
        ``X_2 = R X_1 + T`` (``cv2.stereoCalibrate``'s R, T), mm.
    projector : PinholeModel or None
        ``X_p = R X_1 + T`` when the projector is calibrated too (then each
        camera can also triangulate with it).
    rms : dict
        Reprojection RMS (px) under ``camera1``, ``camera2``, ``stereo``, ... .
    source : str
    """

    camera1: PinholeModel
    camera2: PinholeModel
    projector: PinholeModel | None = None
    rms: dict = field(default_factory=dict)
    source: str = ""

    @property
    def baseline_mm(self) -> float:
        """Distance between the two cameras' optical centres (mm)."""
        return float(np.linalg.norm(self.camera2.center - self.camera1.center))

    def procam(self, camera: int = 0) -> Calibration | None:
        """Camera ``camera`` (0 or 1) with the projector, in that camera's frame; None without one.

        Camera 1's projector pose is re-expressed from camera 2's frame:
        ``X_p = R_p R_2^T (X_2 - T_2) + T_p``.
        """
        if self.projector is None:
            return None
        if camera == 0:
            return Calibration(self.camera1, self.projector, source=self.source)
        R2, T2 = self.camera2.R, self.camera2.t
        R = self.projector.R @ R2.T
        t = self.projector.t - R @ T2
        cam = PinholeModel(K=self.camera2.K.copy(), dist=self.camera2.dist.copy(),
                           size=self.camera2.size)
        prj = PinholeModel(K=self.projector.K.copy(), dist=self.projector.dist.copy(),
                           size=self.projector.size, R=R, t=t)
        return Calibration(cam, prj, source=self.source)


def _two_camera_sizes(keys: _Keys, given1, given2, notes) -> tuple:
    s1 = _size(keys, ("camera_size", "image_size", "imageSize", "S", "cam_size"),
               "image_width", "image_height", given1, "camera", "--camera", notes)
    if any(keys.has(k) for k in ("camera2_size", "image_size2", "imageSize2", "S2")):
        s2 = _size(keys, ("camera2_size", "image_size2", "imageSize2", "S2"), "image2_width",
                   "image2_height", given2, "camera 2", "--camera2", notes)
    elif given2 is not None:
        s2 = tuple(int(v) for v in given2)
        notes.append(f"camera 2 size {s2[0]}x{s2[1]} given by the caller")
    else:
        s2 = s1  # OpenCV's stereo sample stores one image size for both cameras
        notes.append("camera 2 size taken as camera 1's (the file stores one image size)")
    return s1, s2


def is_two_camera_calibration(path: str | os.PathLike) -> bool:
    """True when a calibration file describes two cameras (``camera2_matrix``).

    An OpenCV stereo file (``M1 ... M2``) is ambiguous (device 2 a camera or the
    projector) and counts as one only when read with :func:`read_two_camera_calibration`.
    """
    p = Path(path)
    return p.is_file() and _Keys(p).has("camera2_matrix")


def read_two_camera_calibration(path: str | os.PathLike, *, extrinsics: str | os.PathLike |
                                None = None, camera_size: tuple[int, int] | None = None,
                                camera2_size: tuple[int, int] | None = None,
                                units: str | None = None) -> TwoCameraCalibration:
    """Read a two-camera calibration: fringescan's two-camera keys or OpenCV's stereo results.

    Parameters
    ----------
    path : path-like
        FileStorage YAML/XML or plain YAML/JSON with either ``camera_matrix
        camera_distortion camera_size camera2_matrix camera2_distortion
        camera2_size R2 T2`` (plus optional ``projector_*``, ``R``, ``T``), or
        ``M1 D1 M2 D2 R T`` (OpenCV's ``stereo_calib`` sample; image size under
        ``image_size``/``imageSize``/``S`` where present).
    extrinsics : path-like, optional
        OpenCV's sample writes ``M1 D1 M2 D2`` to ``intrinsics.yml`` and ``R T``
        (with ``R1 R2 P1 P2 Q``) to ``extrinsics.yml``: give the second here.
    camera_size, camera2_size : (int, int), optional
        ``(width, height)``; must agree with the file where it states them, fill
        them in where it does not. Camera 2 defaults to camera 1's size when the
        file holds one image size.
    units : {"mm", "m"}, optional
        As :func:`import_calibration`: a baseline under :data:`MIN_BASELINE_MM`
        with no units is refused as probably metres.

    Returns
    -------
    TwoCameraCalibration

    Raises
    ------
    SessionError
        Missing files or keys (named), a camera-projector file, bad matrices, a
        zero or improbable baseline, a size that disagrees or is not stated.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "stereo.yml"
    >>> _ = p.write_text("M1: [800, 0, 320, 0, 800, 240, 0, 0, 1]\\n"
    ...                  "M2: [800, 0, 320, 0, 800, 240, 0, 0, 1]\\n"
    ...                  "R: [1, 0, 0, 0, 1, 0, 0, 0, 1]\\nT: [-120, 0, 0]\\n"
    ...                  "image_size: [640, 480]\\n")
    >>> cal = read_two_camera_calibration(p)
    >>> cal.camera2.size, round(cal.baseline_mm, 3), cal.projector is None
    ((640, 480), 120.0, True)
    """
    p = Path(path)
    if not p.is_file():
        raise SessionError(f"calibration file is missing: {p}")
    if units not in (None, "mm", "m"):
        raise ValueError(f"units must be 'mm' or 'm', got {units!r}")
    keys = _Keys(p)
    if extrinsics is not None:
        e = Path(extrinsics)
        if not e.is_file():
            raise SessionError(f"extrinsics file is missing: {e}")
        for k, v in _Keys(e).values.items():
            keys.values.setdefault(k, v)
    notes: list[str] = []
    if keys.has("camera2_matrix"):
        form, k1, d1, k2, d2, rk, tk = ("fringescan", "camera_matrix", "camera_distortion",
                                        "camera2_matrix", "camera2_distortion", "R2", "T2")
    elif keys.has("M1") and keys.has("M2"):
        form, k1, d1, k2, d2, rk, tk = "opencv-stereo", "M1", "D1", "M2", "D2", "R", "T"
        if not (keys.has("R") and keys.has("T")):
            raise SessionError(f"{p.name} has the intrinsics M1 D1 M2 D2 but no extrinsics R, T "
                               "(OpenCV's stereo sample writes them to extrinsics.yml: give it "
                               "as extrinsics=, or merge the two files)")
    elif keys.has("projector_matrix") or keys.has("M4") or keys.has("proj_int"):
        raise SessionError(f"{p.name} is a camera-projector calibration (one camera): a "
                           "two-camera session needs camera2_matrix ... R2 T2 or OpenCV's "
                           "stereo M1 D1 M2 D2 R T of the two cameras")
    else:
        found = ", ".join(sorted(keys.values)[:12]) or "none"
        raise SessionError(f"{p.name} is not a two-camera calibration (keys found: {found}); "
                           "accepted: fringescan (camera_matrix ... camera2_matrix "
                           "camera2_distortion camera2_size R2 T2) or OpenCV stereo "
                           "(M1 D1 M2 D2 R T)")
    K1, D1 = _matrix(keys, k1, "camera 1 matrix"), _distortion(keys, d1)
    K2, D2 = _matrix(keys, k2, "camera 2 matrix"), _distortion(keys, d2)
    R, _ = _rotation(keys, (rk,))
    T = keys.array(tk, "translation camera 1 -> camera 2").ravel()
    if T.size != 3:
        raise SessionError(f"{p.name}: '{tk}' has {T.size} values, expected 3 (a translation)")
    scale = 1000.0 if units == "m" else 1.0
    T = T * scale
    norm = float(np.linalg.norm(T))
    if norm == 0:
        raise SessionError(f"{p.name}: '{tk}' is zero: both cameras would sit at one point and "
                           "nothing can be triangulated; the extrinsics were never calibrated")
    if units is None and norm < MIN_BASELINE_MM:
        raise SessionError(
            f"{p.name}: '{tk}' has a baseline of {norm:.4g}, which in millimetres is too short "
            "for a two-camera rig: it is almost surely in metres. Convert it with --units m (or "
            f"say --units mm if {norm:.4g} mm is right)")
    s1, s2 = _two_camera_sizes(keys, camera_size, camera2_size, notes)
    projector = None
    if form == "fringescan" and keys.has("projector_matrix"):
        Rp, _ = _rotation(keys, ("R",))
        Tp = keys.array("T", "translation camera 1 -> projector").ravel() * scale
        ps = _size(keys, _PROJECTOR_SIZE_KEYS, "projector_width", "projector_height", None,
                   "projector", "--projector", notes)
        projector = PinholeModel(K=_matrix(keys, "projector_matrix", "projector matrix"),
                                 dist=_distortion(keys, "projector_distortion"), size=ps,
                                 R=Rp, t=Tp)
    try:
        cam1 = PinholeModel(K=K1, dist=D1, size=s1)
        cam2 = PinholeModel(K=K2, dist=D2, size=s2, R=R, t=T)
    except ValueError as exc:
        raise SessionError(f"{p.name}: {exc}") from None
    rms = {}
    for k in ("camera", "camera2", "projector", "stereo", "camera_stereo"):
        if keys.has(f"rms_{k}"):
            rms[k] = float(keys.array(f"rms_{k}").ravel()[0])
    src = keys.values.get("source")
    source = str(src) if form == "fringescan" and isinstance(src, str) else (
        f"imported from {p.name} ({form}, two cameras)")
    return TwoCameraCalibration(cam1, cam2, projector, rms, source)


def write_two_camera_calibration(path: str | os.PathLike, cal: TwoCameraCalibration) -> None:
    """Write a two-camera calibration (atomically) as OpenCV FileStorage YAML.

    Camera 1 and the projector (when calibrated) under the camera-projector
    keys of :func:`~fringescan.processing.session.save_calibration`, so the file
    also reads as camera 1 + projector; camera 2 under ``camera2_matrix``,
    ``camera2_distortion``, ``camera2_size``, ``R2``, ``T2``
    (``X_2 = R2 X_1 + T2``, mm); ``rms_*``, ``source``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> c1 = PinholeModel.from_fov((640, 480), 800.0)
    >>> c2 = PinholeModel.from_fov((640, 480), 800.0, t=np.array([-150.0, 0, 0]))
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "two.yml"
    >>> write_two_camera_calibration(p, TwoCameraCalibration(c1, c2, source="doc"))
    >>> read_two_camera_calibration(p).camera2.t.tolist(), is_two_camera_calibration(p)
    ([-150.0, 0.0, 0.0], True)
    """
    import datetime as _dt
    import tempfile

    import cv2

    from fringescan.processing.session import _software_version

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.stem + ".", suffix=".yml", dir=path.parent)
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        c1, c2, prj = cal.camera1, cal.camera2, cal.projector
        fs.write("camera_matrix", c1.K)
        fs.write("camera_distortion", c1.dist.reshape(1, 5))
        fs.write("camera_size", np.array(c1.size, dtype=np.int32).reshape(1, 2))
        fs.write("camera2_matrix", c2.K)
        fs.write("camera2_distortion", c2.dist.reshape(1, 5))
        fs.write("camera2_size", np.array(c2.size, dtype=np.int32).reshape(1, 2))
        fs.write("R2", c2.R)
        fs.write("T2", c2.t.reshape(3, 1))
        if prj is not None:
            fs.write("projector_matrix", prj.K)
            fs.write("projector_distortion", prj.dist.reshape(1, 5))
            fs.write("projector_size", np.array(prj.size, dtype=np.int32).reshape(1, 2))
            fs.write("R", prj.R)
            fs.write("T", prj.t.reshape(3, 1))
        for k, v in cal.rms.items():
            fs.write(f"rms_{k}", float(v))
        fs.write("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        fs.write("software_version", _software_version())
        fs.write("source", cal.source or "unspecified")
        fs.release()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
