"""``fringescan batch`` on a real Dask cluster (issue 15).

A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (free ports through
a scheduler file, no dashboards) run the batch over three small virtual sessions; their
results are compared with those of the serial commands on copies of the same sessions. A
second run kills the worker that holds a session's lock (so mid-task, mid-write) with SIGKILL
and checks the batch still completes with the same results. Every process started here runs
in its own process group, which a finalizer kills even when the test fails.

What "the same results" means (derived in ``benchmarks/kill_campaign.py``, loaded by path):
clouds, the per-view phase/quality entries and ``batch.json``'s skip records byte for byte
(processing is deterministic); registration poses within ``POSE_TOL`` (1e-6 mm: Open3D's
threaded reductions move them by ~3e-11 mm run to run, and ``OMP_NUM_THREADS=1`` does not make
them bit-identical here: measured, two single-thread stitches differed by 5e-12 mm); the mesh
by kill_campaign's criterion (every vertex within 4 float32 ulps, or at most 0.1 % moved),
with a move of up to one octree cell allowed (:func:`_assert_mesh_close` says why); an export
by its sidecar's sha256 and its triangles by the same criterion.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve()
VENV_BIN = Path(sys.executable).parent
#: 320x256 camera (the virtual rig binned 4x), 8-bit projector: a 2-view demo session scans in
#: about 2 s and runs process/stitch/mesh/export in about 5 s here (kill_campaign's rig).
RIG_CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}
DEPTH = 6  # Poisson depth of kill_campaign's meshes (its mesh tolerance assumes it)
#: Two 30-degree views see under half of the sphere: with the default trim 0.02 the mesh is
#: refused (57 % of its surface invented, over model.MAX_FILLED_SHARE); trimming the 20 %
#: least supported surface leaves 42 % filled, so the mesh is written.
MESH = ("--depth", str(DEPTH), "--trim", "0.2")


def _kc():
    path = HERE.parents[1] / "benchmarks" / "kill_campaign.py"
    spec = importlib.util.spec_from_file_location("fringescan_kill_campaign", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _fs(*argv: str) -> int:
    from fringescan.app.cli import main

    return main(list(argv))


def _command(*argv: str) -> None:
    """A serial command as a user runs it: its own process."""
    r = subprocess.run([str(VENV_BIN / "fringescan"), *argv], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, (argv, r.stderr[-2000:])


# --------------------------------------------------------------------------- sessions
@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """Three captured, unprocessed sphere sessions (seeds 0, 1, 2) in ``raw/``."""
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    root = tmp_path_factory.mktemp("batch")
    for seed in range(3):
        rig = root / f"rig{seed}.yml"
        save_rig_file(rig, virtual_rig_spec("sphere", seed, RIG_CONFIG))
        assert _fs("scan", str(root / "raw" / f"s{seed}"), "--rig", str(rig), "--views", "2",
                   "--step-deg", "30", "--protocol", "demo", "--quiet") == 0
    return root


@pytest.fixture(scope="module")
def serial(collection) -> Path:
    """The serial commands' results on a copy of the collection."""
    out = collection / "serial"
    shutil.copytree(collection / "raw", out)
    for s in sorted(out.iterdir()):
        for argv in (("process", "--quiet"), ("stitch", "--quiet"), ("mesh", *MESH),
                     ("export", "--format", "stl")):
            _command(argv[0], str(s), *argv[1:])
    return out


def _copy(collection: Path, name: str) -> Path:
    dst = collection / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(collection / "raw", dst)
    return dst


# --------------------------------------------------------------------------- the cluster
class Cluster:
    """A scheduler and workers as separate process groups, killed by :meth:`close`."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.file = folder / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.address = ""

    def start(self, n_workers: int) -> None:
        self._start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(self.file)], "scheduler")
        deadline = time.monotonic() + 60
        while not self.file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert self.file.is_file(), self.log_tail()
        for i in range(n_workers):
            self._start(["worker", "--scheduler-file", str(self.file), "--host", "127.0.0.1",
                         "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                         "--name", f"w{i}"], f"worker{i}")
        self.address = json.loads(self.file.read_text())["address"]
        assert self.address.startswith("tcp://127.0.0.1:"), self.address
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(n_workers, timeout=60)

    def _start(self, args: list[str], name: str) -> None:
        log = self.folder / f"{name}.log"
        self.logs.append(log)
        with open(log, "wb") as f:
            self.procs.append(subprocess.Popen([str(VENV_BIN / "dask"), *args], stdout=f,
                                               stderr=subprocess.STDOUT,
                                               start_new_session=True))

    def worker_pids(self) -> set[int]:
        """PIDs of the processes that run tasks (the nannies' children)."""
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            return {int(pid) for pid in c.run(os.getpid).values()}

    def log_tail(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}"
                         for p in self.logs if p.is_file())

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(self.procs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=15)


@pytest.fixture
def cluster(tmp_path, request) -> Cluster:
    pytest.importorskip("distributed")
    c = Cluster(tmp_path)
    request.addfinalizer(c.close)  # before anything starts: a failed start is cleaned too
    c.start(n_workers=2)
    return c


# --------------------------------------------------------------------------- comparisons
def _stl_triangles(raw: bytes) -> np.ndarray:
    n = int(np.frombuffer(raw[80:84], "<u4")[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    assert len(raw) == 84 + n * rec.itemsize
    return np.frombuffer(raw[84:], rec)["v"]


def assert_same_as_serial(batch: Path, serial: Path, kc) -> None:
    for s in sorted(serial.iterdir()):
        b = batch / s.name
        for f in sorted(s.glob("view_*/results/*")):
            rel = f.relative_to(s)
            assert (b / rel).read_bytes() == f.read_bytes(), f"{s.name}/{rel} differs"
        assert sorted(p.relative_to(s) for p in s.glob("view_*/results/*")) == \
            sorted(p.relative_to(b) for p in b.glob("view_*/results/*"))
        ms, mb = (json.loads((x / "session.json").read_text()) for x in (s, b))
        assert [(v["status"], v.get("results")) for v in mb["views"]] == \
            [(v["status"], v.get("results")) for v in ms["views"]]
        rs, rb = (json.loads((x / "model" / "registration.json").read_text()) for x in (s, b))
        assert kc.pose_difference(rs, rb) <= kc.POSE_TOL, s.name
        va, _ = kc.mesh_arrays((b / "model" / "mesh.ply").read_bytes())
        vs, _ = kc.mesh_arrays((s / "model" / "mesh.ply").read_bytes())
        _assert_mesh_close(va, vs, kc.mesh_tolerance((s / "model" / "mesh.ply").read_bytes()),
                           s.name)
        stl = (b / "model" / "mesh.stl").read_bytes()
        side = json.loads((b / "model" / "mesh.stl.json").read_text())
        assert side["sha256"] == kc.sha(stl)
        # The STL is in the object frame (the mesh moved by the registration), so compare
        # it with the serial STL corner by corner, by the mesh's own criterion.
        tri_b = _stl_triangles(stl).reshape(-1, 3).astype(np.float64)
        tri_s = _stl_triangles((s / "model" / "mesh.stl").read_bytes()).reshape(-1, 3)
        _assert_mesh_close(tri_b, tri_s, kc.mesh_tolerance((s / "model" / "mesh.ply")
                                                          .read_bytes()), s.name + " STL")


def _assert_mesh_close(a: np.ndarray, b: np.ndarray, tol: float, what: str) -> None:
    """Vertices (or STL corners) ``a`` are ``b`` up to Poisson's run-to-run noise.

    kill_campaign's criterion (every point within 4 float32 ulps, or at most 0.1 % moved),
    with the largest move allowed one octree cell (1.1 x extent / 2**DEPTH = 1.7 mm) instead
    of half: with --trim 0.2 the density cut runs through many boundary triangles, and the
    ulps-level noise decides whether one at the threshold is kept, which moves the nearest
    vertex of the other mesh by up to a cell edge (measured: one vertex of 13,000 by 0.99 mm).
    Any real change of the input moves far more than 0.1 % of the vertices.
    """
    from scipy.spatial import cKDTree

    # nearest points both ways (the meshes may order or split a few triangles differently)
    d = np.concatenate([cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]])
    cell = 1.1 * float(np.ptp(b, axis=0).max()) / 2 ** DEPTH
    assert d.max() <= tol or (np.mean(d > tol) <= 1e-3 and d.max() <= cell), \
        (what, float(d.max()), float(np.mean(d > tol)), cell)


def _snapshot(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


# --------------------------------------------------------------------------- tests
@pytest.mark.slow
def test_batch_on_a_real_cluster_matches_the_serial_commands(collection, serial, cluster,
                                                             capsys):
    kc = _kc()
    batch = _copy(collection, "batch")
    broken = batch / "s9_broken"
    shutil.copytree(batch / "s0", broken)
    (broken / "view_001" / "frames" / "0003_fringe_x_P2048_s01.png").unlink()
    sessions = [str(p) for p in sorted(batch.iterdir())]
    rc = _fs("batch", *sessions, "--scheduler", cluster.address, *MESH,
             "--quiet")
    out, err = capsys.readouterr()
    assert rc == 2, cluster.log_tail()
    # the broken session is named with its missing frame and the fix; the others go on
    assert "1 of 4 session(s) failed (s9_broken:" in err and "0003_fringe_x_P2048_s01.png" in err
    assert "--resume" in err
    table = {line.split()[0]: line for line in out.splitlines() if line.startswith("s")}
    assert "FAILED" in table["s9_broken"] and all(
        table[f"s{i}"].rstrip().endswith("ok") for i in range(3)), out
    shutil.rmtree(broken)
    assert_same_as_serial(batch, serial, kc)

    # Run again: every step is up to date (skipped) and no file changes.
    before = _snapshot(batch)
    assert _fs("batch", str(batch), "--scheduler", cluster.address, *MESH,
               "--quiet") == 0
    out = capsys.readouterr().out
    assert out.count("ok (5 steps up to date)") == 3, out  # 2 views + stitch, mesh, export
    assert _snapshot(batch) == before

    # Another mesh depth: only mesh and export rerun (the clouds and poses are kept).
    assert _fs("batch", str(batch / "s1"), "--scheduler", cluster.address, "--depth", "5",
               "--trim", "0.2", "--quiet") == 0
    assert "ok (3 steps up to date)" in capsys.readouterr().out
    after = _snapshot(batch / "s1")
    old = {k[len("s1/"):]: v for k, v in before.items() if k.startswith("s1/")}
    assert after["model/registration.json"] == old["model/registration.json"]
    assert after["view_000/results/points.ply"] == old["view_000/results/points.ply"]
    assert after["model/mesh.ply"] != old["model/mesh.ply"]
    assert after["model/mesh.stl"] != old["model/mesh.stl"]


@pytest.mark.slow
def test_a_worker_killed_mid_task_loses_nothing(collection, serial, cluster, tmp_path):
    kc = _kc()
    batch = _copy(collection, "killed")
    workers = cluster.worker_pids()
    log = tmp_path / "batch.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "fringescan.app.cli", "batch", str(batch),
                                 "--scheduler", cluster.address, *MESH,
                                 "--quiet"], stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        killed = None
        deadline = time.monotonic() + 120
        while killed is None and proc.poll() is None and time.monotonic() < deadline:
            for lock in batch.glob("*/.fringescan.lock"):
                try:
                    owner = json.loads(lock.read_text())
                except (OSError, ValueError):
                    continue  # released or being written this instant
                if owner["pid"] in workers:
                    os.kill(owner["pid"], signal.SIGKILL)  # while it holds the lock: mid-write
                    killed = (lock.parent.name, owner["command"])
                    break
            time.sleep(0.01)
        rc = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = log.read_text()
    assert killed is not None, text
    assert rc == 0, (killed, text, cluster.log_tail())
    assert "3 of 3 session(s) done" in text
    assert not list(batch.rglob(".fringescan.lock")) and not list(batch.rglob(".*.tmp"))
    assert_same_as_serial(batch, serial, kc)


def test_batch_refuses_what_cannot_be_right(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    cases = [
        (["batch", str(tmp_path / "nowhere")], "no such folder"),
        (["batch", str(tmp_path / "empty")], "is neither a session (no session.json) nor a "
                                             "folder of sessions"),
        (["batch", str(tmp_path), "--steps", "process,polish"], "unknown step(s) polish"),
        (["batch", str(tmp_path), "--steps", "process,mesh"],
         "leaves out stitch, which mesh needs from process: use --steps process,stitch,mesh"),
        (["batch", str(tmp_path), "--workers", "0"], "give at least 1 worker process"),
        (["batch", str(tmp_path), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
         "leave out one of them"),
        (["batch", str(tmp_path), "--formats", "stl,dwg"], "unknown dwg"),
    ]
    for argv, msg in cases:
        assert _fs(*argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("fringescan: error: ") and msg in err, (argv, err)
        assert "Traceback" not in err


def test_parse_steps_orders_and_find_sessions_dedups(tmp_path):
    from fringescan.processing.batch import find_sessions, parse_steps

    assert parse_steps("export, mesh,stitch") == ("stitch", "mesh", "export")
    s = tmp_path / "a"
    s.mkdir()
    (s / "session.json").write_text("{}")
    assert find_sessions([s, tmp_path, s / "."]) == [s]


def test_batch_parser_is_registered():
    from fringescan.app.cli import build_parser

    args = build_parser().parse_args(["batch", "x", "--steps", "stitch,mesh"])
    assert isinstance(args, argparse.Namespace) and args.steps == "stitch,mesh"
    assert args.func.__name__ == "cmd_batch"


@pytest.mark.slow
def test_a_scheduler_that_does_not_answer_is_named(tmp_path, capsys):
    """Port 1 on 127.0.0.1 has no scheduler: refused after the 10 s connect timeout."""
    pytest.importorskip("distributed")
    s = tmp_path / "s"
    s.mkdir()
    (s / "session.json").write_text("{}")
    assert _fs("batch", str(s), "--scheduler", "tcp://127.0.0.1:1", "--quiet") == 2
    err = capsys.readouterr().err
    assert "no Dask scheduler answers at tcp://127.0.0.1:1" in err and "dask scheduler" in err
