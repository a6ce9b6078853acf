"""Issue 13 item 4: the graph editor used by hand (zoom, pan, readable nodes, ports one can hit,
drops that say why, placement, links, messages on the canvas, parameters in words)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt
from PySide6.QtGui import QFont, QFontMetricsF, QWheelEvent
from PySide6.QtWidgets import QComboBox, QDoubleSpinBox, QLineEdit, QToolButton

from fringescan.plugins.graph import Node, Param, Port
from fringescan.plugins.registry import Registry


class Angle(Node):
    """A node declaring a radian parameter shown in degrees, and an enumeration."""

    type_name = "usability.angle"
    category = "test"
    description = "Tilt an image by an angle."
    outputs = (Port("image", "image"),)
    params = (
        Param("tilt", "float", 0.0, range=(0.0, math.pi), unit="rad", display_unit="deg",
              label="tilt angle", description="how far the plane is tilted"),
        Param("object", "str", "bunny", choices=("bunny", "sphere"), label="object",
              description="built-in mesh or a mesh file"),
        Param("mode", "choice", "fast", choices=("fast", "exact")),
    )

    def run(self, inputs, params, progress):
        return {"image": np.full((2, 2), params["tilt"])}


class Double(Node):
    type_name = "usability.double"
    category = "test"
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)

    def run(self, inputs, params, progress):
        return {"image": 2 * inputs["image"]}


class PerView(Node):
    """An aggregate: runs per item and reports each item's state, as session.views does."""

    type_name = "usability.per_view"
    category = "test"
    aggregate = True
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)
    params = (Param("fail_view", "int", 1, range=(0, 10)),)

    def run(self, inputs, params, progress):
        for v in range(3):
            if v == params["fail_view"]:
                self.context.report(f"view {v}", "failed", "2 of 14 frames missing")
            else:
                self.context.report(f"view {v}", "done", "1000 points")
        return {"image": inputs["image"]}


def _registry() -> Registry:
    from fringescan.plugins.builtin import NODES
    from fringescan.plugins.session_nodes import NODES as SESSION
    from fringescan.plugins.stitching_nodes import NODES as STITCHING

    reg = Registry()
    for cls in NODES + STITCHING + SESSION:
        reg.register(cls, origin="builtin")
    for cls in (Angle, Double, PerView):
        reg.register(cls, origin="builtin")
    return reg


@pytest.fixture
def editor(qtbot):
    from fringescan.app.graph_editor import GraphEditor

    ed = GraphEditor(registry=_registry())
    ed.resize(1280, 700)
    qtbot.addWidget(ed)
    ed.show()
    qtbot.waitExposed(ed)
    yield ed
    ed.cancel()
    ed.wait(10000)


def _chain(editor):
    a = editor.add_node("usability.angle", pos=(0.0, 0.0))
    b = editor.add_node("usability.double", pos=(400.0, 0.0))
    assert editor.connect_ports(f"{a}.image", f"{b}.image")
    editor.view.resetTransform()
    editor.view.centerOn(300, 60)
    return a, b


def _view_point(editor, scene_point) -> QPoint:
    return editor.view.mapFromScene(scene_point)


def test_node_text_is_at_least_9_pt_and_ports_are_10_px_targets(editor, qtbot):
    from fringescan.app import graph_editor as ge

    a, b = _chain(editor)
    assert editor.view.zoom == 1.0
    # 9 pt at 100 %: the x-height of the canvas font is several pixels, never the old 7 pt
    assert ge.TEXT_PT >= 9 and ge.TITLE_PT >= 9
    assert QFontMetricsF(QFont("Sans", ge.TEXT_PT)).height() >= 12.0
    for item in editor._items.values():
        for port in item.ports.values():
            r = editor.view.mapFromScene(port.sceneBoundingRect()).boundingRect()
            assert r.width() >= 10 and r.height() >= 10, (port.ref, r)
    # a press 9 px beside a port's centre (outside its drawn 6 px dot and the old 8 px box)
    # still grabs the port
    port = editor._items[a].ports[("out", "image")]
    centre = _view_point(editor, port.scenePos())
    assert editor.view._port_at(centre + QPoint(9, 0)) is port
    assert editor.view._port_at(centre + QPoint(0, 9)) is port


def test_wheel_zooms_about_the_cursor_drag_pans_and_fit_shows_everything(editor, qtbot):
    _chain(editor)
    vp = editor.view.viewport()
    pos = QPointF(vp.width() / 2, vp.height() / 2)
    ev = QWheelEvent(pos, vp.mapToGlobal(pos), QPoint(0, 0), QPoint(0, 240), Qt.NoButton,
                     Qt.NoModifier, Qt.NoScrollPhase, False)
    editor.view.wheelEvent(ev)
    assert editor.view.zoom == pytest.approx(1.15 ** 2)  # two notches, 15 % each
    assert editor.zoom_label.text() == f"{100 * 1.15 ** 2:.0f} %"
    h0 = editor.view.horizontalScrollBar().value()
    v0 = editor.view.verticalScrollBar().value()
    start = QPoint(vp.width() // 2, vp.height() // 2)
    qtbot.mousePress(vp, Qt.MiddleButton, pos=start)
    qtbot.mouseMove(vp, start + QPoint(-60, -40))
    qtbot.mouseRelease(vp, Qt.MiddleButton, pos=start + QPoint(-60, -40))
    # the canvas follows the hand: dragging left/up scrolls right/down by the same pixels
    assert editor.view.horizontalScrollBar().value() - h0 == 60
    assert editor.view.verticalScrollBar().value() - v0 == 40
    for _ in range(3):
        editor.add_node("usability.double")
    qtbot.mouseClick(editor.fit_button, Qt.LeftButton)
    visible = editor.view.mapToScene(vp.rect()).boundingRect()
    for item in editor._items.values():
        assert visible.contains(item.sceneBoundingRect()), item.node_id


def test_a_drop_that_misses_a_port_says_so_on_the_canvas(editor, qtbot):
    from fringescan.app.graph_editor import MISSED_DROP

    a, b = _chain(editor)
    vp = editor.view.viewport()
    port = _view_point(editor, editor._items[a].ports[("out", "image")].scenePos())
    empty = _view_point(editor, QPointF(200.0, 400.0))
    assert editor.view._port_at(empty) is None
    qtbot.mousePress(vp, Qt.LeftButton, pos=port)
    qtbot.mouseMove(vp, empty)
    qtbot.mouseRelease(vp, Qt.LeftButton, pos=empty)
    assert editor.last_message == MISSED_DROP
    overlay = editor.view.overlay
    assert overlay.isVisible() and overlay.text() == MISSED_DROP
    assert vp.rect().contains(overlay.geometry())  # on the canvas, wholly inside it
    assert editor.graph.links == [(f"{a}.image", f"{b}.image")]  # nothing changed


def test_new_nodes_never_land_on_others(editor, qtbot):
    item = editor.palette_item("usability.double")
    for _ in range(6):  # double-click the palette six times: all at the canvas centre
        editor._palette_activated(item)
    rects = [it.sceneBoundingRect() for it in editor._items.values()]
    assert len(rects) == 6
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            assert not rects[i].intersects(rects[j]), (i, j)


def test_links_are_drawn_over_the_nodes(editor):
    a, b = _chain(editor)
    link = editor._links[0]
    assert link.zValue() > max(it.zValue() for it in editor._items.values())
    assert link.pen().widthF() >= 2.0


def test_the_run_button_stays_in_place_whatever_the_message(editor, qtbot):
    _chain(editor)
    before = editor.run_button.mapTo(editor, QPoint(0, 0)), editor.run_button.size()
    editor._say("a long message " * 40, error=True)
    qtbot.wait(20)
    after = editor.run_button.mapTo(editor, QPoint(0, 0)), editor.run_button.size()
    assert before == after
    assert editor.view.overlay.isVisible()  # the message is on the canvas
    # the Run button is above the canvas (a fixed bar), never under the parameter panel
    assert editor.run_button.mapTo(editor, QPoint(0, 0)).y() < editor.view.mapTo(
        editor, QPoint(0, 0)).y()


def test_parameters_in_words_units_in_display_units_choices_and_browse(editor, qtbot, tmp_path):
    a, _ = _chain(editor)
    editor.select_node(a)
    panel = editor.params_panel
    tilt = panel.widgets["tilt"]
    assert isinstance(tilt, QDoubleSpinBox)
    # radians declared, degrees shown: range 0..180 deg, suffix deg, typed 45 -> pi/4 stored
    assert tilt.suffix() == " deg" and tilt.maximum() == pytest.approx(180.0)
    label = panel.form.labelForField(tilt)
    assert label.text() == "tilt angle (deg)"
    assert "allowed: from 0 to 180 deg" in tilt.toolTip() and "degrees" in tilt.toolTip()
    tilt.setValue(45.0)
    tilt.editingFinished.emit()
    assert editor.graph.params(a)["tilt"] == pytest.approx(math.pi / 4)
    # an enumeration is a combo box; suggestions of a free text an editable one
    assert isinstance(panel.widgets["mode"], QComboBox)
    obj = panel.widgets["object"]
    assert isinstance(obj, QComboBox) and obj.isEditable()
    assert [obj.itemText(i) for i in range(obj.count())] == ["bunny", "sphere"]
    obj.setCurrentIndex(1)
    obj.activated.emit(1)
    assert editor.graph.params(a)["object"] == "sphere"

    # a path parameter has a browse button; what it picks becomes the value (undoable)
    v = editor.add_node("session.views")
    editor.select_node(v)
    assert isinstance(panel.widgets["path"], QLineEdit)
    button = panel.browse_buttons["path"]
    assert isinstance(button, QToolButton)
    qtbot.waitUntil(button.isVisible, timeout=2000)  # laid out on the next event-loop turn
    asked = []
    panel.ask_path = lambda kind, title, start: asked.append(kind) or str(tmp_path)
    qtbot.mouseClick(button, Qt.LeftButton)
    assert asked == ["folder"] and editor.graph.params(v)["path"] == str(tmp_path)
    assert panel.widgets["path"].text() == str(tmp_path)
    editor.undo_stack.undo()
    assert editor.graph.params(v)["path"] == ""
    # the register node's internal names read as words
    r = editor.add_node("stitch.register_views")
    editor.select_node(r)
    assert panel.form.labelForField(panel.widgets["min_fitness"]).text() == "min fitness"
    assert panel.form.labelForField(panel.widgets["voxel_mm"]).text() == "voxel mm (mm)"


def test_a_changed_parameter_resets_the_states_downstream(editor, qtbot):
    a, b = _chain(editor)
    c = editor.add_node("usability.angle", params={"tilt": 0.25})  # not a's cached twin
    assert editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=10000)
    assert {n: editor.node_state(n)[0] for n in (a, b, c)} == {a: "done", b: "done", c: "done"}
    editor.set_param(a, "tilt", 0.5)
    # a and what it feeds no longer match their last results; c is untouched
    assert editor.node_state(a)[0] == "idle" and editor.node_state(b)[0] == "idle"
    assert editor.node_state(c)[0] == "done"


def test_per_view_states_of_an_aggregate_show_on_the_node(editor, qtbot):
    a, _ = _chain(editor)
    p = editor.add_node("usability.per_view")
    assert editor.connect_ports(f"{a}.image", f"{p}.image")
    seen = []
    editor.item_state_changed.connect(lambda *e: seen.append(e))
    assert editor.run()
    qtbot.waitUntil(lambda: not editor.is_running, timeout=10000)
    assert editor.item_states[p] == {"view 0": ("done", "1000 points"),
                                     "view 1": ("failed", "2 of 14 frames missing"),
                                     "view 2": ("done", "1000 points")}
    assert [e[1:3] for e in seen] == [("view 0", "done"), ("view 1", "failed"),
                                      ("view 2", "done")]
    tip = editor._items[p].toolTip()
    assert "view 1: failed: 2 of 14 frames missing" in tip
    # the node reserved a row for the chips: it is taller than a plain one-port node
    assert editor._items[p].height > editor._items[a].height
    editor.set_param(a, "tilt", 1.0)  # upstream change: the per-view states are stale
    assert p not in editor.item_states
