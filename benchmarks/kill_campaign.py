"""A randomised kill campaign (issue 11): SIGKILL scan, process, stitch, mesh and export at
random moments and check that every file of the session is the old one or a complete new one.

Not a test (``tests/test_kill_campaign.py`` runs a short, seeded campaign through
:func:`run_campaign`); run ``python benchmarks/kill_campaign.py [--chains 4] [--kills 5]
[--seed 0]`` for the longer one, which prints a table.

How it works. A small session (the virtual rig, a binned 320x256 camera, the sphere, two
views, the demo protocol) is first taken through the whole chain uninterrupted: the
reference. Then each *chain* takes a new session through the same commands; each command is
started as a subprocess (``python -m fringescan ...``) and SIGKILLed at a seeded random moment
within its reference duration, ``--kills`` times in a row (each start after a kill is the
rerun of the previous one: ``scan --resume`` once the manifest exists, the others as they
are), then run to completion. Odd chains first write an *old* model with other parameters
(process ``--set clean.max_angle_deg=60``, stitch ``--voxel-mm 1.5``, mesh ``--depth 5``,
the exports of that mesh), so the killed commands replace files that differ from the new ones.

After every kill each file is checked against the state before the kill and the reference:

- a raw frame is absent, unchanged, or byte-identical to the reference frame (the virtual
  rig's per-frame noise seeds make frames deterministic);
- a cloud parses completely (header + exactly ``n`` records) and is the previous version or
  byte-identical to the reference (processing is deterministic);
- ``session.json`` parses and validates, ``calibration.yml`` loads;
- in a copy of the session, after ``recover(model/)`` (what a reader does): mesh.ply is a
  complete PLY that ``mesh.json`` describes (``check_model``), registration.json parses with
  one pose a view, every export matches its sidecar's sha256 (and its companions theirs);
- no file is a strict prefix of its old or reference version, and no file vanished.

Hidden leftovers (atomic-write ``.tmp`` files, staged ``.txn`` parts, journals, the dead
writer's lock) are counted; in the copy ``recover`` and ``remove_stray_temporaries`` must
remove all but the lock. At the end of each chain the session is compared with the
reference: frames and clouds byte for byte, view status in the manifest, poses and mesh
within the tolerances below (registration is not bit-deterministic: Open3D's multithreaded
reductions sum in a varying order).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The virtual rig binned 4x (320x256 px; focal length scaled with it), 8-bit projector
#: (the demo protocol's depth): a two-view session takes about 2.5 s to capture here.
RIG_CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}
STEPS = ("scan", "process", "stitch", "mesh", "export-stl", "export-ply", "export-obj")
#: Another version of each model file, so a killed command has an old file to replace.
OLD_ARGS = {"process": ["--set", "clean.max_angle_deg=60"], "stitch": ["--voxel-mm", "1.5"],
            "mesh": ["--depth", "5"]}
#: Poses of two uninterrupted runs differ by ~3e-11 mm (summation order of threaded
#: reductions, ~1e-13 relative); any change of input or parameter moves them by > 1e-3 mm
#: (--voxel-mm 1.5 does), so 1e-6 mm / 1e-9 of a rotation entry tells the two apart.
POSE_TOL = 1e-6
#: Mesh vertices are stored as float32 and Poisson is not bit-deterministic (meshing the same
#: registration twice moves vertices by 1-2 float32 ulps: 1.2e-4 mm at z ~ 1100 mm); 4 ulps of
#: the largest coordinate (see :func:`mesh_tolerance`) is still 1/3000 of the 1.7 mm octree
#: cell at depth 6 that any real change of the input would move a vertex by.
MESH_TOL_ULPS = 4
HIDDEN_KINDS = (("lock", ".fringescan.lock"), ("journal", ".fringescan-txn."),
                ("staged", ".txn"), ("tmp", ".tmp"))


# --------------------------------------------------------------------------- files
def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def snapshot(root: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``root`` (hidden ones too)."""
    if not root.is_dir():
        return {}
    return {p.relative_to(root).as_posix(): sha(p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file()}


def is_hidden(rel: str) -> bool:
    return any(part.startswith(".") for part in rel.split("/"))


def hidden_kind(rel: str) -> str:
    name = rel.rsplit("/", 1)[-1]
    for kind, mark in HIDDEN_KINDS:
        if mark in name:
            return kind
    return "other"


def parse_ply(raw: bytes) -> dict[str, np.ndarray]:
    """Parse a binary little-endian PLY (vertices; faces as ``list uchar int``) exactly.

    Raises ValueError unless the file holds exactly the records its header announces
    (a truncated or over-long file is refused).
    """
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError("no PLY header")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError("not binary little-endian")
    types = {"float": "<f4", "uchar": "u1", "double": "<f8", "int": "<i4"}
    elements: list[list] = []
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            elements.append([parts[1], int(parts[2]), []])
        elif parts[:1] == ["property"]:
            if parts[1] == "list":
                if parts[2:4] != ["uchar", "int"]:
                    raise ValueError(f"unsupported list property {line!r}")
                elements[-1][2] += [("n", "u1"), ("i", "<i4", 3)]  # triangles only
            else:
                elements[-1][2].append((parts[2], types[parts[1]]))
    out: dict[str, np.ndarray] = {}
    offset = end + len(b"end_header\n")
    for name, count, fields in elements:
        dt = np.dtype(fields)
        if offset + count * dt.itemsize > len(raw):
            raise ValueError(f"truncated: {name} needs {count * dt.itemsize} bytes, "
                             f"{len(raw) - offset} left")
        out[name] = np.frombuffer(raw, dtype=dt, count=count, offset=offset)
        offset += count * dt.itemsize
    if offset != len(raw):
        raise ValueError(f"{len(raw) - offset} bytes after the last element")
    if "face" in out and np.any(out["face"]["n"] != 3):
        raise ValueError("a face is not a triangle")
    return out


def mesh_arrays(raw: bytes) -> tuple[np.ndarray, np.ndarray]:
    d = parse_ply(raw)
    v = d["vertex"]
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64), d["face"]["i"]


def mesh_distance(a: bytes, b: bytes) -> float:
    """Largest distance (mm) from a vertex of one mesh to the nearest vertex of the other."""
    from scipy.spatial import cKDTree

    va, fa = mesh_arrays(a)
    vb, fb = mesh_arrays(b)
    if va.shape == vb.shape and np.array_equal(fa, fb):
        return float(np.max(np.linalg.norm(va - vb, axis=1))) if len(va) else 0.0
    return float(max(cKDTree(vb).query(va)[0].max(), cKDTree(va).query(vb)[0].max()))


def mesh_tolerance(raw: bytes) -> float:
    """``MESH_TOL_ULPS`` float32 ulps at the mesh's largest coordinate (mm).

    Examples
    --------
    >>> float(np.spacing(np.float32(1098.0)))  # one ulp at the sphere's far side
    0.0001220703125
    """
    v, _ = mesh_arrays(raw)
    return MESH_TOL_ULPS * float(np.spacing(np.float32(np.abs(v).max()))) if len(v) else 0.0


def mesh_matches(a: bytes, b: bytes) -> tuple[bool, float, float]:
    """Whether mesh ``a`` is mesh ``b`` up to Poisson's run-to-run noise; ``(ok, max mm,
    share of vertices moved beyond the ulps tolerance)``.

    Poisson on this machine is not bit-deterministic: vertices move by 1-2 float32 ulps
    between runs, and where the implicit function is nearly flat along an octree edge an
    iso-vertex can slide along that edge (0.358 mm, one vertex, seen twice in campaigns
    whose poses differed by 7e-11 from summation order). So: every vertex within
    :func:`mesh_tolerance`, or at most 0.1 % of them moved and none by more than half an
    octree cell (depth 6: 1.1 x extent / 64); any real change of the input moves many.
    """
    va, fa = mesh_arrays(a)
    vb, fb = mesh_arrays(b)
    tol = mesh_tolerance(b)
    if va.shape == vb.shape and np.array_equal(fa, fb):
        d = np.linalg.norm(va - vb, axis=1)
    else:
        from scipy.spatial import cKDTree

        d = np.concatenate([cKDTree(vb).query(va)[0], cKDTree(va).query(vb)[0]])
    if not len(d):
        return True, 0.0, 0.0
    moved = float(np.mean(d > tol))
    half_cell = 0.5 * 1.1 * float(np.ptp(vb, axis=0).max()) / 2 ** 6 if len(vb) else 0.0
    ok = bool(d.max() <= tol or (moved <= 1e-3 and d.max() <= half_cell))
    return ok, float(d.max()), moved


def pose_difference(a: dict, b: dict) -> float:
    """Largest entry of the difference of two registrations' 4x4 poses (mm / unitless)."""
    pa, pb = np.asarray(a["poses"], float), np.asarray(b["poses"], float)
    if pa.shape != pb.shape:
        return float("inf")
    return float(np.max(np.abs(pa - pb))) if pa.size else 0.0


def without_date(text: bytes) -> bytes:
    return b"\n".join(line for line in text.splitlines() if not line.startswith(b"date:"))


# --------------------------------------------------------------------------- commands
def argv_for(step: str, session: Path, rig: Path, old: bool = False) -> list[str]:
    """The ``fringescan`` arguments of ``step`` (``old``: the other parameters)."""
    s = str(session)
    if step == "scan":
        if (session / "session.json").is_file():
            return ["scan", s, "--resume", "--quiet"]
        return ["scan", s, "--rig", str(rig), "--views", "2", "--step-deg", "30",
                "--protocol", "demo", "--quiet"]
    if step == "process":
        return ["process", s, "--quiet"] + (OLD_ARGS["process"] if old else [])
    if step == "stitch":
        return ["stitch", s, "--quiet"] + (OLD_ARGS["stitch"] if old else [])
    if step == "mesh":
        # two views of a sphere cover under half of it: a deliberately partial model
        return ["mesh", s, "--max-filled-share", "1"] + (OLD_ARGS["mesh"] if old
                                                          else ["--depth", "6"])
    return ["export", s, "--format", step.split("-", 1)[1]]


def start(argv: list[str], log: Path) -> subprocess.Popen:
    # Its own process group, so the kill reaches anything it might spawn.
    with open(log, "wb") as err:  # the child holds its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", "fringescan", *argv],
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)


def run_to_end(argv: list[str], log: Path) -> tuple[int, float]:
    t0 = time.perf_counter()
    p = start(argv, log)
    rc = p.wait()
    return rc, time.perf_counter() - t0


def last_line(log: Path) -> str:
    lines = [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
    return lines[-1] if lines else ""


# --------------------------------------------------------------------------- checks
@dataclass
class Reference:
    root: Path
    files: dict[str, bytes]
    durations: dict[str, float]

    def get(self, rel: str) -> bytes | None:
        return self.files.get(rel)


def _prefix_of(data: bytes, *versions: bytes | None) -> bool:
    return any(v is not None and len(data) < len(v) and v.startswith(data) for v in versions)


def check_session(root: Path, before: dict[str, bytes], ref: Reference) -> dict:
    """Check every file of ``root`` after a kill (see the module docstring).

    ``before`` holds the bytes of every file before the command started. Returns
    ``files`` (checked), ``torn`` (one "file: what is wrong" line each), ``differs``
    (complete new model files farther from the reference than the tolerance), ``changed``,
    ``hidden`` (kind -> count), ``repaired`` (parts ``recover`` rolled forward in the
    copy), ``torn_before_recover`` (pairs a reader that skips ``recover`` would see torn)
    and ``strays_left`` (hidden files other than the lock after recover + cleaning).
    """
    from fringescan.processing.locking import remove_stray_temporaries
    from fringescan.processing.model import check_model
    from fringescan.processing.session import Session, load_calibration
    from fringescan.processing.transaction import recover

    torn: list[str] = []
    now = {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()} \
        if root.is_dir() else {}
    hidden: dict[str, int] = {}
    for rel in now:
        if is_hidden(rel):
            hidden[hidden_kind(rel)] = hidden.get(hidden_kind(rel), 0) + 1
    for rel in before:
        if not is_hidden(rel) and rel not in now:
            torn.append(f"{rel}: lost (present before the command, absent after the kill)")
    changed = 0
    data = {rel: p.read_bytes() for rel, p in now.items() if not is_hidden(rel)}
    for rel, raw in data.items():
        if before.get(rel) == raw:
            continue
        changed += 1
        want = ref.get(rel)
        if _prefix_of(raw, want, before.get(rel)):
            torn.append(f"{rel}: a truncated prefix ({len(raw)} bytes)")
            continue
        if "/frames/" in rel or "/results/" in rel:
            if rel.endswith(".ply"):
                try:
                    parse_ply(raw)
                except ValueError as exc:
                    torn.append(f"{rel}: incomplete PLY ({exc})")
                    continue
            if raw != want:
                torn.append(f"{rel}: neither the old file nor the reference "
                            f"({len(raw)} bytes, reference {len(want or b'')})")
        elif rel == "session.json":
            try:
                Session.open(root)
            except ValueError as exc:
                torn.append(f"session.json: {exc}")
        elif rel == "calibration.yml":
            if want is None or without_date(raw) != without_date(want):
                torn.append("calibration.yml: differs from the reference beyond its date")
    if "calibration.yml" in data and (root / "session.json").is_file():
        try:
            load_calibration(root / "calibration.yml")
        except Exception as exc:  # any failure to read it is what we are looking for
            torn.append(f"calibration.yml: does not load ({exc})")

    # A reader recovers model/ first: check what it sees, in a copy (the session is left
    # as the kill left it for the rerun).
    torn_before = _model_consistency(root, data)
    with tempfile.TemporaryDirectory(prefix="kc-check-") as tmp:
        copy = Path(tmp) / "s"
        shutil.copytree(root, copy) if root.is_dir() else copy.mkdir()
        repaired = recover(copy / "model")
        remove_stray_temporaries(copy)
        strays = [p.relative_to(copy).as_posix() for p in copy.rglob(".*")
                  if p.is_file() and p.name != ".fringescan.lock"]
        try:
            check_model(copy)
        except ValueError as exc:
            torn.append(f"model/mesh.json: {exc}")
        cdata = {p.relative_to(copy).as_posix(): p.read_bytes() for p in copy.rglob("*")
                 if p.is_file() and not is_hidden(p.relative_to(copy).as_posix())}
        torn += _model_consistency(copy, cdata, ref=ref, before=before)
    # A complete new file that is not the reference's is a reproducibility finding, not a tear.
    differs = [t for t in torn if ": new but " in t]
    torn = [t for t in torn if t not in differs]
    return {"files": len(now), "torn": torn, "differs": differs, "changed": changed,
            "hidden": hidden,
            "repaired": len(repaired), "torn_before_recover": len(torn_before),
            "strays_left": strays}


def _model_consistency(root: Path, data: dict[str, bytes], ref: Reference | None = None,
                       before: dict[str, bytes] | None = None) -> list[str]:
    """Problems of the model files: mesh vs mesh.json, exports vs sidecars, registration."""
    out: list[str] = []
    mesh, info = data.get("model/mesh.ply"), data.get("model/mesh.json")
    if mesh is not None:
        try:
            parse_ply(mesh)
        except ValueError as exc:
            out.append(f"model/mesh.ply: incomplete PLY ({exc})")
        else:
            old, want = (before or {}).get("model/mesh.ply"), ref and ref.get("model/mesh.ply")
            if want is not None and mesh != old and not mesh_matches(mesh, want)[0]:
                va, fa = mesh_arrays(mesh)
                vr, fr = mesh_arrays(want)
                out.append(f"model/mesh.ply: new but {mesh_distance(mesh, want):.3g} mm "
                           f"from the reference ({len(va)} vertices, {len(fa)} triangles; "
                           f"reference {len(vr)}, {len(fr)})")
    if (mesh is None) != (info is None):
        out.append("model/mesh.ply and mesh.json: one without the other")
    elif info is not None:
        try:
            want = json.loads(info)["mesh_sha256"]
            if want != sha(mesh):
                out.append("model/mesh.json: describes another mesh.ply")
        except (ValueError, KeyError) as exc:
            out.append(f"model/mesh.json: unreadable ({exc})")
    reg = data.get("model/registration.json")
    if reg is not None:
        try:
            doc = json.loads(reg)
            if len(doc["poses"]) != len(doc["views"]):
                out.append("model/registration.json: poses and views differ in number")
            old = (before or {}).get("model/registration.json")
            if ref is not None and reg != old and ref.get("model/registration.json"):
                d = pose_difference(doc, json.loads(ref.get("model/registration.json")))
                if d > POSE_TOL:
                    out.append(f"model/registration.json: new but {d:.3g} from the reference")
        except (ValueError, KeyError) as exc:
            out.append(f"model/registration.json: unreadable ({exc})")
    for rel, raw in data.items():
        if not (rel.startswith("model/") and rel.endswith(".json")):
            continue
        try:
            doc = json.loads(raw)
        except ValueError as exc:
            out.append(f"{rel}: unreadable ({exc})")
            continue
        if not isinstance(doc, dict) or doc.get("format") != "fringescan-provenance":
            continue
        target = f"model/{doc.get('file')}"
        if target not in data:
            out.append(f"{rel}: its file {target} is missing")
        elif sha(data[target]) != doc.get("sha256"):
            out.append(f"{rel}: does not describe {target} (sha256 differs)")
        for name, h in (doc.get("companion_files") or {}).items():
            if sha(data.get(f"model/{name}", b"")) != h:
                out.append(f"{rel}: companion model/{name} missing or of another export")
    for rel, raw in data.items():
        if rel.startswith("model/") and rel.rsplit(".", 1)[-1] in ("stl", "obj", "glb", "step") \
                and f"{rel}.json" not in data:
            out.append(f"{rel}: an export without its provenance sidecar")
        if rel.endswith(".stl") and (len(raw) < 84 or
                                     len(raw) != 84 + 50 * int.from_bytes(raw[80:84], "little")):
            out.append(f"{rel}: incomplete STL ({len(raw)} bytes)")
    return out


def compare_with_reference(root: Path, ref: Reference) -> dict:
    """The finished session against the uninterrupted one."""
    got = {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*")
           if p.is_file()}
    frames = [r for r in ref.files if "/frames/" in r]
    clouds = [r for r in ref.files if "/results/" in r]
    m, mref = json.loads(got["session.json"]), json.loads(ref.files["session.json"])

    def plan(doc: dict) -> list:
        return [(v["index"], v["folder"], v.get("angle_deg"), v.get("status"),
                 v.get("results"), [f["file"] for f in v["frames"]]) for v in doc["views"]]

    mesh_ok, mesh_d, mesh_moved = mesh_matches(got["model/mesh.ply"],
                                               ref.files["model/mesh.ply"]) \
        if "model/mesh.ply" in got else (False, float("inf"), 1.0)
    reg_d = pose_difference(json.loads(got["model/registration.json"]),
                            json.loads(ref.files["model/registration.json"])) \
        if "model/registration.json" in got else float("inf")
    exports = ("model/mesh.stl", "model/mesh_export.ply", "model/mesh.obj", "model/mesh.mtl")
    return {
        "frames_identical": sum(got.get(r) == ref.files[r] for r in frames),
        "frames": len(frames),
        "clouds_identical": sum(got.get(r) == ref.files[r] for r in clouds),
        "clouds": len(clouds),
        "manifest_equal": plan(m) == plan(mref),
        "manifest_status": [v.get("status") for v in m["views"]],
        "manifest_status_ref": [v.get("status") for v in mref["views"]],
        "pose_difference": reg_d,
        "mesh_distance_mm": mesh_d,
        "mesh_matches": mesh_ok,
        "mesh_moved_share": mesh_moved,
        "mesh_tolerance_mm": mesh_tolerance(ref.files["model/mesh.ply"]),
        "mesh_bit_identical": got.get("model/mesh.ply") == ref.files.get("model/mesh.ply"),
        "exports_present": all(e in got for e in exports),
        "model_problems": _model_consistency(root, got),
        "hidden_left": sorted(r for r in got if is_hidden(r)),
        "unexpected_files": sorted(set(r for r in got if not is_hidden(r)) - set(ref.files)),
    }


# --------------------------------------------------------------------------- campaign
@dataclass
class Kill:
    chain: int
    step: str
    old_model: bool
    at_s: float
    fraction: float  # of the reference duration
    killed: bool  # False: it had finished before the kill moment
    rc: int | None
    check: dict = field(default_factory=dict)
    message: str = ""


@dataclass
class Campaign:
    reference_durations: dict[str, float]
    kills: list[Kill]
    completions: list[dict]  # per (chain, step): runs needed after the last kill, rc, message
    finals: list[dict]
    findings: list[str]
    wall_s: float


def make_rig(folder: Path) -> Path:
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    rig = folder / "rig.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, RIG_CONFIG))
    return rig


def reference_chain(work: Path, rig: Path) -> Reference:
    root = work / "reference"
    durations = {}
    for step in STEPS:
        rc, dt = run_to_end(argv_for(step, root, rig), work / f"ref-{step}.log")
        if rc != 0:
            raise RuntimeError(f"reference {step} failed: {last_line(work / f'ref-{step}.log')}")
        durations[step] = dt
    files = {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*")
             if p.is_file()}
    return Reference(root, files, durations)


def _draw_moment(rng: np.random.Generator) -> float:
    """Half the kills anywhere in the run, half in its last quarter (where the model
    commands write and commit) and just past it (a kill that comes too late is a no-op)."""
    if rng.random() < 0.5:
        return float(rng.uniform(0.0, 1.0))
    return float(rng.uniform(0.75, 1.05))


def run_campaign(work: str | os.PathLike, *, chains: int = 2, kills_per_step: int = 3,
                 seed: int = 0, max_completion_runs: int = 3,
                 log=None) -> Campaign:
    """Run the campaign in ``work`` (a scratch folder); see the module docstring.

    Parameters
    ----------
    chains : int
        Sessions taken through the whole chain; odd ones replace an old model.
    kills_per_step : int
        Kills (of a still-running command) per command and chain before it is run to the end.
    seed : int
        Seed of the kill moments (the moments are fractions of the measured reference
        durations, so the same seed draws the same fractions on any machine).
    """
    say = log or (lambda *_: None)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    rig = make_rig(work)
    ref = reference_chain(work, rig)
    say("reference: " + ", ".join(f"{k} {v:.2f} s" for k, v in ref.durations.items()))
    kills: list[Kill] = []
    completions: list[dict] = []
    finals: list[dict] = []
    findings: list[str] = []
    seen: dict[str, float] = {}  # the last complete run of each command (s)
    for c in range(chains):
        root = work / f"chain{c}"
        old_model = c % 2 == 1
        for step in STEPS:
            if old_model and step == "process":  # write the old model over the new frames
                for s in STEPS[1:]:
                    rc, _ = run_to_end(argv_for(s, root, rig, old=True), work / "old.log")
                    if rc != 0:
                        raise RuntimeError(f"old {s} failed: {last_line(work / 'old.log')}")
            # Reruns are faster than the cold reference run (caches, imports): aim the kills
            # at the last complete run of this command (not for scan, whose resumed runs
            # have less to do).
            duration = seen.get(step, ref.durations[step]) if step != "scan" \
                else ref.durations[step]
            done = 0
            attempts = 0
            while done < kills_per_step and attempts < 4 * kills_per_step:
                attempts += 1
                before = {r: (root / r).read_bytes() for r in snapshot(root)}
                argv = argv_for(step, root, rig)
                log_file = work / f"c{c}-{step}-{attempts}.log"
                frac = _draw_moment(rng)
                t0 = time.perf_counter()
                p = start(argv, log_file)
                try:
                    rc = p.wait(timeout=frac * duration)
                    killed = False
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    rc = p.wait()
                    killed = True
                at = time.perf_counter() - t0
                if not killed and rc == 0 and step != "scan":
                    seen[step] = duration = at
                k = Kill(c, step, old_model, at, frac, killed, None if killed else rc)
                if not killed and rc != 0:
                    k.message = last_line(log_file)
                    findings.append(f"chain {c} {step}: the rerun after a kill failed "
                                    f"(exit {rc}): {k.message}")
                k.check = check_session(root, before, ref)
                for t in k.check["torn"] + k.check["differs"]:
                    findings.append(f"chain {c} {step} killed at {at:.2f} s "
                                    f"({frac:.2f} of {duration:.2f} s): {t}")
                for s in k.check["strays_left"]:
                    findings.append(f"chain {c} {step}: {s} survives recover + "
                                    "remove_stray_temporaries")
                kills.append(k)
                done += killed
                say(f"chain {c} {step:10s} {'kill' if killed else 'done'} at {at:5.2f} s "
                    f"({frac:.2f}): changed {k.check['changed']}, hidden {k.check['hidden']}, "
                    f"torn {len(k.check['torn'])}")
            runs, rc = 0, None
            while runs < max_completion_runs and rc != 0:
                runs += 1
                log_file = work / f"c{c}-{step}-final{runs}.log"
                rc, dt = run_to_end(argv_for(step, root, rig), log_file)
            if rc == 0 and step != "scan":
                seen[step] = dt
            comp = {"chain": c, "step": step, "runs": runs, "rc": rc,
                    "message": "" if rc == 0 else last_line(log_file),
                    "hidden_after": sorted(r for r in snapshot(root) if is_hidden(r))}
            completions.append(comp)
            if rc != 0:
                findings.append(f"chain {c} {step}: never completed after the kills "
                                f"({runs} runs, exit {rc}): {comp['message']}")
                break
        final = compare_with_reference(root, ref)
        final["chain"] = c
        finals.append(final)
        if final["frames_identical"] != final["frames"]:
            findings.append(f"chain {c}: {final['frames'] - final['frames_identical']} frames "
                            "differ from the uninterrupted session")
        if final["clouds_identical"] != final["clouds"]:
            findings.append(f"chain {c}: clouds differ from the uninterrupted session")
        if not final["manifest_equal"]:
            findings.append(f"chain {c}: session.json views differ from the uninterrupted "
                            f"one (status {final['manifest_status']}, reference "
                            f"{final['manifest_status_ref']})")
        if final["pose_difference"] > POSE_TOL or not final["mesh_matches"]:
            findings.append(f"chain {c}: model differs (poses {final['pose_difference']:.3g}, "
                            f"mesh {final['mesh_distance_mm']:.3g} mm)")
        for problem in final["model_problems"]:
            findings.append(f"chain {c} final: {problem}")
        if final["unexpected_files"]:
            findings.append(f"chain {c}: unexpected files {final['unexpected_files']}")
    return Campaign(ref.durations, kills, completions, finals, findings,
                    time.perf_counter() - t_start)


# --------------------------------------------------------------------------- report
def report(c: Campaign) -> str:
    """The campaign's figures as a plain-text table."""
    lines = ["command      ref s  starts  kills  done-first  kill moment (fraction of ref: "
             "min / median / max)  changed-disk  hidden-left  repaired  torn"]
    for step in STEPS:
        ks = [k for k in c.kills if k.step == step]
        killed = [k for k in ks if k.killed]
        fr = np.array([k.fraction for k in killed]) if killed else np.array([np.nan])
        lines.append(
            f"{step:11s} {c.reference_durations[step]:6.2f} {len(ks):7d} {len(killed):6d} "
            f"{len(ks) - len(killed):11d}   {np.nanmin(fr):.2f} / {np.nanmedian(fr):.2f} / "
            f"{np.nanmax(fr):.2f}{'':26s}"
            f"{sum(k.check['changed'] > 0 for k in killed):12d} "
            f"{sum(bool(k.check['hidden']) for k in killed):12d} "
            f"{sum(k.check['repaired'] for k in killed):9d} "
            f"{sum(len(k.check['torn']) for k in ks):5d}")
    killed = [k for k in c.kills if k.killed]
    hidden: dict[str, int] = {}
    for k in killed:
        for kind, n in k.check["hidden"].items():
            hidden[kind] = hidden.get(kind, 0) + n
    hist = np.histogram([k.fraction for k in killed], bins=[0, 0.25, 0.5, 0.75, 1.0, 1.05])[0]
    lines += [
        f"kills: {len(killed)} (of {len(c.kills)} starts); moments in quarters of the "
        f"reference duration [0-.25, .25-.5, .5-.75, .75-1, >1]: {hist.tolist()}",
        f"files checked: {sum(k.check['files'] for k in c.kills)}; torn or lost files: "
        f"{sum(len(k.check['torn']) for k in c.kills)}; complete new files unlike the "
        f"reference: {sum(len(k.check['differs']) for k in c.kills)}; "
        f"pairs torn until recover(): "
        f"{sum(k.check['torn_before_recover'] for k in c.kills)}; parts rolled forward by "
        f"recover(): {sum(k.check['repaired'] for k in c.kills)}",
        f"hidden files seen after kills (kind: count): {hidden}",
        f"reruns after a kill that failed: "
        f"{sum(1 for k in c.kills if not k.killed and k.rc != 0)}; completion runs needed "
        f"(per command and chain): {[d['runs'] for d in c.completions]}",
        f"hidden files left after the completed commands: "
        f"{sorted({h for d in c.completions for h in d['hidden_after']}) or 'none'}",
    ]
    for f in c.finals:
        lines.append(
            f"chain {f['chain']}: frames {f['frames_identical']}/{f['frames']} identical, "
            f"clouds {f['clouds_identical']}/{f['clouds']}, manifest views "
            f"{'equal' if f['manifest_equal'] else 'DIFFER'} (status {f['manifest_status']}), "
            f"poses within {f['pose_difference']:.2g}, mesh "
            f"{'bit-identical' if f['mesh_bit_identical'] else 'within'} "
            f"{f['mesh_distance_mm']:.2g} mm (tolerance {f['mesh_tolerance_mm']:.2g}), exports "
            f"{'complete' if f['exports_present'] and not f['model_problems'] else 'PROBLEM'}, "
            f"hidden left {f['hidden_left'] or 'none'}")
    lines.append(f"findings: {len(c.findings)}")
    lines += [f"  - {x}" for x in c.findings]
    lines.append(f"wall time {c.wall_s:.0f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--kills", type=int, default=5, help="kills per command and chain")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary)")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    say = (lambda m: print(m, flush=True)) if args.verbose else None
    if args.keep:
        c = run_campaign(args.keep, chains=args.chains, kills_per_step=args.kills,
                         seed=args.seed, log=say)
    else:
        with tempfile.TemporaryDirectory(prefix="kill-campaign-") as tmp:
            c = run_campaign(tmp, chains=args.chains, kills_per_step=args.kills,
                             seed=args.seed, log=say)
    print(report(c))
    return 1 if c.findings else 0


if __name__ == "__main__":
    sys.exit(main())
