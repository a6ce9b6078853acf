"""Issue 13 item 2: one graph holds a whole session (``session.views`` -> register -> mesh).

The shipped ``thesis-session`` graph, run through ``fringescan run``, must give the model the
session panel's buttons give (``fringescan process`` + ``stitch`` + ``mesh``): the same
registration poses and the same mesh up to Poisson's run-to-run noise (the kill campaign's
criterion, ``benchmarks/kill_campaign.py::mesh_matches``).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from fringescan.plugins.graph import Graph, GraphError, ResultCache
from fringescan.plugins.registry import Registry, discover
from fringescan.plugins.session_nodes import NODES as SESSION_NODES
from fringescan.plugins.session_nodes import load_session_graph, model_graph

HERE = Path(__file__).resolve().parent
#: The kill campaign's small rig: 320x256 px, 8-bit projector, a sphere, 2 views 30 deg apart
#: with the demo protocol (about 3 s to capture here).
RIG_CONFIG = {"camera_size": [320, 256], "camera_f_px": 2835 / 4, "projector_bits": 8}


def _campaign():
    path = HERE.parent / "benchmarks" / "kill_campaign.py"
    spec = importlib.util.spec_from_file_location("fringescan_kill_campaign_sg", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up while defined
    spec.loader.exec_module(mod)
    return mod


def _registry() -> Registry:
    """Every discovered node type plus the session nodes (registered by hand until the
    ``fringescan.nodes`` entry point ``session`` is installed)."""
    reg = discover()
    for cls in SESSION_NODES:
        if cls.type_name not in reg:
            reg.register(cls, origin="session")
    return reg


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    from fringescan.app.cli import main
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    work = tmp_path_factory.mktemp("session_graph")
    rig = work / "rig.yml"
    save_rig_file(rig, virtual_rig_spec("sphere", 0, RIG_CONFIG))
    session = work / "captured"
    assert main(["scan", str(session), "--rig", str(rig), "--views", "2", "--step-deg", "30",
                 "--protocol", "demo", "--quiet"]) == 0
    return session


@pytest.fixture
def with_session_nodes(monkeypatch):
    import fringescan.plugins.registry as registry

    reg = _registry()
    monkeypatch.setattr(registry, "default_registry", lambda: reg)
    return reg


@pytest.mark.slow
def test_thesis_session_run_gives_the_panels_model(captured, tmp_path, with_session_nodes,
                                                  capsys):
    from fringescan.app.cli import main

    kc = _campaign()
    by_cli, by_graph, by_parts = tmp_path / "cli", tmp_path / "graph", tmp_path / "parts"
    shutil.copytree(captured, by_cli)
    shutil.copytree(captured, by_graph)
    # the session panel's buttons: process, then stitch + mesh (depth 6 to stay fast)
    assert main(["process", str(by_cli), "--quiet"]) == 0
    shutil.copytree(by_cli, by_parts)
    assert main(["stitch", str(by_cli), "--quiet"]) == 0
    # two views of a sphere cover under half of it: both paths told it is deliberately partial
    assert main(["mesh", str(by_cli), "--depth", "6", "--max-filled-share", "1"]) == 0
    capsys.readouterr()
    assert main(["run", "thesis-session", "--quiet", "--set", f"views.path={by_graph}",
                 "--set", "mesh.depth=6", "--set", "model.max_filled_share=1"]) == 0
    # each view's state and figures, as `process` prints them, and a summary; never "no
    # quality figures" for a graph whose views node measured every view
    out = capsys.readouterr().out
    view_lines = [ln for ln in out.splitlines() if ln.startswith("view ")]
    assert len(view_lines) == 2 and all(" points, valid " in ln for ln in view_lines), out
    assert "no quality figures" not in out
    assert "quality: 2 views (2 done)" in out, out
    # the panel's Stitch + mesh: the graph's own nodes after session.views, on the clouds
    # that processing wrote (session.processed_views in its place)
    g = load_session_graph(registry=with_session_nodes)
    g.set_param("mesh", "depth", 6)
    g.set_param("model", "max_filled_share", 1.0)
    part = model_graph(g, by_parts)
    assert [part.node_type(n) for n in part.topological_order()] == [
        "session.processed_views", "stitch.register_views", "mesh.poisson",
        "session.save_model"]
    assert sorted(part.links) == sorted(g.links)
    part.execute()
    regs = {d.name: json.loads((d / "model" / "registration.json").read_text())
            for d in (by_cli, by_graph, by_parts)}
    reg_cli = regs["cli"]
    for name in ("graph", "parts"):
        assert regs[name]["views"] == reg_cli["views"] == [0, 1]
        assert regs[name]["angles_deg"] == reg_cli["angles_deg"] == [0.0, 30.0]
        # the same prior groups as `stitch` (one turntable pass)
        assert regs[name]["groups"] == reg_cli["groups"] == ["pass 0", "pass 0"]
        # POSE_TOL (1e-6 mm): two uninterrupted runs differ by ~3e-11, a real change > 1e-3
        assert kc.pose_difference(regs[name], reg_cli) < kc.POSE_TOL, name
        ok, max_mm, moved = kc.mesh_matches(
            (tmp_path / name / "model" / "mesh.ply").read_bytes(),
            (by_cli / "model" / "mesh.ply").read_bytes())
        assert ok, f"{name}: meshes differ: {max_mm} mm, {moved:.4%} of vertices moved"
    # mesh.json: the graph's session.save_model records what `fringescan mesh` records (it
    # wrote no parameters, edits or hole report); only its "graph" entry says who wrote it
    infos = {d.name: json.loads((d / "model" / "mesh.json").read_text())
             for d in (by_cli, by_graph, by_parts)}
    for name in ("graph", "parts"):
        assert set(infos[name]) - {"graph"} == set(infos["cli"]), name
        assert infos[name]["parameters"] == infos["cli"]["parameters"], name
        assert infos[name]["edits"] == infos["cli"]["edits"], name
        # figures of the mesh: the meshes differ by the few vertices mesh_matches allows (the
        # poses by ~3e-11 mm), which can add or drop a filled hole triangle (150 against 149
        # seen) or flip a triangle at the measured tolerance: within 5 %, not equal
        for key in ("measured_tolerance_mm", "filled_share", "holes_filled_triangles",
                    "open_holes", "inner_shells_removed"):
            a, b = infos[name][key], infos["cli"][key]
            if isinstance(b, list):  # the open holes: one entry each
                a, b = len(a), len(b)
            assert abs(a - b) <= 0.05 * abs(b), (name, key, a, b)
    # the per-view results are those `process` writes, bit for bit (same graph, same frames)
    for v in (0, 1):
        a = (by_cli / f"view_{v:03d}" / "results" / "points.ply").read_bytes()
        b = (by_graph / f"view_{v:03d}" / "results" / "points.ply").read_bytes()
        assert a.split(b"end_header")[1] == b.split(b"end_header")[1]


@pytest.mark.slow
def test_views_aggregate_states_cache_and_metadata(captured, tmp_path):
    reg = _registry()
    session = tmp_path / "s"
    shutil.copytree(captured, session)
    g = Graph.load(HERE.parent / "resources" / "graphs" / "thesis-session.json", registry=reg)
    for n in ("register", "mesh", "model"):
        g.remove_node(n)
    g.set_param("views", "path", str(session))
    g.set_param("views", "write", False)
    events: list[tuple] = []
    cache = ResultCache()
    out = g.execute(cache=cache, observer=lambda *e: events.append(e))
    views = out["views"]["views"]
    # each cloud carries its own view index and turntable angle (never a selection's)
    assert views["views"] == [0, 1] and views["angles_deg"] == [0.0, 30.0]
    assert [c.name for c in views["clouds"]] == ["view 0", "view 1"]
    assert views["prior_poses"].shape == (2, 4, 4)
    # the priors as `fringescan stitch` reads them: one turntable pass
    assert views["groups"] == ["pass 0", "pass 0"] and views["passes"] == [0, 0]
    np.testing.assert_array_equal(np.stack(views["priors"]), views["prior_poses"])
    # the prior of view 1 is a 30 degree turn (rotation angle from the trace)
    rot = views["prior_poses"][1][:3, :3] @ views["prior_poses"][0][:3, :3].T
    assert np.degrees(np.arccos((np.trace(rot) - 1) / 2)) == pytest.approx(30.0, abs=1e-9)
    per_view = [e for e in events if e[1] is not None]
    assert [(e[1], e[2]) for e in per_view] == [("view 0", "running"), ("view 0", "done"),
                                                ("view 1", "running"), ("view 1", "done")]
    assert ("views", None, "done", "") in events
    # nothing was written (write off): no result cloud in the session
    assert not (session / "view_000" / "results" / "points.ply").exists()
    # a second run: the frames' content hashes are unchanged, so every view is cached
    events.clear()
    again = g.execute(cache=cache, observer=lambda *e: events.append(e))
    assert [(e[1], e[2]) for e in events if e[1] is not None and e[2] != "running"] == [
        ("view 0", "cached"), ("view 1", "cached")]
    for a, b in zip(again["views"]["views"]["clouds"], views["clouds"], strict=True):
        np.testing.assert_array_equal(a.points, b.points)
    rows = again["views"]["report"]["views"]
    assert [r["state"] for r in rows] == ["cached", "cached"]
    assert all("points" in r["quality"] for r in rows)


@pytest.mark.slow
def test_views_aggregate_names_missing_frames(captured, tmp_path):
    reg = _registry()
    session = tmp_path / "s"
    shutil.copytree(captured, session)
    frame = sorted((session / "view_001" / "frames").glob("*.png"))[3]
    frame.unlink()
    g = Graph(registry=reg)
    g.add_node("session.views", {"path": str(session), "write": False}, node_id="views")
    events: list[tuple] = []
    with pytest.raises(GraphError) as err:
        g.execute(observer=lambda *e: events.append(e))
    msg = str(err.value)
    assert "1 of 2 views failed" in msg and "view 1" in msg and "frames missing" in msg
    assert "--resume" in msg
    failed = [e for e in events if e[1] == "view 1"]
    assert failed and failed[0][2] == "failed" and frame.name in failed[0][3]
    # keep_invalid: view 0 alone is too few to register, said so
    g.set_param("views", "keep_invalid", True)
    with pytest.raises(GraphError, match="1 view\\(s\\) gave a cloud; a whole session needs "
                                         "at least two"):
        g.execute()


def test_views_aggregate_refuses_slips_by_name(tmp_path):
    reg = _registry()
    g = Graph(registry=reg)
    g.add_node("session.views", node_id="views")
    with pytest.raises(GraphError, match="set 'session folder' \\(path\\)"):
        g.execute()
    g.set_param("views", "path", str(tmp_path))
    with pytest.raises(GraphError, match="is not a session folder \\(no session.json\\)"):
        g.execute()


def test_thesis_session_is_shipped_and_regenerated(tmp_path):
    from fringescan.plugins.builtin import write_builtin_graphs

    paths = {p.name: p for p in write_builtin_graphs(tmp_path)}
    shipped = HERE.parent / "resources" / "graphs" / "thesis-session.json"
    assert json.loads(paths["thesis-session.json"].read_text()) == json.loads(
        shipped.read_text())
    g = Graph.load(shipped, registry=_registry())
    assert g.validate() == []
    assert ("views.views", "register.views") in g.links
    assert [g.node_type(n) for n in g.topological_order()] == [
        "session.views", "stitch.register_views", "mesh.poisson", "session.save_model"]


def test_cli_run_refuses_a_missing_session_folder(tmp_path, with_session_nodes, capsys):
    from fringescan.app.cli import main

    assert main(["run", "thesis-session", "--quiet", "--set",
                 f"views.path={tmp_path / 'nowhere'}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: ") and "no session.json" in err


def test_model_graph_keeps_what_follows_the_views_and_refuses_slips(tmp_path):
    reg = _registry()
    g = load_session_graph(registry=reg)
    g.set_param("views", "views", "0, 2")
    g.set_param("register", "voxel_mm", 2.0)
    g.add_node("session.views", node_id="other")  # a second aggregate: which one is unclear
    with pytest.raises(ValueError, match="2 session.views nodes \\(views, other\\)"):
        model_graph(g, tmp_path)
    g.remove_node("other")
    # a node that does not depend on the views is left out of Stitch + mesh
    g.add_node("source.session_view", node_id="lonely")
    part = model_graph(g, tmp_path)
    assert "lonely" not in part.node_ids
    assert part.node_type("views") == "session.processed_views"
    assert part.params("views") == {"path": str(tmp_path), "views": "0, 2"}
    assert part.params("register")["voxel_mm"] == 2.0
    assert part.outputs == ["model.path"]  # views.report only a processing run makes
    # the source refuses a folder that is not a session, by name
    with pytest.raises(GraphError, match="is not a session folder"):
        part.execute()
    bare = Graph(registry=reg)
    with pytest.raises(ValueError, match="has no session.views node"):
        model_graph(bare, tmp_path)


def test_views_aggregate_writes_a_two_camera_sessions_views(tmp_path):
    """Both cameras' views are measured into their results (as `stereo process`): a run that
    asks for nothing written is refused by name, before anything is measured."""
    from fringescan.app.cli import main

    session = tmp_path / "two"
    assert main(["stereo", "scan", str(session), "--object", "sphere", "--camera-size",
                 "160x128", "--protocol", "fast-4step", "--views", "2", "--quiet"]) == 0
    g = Graph(registry=_registry())
    g.add_node("session.views", {"path": str(session), "write": False}, node_id="views")
    with pytest.raises(GraphError, match="two-camera session's views are measured into their "
                                         "results/points.ply .*set 'write results' on"):
        g.execute()
    assert not (session / "view_000" / "results" / "points.ply").exists()
