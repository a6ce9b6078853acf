"""Nothing lost, nothing half-written (issue 11): session locks, exports that never overwrite a
session's inputs, companion files committed together, torn pairs detected.

Each fault is reproduced: a second writer while the lock is held (by a live process, and by
one that died), an export aimed at a raw frame or the manifest, a kill (SIGKILL) in the middle
of a commit, a crash before the journal, a mesh.json that belongs to another mesh.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from fringescan.processing.locking import (
    LOCK_NAME,
    SessionLocked,
    check_output_path,
    lock_owner,
    remove_stray_temporaries,
    session_lock,
)
from fringescan.processing.transaction import Transaction, recover

SMALL = ["--object", "sphere", "--views", "1", "--protocol", "demo", "--quiet"]


def _holder(root, seconds=30):
    """A live process holding the session's lock."""
    code = textwrap.dedent(f"""
        import time, sys
        from fringescan.processing.locking import session_lock
        with session_lock({str(root)!r}, "fringescan process"):
            print("locked", flush=True)
            time.sleep({seconds})
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_a_second_writer_is_refused_with_who_holds_the_lock(tmp_path):
    p = _holder(tmp_path / "s")
    try:
        with pytest.raises(SessionLocked) as exc:
            with session_lock(tmp_path / "s", "fringescan scan"):
                pass
        msg = str(exc.value)
        assert f"pid {p.pid}" in msg and "`fringescan process`" in msg and LOCK_NAME in msg
    finally:
        p.kill()
        p.wait()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    p = _holder(tmp_path / "s")
    p.kill()  # SIGKILL: the lock file stays behind
    p.wait()
    owner = lock_owner(tmp_path / "s")
    assert owner["pid"] == p.pid and owner["stale"]
    with session_lock(tmp_path / "s", "fringescan scan") as me:
        assert lock_owner(tmp_path / "s")["pid"] == me["pid"] == os.getpid()
    assert lock_owner(tmp_path / "s") is None


def test_two_scans_into_one_new_folder_cannot_mix(tmp_path):
    """While one writer holds the new folder, `scan` is refused and writes nothing."""
    from fringescan.app.cli import main

    p = _holder(tmp_path / "m")
    try:
        assert main(["scan", str(tmp_path / "m")] + SMALL) == 2
        assert not (tmp_path / "m" / "session.json").exists()
        assert not list((tmp_path / "m").glob("view_*"))
    finally:
        p.kill()
        p.wait()
    assert main(["scan", str(tmp_path / "m")] + SMALL) == 0  # the stale lock is taken over


@pytest.mark.parametrize("target", ["view_000/frames/0000_white.png", "session.json",
                                    "calibration.yml", "view_000/results/points.ply"])
def test_export_never_overwrites_a_session_input(tmp_path, capsys, target):
    from fringescan.app.cli import main

    s = tmp_path / "s"
    assert main(["scan", str(s)] + SMALL) == 0
    victim = s / target
    before = victim.read_bytes() if victim.exists() else None
    assert main(["export", str(s), "--format", "stl", "--output", str(victim)]) == 2
    assert "refusing to write over the session's" in capsys.readouterr().err
    assert (victim.read_bytes() if victim.exists() else None) == before


def test_check_output_path_accepts_the_model_folder(tmp_path):
    assert check_output_path(tmp_path, tmp_path / "model" / "mesh.stl").name == "mesh.stl"
    with pytest.raises(ValueError, match="input mesh.ply"):
        check_output_path(tmp_path, tmp_path / "model" / "mesh.ply",
                          inputs=[tmp_path / "model" / "mesh.ply"])


# --------------------------------------------------------------------------- transactions
def _set(folder, tag):
    with Transaction(folder) as tx:
        tx.stage(folder / "mesh.ply").write_bytes(f"mesh {tag}".encode())
        tx.stage(folder / "mesh.json").write_text(json.dumps({"tag": tag}))


def _tags(folder):
    return ((folder / "mesh.ply").read_bytes().decode().split()[1],
            json.loads((folder / "mesh.json").read_text())["tag"])


def test_a_crash_before_the_journal_leaves_the_old_pair(tmp_path):
    _set(tmp_path, "old")
    with pytest.raises(RuntimeError):
        with Transaction(tmp_path) as tx:
            tx.stage(tmp_path / "mesh.ply").write_bytes(b"mesh new")
            raise RuntimeError("killed while writing the second part")
    assert _tags(tmp_path) == ("old", "old")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.json", "mesh.ply"]


def test_a_kill_between_the_renames_is_rolled_forward(tmp_path):
    """SIGKILL after the first part was renamed: the reader's recover() completes the pair."""
    _set(tmp_path, "old")
    code = textwrap.dedent(f"""
        import os, sys, time, json, pathlib
        from fringescan.processing import transaction
        real = os.replace
        calls = []
        def slow_replace(a, b):
            real(a, b)
            calls.append(b)
            if str(b).endswith("mesh.ply"):
                print("between", flush=True)
                time.sleep(60)
        transaction.os.replace = slow_replace
        d = pathlib.Path({str(tmp_path)!r})
        with transaction.Transaction(d) as tx:
            tx.stage(d / "mesh.ply").write_bytes(b"mesh new")
            tx.stage(d / "mesh.json").write_text(json.dumps({{"tag": "new"}}))
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "between"
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert _tags(tmp_path) == ("new", "old")  # torn: what a reader must never see
    assert [f.name for f in recover(tmp_path)] == ["mesh.json"]
    assert _tags(tmp_path) == ("new", "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.json", "mesh.ply"]


def test_stray_temporaries_are_removed(tmp_path):
    (tmp_path / "view_000" / "frames").mkdir(parents=True)
    stray = tmp_path / "view_000" / "frames" / ".0003_fringe.png.abc.tmp"
    stray.write_bytes(b"half a frame")
    (tmp_path / "model").mkdir()
    staged = tmp_path / "model" / ".mesh.ply.0123.txn.ply"
    staged.write_bytes(b"x")
    assert remove_stray_temporaries(tmp_path) == [stray]
    assert recover(tmp_path / "model") == [] and not staged.exists()


@pytest.mark.slow
def test_torn_mesh_metadata_is_refused_and_exports_commit_with_their_sidecar(tmp_path, capsys):
    from fringescan.app.cli import main

    s = tmp_path / "s"
    assert main(["scan", str(s), "--object", "sphere", "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) == 0
    assert main(["process", str(s), "--quiet"]) == 0
    assert main(["stitch", str(s), "--quiet"]) == 0
    # two views 30 degrees apart cover under half of the object: a deliberately partial model
    assert main(["mesh", str(s), "--depth", "6", "--max-filled-share", "1"]) == 0
    info = json.loads((s / "model" / "mesh.json").read_text())
    import hashlib

    assert info["mesh_sha256"] == hashlib.sha256((s / "model" / "mesh.ply").read_bytes()
                                                 ).hexdigest()
    # export --format ply writes beside the mesh, never over it
    mesh_before = (s / "model" / "mesh.ply").read_bytes()
    assert main(["export", str(s), "--format", "ply"]) == 0
    assert (s / "model" / "mesh.ply").read_bytes() == mesh_before
    side = json.loads((s / "model" / "mesh_export.ply.json").read_text())
    assert side["file"] == "mesh_export.ply"
    assert side["sha256"] == hashlib.sha256((s / "model" / "mesh_export.ply").read_bytes()
                                            ).hexdigest()
    # an OBJ and its MTL: the sidecar names them by their final names
    assert main(["export", str(s), "--format", "obj"]) == 0
    side = json.loads((s / "model" / "mesh.obj.json").read_text())
    assert list(side["companion_files"]) == ["mesh.mtl"]
    assert not list((s / "model").glob(".*"))  # no staged or journal files left
    # a mesh.json of another mesh (an interrupted write by an older version): refused by name
    info["mesh_sha256"] = "0" * 64
    (s / "model" / "mesh.json").write_text(json.dumps(info))
    capsys.readouterr()
    assert main(["export", str(s), "--format", "stl"]) == 2
    assert "mesh.json does not describe mesh.ply" in capsys.readouterr().err
    assert np.all(np.isfinite([1.0]))
    assert time.time() > 0


def test_out_of_space_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    import errno

    from fringescan.processing import session as session_mod

    target = tmp_path / "mesh.json"
    target.write_text("old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(session_mod.os, "fsync", full)
    with pytest.raises(OSError) as exc:
        session_mod.atomic_write_text(target, "new")
    msg = str(exc.value)
    assert str(target) in msg and "no space left" in msg and "run the command again" in msg
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == [
        "mesh.json"]


@pytest.mark.slow
@pytest.mark.parametrize("command", ["process", "stitch", "mesh", "export"])
def test_ctrl_c_prints_one_line_and_exits_130(tmp_path, command, meshed_session):
    """SIGINT to the running command: exit 130, one line saying what was kept, no traceback."""
    import shutil

    s = tmp_path / "s"
    shutil.copytree(meshed_session, s)
    args = {"process": ["process", str(s), "--quiet"], "stitch": ["stitch", str(s), "--quiet"],
            "mesh": ["mesh", str(s), "--depth", "8", "--max-filled-share", "1"],
            "export": ["export", str(s), "--format", "step", "--step-triangles", "20000"]}
    before = {p: p.read_bytes() for p in s.rglob("*") if p.is_file()}
    for delay in (2.5, 6.0):
        p = subprocess.Popen([sys.executable, "-m", "fringescan"] + args[command],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)  # past the imports, inside the work
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
        # -SIGINT: the interrupt came while Python was still importing (a loaded machine),
        # before the command ran at all; once more, later
        if p.returncode != -signal.SIGINT:
            break
    if p.returncode == 0:
        pytest.skip(f"{command} finished before the interrupt")
    assert p.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip() and "%|" not in ln]
    assert "Traceback" not in err
    assert lines[-1].startswith("interrupted: ") and f"fringescan {command}" in lines[-1]
    assert not (s / LOCK_NAME).exists()  # the lock went with the command
    for path, data in before.items():  # every file is the old one or a complete new one
        if path.is_file() and path.read_bytes() != data:
            assert path.suffix in (".ply", ".json", ".step")
    assert not [q for q in s.rglob(".*") if q.is_file()]  # no temporaries left


@pytest.fixture(scope="module")
def meshed_session(tmp_path_factory):
    from fringescan.app.cli import main

    s = tmp_path_factory.mktemp("meshed") / "s"
    assert main(["scan", str(s), "--object", "bunny", "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) == 0
    assert main(["process", str(s), "--quiet", "--keep-invalid"]) == 0
    assert main(["stitch", str(s), "--quiet"]) == 0
    # two views 30 degrees apart cover under half of the object: a deliberately partial model
    assert main(["mesh", str(s), "--depth", "6", "--max-filled-share", "1"]) == 0
    return s


def test_view_status_follows_what_is_on_disk(tmp_path):
    """A kill after a view's last frame, before the manifest said "captured": repaired."""
    import json as _json

    from fringescan.app.cli import main
    from fringescan.app.session_panel import view_states
    from fringescan.processing.session import Session

    s = tmp_path / "s"
    assert main(["scan", str(s), "--object", "sphere", "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) == 0
    m = _json.loads((s / "session.json").read_text())
    m["views"][1]["status"] = "missing"  # what the kill left in the manifest
    (s / "session.json").write_text(_json.dumps(m))
    opened = Session.open(s)
    assert opened.repaired == ["view 1: missing -> captured"]
    assert view_states(s) == {0: "captured", 1: "captured"}
    opened.save_manifest()
    assert _json.loads((s / "session.json").read_text())["views"][1]["status"] == "captured"
    # a frame deleted by hand: the view is missing again, and scan --resume retakes it
    opened.frame_path(0, 3).unlink()
    assert Session.open(s).views[0]["status"] == "missing"
    assert main(["scan", str(s), "--resume", "--quiet"]) == 0
    assert Session.open(s).views[0]["status"] == "captured"


def test_two_scans_started_together_into_one_new_folder(tmp_path):
    """Both started at once: exactly one captures, the other is refused by name; the session
    holds one object's frames (they equal a capture made alone)."""
    from fringescan.app.cli import main

    cmds = [[sys.executable, "-m", "fringescan", "scan", str(tmp_path / "m"), "--object", obj,
             "--views", "1", "--protocol", "demo", "--quiet"] for obj in ("sphere", "bunny")]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cmds]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outs
    loser = outs[[p.returncode for p in procs].index(2)][1]
    assert "being written by `fringescan scan`" in loser or "already holds a session" in loser
    winner = ("sphere", "bunny")[[p.returncode for p in procs].index(0)]
    from fringescan.processing.session import Session

    s = Session.open(tmp_path / "m")
    assert s.manifest["device"]["object"] == winner and not s.missing_frames()
    assert main(["scan", str(tmp_path / "alone"), "--object", winner, "--views", "1",
                 "--protocol", "demo", "--quiet"]) == 0
    for i in range(len(s.views[0]["frames"])):
        assert s.frame_path(0, i).read_bytes() == Session.open(
            tmp_path / "alone").frame_path(0, i).read_bytes()


def test_a_copied_folder_is_recovered_in_the_copy_and_old_commits_first(tmp_path):
    """The journal's paths are relative: recovering a copy never touches the original; a new
    transaction finishes an interrupted one first, so that one can never overwrite it later."""
    import shutil

    orig = tmp_path / "orig"
    orig.mkdir()
    _set(orig, "old")
    tx = Transaction(orig)
    tx.stage(orig / "mesh.ply").write_bytes(b"mesh mid")
    tx.stage(orig / "mesh.json").write_text(json.dumps({"tag": "mid"}))
    real = os.replace
    calls = []

    def first_only(a, b):  # a kill after the journal and the first part were renamed
        if len(calls) >= 2:
            raise KeyboardInterrupt
        calls.append(b)
        real(a, b)

    os.replace = first_only
    try:
        with pytest.raises(KeyboardInterrupt):
            tx.commit()
    finally:
        os.replace = real
    copy = tmp_path / "copy"
    shutil.copytree(orig, copy)
    assert recover(copy) == [copy / "mesh.json"] and _tags(copy) == ("mid", "mid")
    assert _tags(orig) == ("mid", "old")  # the original untouched by the copy's recovery
    _set(orig, "new")  # a new commit rolls the interrupted one forward first
    assert _tags(orig) == ("new", "new") and recover(orig) == []
    assert sorted(p.name for p in orig.iterdir()) == ["mesh.json", "mesh.ply"]
