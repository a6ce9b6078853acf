"""The session folder: raw frames, manifest, calibration and results on disk.

This module is the only place in ``processing/`` that touches files (the
"pipelines on disk" layer): the algorithms stay pure functions. A session is a
folder a person can inspect with ordinary tools::

    session/
      session.json            versioned manifest (rig, protocol, every frame)
      calibration.yml         OpenCV FileStorage (cv2.FileStorage reads it)
      view_000/frames/0000_white.png ...   16-bit PNG frames
      view_000/results/points.ply           results beside the raw frames
      reference/frames/...                  optional reference-plane view

Frames are written atomically (a temporary file renamed into place), so a
capture killed half-way leaves every finished frame readable; the manifest lists
the planned frames up front, and :meth:`Session.missing_frames` says exactly
what is absent.

Views, passes and priors (the manifest keys registration reads, all optional):

- ``angle_deg``: the turntable angle of a view, degrees; ``null`` or absent
  for a view off the turntable.
- ``pass``: the turntable pass the view belongs to (0, 1, ...; default 0). A
  pass is one way the object stood on the table (upright, tilted, turned
  over): the angles relate the views of one pass only; passes are joined by
  global registration. Each pass uses the calibration's turntable axis unless
  ``passes`` says otherwise: ``"passes": [{"pass": 1, "axis_point": [x, y,
  z], "axis_direction": [x, y, z]}, {"pass": 2, "axis": null}]`` (mm, camera
  frame; ``"axis": null``: no axis, the pass's views are placed globally).
- ``pose``: a 4 x 4 rigid transform (mm) from the view's frame to the object
  frame; views with poses are related by them (it wins over ``angle_deg``).
- A view with none of these is placed by global registration alone.

A session of point clouds from another scanner needs no frames and no
calibration: each view gives ``"cloud": "scans/a.ply"`` (relative to the
session folder; PLY, PCD, XYZ or PTS as Open3D reads them), optionally
``"cloud_units"`` (``"mm"``, ``"cm"``, ``"m"``, ``"in"``; default mm) and
``"sensor_origin": [x, y, z]`` (the scanner's position in the cloud's frame,
mm). A cloud without normals needs ``sensor_origin`` (the normals are
estimated and turned towards it) and is refused without it; ``camera`` may
then be left out and ``"calibration": null``::

    {"format": "fringescan-session", "version": 1, "calibration": null,
     "views": [{"index": 0, "cloud": "bun000.ply", "cloud_units": "m",
                "sensor_origin": [0, 0, 1000]},
               {"index": 1, "cloud": "chin.ply", "cloud_units": "m",
                "sensor_origin": [0, 0, 1000], "pass": 1}]}
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fringescan.processing.camera import PinholeModel

FORMAT_NAME = "fringescan-session"
FORMAT_VERSION = 1
MANIFEST = "session.json"
#: Length units a point-cloud view's file may be in (``cloud_units``), as factors to mm.
CLOUD_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
CALIBRATION = "calibration.yml"
FRAME_KINDS = ("fringe", "gray", "white", "black")
#: What the manifest records of how each frame was captured (the capture loop's metadata).
FRAME_METADATA = ("exposure_ms", "timestamp", "presented_at", "device_timestamp", "frame_id",
                  "retries", "saturated")


class SessionError(ValueError):
    """A session folder that is missing, malformed or incomplete."""


def _software_version() -> str:
    try:
        from fringescan import __version__

        return __version__
    except Exception:  # pragma: no cover - only when imported outside the package
        return "unknown"


# --------------------------------------------------------------------------- atomic I/O
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    Either the old file (or none) or the complete new one exists afterwards;
    a crash never leaves a truncated file under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise OSError(exc.errno, f"no space left on the disk ({os.strerror(exc.errno)}) "
                                     f"while writing {path}: nothing "
                                     "was half-written (the previous file, if any, is intact); "
                                     f"free space where {path.parent} lives and run the "
                                     "command again") from exc
        if isinstance(exc, OSError) and exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise OSError(exc.errno, f"cannot write {path} ({os.strerror(exc.errno)}): make the "
                                     "folder writable or choose another output") from exc
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a 8/16-bit PNG or a float32 TIFF atomically (format from the suffix)."""
    import cv2

    path = Path(path)
    image = np.asarray(image)
    suffix = path.suffix.lower()
    if suffix == ".png" and image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG frames must be uint8 or uint16, got {image.dtype}")
    if suffix in (".tif", ".tiff") and image.dtype == np.float64:
        image = image.astype(np.float32)
    ok, buf = cv2.imencode(suffix, image)
    if not ok:
        raise OSError(f"could not encode {path.name} as {suffix}")
    atomic_write_bytes(path, buf.tobytes())


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read a frame unchanged (8/16-bit stays integer, TIFF float stays float).

    Raises
    ------
    SessionError
        If the file is missing or is not a readable image.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise SessionError(f"frame file is missing: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError(f"not a readable image (truncated or wrong format?): {path}")
    if img.ndim == 3:  # colour capture from other hardware: use luminance
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


# --------------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    """Camera and projector models of a rig, plus the turntable axis if known.

    The projector's ``R, t`` are the stereo extrinsics ``X_p = R X_c + T``
    (``cv2.stereoCalibrate``'s convention). Lengths in mm.
    """

    camera: PinholeModel
    projector: PinholeModel
    turntable_axis_point: np.ndarray | None = None
    turntable_axis_direction: np.ndarray | None = None
    rms: dict = field(default_factory=dict)
    source: str = ""
    #: The projector's measured gray-level response
    #: (:class:`~fringescan.processing.gamma.ProjectorResponse`), None if linear/unknown.
    projector_response: object = None

    def to_dict(self) -> dict:
        d = {"camera": self.camera.to_dict(), "projector": self.projector.to_dict(),
             "rms": dict(self.rms), "source": self.source}
        if self.turntable_axis_point is not None:
            d["turntable_axis_point"] = np.asarray(self.turntable_axis_point).tolist()
            d["turntable_axis_direction"] = np.asarray(self.turntable_axis_direction).tolist()
        return d


def save_calibration(path: str | os.PathLike, calib: Calibration) -> None:
    """Write a calibration as OpenCV FileStorage YAML (readable by ``cv2.FileStorage``).

    Keys: ``camera_matrix``, ``camera_distortion``, ``camera_size`` (w, h),
    ``projector_matrix``, ``projector_distortion``, ``projector_size``, ``R``,
    ``T`` (projector from camera, mm), optional ``turntable_axis_point`` and
    ``turntable_axis_direction``, ``date``, ``software_version``, ``source``.
    """
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.stem + ".", suffix=".yml", dir=path.parent)
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        cam, prj = calib.camera, calib.projector
        fs.write("camera_matrix", cam.K)
        fs.write("camera_distortion", cam.dist.reshape(1, 5))
        fs.write("camera_size", np.array(cam.size, dtype=np.int32).reshape(1, 2))
        fs.write("projector_matrix", prj.K)
        fs.write("projector_distortion", prj.dist.reshape(1, 5))
        fs.write("projector_size", np.array(prj.size, dtype=np.int32).reshape(1, 2))
        fs.write("R", prj.R)
        fs.write("T", prj.t.reshape(3, 1))
        if calib.turntable_axis_point is not None:
            fs.write("turntable_axis_point",
                     np.asarray(calib.turntable_axis_point, dtype=np.float64).reshape(3, 1))
            fs.write("turntable_axis_direction",
                     np.asarray(calib.turntable_axis_direction, dtype=np.float64).reshape(3, 1))
        for k, v in calib.rms.items():
            fs.write(f"rms_{k}", float(v))
        resp = calib.projector_response
        if resp is not None:  # `calibrate gamma`: the shipped graphs linearise with it
            fs.write("projector_gamma", float(resp.gamma))
            fs.write("projector_response_levels",
                     np.asarray(resp.levels, np.float64).reshape(1, -1))
            fs.write("projector_response", np.asarray(resp.response, np.float64).reshape(1, -1))
            fs.write("projector_response_rms", float(resp.rms))
        fs.write("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        fs.write("software_version", _software_version())
        fs.write("source", calib.source or "unspecified")
        fs.release()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def open_filestorage(path: str | os.PathLike):
    """Open an OpenCV FileStorage file for reading, with a clear error if it cannot be.

    Raises
    ------
    SessionError
        The file is missing or is not an OpenCV FileStorage (YAML/XML) file.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise SessionError(f"calibration file is missing: {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        raise SessionError(f"{path} is not an OpenCV FileStorage file") from exc
    if not fs.isOpened():
        raise SessionError(f"{path} is not an OpenCV FileStorage file")
    return fs


def load_calibration(path: str | os.PathLike, *, camera_size: tuple[int, int] | None = None
                     ) -> Calibration:
    """Read a calibration: fringescan's own, or another tool's (OpenCV stereo, SLMaster, ...).

    Every form :func:`fringescan.processing.calibration_io.import_calibration`
    accepts; the projector response (from ``calibrate gamma``) comes along.

    Parameters
    ----------
    path : path-like
        OpenCV FileStorage YAML/XML file, or plain YAML/JSON.
    camera_size : (int, int), optional
        If given, the calibration's camera size must match (frames of another
        size cannot be measured with it).

    Raises
    ------
    SessionError
        Missing file, missing keys (named), wrong shapes, non-finite values, a
        matrix that is no rotation, an improbable baseline, or a size mismatch.
    """
    from fringescan.processing.calibration_io import import_calibration

    imp = import_calibration(path, camera_size=camera_size)
    imp.calibration.projector_response = imp.response
    return imp.calibration


def _dist5(d: np.ndarray | None) -> np.ndarray:
    d = np.zeros(5) if d is None else np.asarray(d, dtype=np.float64).ravel()
    if d.size > 5 and np.any(d[5:]):
        raise SessionError("only the 5-coefficient OpenCV distortion (k1 k2 p1 p2 k3) is supported")
    return np.concatenate([d[:5], np.zeros(max(0, 5 - d.size))])


# --------------------------------------------------------------------------- PLY
def write_ply(path: str | os.PathLike, points: np.ndarray, *, normals: np.ndarray | None = None,
              scalars: dict[str, np.ndarray] | None = None,
              colors: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY point cloud atomically.

    Parameters
    ----------
    points : (M, 3) float
        Coordinates (mm).
    normals : (M, 3) float, optional
        Stored as ``nx ny nz``.
    scalars : dict of (M,) arrays, optional
        Extra float32 vertex properties, e.g. ``intensity``, ``modulation``.
    colors : (M, 3) uint8, optional
        Stored as ``red green blue``.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got {points.shape}")
    m = points.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols: dict[str, np.ndarray] = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64).reshape(m, 3)
        for i, n in enumerate(("nx", "ny", "nz")):
            fields.append((n, "<f4"))
            cols[n] = normals[:, i]
    if colors is not None:
        colors = np.asarray(colors).reshape(m, 3)
        for i, n in enumerate(("red", "green", "blue")):
            fields.append((n, "u1"))
            cols[n] = colors[:, i]
    for name, arr in (scalars or {}).items():
        arr = np.asarray(arr).reshape(-1)
        if arr.size != m:
            raise ValueError(f"scalar '{name}' has {arr.size} values for {m} points")
        fields.append((name, "<f4"))
        cols[name] = arr
    data = np.empty(m, dtype=fields)
    for name, _ in fields:
        data[name] = cols[name]
    type_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0",
              f"comment fringescan {_software_version()} (units: mm)", f"element vertex {m}"]
    header += [f"property {type_names[t]} {n}" for n, t in fields]
    header.append("end_header")
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + data.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a binary little-endian vertex-only PLY written by :func:`write_ply`."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is read here")
    n = 0
    fields = []
    types = {"float": "<f4", "uchar": "u1", "double": "<f8", "int": "<i4"}
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            fields.append((parts[2], types[parts[1]]))
    data = np.frombuffer(raw, dtype=fields, count=n, offset=end + len(b"end_header\n"))
    return {name: np.array(data[name]) for name, _ in fields}


def write_cloud_ply(path: str | os.PathLike, cloud: dict) -> int:
    """Write the valid points of an organised cloud as PLY; returns the point count.

    ``cloud`` holds ``points`` (H, W, 3) mm and optionally ``valid`` (H, W),
    ``normals`` (H, W, 3) and per-pixel scalars ``intensity``, ``modulation``,
    ``uncertainty`` (H, W). A point is written where it and its normal (if
    normals are given) are finite and ``valid`` holds; its pixel goes along as
    ``row`` and ``col`` so the organised cloud can be rebuilt.
    """
    pts = np.asarray(cloud["points"])
    valid = cloud.get("valid")
    valid = np.ones(pts.shape[:2], bool) if valid is None else np.asarray(valid, bool).copy()
    valid &= np.all(np.isfinite(pts), axis=-1)
    normals = cloud.get("normals")
    if normals is not None:
        normals = np.asarray(normals)
        valid &= np.all(np.isfinite(normals), axis=-1)
    scalars = {k: np.asarray(cloud[k])[valid] for k in ("intensity", "modulation",
                                                        "uncertainty")
               if cloud.get(k) is not None}
    rows, cols = np.nonzero(valid)
    scalars["row"], scalars["col"] = rows, cols
    write_ply(path, pts[valid], normals=None if normals is None else normals[valid],
              scalars=scalars)
    return int(valid.sum())


# --------------------------------------------------------------------------- session
@dataclass
class ViewData:
    """All frames of one view, grouped for the phase algorithms."""

    index: int | str
    angle_deg: float
    stacks: dict[tuple[str, float], np.ndarray]
    shifts: dict[tuple[str, float], np.ndarray]
    white: np.ndarray | None
    black: np.ndarray | None
    gray: np.ndarray | None
    gray_axis: str | None
    bit_depth: int
    content_hash: str

    @property
    def periods(self) -> dict[str, list[float]]:
        """Periods per axis, coarse to fine."""
        out: dict[str, list[float]] = {}
        for axis, p in self.stacks:
            out.setdefault(axis, []).append(p)
        return {a: sorted(v, reverse=True) for a, v in out.items()}


def group_frames(specs: list[dict], images: list[np.ndarray], *, index: int | str = 0,
                 angle_deg: float = 0.0, bit_depth: int = 16) -> ViewData:
    """Group a view's frames by kind for the phase algorithms.

    Parameters
    ----------
    specs : list of dict
        One manifest frame entry per image (``kind``, ``axis``, ``period_px``,
        ``shift_rad``, ``bit``, optionally ``file``), in capture order.
    images : list of (H, W) arrays
        The frames, same order.
    index, angle_deg, bit_depth
        Stored in the result (view index, turntable angle in degrees, camera bits).

    Returns
    -------
    ViewData
        Fringe stacks keyed by ``(axis, period_px)`` in capture order with their
        shifts, the Gray-code stack sorted by bit (MSB first), white and black,
        and a content hash of the frames (so caches key on content, not paths).
    """
    if len(specs) != len(images):
        raise ValueError(f"{len(specs)} frame descriptions for {len(images)} images")
    h = hashlib.sha256()
    groups: dict[tuple[str, float], list[tuple[float, np.ndarray]]] = {}
    gray: list[tuple[int, np.ndarray]] = []
    gray_axis = None
    white = black = None
    for f, img in zip(specs, images, strict=True):
        h.update(str(f.get("file", f.get("kind"))).encode())
        h.update(np.ascontiguousarray(img).tobytes())
        imgf = np.asarray(img, dtype=np.float64)
        kind = f["kind"]
        if kind == "fringe":
            key = (f["axis"], float(f["period_px"]))
            groups.setdefault(key, []).append((float(f["shift_rad"]), imgf))
        elif kind == "gray":
            gray.append((int(f["bit"]), imgf))
            gray_axis = f["axis"]
        elif kind == "white":
            white = imgf
        elif kind == "black":
            black = imgf
    stacks = {k: np.stack([im for _, im in g]) for k, g in groups.items()}
    shifts = {k: np.array([s for s, _ in g]) for k, g in groups.items()}
    gray_stack = np.stack([im for _, im in sorted(gray, key=lambda t: t[0])]) if gray else None
    return ViewData(index=index, angle_deg=float(angle_deg), stacks=stacks, shifts=shifts,
                    white=white, black=black, gray=gray_stack, gray_axis=gray_axis,
                    bit_depth=int(bit_depth), content_hash=h.hexdigest())


def _frame_name(i: int, spec: dict) -> str:
    kind = spec["kind"]
    if kind == "fringe":
        p = spec["period_px"]
        ptxt = f"{p:g}".replace(".", "p")
        return f"{i:04d}_fringe_{spec['axis']}_P{ptxt}_s{spec['step']:02d}.png"
    if kind == "gray":
        return f"{i:04d}_gray_{spec['axis']}_b{spec['bit']:02d}.png"
    return f"{i:04d}_{kind}.png"


class Session:
    """A capture session folder (see the module docstring for the layout)."""

    def __init__(self, root: Path, manifest: dict) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self._calibration: Calibration | None = None
        #: What :meth:`repair_status` changed when the session was opened.
        self.repaired: list[str] = []

    # ---------------------------------------------------------------- creation
    @classmethod
    def create(cls, root: str | os.PathLike, *, protocol, calibration: Calibration,
               angles_deg: Iterable[float], camera_bit_depth: int,
               device: dict | None = None, reference: bool = False,
               exist_ok: bool = False) -> Session:
        """Create a new session folder with the full frame plan in its manifest.

        Parameters
        ----------
        protocol : fringescan.processing.patterns.Protocol
            The pattern sequence captured at every view.
        calibration : Calibration
            Written as ``calibration.yml``.
        angles_deg : iterable of float
            Turntable angle of each view (degrees).
        camera_bit_depth : int
            Bit depth of the camera's frames (e.g. 14 stored in 16-bit PNG).
        device : dict, optional
            Description of the device that captured (kind, object, settings).
        reference : bool
            Also plan a reference-plane view (for the reference-plane method).
        """
        root = Path(root)
        if (root / MANIFEST).exists() and not exist_ok:
            raise SessionError(f"{root} already holds a session (use resume or another folder)")
        root.mkdir(parents=True, exist_ok=True)
        frames = [frame_spec_dict(s) for s in protocol.frames()]
        views = []
        for i, a in enumerate(angles_deg):
            folder = f"view_{i:03d}"
            views.append(_view_entry(i, float(a), folder, frames))
        manifest = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "software": {"name": "fringescan", "version": _software_version()},
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "device": device or {},
            "camera": {"width": calibration.camera.width, "height": calibration.camera.height,
                       "bit_depth": int(camera_bit_depth)},
            "projector": {"width": calibration.projector.width,
                          "height": calibration.projector.height,
                          "bit_depth": int(protocol.bit_depth)},
            "calibration": CALIBRATION,
            "protocol": protocol.to_dict(),
            "units": {"length": "mm", "angle": "deg", "exposure": "ms", "period": "projector px"},
            "views": views,
        }
        if reference:
            manifest["reference"] = _view_entry("reference", 0.0, "reference", frames)
        save_calibration(root / CALIBRATION, calibration)
        s = cls(root, manifest)
        s.save_manifest()
        return s

    @classmethod
    def open(cls, root: str | os.PathLike) -> Session:
        """Open an existing session, validating its manifest.

        Raises
        ------
        SessionError
            When the folder or manifest is missing, of another format, of a newer
            version, or lacks required entries (each named in the message).
        """
        root = Path(root)
        mpath = root / MANIFEST
        if not root.is_dir():
            raise SessionError(f"no session folder at {root}")
        if not mpath.is_file():
            raise SessionError(f"{root} has no {MANIFEST}: not a fringescan session")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise SessionError(f"{mpath} is not valid JSON: {exc}") from exc
        validate_manifest(manifest, where=str(mpath))
        s = cls(root, manifest)
        s.repaired = s.repair_status()
        return s

    def repair_status(self) -> list[str]:
        """Make each view's ``status`` say what is on disk; returns what changed.

        A capture killed after a view's last frame but before the manifest was
        saved left the view "missing" for ever; a view whose frames were
        removed by hand stayed "captured". Now a view with every frame on disk is
        at least "captured" ("processed" if its cloud exists), one with a frame
        missing is "missing". :meth:`save_manifest` writes the repair.
        """
        changed = []
        views = list(self.views) + ([self.manifest["reference"]]
                                    if "reference" in self.manifest else [])
        for v in views:
            old = v.get("status", "missing")
            if "cloud" in v:  # a point-cloud view: processed as soon as its file is there
                new = "processed" if self.cloud_path(v["index"]).is_file() else "missing"
                if new != old:
                    v["status"] = new
                    changed.append(f"view {v['index']}: {old} -> {new}")
                continue
            folder = self.root / v["folder"]
            complete = all((folder / f["file"]).is_file() for f in v["frames"])
            if not complete:
                new = "missing"
            elif old == "processed" or (folder / "results" / "points.ply").is_file():
                new = "processed"
            else:
                new = "captured"
            if new != old:
                v["status"] = new
                changed.append(f"view {v['index']}: {old} -> {new}")
        return changed

    def save_manifest(self) -> None:
        """Write the manifest atomically (view states checked against the disk first)."""
        self.repair_status()
        atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1))

    # ---------------------------------------------------------------- accessors
    @property
    def views(self) -> list[dict]:
        return self.manifest["views"]

    @property
    def view_indices(self) -> list[int]:
        return [v["index"] for v in self.views]

    def _view(self, view: int | str) -> dict:
        if view == "reference":
            if "reference" not in self.manifest:
                raise SessionError("this session has no reference-plane view")
            return self.manifest["reference"]
        for v in self.views:
            if v["index"] == view:
                return v
        raise SessionError(f"view {view} is not in this session (views: {self.view_indices})")

    @property
    def camera_bit_depth(self) -> int:
        if "camera" not in self.manifest:
            raise SessionError(f"{self.root} has no camera entry (a session of point clouds): "
                               "it has no frames to check or process; register its clouds "
                               f"with `fringescan stitch {self.root}`")
        return int(self.manifest["camera"]["bit_depth"])

    @property
    def calibration(self) -> Calibration:
        if self._calibration is None:
            cam = self.manifest["camera"]
            if self.manifest.get("calibration", CALIBRATION) is None:
                raise SessionError(f"{self.root} has no calibration (calibration: null): "
                                   "process it with --outputs phase, or add one with "
                                   "`fringescan calibrate import`")
            self._calibration = load_calibration(
                self.root / self.manifest.get("calibration", CALIBRATION),
                camera_size=(int(cam["width"]), int(cam["height"])))
        return self._calibration

    @property
    def protocol(self):
        from fringescan.processing.patterns import Protocol

        if "protocol" not in self.manifest:
            raise SessionError("this session's manifest has no protocol (hand-written frames)")
        return Protocol.from_dict(self.manifest["protocol"])

    def frame_path(self, view: int | str, i: int) -> Path:
        v = self._view(view)
        return self.root / v["folder"] / v["frames"][i]["file"]

    def results_dir(self, view: int | str) -> Path:
        v = self._view(view)
        return self.root / v.get("folder", f"view_{v['index']:03d}") / "results"

    def cloud_path(self, view: int | str) -> Path:
        """The point-cloud file of a view given as a cloud (``"cloud"``, relative to the root).

        Raises
        ------
        SessionError
            If the view has frames instead (its cloud is ``results/points.ply``).
        """
        v = self._view(view)
        if "cloud" not in v:
            raise SessionError(f"view {view} has frames, not a cloud file; its cloud is "
                               f"{self.results_dir(view) / 'points.ply'}")
        return self.root / v["cloud"]

    # ---------------------------------------------------------------- capture
    def frame_done(self, view: int | str, i: int) -> bool:
        """True if frame ``i`` of ``view`` exists under its final name."""
        return self.frame_path(view, i).is_file()

    def write_frame(self, view: int | str, i: int, image: np.ndarray,
                    metadata: dict | None = None) -> Path:
        """Store frame ``i`` of ``view`` atomically; checks size and dtype."""
        cam = self.manifest["camera"]
        image = np.asarray(image)
        if image.shape != (cam["height"], cam["width"]):
            raise SessionError(f"frame {i} of view {view} is {image.shape[1]}x{image.shape[0]}, "
                               f"the session's camera is {cam['width']}x{cam['height']}")
        if image.dtype not in (np.uint8, np.uint16):
            raise SessionError(f"frames are stored as 8/16-bit integers, got {image.dtype}")
        p = self.frame_path(view, i)
        write_image(p, image)
        if metadata:
            self._view(view)["frames"][i].update(
                {k: v for k, v in metadata.items() if k in FRAME_METADATA and v is not None})
        return p

    def mark_view_complete(self, view: int | str) -> None:
        """Record that every frame of ``view`` is captured (and save the manifest)."""
        v = self._view(view)
        missing = self.missing_frames(view)
        if missing:
            raise SessionError(f"view {view} still misses {len(missing)} frames")
        v["status"] = "captured"
        self.save_manifest()

    def discard_view(self, view: int | str) -> int:
        """Remove a view's frames and results so it can be captured again (a rescan).

        The view keeps its place and angle in the manifest; its ``rescans`` count
        goes up and its status becomes ``missing``. Returns the number of frames
        removed.
        """
        v = self._view(view)
        removed = 0
        for f in v["frames"]:
            p = self.root / v["folder"] / f["file"]
            if p.is_file():
                p.unlink()
                removed += 1
        results = self.results_dir(view)
        if results.is_dir():
            for p in results.iterdir():
                if p.is_file():
                    p.unlink()
        v.pop("results", None)
        v["status"] = "missing"
        v["rescans"] = int(v.get("rescans", 0)) + 1
        self.save_manifest()
        return removed

    @property
    def passes(self) -> list[int]:
        """The turntable passes of the views, in order (a view without ``pass`` is pass 0)."""
        return sorted({int(v.get("pass", 0)) for v in self.views})

    def append_pass(self, angles_deg: Iterable[float], *, info: dict | None = None) -> int:
        """Plan a new turntable pass: a ring of views appended to the session; returns its number.

        The new views continue the indices and the ``view_NNN`` folders, carry
        ``"pass": N`` (N = 1 + the largest pass so far) and the session's
        protocol frames; ``passes`` gets an entry ``{"pass": N, **info}`` (e.g.
        ``note``, or ``virtual_tilt_deg`` for the virtual rig's mount). Without
        ``axis_point``/``axis_direction`` or ``"axis": null`` in ``info`` the
        pass uses the calibration's turntable axis (the table stays; only the
        object moved). The manifest is saved; capture the frames as usual.

        Parameters
        ----------
        angles_deg : iterable of float
            Turntable angle of each new view (degrees).
        info : dict, optional
            Extra keys of the pass's ``passes`` entry.

        Raises
        ------
        SessionError
            A session of point clouds (no camera to capture with), no angle or a
            non-finite one, or a pass still missing frames (finish it first,
            with the command in the message).

        Examples
        --------
        >>> import tempfile
        >>> from fringescan.devices.virtual import RigConfig, VirtualRig
        >>> from fringescan.processing.patterns import get_protocol
        >>> rig = VirtualRig("plane", RigConfig(camera_size=(8, 8)))
        >>> calib = Calibration(rig.camera_model(), rig.projector_model())
        >>> s = Session.create(tempfile.mkdtemp(), protocol=get_protocol("demo"),
        ...                    calibration=calib, angles_deg=[], camera_bit_depth=14)
        >>> s.append_pass([0, 120, 240], info={"note": "upright"})
        0
        >>> [(v["index"], v["folder"], v["pass"]) for v in s.views][1:]
        [(1, 'view_001', 0), (2, 'view_002', 0)]
        >>> try:  # nothing captured yet
        ...     s.append_pass([0, 180])
        ... except SessionError as exc:
        ...     print(str(exc).split(": ")[0].split(" is ")[-1])
        not finished (42 frames missing)
        """
        if "camera" not in self.manifest:
            raise SessionError(f"{self.root} is a session of point clouds: there is no camera "
                               "to capture a new pass with; add the pass's clouds as views "
                               "with \"pass\": N in session.json")
        angles = [float(a) for a in angles_deg]
        if not angles:
            raise SessionError("a new pass needs at least one view (--views 1 or more)")
        if not all(math.isfinite(a) for a in angles):
            raise SessionError(f"the angles of a new pass must be finite, got {angles}")
        unfinished = sorted({int(v.get("pass", 0)) for v in self.views
                             if self.missing_frames(v["index"])})
        if unfinished:
            n = sum(len(self.missing_frames(v["index"])) for v in self.views)
            raise SessionError(
                f"pass {unfinished[0]} of {self.root} is not finished ({n} frames missing): "
                f"finish it first with `fringescan scan {self.root} --resume`")
        number = max(self.passes, default=-1) + 1
        frames = [frame_spec_dict(s) for s in self.protocol.frames()]
        start = max(self.view_indices, default=-1) + 1
        used = {v["folder"] for v in self.views}
        for k, a in enumerate(angles):
            index = start + k
            folder = f"view_{index:03d}"
            if folder in used or (self.root / folder).exists():
                raise SessionError(f"{self.root / folder} already exists but is not a view of "
                                   "the manifest: move it away before adding a pass")
            entry = _view_entry(index, a, folder, frames)
            entry["pass"] = number
            self.views.append(entry)
        self.manifest.setdefault("passes", []).append({"pass": number, **dict(info or {})})
        self.save_manifest()
        return number

    def missing_frames(self, view: int | str | None = None) -> list[Path]:
        """Paths of planned frames that are not on disk (all views if ``view`` is None)."""
        views = [self._view(view)] if view is not None else list(self.views)
        if view is None and "reference" in self.manifest:
            views.append(self.manifest["reference"])
        out = []
        for v in views:
            if "cloud" in v:
                if view is None:
                    continue  # a cloud view plans no frames
                raise SessionError(
                    f"view {v['index']} is a point cloud ({v['cloud']}), not fringe frames: "
                    f"there is nothing to process; register the clouds with `fringescan "
                    f"stitch {self.root}`")
            for f in v["frames"]:
                p = self.root / v["folder"] / f["file"]
                if not p.is_file():
                    out.append(p)
        return out

    # ---------------------------------------------------------------- reading
    def load_view(self, view: int | str) -> ViewData:
        """Read and group the frames of one view.

        Raises
        ------
        SessionError
            Naming the missing or unreadable frames, or frames of the wrong size.
        """
        v = self._view(view)
        if len(self.manifest.get("cameras") or []) >= 2:
            raise SessionError(f"view {view} of a two-camera session holds both cameras' frames: "
                               "measure it with `fringescan stereo process` (or read it with "
                               "fringescan.processing.stereo.load_two_camera_view)")
        missing = self.missing_frames(view)
        if missing:
            names = ", ".join(p.name for p in missing[:5])
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            raise SessionError(f"view {view} is incomplete: {len(missing)} frames missing "
                               f"({names}{more}); rescan it or resume the capture")
        cam = self.manifest["camera"]
        shape = (int(cam["height"]), int(cam["width"]))
        return self._decode_view_frames(v, shape)

    def _decode_view_frames(self, v: dict, shape: tuple[int, int]) -> ViewData:
        """Decode a view's frames in parallel straight into their float64 stacks.

        The same grouping as :func:`group_frames` (fringe stacks by ``(axis,
        period_px)`` in capture order, Gray code by bit, white, black), but each
        frame is decoded by a thread (``cv2.imdecode`` releases the GIL) and
        written once into a slot of one preallocated array: no list of frames,
        no ``np.stack`` copy (for the 146 frames of the thesis protocol the
        serial read and the stacking took 15 s of a 25 s view). The content hash
        combines each frame's sha256 (its file name and pixels) in capture order.
        """
        from concurrent.futures import ThreadPoolExecutor

        import cv2

        specs = v["frames"]
        paths = [self.root / v["folder"] / f["file"] for f in specs]
        groups: dict[tuple[str, float], list[int]] = {}
        gray: list[tuple[int, int]] = []
        singles: dict[str, int] = {}
        gray_axis = None
        for i, f in enumerate(specs):
            kind = f["kind"]
            if kind == "fringe":
                groups.setdefault((f["axis"], float(f["period_px"])), []).append(i)
            elif kind == "gray":
                gray.append((int(f["bit"]), i))
                gray_axis = f["axis"]
            elif kind in ("white", "black"):
                singles[kind] = i  # the last one wins, as in group_frames
        order = [i for idx in groups.values() for i in idx]
        order += [i for _, i in sorted(gray)]
        order += list(singles.values())
        slot = {i: k for k, i in enumerate(order)}
        block = _frame_block((len(order),) + shape)
        digests: list[bytes] = [b""] * len(specs)

        def decode(i: int) -> None:
            path = paths[i]
            try:
                data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
            except FileNotFoundError:
                raise SessionError(f"frame file is missing: {path}") from None
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
            if img is None:
                raise SessionError(f"not a readable image (truncated or wrong format?): {path}")
            if img.ndim == 3:  # colour capture from other hardware: use luminance
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            if img.shape != shape:
                raise SessionError(f"{path} is {img.shape[1]}x{img.shape[0]}, "
                                   f"the manifest says {shape[1]}x{shape[0]}")
            h = hashlib.sha256(str(specs[i].get("file", specs[i].get("kind"))).encode())
            h.update(np.ascontiguousarray(img).data)
            digests[i] = h.digest()
            if i in slot:
                block[slot[i]] = img

        workers = max(1, min(8, os.cpu_count() or 1, len(specs)))
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(decode, range(len(specs))))  # re-raises the first failure
        total = hashlib.sha256()
        for d in digests:
            total.update(d)
        pos = 0
        stacks, shifts = {}, {}
        for key, idx in groups.items():
            stacks[key] = block[pos:pos + len(idx)]
            shifts[key] = np.array([float(specs[i]["shift_rad"]) for i in idx])
            pos += len(idx)
        gray_stack = block[pos:pos + len(gray)] if gray else None
        pos += len(gray)
        white = block[slot[singles["white"]]] if "white" in singles else None
        black = block[slot[singles["black"]]] if "black" in singles else None
        return ViewData(index=v["index"], angle_deg=float(v.get("angle_deg") or 0.0),
                        stacks=stacks, shifts=shifts, white=white, black=black,
                        gray=gray_stack, gray_axis=gray_axis,
                        bit_depth=self.camera_bit_depth, content_hash=total.hexdigest())

    # ---------------------------------------------------------------- results
    def write_point_cloud(self, view: int | str, cloud: dict, name: str = "points") -> Path:
        """Write an organised cloud's valid points as ``results/<name>.ply``.

        See :func:`write_cloud_ply` for what ``cloud`` holds.
        """
        path = self.results_dir(view) / f"{name}.ply"
        write_cloud_ply(path, cloud)
        v = self._view(view)
        v.setdefault("results", {})[name] = str(path.relative_to(self.root / v["folder"]))
        v["status"] = "processed"
        self.save_manifest()
        return path

    def write_result_image(self, view: int | str, name: str, image: np.ndarray) -> Path:
        """Write a float map (phase, modulation) as ``results/<name>.tiff`` (float32)."""
        path = self.results_dir(view) / f"{name}.tiff"
        write_image(path, np.asarray(image, dtype=np.float32))
        return path


def frame_spec_dict(spec) -> dict:
    """A :class:`~fringescan.processing.patterns.FrameSpec` as a manifest frame entry."""
    d = {"kind": spec.kind, "axis": spec.axis,
         "period_px": None if spec.period_px is None else float(spec.period_px),
         "step": int(spec.step),
         "shift_rad": None if spec.shift_rad is None else float(spec.shift_rad),
         "bit": None if spec.bit is None else int(spec.bit)}
    return d


def _view_entry(index, angle, folder, frames) -> dict:
    entries = []
    for i, f in enumerate(frames):
        e = dict(f)
        e["file"] = "frames/" + _frame_name(i, f)
        entries.append(e)
    return {"index": index, "angle_deg": angle, "folder": folder, "status": "missing",
            "frames": entries}


def _shown(value: object) -> str:
    """A value as it appears in the JSON file (strings in double quotes)."""
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class _Checker:
    """Collects one ``path: problem`` line per fault of a JSON document."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def add(self, path: str, text: str) -> None:
        self.problems.append(f"{path}: {text}")

    def obj(self, parent: dict, key: str, path: str, *, required: bool) -> dict | None:
        if key not in parent:
            if required:
                self.add(path, "required entry is missing (an object)")
            return None
        v = parent[key]
        if not isinstance(v, dict):
            self.add(path, f"expected an object, got {_shown(v)}")
            return None
        return v

    def integer(self, parent: dict, key: str, path: str, *, required: bool,
                lo: int | None = None, hi: int | None = None) -> int | None:
        if key not in parent:
            if required:
                self.add(path, "required entry is missing (an integer)")
            return None
        v = parent[key]
        if not _is_int(v):
            self.add(path, f"expected an integer, got {_shown(v)}")
            return None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
            self.add(path, f"expected an integer {rng}, got {v}")
            return None
        return v

    def number(self, parent: dict, key: str, path: str, *, required: bool,
               positive: bool = False, unit: str = "") -> float | None:
        if key not in parent or (parent[key] is None and not required):
            if required:
                self.add(path, f"required entry is missing (a number{unit})")
            return None
        v = parent[key]
        if not _is_number(v):
            self.add(path, f"expected a number{unit}, got {_shown(v)}")
            return None
        if not math.isfinite(v):
            self.add(path, f"expected a finite number{unit}, got {_shown(v)}")
            return None
        if positive and v <= 0:
            self.add(path, f"expected a number > 0{unit}, got {_shown(v)}")
            return None
        return float(v)

    def text(self, parent: dict, key: str, path: str, *, required: bool,
             choices: tuple[str, ...] | None = None) -> str | None:
        if key not in parent:
            if required:
                what = f"one of {', '.join(map(_shown, choices))}" if choices else "a string"
                self.add(path, f"required entry is missing ({what})")
            return None
        v = parent[key]
        if choices is not None and v not in choices:
            self.add(path, f"expected one of {', '.join(map(_shown, choices))}, got {_shown(v)}")
            return None
        if not isinstance(v, str) or not v:
            self.add(path, f"expected a non-empty string, got {_shown(v)}")
            return None
        return v


def _check_vector(c: _Checker, v: dict, key: str, path: str, shape: tuple[int, ...],
                  unit: str) -> None:
    """A finite number array of ``shape`` (nested lists), or null, under ``key``."""
    if v.get(key) is None:
        return
    try:
        a = np.asarray(v[key], dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        want = " x ".join(map(str, shape))
        c.add(path, f"expected {want} finite numbers{unit}, got {_shown(v[key])[:60]}")


def _check_pose(c: _Checker, v: dict, path: str) -> None:
    _check_vector(c, v, "pose", path, (4, 4), " (a 4 x 4 rigid transform, mm)")
    if v.get("pose") is None or any(p.startswith(path) for p in c.problems):
        return
    T = np.asarray(v["pose"], dtype=np.float64)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 \
            or not np.allclose(T[3], [0, 0, 0, 1]):
        c.add(path, "expected a rigid transform (rotation rows orthonormal to 1e-6, "
              "determinant +1, last row 0 0 0 1); re-orthonormalise the rotation")


def _check_view(c: _Checker, v: object, path: str, *, reference: bool) -> None:
    if not isinstance(v, dict):
        c.add(path, f"expected an object (a view), got {_shown(v)}")
        return
    if not reference:
        c.integer(v, "index", f"{path}.index", required=True, lo=0)
        c.integer(v, "pass", f"{path}.pass", required=False, lo=0)
        _check_pose(c, v, f"{path}.pose")
    c.number(v, "angle_deg", f"{path}.angle_deg", required=False, unit=" (degrees)")
    if not reference and "cloud" in v:
        # a point cloud from another scanner: no frames, no folder needed
        c.text(v, "cloud", f"{path}.cloud", required=True)
        c.text(v, "cloud_units", f"{path}.cloud_units", required=False,
               choices=tuple(CLOUD_UNITS))
        _check_vector(c, v, "sensor_origin", f"{path}.sensor_origin", (3,),
                      " (the scanner's position in the cloud's frame, mm)")
        if "frames" in v:
            c.add(f"{path}.frames", "a view with a cloud has no frames; remove one of the two")
        return
    c.text(v, "folder", f"{path}.folder", required=True)
    frames = v.get("frames")
    if not isinstance(frames, list) or not frames:
        c.add(f"{path}.frames", "expected a non-empty list of frames, got "
              + ("nothing" if frames is None else _shown(frames)))
        return
    for i, f in enumerate(frames):
        fp = f"{path}.frames[{i}]"
        if not isinstance(f, dict):
            c.add(fp, f"expected an object (a frame), got {_shown(f)}")
            continue
        kind = c.text(f, "kind", f"{fp}.kind", required=True, choices=FRAME_KINDS)
        c.text(f, "file", f"{fp}.file", required=True)
        if kind == "fringe":
            c.text(f, "axis", f"{fp}.axis", required=True, choices=("x", "y"))
            c.number(f, "period_px", f"{fp}.period_px", required=True, positive=True,
                     unit=" (projector px)")
            c.number(f, "shift_rad", f"{fp}.shift_rad", required=True, unit=" (radians)")
        elif kind == "gray":
            c.integer(f, "bit", f"{fp}.bit", required=True, lo=0)
            c.text(f, "axis", f"{fp}.axis", required=True, choices=("x", "y"))


def validate_manifest(m: dict, where: str = "manifest") -> None:
    """Check a manifest (written by fringescan or by hand) against the session schema.

    The schema: ``format`` and ``version``; ``camera`` with positive integer
    ``width``, ``height`` and ``bit_depth`` (1..16) and optional positive
    ``full_well_e`` and ``read_noise_e`` (electrons; they give the expected
    noise of the phase-fit residual); optional ``projector`` with positive
    integer ``width``/``height``; ``calibration`` a file name or ``null`` (no
    calibration: phase outputs only); ``views`` a non-empty list of views with
    unique integer ``index``, unique ``folder``, optional finite ``angle_deg``
    (or null), optional ``pass`` (integer >= 0) and ``pose`` (4 x 4 rigid,
    mm), and ``frames`` (``kind``, ``file``; fringe frames ``axis``,
    ``period_px`` > 0, ``shift_rad``; Gray frames ``bit``) or, for a view
    from another scanner, ``cloud`` (a file) with optional ``cloud_units``
    and ``sensor_origin`` (3 numbers, mm) instead of frames and folder
    (``camera`` is optional when every view is a cloud); optional
    ``reference`` view; optional ``passes`` (``pass`` with ``axis_point``
    and ``axis_direction``, or ``"axis": null``). See the module docstring.

    Parameters
    ----------
    m : dict
        The parsed manifest.
    where : str
        The file name that starts every line of the message.

    Raises
    ------
    SessionError
        With one line per problem, ``WHERE: PATH: problem``, e.g.
        ``session.json: views[1].frames[3].shift_rad: expected a number
        (radians), got "0.5"``.

    Examples
    --------
    >>> validate_manifest({"format": FORMAT_NAME, "version": 1,
    ...     "camera": {"width": 64, "height": 48, "bit_depth": 8},
    ...     "views": [{"index": 0, "folder": "v", "frames": [
    ...         {"kind": "white", "file": "w.png"}]}]})
    >>> two = [{"index": 0, "folder": f, "frames": [{"kind": "white", "file": "w.png"}]}
    ...        for f in ("v", "w")]
    >>> try:
    ...     validate_manifest({"format": FORMAT_NAME, "version": 1, "views": two,
    ...                        "camera": {"width": 64, "height": 48, "bit_depth": 8}},
    ...                       where="session.json")
    ... except SessionError as exc:
    ...     print(exc)
    session.json: views[1].index: 0 is also the index of views[0]; give every view its own index
    """
    c = _Checker()
    if not isinstance(m, dict):
        raise SessionError(f"{where}: expected a JSON object at the top, got {_shown(m)[:40]}")
    if m.get("format") != FORMAT_NAME:
        c.add("format", f"'format' must be {_shown(FORMAT_NAME)}, got {_shown(m.get('format'))}")
    ver = c.integer(m, "version", "version", required=True, lo=1)
    if ver is not None and ver > FORMAT_VERSION:
        c.add("version", f"version {ver} is newer than this fringescan reads "
              f"({FORMAT_VERSION}); update fringescan")
    all_clouds = isinstance(m.get("views"), list) and bool(m["views"]) and all(
        isinstance(v, dict) and "cloud" in v for v in m["views"])
    cam = c.obj(m, "camera", "camera", required=not all_clouds)
    if cam is not None:
        for k in ("width", "height"):
            c.integer(cam, k, f"camera.{k}", required=True, lo=1)
        c.integer(cam, "bit_depth", "camera.bit_depth", required=True, lo=1, hi=16)
        for k in ("full_well_e", "read_noise_e"):
            c.number(cam, k, f"camera.{k}", required=False, positive=k == "full_well_e",
                     unit=" (electrons)")
    prj = c.obj(m, "projector", "projector", required=False)
    if prj is not None:
        for k in ("width", "height"):
            c.integer(prj, k, f"projector.{k}", required=False, lo=1)
    cal = m.get("calibration", CALIBRATION)
    if cal is not None and (not isinstance(cal, str) or not cal):
        c.add("calibration", f"expected a file name or null (no calibration), got {_shown(cal)}")
    views = m.get("views")
    if not isinstance(views, list) or not views:
        c.add("views", "expected a non-empty list of views, got "
              + ("nothing" if views is None else _shown(views)[:40]))
        views = []
    seen_index: dict[int, int] = {}
    seen_folder: dict[str, int] = {}
    for i, v in enumerate(views):
        _check_view(c, v, f"views[{i}]", reference=False)
        if not isinstance(v, dict):
            continue
        idx = v.get("index")
        if _is_int(idx):
            if idx in seen_index:
                c.add(f"views[{i}].index", f"{idx} is also the index of views[{seen_index[idx]}]; "
                      "give every view its own index")
            else:
                seen_index[idx] = i
        folder = v.get("folder")
        if isinstance(folder, str):
            if folder in seen_folder:
                c.add(f"views[{i}].folder", f"{_shown(folder)} is also the folder of "
                      f"views[{seen_folder[folder]}]; give every view its own folder")
            else:
                seen_folder[folder] = i
    if "reference" in m:
        _check_view(c, m["reference"], "reference", reference=True)
    passes = m.get("passes")
    if passes is not None:
        if not isinstance(passes, list):
            c.add("passes", f"expected a list of passes, got {_shown(passes)[:40]}")
            passes = []
        for i, p in enumerate(passes):
            pp = f"passes[{i}]"
            if not isinstance(p, dict):
                c.add(pp, f"expected an object (a pass), got {_shown(p)[:40]}")
                continue
            c.integer(p, "pass", f"{pp}.pass", required=True, lo=0)
            if "axis" in p and p["axis"] is not None:
                c.add(f"{pp}.axis", f"expected null (no turntable axis: the pass's views are "
                      f"placed by global registration), got {_shown(p['axis'])[:40]}; give "
                      "an axis as axis_point and axis_direction")
            _check_vector(c, p, "axis_point", f"{pp}.axis_point", (3,), " (mm)")
            _check_vector(c, p, "axis_direction", f"{pp}.axis_direction", (3,), "")
            if (p.get("axis_point") is None) != (p.get("axis_direction") is None):
                c.add(pp, "give both axis_point and axis_direction, or neither")
    if c.problems:
        raise SessionError("\n".join(f"{where}: {p}" for p in c.problems))


def _frame_block(shape: tuple[int, ...]) -> np.ndarray:
    """A float64 array for a view's frames on plain 4 KiB pages (anonymous ``mmap``).

    numpy asks for transparent huge pages on large arrays; for a fresh 1.5 GB
    block on a busy machine the kernel then compacts memory on first touch:
    measured 30 ms CPU per 1.3 MP frame written, against 4.4 ms on plain pages
    (and 2.2 ms for huge pages that happen to be free). The decode writes each
    page once, so the predictable cost wins. Freed with the last array using it.
    """
    import mmap

    nbytes = int(np.prod(shape)) * 8
    if nbytes == 0:
        return np.empty(shape, dtype=np.float64)
    buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    return np.frombuffer(buf, dtype=np.float64).reshape(shape)
