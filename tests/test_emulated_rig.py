"""The emulated rig end to end: real driver libraries, a virtual truth.

``examples/rigs/emulated.yml``: the Basler driver against pylon's own camera
emulation (each frame is the virtual scene's render of the pattern on the
projector, handed to pylon as an image file, triggered and grabbed through the
SDK), the screen projector on screen 1 of a private two-screen Xvfb, the GRBL
driver against the GRBL emulator on a pseudo-terminal. The scene renders
exactly what the virtual rig renders (same per-frame noise seeds, 8-bit
patterns shown unchanged by an 8-bit screen, Mono16 bit-exact through pylon),
so the emulated session must hold the virtual rig's frames bit for bit; its
mesh then meets the virtual rig's mesh bounds (tests/test_registration_virtual.py).

The camera is binned by 2 (640 x 512, f = 2835 / 2 px: the same field) to keep
CI time; that is the rig file's only change.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pypylon", reason="pypylon is not installed (pip install fringescan[basler])")
pytest.importorskip("serial", reason="pyserial is not installed (pip install fringescan[serial])")
pytest.importorskip("PySide6", reason="the screen projector's window needs PySide6")

ROOT = Path(__file__).resolve().parents[1]
BINNED = {"camera_size": [640, 512], "camera_f_px": 2835.0 / 2}


@pytest.fixture()
def emulated_rig(tmp_path, two_screen_display, monkeypatch):
    """The shipped emulated rig file, camera binned, projector on the private Xvfb."""
    from fringescan.devices.rig import load_rig_file, save_rig_file

    monkeypatch.setenv("PYLON_CAMEMU", "1")
    spec = load_rig_file(ROOT / "examples" / "rigs" / "emulated.yml")
    spec["scene"]["config"] = dict(BINNED)
    spec["projector"]["display"] = two_screen_display
    path = tmp_path / "emulated.yml"
    save_rig_file(path, spec)
    return path


def _frames(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.glob("view_*/frames/*.png"))}


def test_emulated_rig_frames_are_the_virtual_rigs(tmp_path, emulated_rig):
    """Two views: every frame through pylon, the screen and GRBL equals the virtual rig's."""
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    assert main(["scan", str(tmp_path / "emu"), "--rig", str(emulated_rig), "--views", "2",
                 "--protocol", "demo", "--quiet"]) == 0
    save_rig_file(tmp_path / "virtual.yml",
                  virtual_rig_spec("bunny", 0, dict(BINNED, projector_bits=8)))
    assert main(["scan", str(tmp_path / "virt"), "--rig", str(tmp_path / "virtual.yml"),
                 "--views", "2", "--protocol", "demo", "--quiet"]) == 0
    emu, virt = _frames(tmp_path / "emu"), _frames(tmp_path / "virt")
    assert len(emu) == 2 * 14 and emu.keys() == virt.keys()
    assert [k for k in emu if emu[k] != virt[k]] == []
    m = json.loads((tmp_path / "emu" / "session.json").read_text())
    dev = m["device"]
    assert dev["kind"] == "rig"
    assert dev["camera_device"]["driver"] == "basler"
    assert dev["camera_device"]["serial"] == "0815-0000"
    assert dev["projector_device"]["driver"] == "screen"
    assert dev["turntable_device"]["driver"] == "grbl-serial"
    frames = m["views"][1]["frames"]
    assert all(f["retries"] == 0 for f in frames)
    assert all(f["presented_at"] <= f["timestamp"] for f in frames)


@pytest.mark.slow
def test_emulated_rig_scans_the_bunny_to_the_virtual_rigs_accuracy(tmp_path, emulated_rig,
                                                                     capsys):
    """12 x 30 degrees, demo protocol, from the command line: scan, process, stitch, mesh.

    Bounds as the virtual rig's mesh test (same binned camera, same Poisson depth 8): 0.3
    mm RMS and 0.6 mm at the 95th percentile against the true bunny, watertight.
    """
    from fringescan.app.cli import main
    from fringescan.devices.virtual import RigConfig, load_mesh
    from fringescan.processing.meshing import Mesh, compare_meshes, mesh_properties

    s = tmp_path / "bunny"
    assert main(["scan", str(s), "--rig", str(emulated_rig), "--views", "12", "--step-deg",
                 "30", "--protocol", "demo", "--quiet"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("capture loop:"))
    print(f"\nemulated rig, 12 views: {line}")
    assert "0 dropped, 0 retried" in line
    assert main(["process", str(s), "--quiet"]) == 0
    assert main(["stitch", str(s), "--quiet"]) == 0
    reg = json.loads((s / "model" / "registration.json").read_text())
    assert all(d["merged"] for d in reg["diagnostics"])
    assert main(["mesh", str(s), "--depth", "8"]) == 0
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(s / "model" / "mesh.ply"))
    mesh = Mesh(np.asarray(m.vertices), np.asarray(m.triangles))
    cfg = RigConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in BINNED.items()})
    gt = load_mesh("bunny")
    ref = Mesh(np.asarray(gt.vertices) + np.asarray(cfg.turntable_axis_point_mm),
               np.asarray(gt.triangles))
    res = compare_meshes(mesh.vertices, ref, max_distance_mm=3.0)
    props = mesh_properties(mesh)
    print(f"emulated-rig mesh: {props['triangles']} triangles, RMS {res['rms_mm']:.3f} mm, "
          f"p95 {res['p95_mm']:.3f} mm, excluded {res['n_excluded']} of {len(mesh.vertices)}")
    assert props["watertight"]
    assert res["rms_mm"] <= 0.3 and res["p95_mm"] <= 0.6
    assert res["n_excluded"] <= 0.02 * len(mesh.vertices)
    assert os.environ.get("PYLON_CAMEMU") == "1"
