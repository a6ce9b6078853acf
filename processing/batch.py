"""A collection of sessions processed as one task graph on a Dask cluster.

One task checks each session, one task per view processes it, then one task per
session stitches, meshes and exports it, each depending on the one before
(:func:`build_tasks`). The views of one session run in turn (each writes the
session's manifest under its lock), the sessions side by side. Tasks pass
session paths and small result dicts, never images: the data stays where the
sessions are (shared storage), which every worker must see under the same path.

Resumable and idempotent
    Every finished step records, in ``SESSION/batch.json``, the content hash of
    its inputs and parameters (the frames, the calibration, the graph file and
    the software version for a view; the clouds, the registration, the mesh
    for the later steps; never paths or dates, as the graph's cache does) and
    the SHA-256 of each file it wrote. A step whose key and files are unchanged
    is skipped; any other change (a re-captured view, another parameter, a file
    edited by hand) reruns it.
Nothing lost to a killed worker
    A task holds the session's lock (:func:`~fringescan.processing.locking.session_lock`,
    the one the serial commands take, waited for rather than refused) while it
    writes, removes a dead writer's temporaries first, and the session writes
    are atomic or transactional: a worker killed mid-task leaves the previous
    files, the scheduler runs the task again elsewhere and it succeeds.
Failures stay in their session
    A task that raises fails its session's later steps only; the other
    sessions go on and :func:`summarise` reports each session's first error.

``dask.distributed`` is imported inside the functions that need it (the
``batch`` extra). The view step itself (``plugins.builtin.process_view``) lives
in a layer above this one, so the caller hands it in as a :class:`ViewProcessor`:
two module-level functions, pickled by name to the workers.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["STATE_FILE", "STEPS", "BatchSettings", "SessionSummary", "ViewProcessor",
           "build_tasks", "find_sessions", "locked", "parse_steps", "run_tasks",
           "summarise", "view_key"]

#: The steps of a batch, in dependency order.
STEPS = ("process", "stitch", "mesh", "export")
#: Per-session record of the finished steps (keys and output hashes).
STATE_FILE = "batch.json"
_STATE_FORMAT = "fringescan-batch"


@dataclass(frozen=True)
class ViewProcessor:
    """The view step, handed in by a layer that may import the processing graph.

    ``prepare(session_path, graph, only_graph=False) -> dict`` checks a session
    the way ``fringescan process`` does (frames complete, calibration present,
    the declared shifts and periods; ``ValueError`` naming the problem) and
    returns ``{"graph_path": str}``, the graph file it runs (its content is part
    of every view key); ``only_graph=True`` answers that alone, checking nothing.
    ``process(session_path, view, graph) -> dict`` runs the graph on one view,
    writes its results and returns ``paths`` (files written), ``n_points``,
    ``valid_fraction`` and ``problem`` (str or None). Both must be module-level
    functions so that the workers import them by name.
    """

    prepare: Callable[..., dict]
    process: Callable[[str, int, str | None], dict]


@dataclass(frozen=True)
class BatchSettings:
    """What a batch runs: the steps and the parameters of each (defaults: the commands').

    Examples
    --------
    >>> s = BatchSettings(steps=("process", "stitch"))
    >>> s.mesh["depth"], s.export_formats
    (8, ('stl',))
    """

    steps: tuple[str, ...] = STEPS
    graph: str | None = None
    stitch: dict = field(default_factory=lambda: {"voxel_mm": 1.0, "min_fitness": 0.3,
                                                  "colored": False, "seed": 0})
    mesh: dict = field(default_factory=lambda: {"depth": 8, "trim": 0.02, "voxel_mm": 0.5,
                                                "smooth": 0, "triangles": 0,
                                                "colour_white": 0.95})
    export_formats: tuple[str, ...] = ("stl",)
    #: How long a task waits for a session another writer holds (s).
    lock_timeout_s: float = 3600.0


def parse_steps(text: str) -> tuple[str, ...]:
    """``"process,stitch"`` -> the steps in dependency order; refuses unknown or gapped steps.

    Examples
    --------
    >>> parse_steps("mesh,stitch")
    ('stitch', 'mesh')
    >>> parse_steps("process,mesh")
    Traceback (most recent call last):
    ...
    ValueError: --steps process,mesh leaves out stitch, which mesh needs from process: use \
--steps process,stitch,mesh (a later step may start where an earlier batch or command stopped)
    """
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in STEPS]
    if unknown or not names:
        raise ValueError(f"--steps {text!r}: unknown step(s) {', '.join(unknown) or '(none)'}; "
                         f"choose from {','.join(STEPS)}")
    idx = sorted({STEPS.index(s) for s in names})
    gap = [STEPS[i] for i in range(idx[0], idx[-1]) if i not in idx]
    if gap:
        want = ",".join(STEPS[idx[0]:idx[-1] + 1])
        raise ValueError(f"--steps {text} leaves out {', '.join(gap)}, which "
                         f"{STEPS[idx[-1]]} needs from {STEPS[idx[0]]}: use --steps {want} "
                         "(a later step may start where an earlier batch or command stopped)")
    return tuple(STEPS[i] for i in idx)


def find_sessions(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """The session folders named, or found one level inside the folders named.

    A folder with a ``session.json`` is a session; otherwise its sub-folders that
    have one are (sorted by name). Duplicates are dropped.

    Raises
    ------
    ValueError
        A path that does not exist, or is neither a session nor holds any.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for n in ("b", "a"):
    ...     (d / n).mkdir(); _ = (d / n / "session.json").write_text("{}")
    >>> [p.name for p in find_sessions([d])]
    ['a', 'b']
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise ValueError(f"{p}: no such folder (give session folders or folders of "
                             "sessions)")
        if (p / "session.json").is_file():
            found = [p]
        else:
            found = sorted(c for c in p.iterdir() if (c / "session.json").is_file())
            if not found:
                raise ValueError(f"{p} is neither a session (no session.json) nor a folder of "
                                 "sessions (no sub-folder has one)")
        out += [f for f in found if f.resolve() not in {o.resolve() for o in out}]
    return out


# --------------------------------------------------------------------------- keys and state
def _sha_file(path: Path) -> str | None:
    from fringescan.processing.export import file_sha256

    return file_sha256(path) if path.is_file() else None


def _key(parts: dict) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def _software() -> str:
    from fringescan import __version__

    return str(__version__)


def _calibration_sha(session: Any) -> str | None:
    name = session.manifest.get("calibration", "calibration.yml")
    return None if name is None else _sha_file(session.root / name)


def view_key(session_path: str | os.PathLike, view: int, graph_sha256: str) -> str:
    """Content hash of what a view's processing reads and how (no paths, no dates).

    The view's frame files, the reference plane's frames if there are any, the
    calibration file, the protocol, the graph file and the software version.
    """
    from fringescan.processing.session import Session

    session = Session.open(session_path)
    entry = next(v for v in session.views if v["index"] == view)
    frames = [_sha_file(session.frame_path(view, i)) for i in range(len(entry["frames"]))]
    ref = session.manifest.get("reference")
    ref_frames = None
    if ref:
        ref_frames = [_sha_file(session.frame_path("reference", i))
                      for i in range(len(ref.get("frames", [])))]
    return _key({"step": "process", "software": _software(), "graph": graph_sha256,
                 "frames": frames, "reference": ref_frames,
                 "calibration": _calibration_sha(session),
                 "protocol": session.manifest.get("protocol"),
                 "angle_deg": entry.get("angle_deg")})


def _read_state(root: Path) -> dict:
    try:
        doc = json.loads((root / STATE_FILE).read_text(encoding="utf-8"))
    except (FileNotFoundError, ValueError):
        return {"format": _STATE_FORMAT, "version": 1, "steps": {}}
    if not isinstance(doc, dict) or doc.get("format") != _STATE_FORMAT:
        return {"format": _STATE_FORMAT, "version": 1, "steps": {}}
    doc.setdefault("steps", {})
    return doc


def _finished(root: Path, name: str, key: str) -> dict | None:
    """The recorded result of step ``name`` if its key and every file it wrote are unchanged."""
    rec = _read_state(root)["steps"].get(name)
    if not rec or rec.get("key") != key:
        return None
    for rel, sha in rec.get("outputs", {}).items():
        if _sha_file(root / rel) != sha:
            return None
    return rec.get("result", {})


def _record(root: Path, name: str, key: str, outputs: Sequence[Path], result: dict) -> None:
    """Record a finished step (call with the session's lock held)."""
    from fringescan.processing.session import atomic_write_text

    doc = _read_state(root)
    files = {}
    for p in outputs:
        p = Path(p)
        rel = (p if p.is_absolute() else root / p).resolve().relative_to(root.resolve())
        files[rel.as_posix()] = _sha_file(root / rel)
    doc["steps"][name] = {"key": key, "outputs": files, "result": result}
    atomic_write_text(root / STATE_FILE, json.dumps(doc, indent=1, sort_keys=True))


@contextlib.contextmanager
def locked(session_path: str | os.PathLike, command: str, timeout_s: float = 3600.0):
    """Hold the session's lock, waiting while another writer has it; clean a dead writer's files.

    A lock left by a killed process on this host is stale and taken over at
    once (:func:`~fringescan.processing.locking.session_lock`); one held by a
    live writer (another task of the same session, a serial command) is waited
    for, up to ``timeout_s``, then refused with its owner.
    """
    from fringescan.processing.locking import (
        SessionLocked,
        remove_stray_temporaries,
        session_lock,
    )

    deadline = time.monotonic() + timeout_s
    delay = 0.05
    while True:
        try:
            cm = session_lock(session_path, command)
            cm.__enter__()
            break
        except SessionLocked:
            if time.monotonic() > deadline:
                raise
            time.sleep(delay)
            delay = min(2 * delay, 1.0)
    try:
        remove_stray_temporaries(session_path)  # a killed writer's, now that we hold the lock
        yield
    except BaseException as exc:
        if not cm.__exit__(type(exc), exc, exc.__traceback__):
            raise
    else:
        cm.__exit__(None, None, None)


# --------------------------------------------------------------------------- tasks
def _timed(step: str, session_path: str, fn: Callable[[], dict]) -> dict:
    t0 = time.perf_counter()
    out = fn()
    return {**out, "step": step, "session": str(session_path),
            "elapsed_s": time.perf_counter() - t0}


def prepare_task(session_path: str, settings: BatchSettings, processor: ViewProcessor) -> dict:
    """Check a session (skipped when every view is up to date); returns the view keys."""
    def run() -> dict:
        from fringescan.processing.export import file_sha256
        from fringescan.processing.session import Session

        session = Session.open(session_path)
        graph_path = _graph_file(session_path, settings.graph, processor)
        gsha = file_sha256(graph_path)
        keys = {v: view_key(session_path, v, gsha) for v in session.view_indices}
        todo = [v for v, k in keys.items()
                if _finished(Path(session_path), f"view_{v}", k) is None]
        if todo:
            processor.prepare(session_path, settings.graph)
        return {"keys": keys, "todo": todo}

    return _timed("prepare", session_path, run)


def _graph_file(session_path: str, graph: str | None, processor: ViewProcessor) -> Path:
    # The view processor names the graph file it will run (prepare with graph=None
    # answers only that, without checking), so the key covers its content.
    return Path(processor.prepare(session_path, graph, only_graph=True)["graph_path"])


def view_task(prepared: dict, session_path: str, view: int, settings: BatchSettings,
              processor: ViewProcessor, *after: Any) -> dict:
    """Process one view unless its key and results are unchanged (``after``: ordering only)."""
    def run() -> dict:
        root = Path(session_path)
        key = prepared["keys"][view]
        name = f"view_{view}"
        done = _finished(root, name, key)
        if done is not None:
            return {**done, "view": view, "skipped": True}
        with locked(session_path, f"fringescan batch (process view {view})",
                    settings.lock_timeout_s):
            out = processor.process(session_path, view, settings.graph)
            result = {"n_points": out.get("n_points"),
                      "valid_fraction": out.get("valid_fraction")}
            if out.get("problem"):
                raise ValueError(f"{session_path}: view {view}: {out['problem']} (an empty or "
                                 "mostly invalid view is an error; check its frames with "
                                 f"`fringescan check {session_path}`)")
            _record(root, name, key, out["paths"], result)
        return {**result, "view": view, "skipped": False}

    return _timed("process", session_path, run)


def _points_shas(session: Any) -> dict:
    return {str(v): _sha_file(session.results_dir(v) / "points.ply") for v in session.view_indices}


def stitch_task(session_path: str, settings: BatchSettings, *after: Any) -> dict:
    """Register the session's views (``model/registration.json``) unless already done."""
    def run() -> dict:
        from fringescan.processing.model import model_paths, stitch_session
        from fringescan.processing.session import Session

        root = Path(session_path)
        with locked(session_path, "fringescan batch (stitch)", settings.lock_timeout_s):
            session = Session.open(session_path)
            key = _key({"step": "stitch", "software": _software(), "params": settings.stitch,
                        "points": _points_shas(session),
                        "calibration": _calibration_sha(session)})
            done = _finished(root, "stitch", key)
            if done is not None:
                return {**done, "skipped": True}
            doc = stitch_session(session_path, **settings.stitch)
            res = [d["residual_mm"] for d in doc["diagnostics"] if d["residual_mm"] is not None]
            result = {"views": len(doc["views"]),
                      "residual_mm": max(res) if res else None,
                      "rescan": [i for i, d in zip(doc["views"], doc["diagnostics"],
                                                   strict=True) if d["rescan"]]}
            _record(root, "stitch", key, [model_paths(session_path)["registration"]], result)
        return {**result, "skipped": False}

    return _timed("stitch", session_path, run)


def mesh_task(session_path: str, settings: BatchSettings, *after: Any) -> dict:
    """Mesh the registered views (``model/mesh.ply`` + ``mesh.json``) unless already done."""
    def run() -> dict:
        from fringescan.processing.model import check_model, mesh_session, model_paths
        from fringescan.processing.session import Session

        root = Path(session_path)
        paths = model_paths(session_path)
        with locked(session_path, "fringescan batch (mesh)", settings.lock_timeout_s):
            session = Session.open(session_path)
            key = _key({"step": "mesh", "software": _software(), "params": settings.mesh,
                        "points": _points_shas(session),
                        "registration": _sha_file(paths["registration"])})
            done = _finished(root, "mesh", key)
            if done is not None:
                return {**done, "skipped": True}
            props = mesh_session(session_path, **settings.mesh)
            check_model(session_path)
            result = {"triangles": int(props["triangles"]),
                      "watertight": bool(props["watertight"])}
            _record(root, "mesh", key, [paths["mesh"], paths["mesh_info"]], result)
        return {**result, "skipped": False}

    return _timed("mesh", session_path, run)


def export_task(session_path: str, settings: BatchSettings, *after: Any) -> dict:
    """Export the mesh in each of ``settings.export_formats`` unless already done."""
    def run() -> dict:
        from fringescan.processing.model import export_session_mesh, model_paths

        root = Path(session_path)
        paths = model_paths(session_path)
        with locked(session_path, "fringescan batch (export)", settings.lock_timeout_s):
            key = _key({"step": "export", "software": _software(),
                        "formats": list(settings.export_formats),
                        "mesh": _sha_file(paths["mesh"]),
                        "mesh_info": _sha_file(paths["mesh_info"]),
                        "registration": _sha_file(paths["registration"]),
                        "calibration": _calibration_sha(_open(session_path))})
            done = _finished(root, "export", key)
            if done is not None:
                return {**done, "skipped": True}
            files: list[Path] = []
            for fmt in settings.export_formats:
                files += export_session_mesh(session_path, fmt)
            result = {"files": [Path(f).resolve().relative_to(root.resolve()).as_posix()
                                for f in files]}
            _record(root, "export", key, files, result)
        return {**result, "skipped": False}

    return _timed("export", session_path, run)


def _open(session_path: str) -> Any:
    from fringescan.processing.session import Session

    return Session.open(session_path)


# --------------------------------------------------------------------------- the graph
@dataclass
class SessionTasks:
    """The futures of one session's tasks (``views``: one per view), in step order."""

    path: Path
    prepare: Any = None
    views: list = field(default_factory=list)
    stitch: Any = None
    mesh: Any = None
    export: Any = None

    def all(self) -> list:
        return [f for f in [self.prepare, *self.views, self.stitch, self.mesh, self.export]
                if f is not None]


def build_tasks(client: Any, sessions: Sequence[str | os.PathLike], settings: BatchSettings,
                processor: ViewProcessor | None) -> list[SessionTasks]:
    """Submit every session's tasks to ``client`` (a ``dask.distributed.Client``).

    Views are listed from each manifest here, on the client: the sessions must
    be on storage the client and every worker see under the same path.
    ``processor`` is needed when ``settings.steps`` has ``process``.
    """
    from fringescan.processing.session import Session

    if "process" in settings.steps and processor is None:
        raise ValueError("the process step needs a ViewProcessor")
    token = uuid.uuid4().hex[:8]  # fresh task keys: a long-lived scheduler keeps old ones
    out = []
    for i, path in enumerate(sessions):
        path = str(Path(path).resolve())
        st = SessionTasks(Path(path))
        tag = f"{i}-{Path(path).name}-{token}"
        last: list = []
        if "process" in settings.steps:
            views = Session.open(path).view_indices
            st.prepare = client.submit(prepare_task, path, settings, processor,
                                       key=f"prepare-{tag}", pure=False)
            # A session's views run one after the other: each writes the manifest under the
            # session's lock, so two at once would only hold a worker waiting for it; the
            # other sessions' views fill the workers meanwhile.
            for v in views:
                after = st.views[-1:]
                st.views.append(client.submit(view_task, st.prepare, path, v, settings,
                                              processor, *after,
                                              key=f"process-{tag}-view{v}", pure=False))
            last = st.views
        for step, fn in (("stitch", stitch_task), ("mesh", mesh_task),
                         ("export", export_task)):
            if step in settings.steps:
                fut = client.submit(fn, path, settings, *last, key=f"{step}-{tag}", pure=False)
                setattr(st, step, fut)
                last = [fut]
        out.append(st)
    return out


def run_tasks(tasks: Sequence[SessionTasks],
              on_done: Callable[[int, int, int], None] | None = None) -> None:
    """Wait for every task; ``on_done(done, failed, total)`` after each one ends."""
    from distributed import as_completed

    futures = [f for st in tasks for f in st.all()]
    done = failed = 0
    for fut in as_completed(futures):
        if fut.status == "finished":
            done += 1
        else:
            failed += 1
        if on_done is not None:
            on_done(done, failed, len(futures))


@dataclass
class SessionSummary:
    """One session's line of the summary table (None where a step did not run)."""

    path: Path
    views: int | None = None
    points: int | None = None
    residual_mm: float | None = None
    triangles: int | None = None
    time_s: float = 0.0
    skipped: int = 0
    error: str | None = None
    results: dict = field(default_factory=dict)


def summarise(tasks: Sequence[SessionTasks]) -> list[SessionSummary]:
    """The results of finished tasks, per session; a failed session has its first error.

    ``time_s`` sums the session's task times (its work, wherever it ran).
    """
    out = []
    for st in tasks:
        s = SessionSummary(st.path)
        for f in st.all():
            if f.status != "finished":
                if s.error is None:  # the first in step order is the cause, later ones follow
                    exc = f.exception()
                    s.error = f"{type(exc).__name__}: {exc}" if not isinstance(
                        exc, (ValueError, OSError)) else str(exc)
                continue
            r = f.result()
            s.time_s += r.get("elapsed_s", 0.0)
            s.skipped += bool(r.get("skipped"))
            step = r["step"]
            if step == "process":
                s.views = (s.views or 0) + 1
                s.points = (s.points or 0) + int(r.get("n_points") or 0)
                s.results.setdefault("views", {})[r["view"]] = r
            else:
                s.results[step] = r
                if step == "stitch":
                    s.residual_mm = r.get("residual_mm")
                    s.views = s.views or r.get("views")
                elif step == "mesh":
                    s.triangles = r.get("triangles")
        out.append(s)
    return out
