"""The graph editor driven as a user would: palette, links, refusals, undo, files, runs."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PySide6.QtCore import Qt

from fringescan.plugins.graph import Graph, Node, Param, Port
from fringescan.plugins.registry import Registry


class SlowNode(Node):
    """A third-party-like node that works in small steps and honours cancel."""

    type_name = "thirdparty.slow"
    category = "test"
    description = "Count to 'steps', 20 ms each, checking cancel."
    outputs = (Port("image", "image"),)
    params = (Param("steps", "int", 5, range=(1, 10000), unit="steps", description="how long"),)

    def run(self, inputs, params, progress):
        for i in range(params["steps"]):
            if progress.cancelled():
                from fringescan.processing.progress import Cancelled

                raise Cancelled("stop")
            time.sleep(0.02)
            progress.update((i + 1) / params["steps"], f"step {i + 1}")
        return {"image": np.full((4, 4), float(params["steps"]))}


def _registry() -> Registry:
    from fringescan.plugins.builtin import NODES

    reg = Registry()
    for cls in NODES:
        reg.register(cls, origin="builtin")
    reg.register(SlowNode, origin="example-thirdparty")
    return reg


@pytest.fixture
def editor(qtbot):
    from fringescan.app.graph_editor import GraphEditor

    ed = GraphEditor(registry=_registry())
    ed.resize(1300, 700)
    qtbot.addWidget(ed)
    ed.show()
    qtbot.waitExposed(ed)
    yield ed
    ed.cancel()
    ed.wait(10000)


def test_palette_lists_every_registered_type_including_third_party(editor):
    assert editor.palette_types() == editor.registry.types()
    for name in editor.registry.types():
        assert editor.palette_item(name) is not None, name
    item = editor.palette_item("thirdparty.slow")
    assert "plugin example-thirdparty" in item.parent().text(0)
    editor.filter.setText("unwrap")
    assert editor.palette_item("unwrap.temporal") is not None
    assert editor.palette_item("thirdparty.slow") is None


def test_the_default_registry_is_what_the_palette_shows(qtbot):
    from fringescan.app.graph_editor import GraphEditor
    from fringescan.plugins.registry import default_registry

    ed = GraphEditor()
    qtbot.addWidget(ed)
    assert ed.palette_types() == default_registry().types()
    assert "source.session_view" in ed.palette_types()


def test_edit_refuse_undo_redo_save_reload(editor, qtbot, tmp_path, shots):
    # add a node from the palette as a user does (double-click)
    item = editor.palette_item("phase.phase_set")
    editor.palette.itemDoubleClicked.emit(item, 0)
    assert editor.graph.node_ids == ["phase_set"]
    src = editor.add_node("source.session_view", pos=(-300, 0))
    unwrap = editor.add_node("unwrap.temporal", pos=(300, 0))
    tri = editor.add_node("geometry.triangulate", pos=(600, 0))
    assert editor.undo_stack.count() == 4

    assert editor.connect_ports(f"{src}.frames", "phase_set.frames")
    assert (f"{src}.frames", "phase_set.frames") in editor.graph.links
    # a bad link: a mask output into a projector-coordinate input
    refused = []
    editor.link_refused.connect(refused.append)
    n_before = editor.undo_stack.count()
    assert not editor.connect_ports("phase_set.mask", f"{tri}.projector_coord")
    assert refused and "'mask' does not match input type 'projector_coord'" in refused[0]
    assert "link refused" in editor.status.text()
    assert editor.undo_stack.count() == n_before
    assert len(editor.graph.links) == 1
    # a second link into an input and a cycle are refused by the graph too
    assert editor.connect_ports("phase_set.phase_set", f"{unwrap}.phase_set")
    assert not editor.connect_ports("phase_set.phase_set", f"{unwrap}.phase_set")

    # undo, redo
    links = editor.graph.links
    editor.undo_stack.undo()
    assert editor.graph.links == links[:1]
    editor.undo_stack.redo()
    assert editor.graph.links == links
    # every edit is undoable, back to the empty graph and forward again
    final = editor.document()
    while editor.undo_stack.canUndo():
        editor.undo_stack.undo()
    assert editor.graph.node_ids == []
    while editor.undo_stack.canRedo():
        editor.undo_stack.redo()
    assert editor.document() == final

    # a parameter through its widget: unit, range, tooltip; an out-of-range value is refused
    editor.select_node(unwrap)
    panel = editor.params_panel
    assert panel.node_id == unwrap
    declared = editor.graph.node_class(unwrap).params
    assert set(panel.widgets) == {p.name for p in declared}
    for p in declared:
        tip = panel.widgets[p.name].toolTip()
        assert p.description in tip
        if p.range is not None:  # in words and display units, never "[1.0, 1000000.0]"
            assert f"allowed: {p.range_text()}" in tip and "[" not in tip
    ok, msg = editor.set_param(src, "view", -1)
    assert not ok and "must lie in [0, 100000]" in msg
    ok, _ = editor.set_param(src, "view", 3)
    ok2, _ = editor.set_param(src, "view", 4)  # merges with the previous edit
    assert ok and ok2 and editor.graph.params(src)["view"] == 4
    editor.undo_stack.undo()
    assert editor.graph.params(src)["view"] == 0

    editor.move_node(tri, (650.0, 120.0))
    path = editor.save_graph(tmp_path / "g.json")
    data = json.loads(path.read_text())
    assert data["format"] == "fringescan-graph" and data["layout"][tri] == [650.0, 120.0]
    core = Graph.load(path, registry=editor.registry)  # the core reads the editor's files
    assert core.links == editor.graph.links
    from fringescan.app.graph_editor import GraphEditor

    other = GraphEditor(registry=editor.registry)
    qtbot.addWidget(other)
    other.load_graph(path)
    assert other.document() == editor.document()
    other.undo_stack.undo()  # loading is an edit too
    assert other.graph.node_ids == []
    editor.grab().save(str(shots / "graph_editor.png"))


def test_links_drawn_with_the_mouse(editor, qtbot):
    a = editor.add_node("source.session_view", pos=(0, 0))
    b = editor.add_node("phase.phase_set", pos=(320, 0))
    editor.view.centerOn(250, 60)
    qtbot.wait(50)

    def port_point(node, kind, name):
        item = editor._items[node].ports[(kind, name)]
        return editor.view.mapFromScene(item.scenePos())

    start, end = port_point(a, "out", "frames"), port_point(b, "in", "frames")
    vp = editor.view.viewport()
    qtbot.mousePress(vp, Qt.LeftButton, pos=start)
    qtbot.mouseMove(vp, pos=(start + end) / 2)
    qtbot.mouseRelease(vp, Qt.LeftButton, pos=end)
    assert (f"{a}.frames", f"{b}.frames") in editor.graph.links
    # dragging a calibration output onto the frames input is refused
    c = editor.add_node("phase.phase_set", pos=(320, 200))
    qtbot.wait(20)
    start, end = port_point(a, "out", "calibration"), port_point(c, "in", "frames")
    qtbot.mousePress(vp, Qt.LeftButton, pos=start)
    qtbot.mouseRelease(vp, Qt.LeftButton, pos=end)
    assert (f"{a}.calibration", f"{c}.frames") not in editor.graph.links
    assert "does not match" in editor.last_message


def test_run_small_graph_with_per_node_progress_and_cache(editor, qtbot):
    # a real chain on the virtual rig at 1/4 resolution (320 x 256)
    cap = editor.add_node("device.virtual_capture",
                          params={"object": "sphere", "binning": "4", "protocol": "demo"})
    ph = editor.add_node("phase.phase_set")
    un = editor.add_node("unwrap.temporal")
    for s, d in ((f"{cap}.frames", f"{ph}.frames"), (f"{ph}.phase_set", f"{un}.phase_set")):
        assert editor.connect_ports(s, d)
    seen = []
    editor.run_progress.connect(lambda f, m: seen.append(m))
    with qtbot.waitSignal(editor.run_finished, timeout=30000) as blocker:
        assert editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=5000)
    results = blocker.args[0]
    phase = results[un]["absolute_phase"]["phase"]
    assert phase.shape == (256, 320)
    assert np.isfinite(phase).any()
    assert all(editor.node_state(n)[0] == "done" for n in (cap, ph, un))
    assert any(m.startswith(f"{cap}: frame") for m in seen)  # the capture's own progress
    # second run: the device captures again (not cacheable); same frames -> downstream cached
    with qtbot.waitSignal(editor.run_finished, timeout=30000):
        editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=5000)
    assert editor.node_state(ph)[0] == "cached" and editor.node_state(un)[0] == "cached"


def test_run_cancel_and_invalid_graph(editor, qtbot):
    failures = []
    editor.run_failed.connect(failures.append)
    editor.add_node("phase.phase_set")  # its input is not linked
    assert not editor.run()
    assert "required input 'frames'" in failures[-1]
    editor.remove_node("phase_set")
    slow = editor.add_node("thirdparty.slow", params={"steps": 2000})
    assert editor.run()
    qtbot.waitUntil(lambda: editor.node_state(slow)[0] == "running", timeout=5000)
    editor.cancel()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=5000)
    assert failures[-1] == "cancelled"
    assert editor.node_state(slow)[0] == "cancelled"
