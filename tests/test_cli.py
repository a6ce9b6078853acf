"""The command line as a user runs it: scan, interrupt, resume, process, run, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.processing.session import Session, read_ply


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fringescan", *args], capture_output=True,
                          text=True, timeout=600)


def test_help_explains_units():
    out = run_cli("scan", "--help")
    assert out.returncode == 0
    for word in ("degrees", "projector", "mm"):
        assert word in out.stdout
    top = run_cli("--help")
    assert "millimetres" in top.stdout and "process" in top.stdout


def test_protocols_lists_table_4_1_timing(capsys):
    assert main(["protocols"]) == 0
    out = capsys.readouterr().out
    # thesis-sculpture projects at 9 bits: Table 4.1 gives 24 fps and 4.22 ms.
    assert "thesis-sculpture" in out and "24 fps" in out and "4.22 ms" in out


def test_nodes_lists_builtin_nodes(capsys):
    assert main(["nodes"]) == 0
    out = capsys.readouterr().out
    for name in ("phase.phase_set", "unwrap.temporal", "geometry.triangulate"):
        assert name in out


def test_unknown_object_and_missing_session_are_clear_errors(tmp_path, capsys):
    assert main(["scan", str(tmp_path / "s"), "--object", "teapot"]) == 2
    assert "unknown object 'teapot'" in capsys.readouterr().err
    assert main(["process", str(tmp_path / "nothing")]) == 2
    assert "no session folder" in capsys.readouterr().err


@pytest.mark.slow
def test_scan_interrupt_resume_process(tmp_path):
    """Kill a capture mid-way: finished frames stay readable, process refuses, resume completes."""
    out = tmp_path / "sess"
    proc = subprocess.Popen([sys.executable, "-m", "fringescan", "scan", str(out), "--object",
                             "sphere", "--views", "2", "--protocol", "demo", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # Wait until some frames exist, then kill without warning (as a power cut would).
    deadline = time.time() + 300
    while time.time() < deadline:
        frames = list(out.glob("view_000/frames/*.png"))
        if len(frames) >= 5:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    frames = sorted(out.glob("view_*/frames/*.png"))
    assert frames, "no frame was written before the kill"
    for f in frames:  # every finished frame is complete and readable
        assert cv2.imread(str(f), cv2.IMREAD_UNCHANGED) is not None, f

    refused = run_cli("process", str(out))
    assert refused.returncode == 2
    assert "incomplete" in refused.stderr and "frames missing" in refused.stderr
    assert "Traceback" not in refused.stderr

    resumed = run_cli("scan", str(out), "--resume", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    s = Session.open(out)
    assert not s.missing_frames()

    done = run_cli("process", str(out), "--quiet")
    assert done.returncode == 0, done.stderr
    for v in (0, 1):
        ply = read_ply(out / f"view_{v:03d}" / "results" / "points.ply")
        assert ply["x"].size > 10000
    manifest = json.loads((out / "session.json").read_text())
    assert all(v["status"] == "processed" for v in manifest["views"])


@pytest.mark.slow
def test_resumed_frames_equal_uninterrupted_ones(tmp_path):
    """Per-frame noise seeds: a frame captured after a resume is the same frame."""
    a = tmp_path / "a"
    assert main(["scan", str(a), "--object", "plane", "--views", "1", "--protocol",
                 "fast-4step", "--quiet"]) == 0
    s = Session.open(a)
    victim = s.frame_path(0, 5)
    original = cv2.imread(str(victim), cv2.IMREAD_UNCHANGED)
    victim.unlink()
    assert main(["scan", str(a), "--resume", "--quiet"]) == 0
    np.testing.assert_array_equal(cv2.imread(str(victim), cv2.IMREAD_UNCHANGED), original)


def test_process_rejects_wrong_size_frame(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["scan", str(out), "--object", "plane", "--views", "1", "--protocol",
                 "demo", "--quiet"]) == 0
    f = Session.open(out).frame_path(0, 0)
    cv2.imwrite(str(f), np.zeros((10, 12), np.uint16))
    assert main(["process", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "12x10" in err and "1280x1024" in err


def test_run_graph_with_bad_override_is_clear(capsys):
    assert main(["run", "thesis-sculpture", "--set", "nonsense"]) == 2
    assert "NODE.PARAM=VALUE" in capsys.readouterr().err
    assert main(["run", "no-such-graph"]) == 2
    assert "no graph file" in capsys.readouterr().err


def test_module_entry_points_exist():
    root = Path(__file__).resolve().parents[1]
    assert (root / "app" / "__main__.py").is_file()
    out = run_cli("--version")
    assert out.returncode == 0 and "fringescan" in out.stdout
