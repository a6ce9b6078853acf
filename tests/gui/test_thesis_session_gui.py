"""Issue 13 item 2 done-means and issue 16's window part: the session panel's buttons run the
shipped ``thesis-session`` graph (or the editor's), and process a two-camera session.

- The same model three ways: the panel's Process + Stitch + mesh, the editor's Run of the
  loaded ``thesis-session`` and ``fringescan run thesis-session``, on the 320 x 256 sphere rig
  of ``tests/test_session_graph.py`` (2 views 30 degrees apart). The editor's graph has the
  Poisson depth lowered to 6 and the filled-share limit raised to 1 (two views of a sphere
  cover under half of it): the panel only gives the command line's model if it takes those
  parameters from the editor (at the built-in depth 8 the meshes differ by far more than
  Poisson's run-to-run noise, and at the built-in limit the mesh is refused).
- A two-camera session (``fringescan stereo scan``, the quarter-resolution rig of
  ``tests/test_stereo.py``): the panel's Process measures it by both cameras, draws each
  view's cloud as it finishes and states its quality; the clouds are checked against the
  rig's sphere.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QSettings

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
RIG_CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}
#: the virtual rig's sphere: 50 mm radius, centred on the turntable axis (so in every view)
SPHERE_CENTRE = np.array([0.0, 0.0, 1100.0])
SPHERE_RADIUS_MM = 50.0


def _campaign():
    path = ROOT / "benchmarks" / "kill_campaign.py"
    spec = importlib.util.spec_from_file_location("fringescan_kill_campaign_tsg", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up while defined
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    """The 2-view sphere session of tests/test_session_graph.py, captured, unprocessed."""
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    work = tmp_path_factory.mktemp("thesis_session_gui")
    rig = work / "rig.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, RIG_CONFIG))
    session = work / "captured"
    assert main(["scan", str(session), "--rig", str(rig), "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) == 0
    return session


@pytest.fixture
def window(qtbot, tmp_path):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat))
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    qtbot.waitUntil(lambda: w.viewport.plotter is not None, timeout=30000)
    yield w
    w.session_panel.cancel()
    w.session_panel.wait(20000)
    w.editor.cancel()
    w.editor.wait(20000)
    w.close()


def test_the_panel_runs_the_shipped_session_graph_without_an_editor(qtbot, tmp_path):
    """Without the editor's session graph, the buttons run the shipped thesis-session."""
    from fringescan.app.session_panel import SessionPanel
    from fringescan.plugins.graph import Graph

    panel = SessionPanel()
    qtbot.addWidget(panel)
    g, origin = panel.session_graph()
    assert origin == "shipped"
    assert g.to_dict() == Graph.load(ROOT / "resources" / "graphs"
                                     / "thesis-session.json").to_dict()
    # an editor holding a per-view graph: still the shipped session graph for the model
    per_view = Graph.load(ROOT / "resources" / "graphs" / "thesis-sculpture.json")
    panel.graph_provider = lambda: per_view
    assert panel.session_graph()[1] == "shipped"
    # two aggregates: which one to run is not clear, refused by name
    two = Graph.load(ROOT / "resources" / "graphs" / "thesis-session.json")
    two.add_node("session.views", node_id="views2")
    panel.graph_provider = lambda: two
    panel.folder.setText(str(tmp_path))
    assert not panel.build_model()
    assert "2 session.views nodes (views, views2)" in panel.last_message


@pytest.mark.slow
def test_panel_editor_and_run_give_the_same_model(window, qtbot, captured, tmp_path):
    from fringescan.app.cli import main

    kc = _campaign()
    by_panel, by_editor, by_cli = tmp_path / "panel", tmp_path / "editor", tmp_path / "cli"
    for d in (by_panel, by_editor, by_cli):
        shutil.copytree(captured, d)
    w, panel, editor = window, window.session_panel, window.editor
    editor.load_graph(ROOT / "resources" / "graphs" / "thesis-session.json")
    assert editor.set_param("mesh", "depth", 6)[0]
    assert editor.set_param("model", "max_filled_share", 1.0)[0]
    assert panel.session_graph()[1] == "editor"

    # the panel's buttons: Process (the views aggregate's per-view graph), then Stitch + mesh
    w.open_session(by_panel)
    processed = []
    panel.view_processed.connect(lambda v, r: processed.append(v))
    with qtbot.waitSignal(panel.process_finished, timeout=300000) as blocker:
        assert panel.process()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert sorted(blocker.args[0]) == processed == [0, 1]
    assert panel.ring.states == {0: "processed", 1: "processed"}
    qtbot.waitUntil(lambda: w.viewport.actor_names() == ["view_000", "view_001"],
                    timeout=20000)
    with qtbot.waitSignal(panel.model_finished, timeout=400000) as blocker:
        panel.model_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    result = blocker.args[0]
    ran = {n["id"]: n for n in result["graph"]["nodes"]}
    assert ran["mesh"]["params"]["depth"] == 6  # the editor's parameter, not the built-in 8
    assert ran["views"]["type"] == "session.processed_views"  # the clouds Process wrote
    # recorded for the exports' provenance, as `fringescan mesh` records its parameters
    info = json.loads((by_panel / "model" / "mesh.json").read_text())
    assert info["parameters"]["depth"] == 6 and info["parameters"]["max_filled_share"] == 1.0
    assert Path(result["textured"]).is_file()  # the viewport's textured copy
    assert panel.last_message.startswith("model: ")

    # the editor's Run of the same graph, on another copy; per-view states shown on the node
    events: list[tuple] = []
    editor.item_state_changed.connect(lambda *e: events.append(e))
    with qtbot.waitSignal(editor.run_finished, timeout=400000):
        assert editor.run({"views": {"path": str(by_editor)}})
    qtbot.waitUntil(lambda: not editor.is_running, timeout=10000)
    per_view = [(e[1], e[2]) for e in events if e[0] == "views"]
    for v in ("view 0", "view 1"):
        assert per_view.index((v, "running")) < per_view.index((v, "done")), per_view
    assert {k: s for k, (s, _) in editor.item_states["views"].items()} == {
        "view 0": "done", "view 1": "done"}
    assert "points" in editor.item_states["views"]["view 0"][1]  # its quality line
    assert editor.node_state("model")[0] == "done"

    # the command line
    assert main(["run", "thesis-session", "--quiet", "--set", f"views.path={by_cli}",
                 "--set", "mesh.depth=6", "--set", "model.max_filled_share=1"]) == 0

    regs = {d.name: json.loads((d / "model" / "registration.json").read_text())
            for d in (by_panel, by_editor, by_cli)}
    meshes = {d.name: (d / "model" / "mesh.ply").read_bytes()
              for d in (by_panel, by_editor, by_cli)}
    for name in ("panel", "editor"):
        assert regs[name]["views"] == regs["cli"]["views"] == [0, 1]
        assert regs[name]["angles_deg"] == regs["cli"]["angles_deg"] == [0.0, 30.0]
        # POSE_TOL (1e-6 mm): two uninterrupted runs differ by ~3e-11, any real change > 1e-3
        assert kc.pose_difference(regs[name], regs["cli"]) < kc.POSE_TOL, name
        ok, max_mm, moved = kc.mesh_matches(meshes[name], meshes["cli"])
        assert ok, f"{name}: meshes differ: {max_mm} mm, {moved:.4%} of vertices moved"
    # the per-view clouds are bit for bit the same (same per-view graph, same frames)
    for v in (0, 1):
        body = {d.name: (d / f"view_{v:03d}" / "results" / "points.ply").read_bytes()
                .split(b"end_header")[1] for d in (by_panel, by_editor, by_cli)}
        assert body["panel"] == body["editor"] == body["cli"]


@pytest.fixture(scope="module")
def two_camera(tmp_path_factory):
    """A 2-view two-camera session of the sphere at a quarter of the rig's resolution."""
    from fringescan.app.cli import main

    root = tmp_path_factory.mktemp("two_camera") / "s"
    assert main(["stereo", "scan", str(root), "--object", "sphere", "--camera-size", "320x256",
                 "--protocol", "fast-4step", "--views", "2", "--step-deg", "30",
                 "--quiet"]) == 0
    return root


@pytest.mark.slow
def test_panel_processes_a_two_camera_session(window, qtbot, two_camera, tmp_path):
    from fringescan.processing.session import read_ply

    session = tmp_path / "s"
    shutil.copytree(two_camera, session)
    w, panel = window, window.session_panel
    w.open_session(session)
    assert panel.ring.states == {0: "captured", 1: "captured"}
    results: dict[int, dict] = {}
    panel.view_processed.connect(lambda v, r: results.__setitem__(v, r))
    with qtbot.waitSignal(panel.process_finished, timeout=300000):
        assert panel.process()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert sorted(results) == [0, 1]
    assert panel.ring.states == {0: "processed", 1: "processed"}
    # each cloud drawn as its view finished (Process's per-view signal), placed by its angle
    qtbot.waitUntil(lambda: w.viewport.actor_names() == ["view_000", "view_001"],
                    timeout=20000)
    for v, r in results.items():
        assert r["problem"] is None
        # the two-camera quality line (both cameras' ambiguous orders, left-right
        # rejections, uncertainty, the camera-projector agreement), on the ring after reopening
        assert "camera 1" in r["quality_text"] and "left-right rejected" in r["quality_text"]
        assert panel.ring.reasons[v] == f"view {v}: processed \u2014 {r['quality_text']}"
        ply = read_ply(session / f"view_{v:03d}" / "results" / "points.ply")
        pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)
        # the PLY keeps the points with a finite normal (as for one camera)
        assert r["n_points"] > 1500 and 1000 < pts.shape[0] <= r["n_points"]
        res = np.linalg.norm(pts - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS_MM
        # the bound of tests/test_stereo.py at this resolution: ~0.04 mm per point, so the
        # median of ~2000 points is good to ~0.002 mm; 0.03 mm bounds the interpolation bias
        # across the mesh's facets (measured -0.01 mm there)
        assert abs(np.median(res)) < 0.03, np.median(res)
        assert np.percentile(np.abs(res), 99) < 0.5
    # resuming: nothing left, said so; the stored quality is the processed state's reason
    assert not panel.process()
    assert panel.status.text().startswith("every captured view is processed already")

    # Stitch + mesh afterwards, with the editor's thesis-session (two views of a sphere are
    # a deliberately partial model), and the same graph through `fringescan run`, whose
    # session.views measures the two cameras as Process did: the same model
    from fringescan.app.cli import main
    from fringescan.processing.export import read_ply_mesh

    kc = _campaign()
    w.editor.load_graph(ROOT / "resources" / "graphs" / "thesis-session.json")
    assert w.editor.set_param("mesh", "depth", 6)[0]
    assert w.editor.set_param("model", "max_filled_share", 1.0)[0]
    with qtbot.waitSignal(panel.model_finished, timeout=400000):
        panel.model_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    by_cli = tmp_path / "cli"
    shutil.copytree(two_camera, by_cli)
    assert main(["run", "thesis-session", "--quiet", "--set", f"views.path={by_cli}",
                 "--set", "mesh.depth=6", "--set", "model.max_filled_share=1"]) == 0
    for v in (0, 1):
        assert ((session / f"view_{v:03d}" / "results" / "points.ply").read_bytes()
                == (by_cli / f"view_{v:03d}" / "results" / "points.ply").read_bytes())
    regs = [json.loads((d / "model" / "registration.json").read_text())
            for d in (session, by_cli)]
    assert kc.pose_difference(*regs) < kc.POSE_TOL
    ok, max_mm, moved = kc.mesh_matches((session / "model" / "mesh.ply").read_bytes(),
                                        (by_cli / "model" / "mesh.ply").read_bytes())
    assert ok, f"meshes differ: {max_mm} mm, {moved:.4%} of vertices moved"
    # the measured part of the mesh lies on the sphere: view 0 is the model's frame, and the
    # cloud's median is within 0.03 mm (above); the depth-6 surface (cell ~1.7 mm) departs
    # from a 50 mm sphere by a sagitta h^2 / (8 R) ~ 0.007 mm, so 0.05 mm bounds the sum
    # (measured 0.002 mm). (The two-camera calibration has no turntable axis: view 1 is
    # placed by global registration alone, and any turn about the centre fits a sphere.)
    mesh = read_ply_mesh(session / "model" / "mesh.ply")
    seen = ~np.asarray(mesh.vertex_filled, bool)
    res = np.linalg.norm(np.asarray(mesh.vertices)[seen] - SPHERE_CENTRE, axis=1)
    assert seen.sum() > 1000 and abs(np.median(res - SPHERE_RADIUS_MM)) < 0.05
