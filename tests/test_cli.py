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


def _readme_capture(tmp_path, periods=(2048, 32)) -> Path:
    """The README's worked example: frames from 'other hardware' plus hand-written files.

    The frames come from the virtual rig (a plane), saved as 8-bit PNG under the
    README's names; calibration.yml and session.json are written as a user would.
    """
    from fringescan.devices.virtual import VirtualRig
    from fringescan.processing.patterns import fringe_patterns
    from fringescan.processing.session import Calibration, save_calibration

    rig = VirtualRig(mesh="plane", rng=0)
    root = tmp_path / "my_capture"
    (root / "view_000" / "frames").mkdir(parents=True)
    save_calibration(root / "calibration.yml",
                     Calibration(rig.camera_model(), rig.projector_model()))
    frames = []
    for name, period in zip(("coarse", "fine"), periods, strict=True):
        for k, pattern in enumerate(fringe_patterns(period, 4)):
            img = (rig.render(pattern) >> 6).astype(np.uint8)  # 14-bit -> 8-bit
            file = f"frames/{name}_{k}.png"
            cv2.imwrite(str(root / "view_000" / file), img)
            frames.append({"kind": "fringe", "file": file, "axis": "x", "period_px": period,
                           "shift_rad": k * np.pi / 2})
    manifest = {"format": "fringescan-session", "version": 1,
                "camera": {"width": 1280, "height": 1024, "bit_depth": 8},
                "views": [{"index": 0, "angle_deg": 0, "folder": "view_000", "frames": frames}]}
    (root / "session.json").write_text(json.dumps(manifest, indent=1))
    return root


@pytest.mark.slow
def test_readme_worked_example_processes(tmp_path):
    from fringescan.devices.virtual import VirtualRig

    root = _readme_capture(tmp_path)
    done = run_cli("process", str(root), "--quiet")
    assert done.returncode == 0, done.stderr
    ply = read_ply(root / "view_000" / "results" / "points.ply")
    pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)
    truth = VirtualRig(mesh="plane").ground_truth().points[ply["row"].astype(int),
                                                          ply["col"].astype(int)]
    d = np.linalg.norm(pts - truth, axis=1)
    # 8-bit frames: quantisation q = 1 level against b ~ 0.4 * 255 / 2 ~ 50 levels gives a
    # phase noise ~ sqrt(2/4) * (q / sqrt(12)) / b ~ 0.004 rad at 32 px -> 0.02 px ->
    # ~0.02 mm, plus the camera noise scaled down by 64: median well under 0.1 mm.
    assert ply["x"].size > 500_000
    assert np.median(d) < 0.1


@pytest.mark.slow
def test_readme_worked_example_without_a_calibration_gives_phase_maps(tmp_path):
    """Issue 10: a user with only images (the README's hand-written session, no calibration)
    gets the unwrapped phase and the projector-coordinate map from the command line."""
    import json as _json

    from fringescan.devices.virtual import VirtualRig
    from fringescan.processing.session import read_image

    root = _readme_capture(tmp_path)
    (root / "calibration.yml").unlink()
    m = _json.loads((root / "session.json").read_text())
    m["calibration"] = None
    m["projector"] = {"width": 1920, "height": 1080}  # the extent comes from the session
    (root / "session.json").write_text(_json.dumps(m))
    refused = run_cli("process", str(root), "--quiet")
    assert refused.returncode == 2 and "--outputs phase" in refused.stderr
    done = run_cli("process", str(root), "--quiet", "--outputs", "phase")
    assert done.returncode == 0, done.stderr
    res = root / "view_000" / "results"
    u = read_image(res / "projector_u.tiff")
    assert u.dtype == np.float32 and (res / "unwrapped_phase_x_P32.tiff").is_file()
    assert (res / "wrapped_phase_x_P2048.tiff").is_file()
    truth = VirtualRig(mesh="plane").ground_truth().projector_uv[..., 0]
    ok = np.isfinite(u) & np.isfinite(truth)
    # 8-bit frames at 32 px: phase noise ~0.004 rad (above) is ~0.02 projector px
    assert ok.mean() > 0.3 and np.median(np.abs(u[ok] - truth[ok])) < 0.1


def test_period_list_that_cannot_unwrap_is_refused(tmp_path):
    root = tmp_path / "bad"
    (root / "view_000" / "frames").mkdir(parents=True)
    from fringescan.processing.camera import PinholeModel
    from fringescan.processing.session import Calibration, save_calibration

    cam = PinholeModel.from_fov((64, 48), 100.0)
    prj = PinholeModel.from_fov((1920, 1080), 2400.0, t=[-600.0, 0, 0])
    save_calibration(root / "calibration.yml", Calibration(cam, prj))
    frames = []
    for period in (512.0, 32.0):  # 512 px holds 3.75 fringes on a 1920 px projector
        for k in range(4):
            file = f"frames/p{period:g}_{k}.png"
            img = np.full((48, 64), 100 + 20 * k, np.uint8)
            img[:, ::2] += 50
            cv2.imwrite(str(root / "view_000" / file), img)
            frames.append({"kind": "fringe", "file": file, "axis": "x", "period_px": period,
                           "shift_rad": k * np.pi / 2})
    manifest = {"format": "fringescan-session", "version": 1,
                "camera": {"width": 64, "height": 48, "bit_depth": 8},
                "views": [{"index": 0, "folder": "view_000", "frames": frames}]}
    (root / "session.json").write_text(json.dumps(manifest))
    out = run_cli("process", str(root), "--quiet")  # these synthetic frames fail the checks
    assert out.returncode == 2 and "fails its checks" in out.stderr
    out = run_cli("process", str(root), "--quiet", "--no-check")  # the unwrapper refuses too
    assert out.returncode == 2
    assert "cannot unwrap" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_rescan_replaces_one_view(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["scan", str(out), "--object", "sphere", "--views", "2", "--step-deg", "90",
                 "--protocol", "fast-4step", "--quiet"]) == 0
    assert main(["process", str(out), "--quiet"]) == 0
    s = Session.open(out)
    before = [cv2.imread(str(s.frame_path(v, 5)), cv2.IMREAD_UNCHANGED) for v in (0, 1)]
    assert main(["scan", str(out), "--rescan", "1", "--quiet"]) == 0
    s = Session.open(out)
    after = [cv2.imread(str(s.frame_path(v, 5)), cv2.IMREAD_UNCHANGED) for v in (0, 1)]
    np.testing.assert_array_equal(after[0], before[0])  # view 0 untouched
    # view 1 is a new capture: same scene, new noise (its rescan count enters the seed)
    assert not np.array_equal(after[1], before[1])
    assert np.abs(after[1].astype(int) - before[1].astype(int)).mean() < 200
    v1 = s.views[1]
    assert v1["rescans"] == 1 and v1["status"] == "captured" and "results" not in v1
    assert not (out / "view_001" / "results" / "points.ply").exists()
    assert (out / "view_000" / "results" / "points.ply").exists()


def test_manual_turntable_without_a_terminal_is_a_clear_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fringescan", "scan", str(tmp_path / "m"),
                          "--object", "plane", "--views", "1", "--protocol", "fft-single",
                          "--turntable", "manual", "--quiet"],
                         capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=300)
    assert out.returncode == 2
    assert "needs a terminal" in out.stderr and "Traceback" not in out.stderr


def test_scan_defaults_are_the_thesis_sculpture_session():
    from fringescan.app.cli import build_parser

    args = build_parser().parse_args(["scan", "out"])
    assert (args.views, args.step_deg, args.protocol) == (12, 30.0, "thesis-sculpture")
