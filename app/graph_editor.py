"""The processing-graph editor: a ``QGraphicsView`` node editor over the core's ``Graph``.

The editor is a view of one graph model; it never holds a second copy of the
truth. Every edit (add, remove, connect, disconnect, move, parameter) is a
``QUndoCommand`` on :attr:`GraphEditor.undo_stack` that swaps whole graph
documents (the core's JSON plus a ``"layout"`` of node positions), so undo and
redo restore exactly what was there. Links are checked by the graph itself
(:meth:`Graph.connect`): an incompatible port type, a second link into an
input or a cycle is refused with the graph's own message.

Runs happen on a worker thread (:class:`Worker`): the graph is copied on the
GUI thread, executed with a :class:`QtProgress` whose updates arrive as Qt
signals, and each node shows its own progress and state (running, done,
cached, failed). Cancel asks the progress object to stop; the graph raises
:class:`~fringescan.processing.progress.Cancelled` at the next check.

Saved graphs are the core's JSON (``fringescan-graph``, loadable by
``Graph.load`` and ``fringescan run``) with one extra top-level key,
``"layout"``, that the core ignores.
"""

from __future__ import annotations

import copy
import json
import math
import os
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from PySide6.QtCore import QPointF, QRectF, Qt, QThread, QTimer, Signal
from PySide6.QtGui import (
    QBrush,
    QColor,
    QFont,
    QPainter,
    QPainterPath,
    QPen,
    QUndoCommand,
    QUndoStack,
)
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGraphicsItem,
    QGraphicsLineItem,
    QGraphicsPathItem,
    QGraphicsScene,
    QGraphicsView,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QSpinBox,
    QSplitter,
    QToolButton,
    QTreeWidget,
    QTreeWidgetItem,
    QVBoxLayout,
    QWidget,
)

from fringescan.plugins.graph import Graph, GraphError, ResultCache
from fringescan.processing.progress import Cancelled

__all__ = [
    "GraphEditor",
    "QtProgress",
    "Worker",
    "node_states_from_message",
    "port_colour",
]

NODE_WIDTH = 230.0
PORT_SPACING = 24.0
HEADER = 44.0
#: Node and port text, points: 9 pt is the smallest a person reads at 100 % without effort.
TITLE_PT, TEXT_PT = 10, 9
#: Radius of a port's hit area, scene px: a 20 px target (at least 10 px needed).
PORT_HIT_R = 10.0
#: Height of the row of per-item (per-view) state chips of an aggregate node.
ITEM_ROW = 22.0
ZOOM_MIN, ZOOM_MAX = 0.2, 4.0
MISSED_DROP = ("the link was dropped where there is no port: drop it on a port circle "
               "of another node (outputs on the right, inputs on the left)")
STATE_COLOURS = {
    "idle": "#3c4a5c", "running": "#8a6d1c", "done": "#2f6b3a", "cached": "#26607a",
    "failed": "#8b2c2c", "cancelled": "#5a5a5a", "unknown": "#6b2c6b",
}


def span_ok(rng: Any) -> bool:
    """True when a float range is wide enough for 4 decimals (the spin box's display)."""
    return rng is None or float(rng[1]) - float(rng[0]) >= 1.0


def port_colour(port_type: str) -> QColor:
    """A stable colour per port type (the same type always gets the same hue).

    Examples
    --------
    >>> port_colour("phase").name() == port_colour("phase").name()
    True
    """
    if port_type == "any":
        return QColor("#cccccc")
    h = sum((i + 1) * ord(c) for i, c in enumerate(port_type)) * 47 % 360
    return QColor.fromHsv(h, 170, 230)


def node_states_from_message(message: str, fraction: float, order: list[str]
                             ) -> tuple[str, str, float] | None:
    """Which node a :meth:`Graph.execute` progress update is about, its state and own fraction.

    ``Graph.execute`` gives node ``i`` of ``n`` the share ``[i/n, (i+1)/n]`` and
    prefixes its messages with ``"node_id: "``.

    Parameters
    ----------
    message : str
        The update's message, e.g. ``"phase: running"``.
    fraction : float
        The overall fraction in [0, 1].
    order : list of str
        The node ids in execution order.

    Returns
    -------
    (node_id, state, node_fraction) or None
        ``state`` is ``"running"``, ``"done"`` or ``"cached"``; None when the
        message names no node of ``order``.

    Examples
    --------
    >>> node_states_from_message("b: frame 2/4", 0.75, ["a", "b"])
    ('b', 'running', 0.5)
    >>> node_states_from_message("a: cached", 0.5, ["a", "b"])
    ('a', 'cached', 1.0)
    """
    node_id, sep, rest = message.partition(": ")
    if not sep or node_id not in order:
        return None
    i, n = order.index(node_id), len(order)
    local = min(max(fraction * n - i, 0.0), 1.0)
    state = rest if rest in ("done", "cached") else "running"
    return node_id, state, round(local, 12)


# --------------------------------------------------------------------------- worker threads
class QtProgress:
    """A :class:`~fringescan.processing.progress.Progress` that forwards to a worker's signal.

    ``update`` may be called from the worker thread: the signal is delivered to
    the GUI thread by Qt's queued connection. ``cancelled`` reads a
    ``threading.Event`` set by :meth:`Worker.cancel`.
    """

    def __init__(self, emit: Callable[[float, str], None], event: threading.Event) -> None:
        self._emit = emit
        self._event = event

    def update(self, fraction: float, message: str = "") -> None:  # noqa: D102
        self._emit(float(min(max(fraction, 0.0), 1.0)), str(message))

    def cancelled(self) -> bool:  # noqa: D102
        return self._event.is_set()


class Worker(QThread):
    """Runs ``fn(progress)`` on a thread; the result, an error or a cancel arrive as signals.

    Signals
    -------
    progressed(float, str)
        Every progress update.
    succeeded(object)
        The return value of ``fn``.
    failed(str, object)
        A readable message and the exception.
    was_cancelled()
        ``fn`` stopped because :meth:`cancel` was called.
    """

    progressed = Signal(float, str)
    #: ``(node_id, item, state, detail)`` from :meth:`Graph.execute`'s observer
    observed = Signal(str, object, str, str)
    succeeded = Signal(object)
    failed = Signal(str, object)
    was_cancelled = Signal()

    def __init__(self, fn: Callable[[QtProgress], Any], parent: Any = None) -> None:
        super().__init__(parent)
        self._fn = fn
        self._event = threading.Event()
        self.progress = QtProgress(self.progressed.emit, self._event)

    def cancel(self) -> None:
        """Ask the work to stop at its next cancellation check."""
        self._event.set()

    def run(self) -> None:  # noqa: D102 (runs on the worker thread)
        try:
            result = self._fn(self.progress)
        except Cancelled:
            self.was_cancelled.emit()
        except Exception as exc:  # delivered to the GUI, never lost in the thread
            self.failed.emit(f"{type(exc).__name__}: {exc}" if not isinstance(exc, GraphError)
                             else str(exc), exc)
        else:
            self.succeeded.emit(result)


def preload_kernels(pause_s: float = 0.01) -> dict[str, int]:
    """Load the compiled numba kernels the processing nodes call, one at a time.

    A graph run in the editor is the first processing in the window's process
    (Process runs in a worker process): its first call of each kernel imports
    numba and loads the kernel's machine code from numba's disk cache, holding
    the GIL, which the window then waits for (the stall of a first graph run).
    Loading them here, ahead of the run, on a thread, with a pause between
    kernels so the window gets the GIL in between, takes that cost out of the
    run. Only the signatures numba's disk cache lists for the current source
    are loaded (a stale or missing cache lists none: the run compiles them, as
    before); should one fail to load, numba compiles it here instead, which is
    what the run would have done.

    Returns
    -------
    dict
        ``{"kernels": loaded, "signatures": loaded, "failed": n}``.
    """
    import time

    from fringescan.processing import _kernels

    out = {"kernels": 0, "signatures": 0, "failed": 0}
    for name in sorted(vars(_kernels)):
        disp = getattr(_kernels, name)
        cache = getattr(disp, "_cache", None)
        if cache is None or not hasattr(disp, "compile"):
            continue
        try:  # numba's index of what is on disk for this source file (valid stamps only)
            index = cache._cache_file._load_index()
        except Exception:  # noqa: BLE001 - any numba-internal trouble: the run compiles
            continue
        loaded = 0
        for key in index:
            try:
                disp.compile(key[0])
                loaded += 1
            except Exception:  # noqa: BLE001 - a signature numba cannot build: the run
                out["failed"] += 1  # will raise the same error, with its node named
            time.sleep(pause_s)
        out["kernels"] += bool(loaded)
        out["signatures"] += loaded
    return out


_PRELOAD: dict[str, Any] = {}


def start_preloading_kernels() -> None:
    """Start :func:`preload_kernels` on a daemon thread, once per process."""
    if _PRELOAD:
        return
    _PRELOAD["started"] = True

    def work() -> None:
        try:
            _PRELOAD["result"] = preload_kernels()
        except Exception as exc:  # noqa: BLE001 - a preload is an optimisation only
            _PRELOAD["error"] = f"{type(exc).__name__}: {exc}"

    th = threading.Thread(target=work, name="preload-kernels", daemon=True)
    _PRELOAD["thread"] = th
    th.start()


def kernels_preloaded() -> bool:
    """True once :func:`start_preloading_kernels` has finished (or was never started)."""
    th = _PRELOAD.get("thread")
    return th is None or not th.is_alive()


# --------------------------------------------------------------------------- scene items
class _PortItem(QGraphicsItem):
    R = 6.0

    def __init__(self, node: _NodeItem, name: str, ptype: str, is_output: bool,
                 optional: bool, description: str, y: float) -> None:
        super().__init__(node)
        self.node, self.name, self.ptype = node, name, ptype
        self.is_output, self.optional = is_output, optional
        self.setPos(NODE_WIDTH if is_output else 0.0, y)
        kind = "output" if is_output else ("optional input" if optional else "input")
        self.setToolTip(f"{name} ({kind}, type '{ptype}')" + (f": {description}"
                                                               if description else ""))
        self.setAcceptHoverEvents(True)

    @property
    def ref(self) -> str:
        return f"{self.node.node_id}.{self.name}"

    def boundingRect(self) -> QRectF:
        return QRectF(-PORT_HIT_R, -PORT_HIT_R, 2 * PORT_HIT_R, 2 * PORT_HIT_R)

    def shape(self) -> QPainterPath:  # noqa: D102 - the hit area: larger than the drawn dot
        path = QPainterPath()
        path.addEllipse(QPointF(0, 0), PORT_HIT_R, PORT_HIT_R)
        return path

    def paint(self, painter: QPainter, option: Any, widget: Any = None) -> None:
        painter.setRenderHint(QPainter.Antialiasing)
        painter.setPen(QPen(QColor("#111111"), 1.2))
        brush = port_colour(self.ptype)
        painter.setBrush(QBrush(brush) if not self.optional else QBrush(brush.darker(160)))
        painter.drawEllipse(QPointF(0, 0), self.R, self.R)
        painter.setPen(QColor("#e8e8e8"))
        painter.setFont(QFont("Sans", TEXT_PT))
        if self.is_output:
            painter.drawText(QRectF(-NODE_WIDTH / 2 - 12, -10, NODE_WIDTH / 2, 20),
                             int(Qt.AlignRight | Qt.AlignVCenter), self.name)
        else:
            painter.drawText(QRectF(12, -10, NODE_WIDTH / 2, 20),
                             int(Qt.AlignLeft | Qt.AlignVCenter), self.name)


class _NodeItem(QGraphicsItem):
    def __init__(self, editor: GraphEditor, node_id: str) -> None:
        super().__init__()
        self.editor, self.node_id = editor, node_id
        g = editor.graph
        self.type_name = g.node_type(node_id)
        try:
            cls = g.node_class(node_id)
        except GraphError:
            cls = None
        self.known = cls is not None
        inputs = cls.inputs if cls else ()
        outputs = cls.outputs if cls else ()
        self.height = HEADER + PORT_SPACING * max(len(inputs), len(outputs), 1) + 12
        #: per-item states (``"view 3"``) drawn as chips below the ports
        self.item_states = editor.item_states.get(node_id, {})
        if self.item_states or editor.is_aggregate(node_id):
            self.height += ITEM_ROW
        self.ports: dict[tuple[str, str], _PortItem] = {}
        for i, p in enumerate(inputs):
            self.ports[("in", p.name)] = _PortItem(self, p.name, p.type, False, p.optional,
                                                   p.description, HEADER + PORT_SPACING * i + 8)
        for i, p in enumerate(outputs):
            self.ports[("out", p.name)] = _PortItem(self, p.name, p.type, True, False,
                                                    p.description, HEADER + PORT_SPACING * i + 8)
        self.setFlags(QGraphicsItem.ItemIsMovable | QGraphicsItem.ItemIsSelectable
                      | QGraphicsItem.ItemSendsGeometryChanges)
        self.setToolTip(f"{node_id} ({self.type_name})\n{cls.description if cls else ''}")
        self.setZValue(1)

    def boundingRect(self) -> QRectF:
        return QRectF(-2, -2, NODE_WIDTH + 4, self.height + 4)

    def paint(self, painter: QPainter, option: Any, widget: Any = None) -> None:
        state, frac = self.editor.node_state(self.node_id)
        if not self.known:
            state = "unknown"
        painter.setRenderHint(QPainter.Antialiasing)
        pen = QPen(QColor("#ffd54a") if self.isSelected() else QColor("#101010"),
                   2.5 if self.isSelected() else 1.0)
        painter.setPen(pen)
        painter.setBrush(QColor(STATE_COLOURS.get(state, STATE_COLOURS["idle"])))
        painter.drawRoundedRect(QRectF(0, 0, NODE_WIDTH, self.height), 6, 6)
        painter.setPen(QColor("#ffffff"))
        painter.setFont(QFont("Sans", TITLE_PT, QFont.Bold))
        painter.drawText(QRectF(8, 2, NODE_WIDTH - 16, 20), int(Qt.AlignLeft | Qt.AlignVCenter),
                         self.node_id)
        painter.setFont(QFont("Sans", TEXT_PT))
        painter.drawText(QRectF(8, 22, NODE_WIDTH - 16, 18), int(Qt.AlignLeft | Qt.AlignVCenter),
                         self.type_name + ("" if self.known else "  (unknown type)")
                         + (f"  [{state}]" if state not in ("idle", "unknown") else ""))
        items = self.editor.item_states.get(self.node_id, {})
        if items:
            x, y = 6.0, self.height - 12 - ITEM_ROW
            painter.setFont(QFont("Sans", TEXT_PT))
            def order(kv: tuple) -> tuple:  # view 2 before view 10, whatever came first
                tail = kv[0].rsplit(" ", 1)[-1]
                return (0, int(tail), kv[0]) if tail.isdigit() else (1, 0, kv[0])

            for name, (st, _why) in sorted(items.items(), key=order):
                label = name.replace("view ", "")
                w = max(22.0, 8.0 + 7.0 * len(label))
                if x + w > NODE_WIDTH - 6:
                    break
                painter.setPen(Qt.NoPen)
                painter.setBrush(QColor(STATE_COLOURS.get(st, STATE_COLOURS["idle"])).lighter(130))
                painter.drawRoundedRect(QRectF(x, y, w, ITEM_ROW - 4), 3, 3)
                painter.setPen(QColor("#ffffff"))
                painter.drawText(QRectF(x, y, w, ITEM_ROW - 4), int(Qt.AlignCenter), label)
                x += w + 3
        if state in ("running", "done", "cached"):
            painter.setPen(Qt.NoPen)
            painter.setBrush(QColor("#1b1b1b"))
            painter.drawRect(QRectF(6, self.height - 8, NODE_WIDTH - 12, 4))
            painter.setBrush(QColor("#7fd67f"))
            painter.drawRect(QRectF(6, self.height - 8, (NODE_WIDTH - 12) * frac, 4))

    def item_tooltip(self) -> str:
        """The per-item states in words (``view 1: failed: 3 of 14 frames missing``)."""
        items = self.editor.item_states.get(self.node_id, {})
        return "\n".join(f"{n}: {st}" + (f": {why}" if why else "")
                         for n, (st, why) in items.items())

    def port_pos(self, kind: str, name: str) -> QPointF | None:
        item = self.ports.get((kind, name))
        return None if item is None else item.scenePos()

    def itemChange(self, change: Any, value: Any) -> Any:
        if change == QGraphicsItem.ItemPositionHasChanged:
            self.editor._update_links(self.node_id)
        return super().itemChange(change, value)


class _LinkItem(QGraphicsPathItem):
    def __init__(self, src: str, dst: str, ptype: str) -> None:
        super().__init__()
        self.src, self.dst = src, dst
        colour = port_colour(ptype)
        colour.setAlpha(210)  # above the nodes, yet the node text shows through
        self.setPen(QPen(colour, 2.6))
        self.setFlags(QGraphicsItem.ItemIsSelectable)
        self.setToolTip(f"{src} -> {dst} ({ptype})")
        self.setZValue(2)  # drawn over the nodes it crosses: never hidden behind one

    def set_ends(self, a: QPointF, b: QPointF) -> None:
        path = QPainterPath(a)
        dx = max(abs(b.x() - a.x()) * 0.5, 40.0)
        path.cubicTo(a + QPointF(dx, 0), b - QPointF(dx, 0), b)
        self.setPath(path)


class _GraphView(QGraphicsView):
    """Drag from a port to another to link them (a drop elsewhere says why nothing happened);
    the wheel zooms about the cursor, a middle- or right-button drag (or Space + drag) pans."""

    def __init__(self, editor: GraphEditor) -> None:
        super().__init__(editor.scene)
        self.editor = editor
        self.setRenderHint(QPainter.Antialiasing)
        self.setDragMode(QGraphicsView.RubberBandDrag)
        self.setBackgroundBrush(QColor("#23272e"))
        self.setTransformationAnchor(QGraphicsView.AnchorUnderMouse)
        self._drag_port: _PortItem | None = None
        self._drag_line: QGraphicsLineItem | None = None
        self._pan_from: Any = None
        self._space = False
        # messages on the canvas, where the eyes are (bottom left, over the nodes)
        self.overlay = QLabel(self.viewport())
        self.overlay.setWordWrap(True)
        self.overlay.setAttribute(Qt.WA_TransparentForMouseEvents)
        self.overlay.hide()

    @property
    def zoom(self) -> float:
        """The scale of the canvas (1.0: 100 %)."""
        return float(self.transform().m11())

    def zoom_by(self, factor: float) -> None:
        """Scale the canvas by ``factor`` (kept in ``[ZOOM_MIN, ZOOM_MAX]``)."""
        target = min(max(self.zoom * factor, ZOOM_MIN), ZOOM_MAX)
        f = target / self.zoom
        self.scale(f, f)
        self.editor._show_zoom()

    def show_message(self, text: str, error: bool = False) -> None:
        """Show ``text`` on the canvas (empty hides it)."""
        if not text:
            self.overlay.hide()
            return
        self.overlay.setText(text)
        colour = "#ffb0b0" if error else "#e8f0ff"
        self.overlay.setStyleSheet(f"QLabel {{ background: rgba(20, 22, 26, 215); "
                                   f"color: {colour}; padding: 6px; border-radius: 4px; "
                                   f"font-size: {TEXT_PT + 1}pt; }}")
        self._place_overlay()
        self.overlay.show()
        self.overlay.raise_()

    def _place_overlay(self) -> None:
        vp = self.viewport().rect()
        w = max(120, vp.width() - 16)
        self.overlay.setFixedWidth(w)
        self.overlay.adjustSize()
        self.overlay.move(8, max(0, vp.height() - self.overlay.height() - 8))

    def resizeEvent(self, event: Any) -> None:  # noqa: D102
        super().resizeEvent(event)
        if self.overlay.isVisible():
            self._place_overlay()

    def wheelEvent(self, event: Any) -> None:  # noqa: D102 - zoom about the cursor
        steps = event.angleDelta().y() / 120.0
        if steps:
            self.zoom_by(1.15 ** steps)
        event.accept()

    def _pan_start(self, event: Any) -> bool:
        pan = event.button() in (Qt.MiddleButton, Qt.RightButton) or (
            self._space and event.button() == Qt.LeftButton)
        if pan:
            self._pan_from = event.position()
            self.viewport().setCursor(Qt.ClosedHandCursor)
        return pan

    def _port_at(self, pos: Any) -> _PortItem | None:
        for item in self.items(pos):
            if isinstance(item, _PortItem):
                return item
        return None

    def mousePressEvent(self, event: Any) -> None:
        if self._pan_start(event):
            event.accept()
            return
        port = self._port_at(event.position().toPoint())
        if port is not None and event.button() == Qt.LeftButton:
            self._drag_port = port
            start = port.scenePos()
            self._drag_line = QGraphicsLineItem(start.x(), start.y(), start.x(), start.y())
            self._drag_line.setPen(QPen(port_colour(port.ptype), 2, Qt.DashLine))
            self.scene().addItem(self._drag_line)
            event.accept()
            return
        super().mousePressEvent(event)

    def mouseMoveEvent(self, event: Any) -> None:
        if self._pan_from is not None:
            d = event.position() - self._pan_from
            self._pan_from = event.position()
            self.horizontalScrollBar().setValue(self.horizontalScrollBar().value() - int(d.x()))
            self.verticalScrollBar().setValue(self.verticalScrollBar().value() - int(d.y()))
            event.accept()
            return
        if self._drag_line is not None:
            p = self.mapToScene(event.position().toPoint())
            line = self._drag_line.line()
            self._drag_line.setLine(line.x1(), line.y1(), p.x(), p.y())
            event.accept()
            return
        super().mouseMoveEvent(event)

    def mouseReleaseEvent(self, event: Any) -> None:
        if self._pan_from is not None:
            self._pan_from = None
            self.viewport().unsetCursor()
            event.accept()
            return
        if self._drag_line is not None:
            self.scene().removeItem(self._drag_line)
            self._drag_line = None
            start, self._drag_port = self._drag_port, None
            end = self._port_at(event.position().toPoint())
            if start is not None and end is not None and end is not start:
                if start.is_output and not end.is_output:
                    self.editor.connect_ports(start.ref, end.ref)
                elif end.is_output and not start.is_output:
                    self.editor.connect_ports(end.ref, start.ref)
                else:
                    self.editor._refuse("links go from an output to an input")
            elif start is not None and end is None:
                self.editor._say(MISSED_DROP, error=True)
            event.accept()
            return
        super().mouseReleaseEvent(event)
        self.editor._commit_moves()

    def keyPressEvent(self, event: Any) -> None:
        if event.key() in (Qt.Key_Delete, Qt.Key_Backspace):
            self.editor.delete_selected()
            event.accept()
            return
        if event.key() == Qt.Key_Space and not event.isAutoRepeat():
            self._space = True
        elif event.key() in (Qt.Key_Plus, Qt.Key_Equal):
            self.zoom_by(1.25)
        elif event.key() == Qt.Key_Minus:
            self.zoom_by(1 / 1.25)
        elif event.key() == Qt.Key_F:
            self.editor.fit_view()
        super().keyPressEvent(event)

    def keyReleaseEvent(self, event: Any) -> None:  # noqa: D102
        if event.key() == Qt.Key_Space and not event.isAutoRepeat():
            self._space = False
        super().keyReleaseEvent(event)


# --------------------------------------------------------------------------- undo
class _SnapshotCommand(QUndoCommand):
    """Swap whole graph documents (graph JSON + layout): exact undo for every kind of edit."""

    def __init__(self, editor: GraphEditor, text: str, before: dict, after: dict,
                 merge_key: str | None = None) -> None:
        super().__init__(text)
        self.editor, self.before, self.after, self.merge_key = editor, before, after, merge_key

    def redo(self) -> None:  # noqa: D102
        self.editor._apply(self.after)

    def undo(self) -> None:  # noqa: D102
        self.editor._apply(self.before)

    def id(self) -> int:  # noqa: D102
        return 1 if self.merge_key else -1

    def mergeWith(self, other: QUndoCommand) -> bool:  # noqa: D102
        if isinstance(other, _SnapshotCommand) and other.merge_key == self.merge_key:
            self.after = other.after
            return True
        return False


# --------------------------------------------------------------------------- parameter panel
class ParamPanel(QWidget):
    """Widgets for the parameters of one node, with units, ranges and tooltips."""

    def __init__(self, editor: GraphEditor) -> None:
        super().__init__()
        self.editor = editor
        self.node_id: str | None = None
        self.widgets: dict[str, QWidget] = {}
        self.decls: dict[str, Any] = {}
        self.browse_buttons: dict[str, QToolButton] = {}
        outer = QVBoxLayout(self)
        self.title = QLabel("no node selected")
        self.title.setWordWrap(True)
        outer.addWidget(self.title)
        self.form_host = QWidget()
        self.form = QFormLayout(self.form_host)
        outer.addWidget(self.form_host)
        self.message = QLabel("")
        self.message.setWordWrap(True)
        self.message.setStyleSheet("color: #d04040")
        outer.addWidget(self.message)
        outer.addStretch(1)

    def show_node(self, node_id: str | None) -> None:
        """Rebuild the form for ``node_id`` (None clears it)."""
        while self.form.rowCount():
            self.form.removeRow(0)
        self.widgets, self.decls, self.browse_buttons = {}, {}, {}
        self.message.setText("")
        self.node_id = node_id
        g = self.editor.graph
        if node_id is None or node_id not in g.node_ids:
            self.node_id = None
            self.title.setText("no node selected")
            return
        try:
            cls = g.node_class(node_id)
        except GraphError as exc:
            self.title.setText(str(exc))
            return
        self.title.setText(f"<b>{node_id}</b> ({cls.type_name} v{cls.version})<br>"
                           f"{cls.description}")
        values = g.params(node_id)
        self.decls = {p.name: p for p in cls.params}
        for p in cls.params:
            w = self._widget(p, values.get(p.name))
            tip = p.help_text()
            w.setToolTip(tip)
            unit = p.shown_unit()
            label = QLabel(p.display_label() + (f" ({unit})" if unit else ""))
            label.setToolTip(tip)
            label.setBuddy(w)
            self.form.addRow(label, self._with_browse(p, w))
            self.widgets[p.name] = w

    def refresh_values(self) -> None:
        """Show the model's current values without emitting edits."""
        if self.node_id is None or self.node_id not in self.editor.graph.node_ids:
            self.show_node(None)
            return
        values = self.editor.graph.params(self.node_id)
        for name, w in self.widgets.items():
            w.blockSignals(True)
            try:
                self._set_value(w, self.decls[name].to_display(values.get(name)))
            finally:
                w.blockSignals(False)

    def _with_browse(self, p: Any, w: QWidget) -> QWidget:
        """A path parameter's field with a Browse... button beside it."""
        kind = p.path_kind()
        if not kind or not isinstance(w, QLineEdit):
            return w
        host = QWidget()
        row = QHBoxLayout(host)
        row.setContentsMargins(0, 0, 0, 0)
        row.addWidget(w, 1)
        b = QToolButton()
        b.setText("Browse...")
        b.setObjectName(f"browse_{p.name}")
        b.setToolTip({"folder": "choose a folder", "save": "choose the file to write"}.get(
            kind, "choose a file"))
        b.clicked.connect(lambda _=False, p=p, w=w: self.browse(p.name))
        row.addWidget(b)
        self.browse_buttons[p.name] = b
        return host

    #: replaced by tests; ``(kind, title, start) -> path or ""``
    def ask_path(self, kind: str, title: str, start: str) -> str:
        """Ask for a folder or file with the platform dialog."""
        if kind == "folder":
            return QFileDialog.getExistingDirectory(self, title, start)
        if kind == "save":
            return QFileDialog.getSaveFileName(self, title, start)[0]
        return QFileDialog.getOpenFileName(self, title, start)[0]

    def browse(self, name: str) -> None:
        """Let the user pick the path of parameter ``name`` and set it (one undo step)."""
        p = self.decls[name]
        w = self.widgets[name]
        chosen = self.ask_path(p.path_kind(), f"{p.display_label()} - {self.node_id}",
                               w.text() if isinstance(w, QLineEdit) else "")
        if chosen:
            w.setText(chosen)
            self._committer(name)(chosen)

    @staticmethod
    def _set_value(w: QWidget, value: Any) -> None:
        if isinstance(w, QCheckBox):
            w.setChecked(bool(value))
        elif isinstance(w, QComboBox):
            w.setCurrentText(str(value))
        elif isinstance(w, (QDoubleSpinBox, QSpinBox)):
            w.setValue(value)
        elif isinstance(w, QLineEdit):
            if value is None:
                w.setText("")
            elif isinstance(value, (list, tuple)):
                w.setText(", ".join(f"{v:g}" for v in value))
            else:
                w.setText(str(value))

    def _widget(self, p: Any, value: Any) -> QWidget:
        commit = self._committer(p.name)
        if p.type == "bool":
            w: QWidget = QCheckBox()
            w.setChecked(bool(value))
            w.toggled.connect(commit)
        elif p.type == "choice":
            w = QComboBox()
            w.addItems([str(c) for c in p.choices or ()])
            w.setCurrentText(str(value))
            w.currentTextChanged.connect(commit)
        elif p.type == "str" and p.choices:
            # suggestions (built-in meshes, protocols) and still free text (a file)
            w = QComboBox()
            w.setEditable(True)
            w.addItems([str(c) for c in p.choices])
            w.setCurrentText(str(value))
            w.activated.connect(lambda _i, w=w: commit(w.currentText()))
            w.lineEdit().editingFinished.connect(lambda w=w: commit(w.currentText()))
        elif p.type == "float" and not p.optional:
            w = QDoubleSpinBox()
            rng = p.range if p.range is not None else (-1e12, 1e12)
            lo, hi = sorted(float(p.to_display(r)) for r in rng)
            w.setDecimals(4 if span_ok((lo, hi)) else 6)
            w.setRange(lo, hi)
            span = hi - lo
            w.setSingleStep(10 ** round(math.log10(span / 100))
                            if 0 < span < 1e11 else 0.1)
            if p.shown_unit():
                w.setSuffix(f" {p.shown_unit()}")
            w.setValue(float(p.to_display(value)))
            w.editingFinished.connect(lambda w=w, p=p: commit(p.from_display(w.value())))
        elif p.type == "int" and not p.optional:
            w = QSpinBox()
            lo, hi = p.range if p.range is not None else (-(2**31), 2**31 - 1)
            w.setRange(int(max(lo, -(2**31))), int(min(hi, 2**31 - 1)))
            if p.shown_unit():
                w.setSuffix(f" {p.shown_unit()}")
            w.setValue(int(value))
            w.editingFinished.connect(lambda w=w: commit(w.value()))
        else:
            w = QLineEdit()
            if p.optional:
                w.setPlaceholderText("automatic")
            self._set_value(w, p.to_display(value))
            w.editingFinished.connect(
                lambda w=w, p=p: commit(p.from_display(self._parse_text(p, w.text()))))
        return w

    @staticmethod
    def _parse_text(p: Any, text: str) -> Any:
        text = text.strip()
        if p.optional and text == "":
            return None
        if p.type == "str":
            return text
        if p.type == "list[float]":
            try:
                return [float(t) for t in text.replace(";", ",").split(",") if t.strip()]
            except ValueError:
                return text
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text

    def _committer(self, name: str) -> Callable[[Any], None]:
        def commit(value: Any) -> None:
            if self.node_id is None:
                return
            if self.editor.graph.params(self.node_id).get(name) == value:
                return
            ok, msg = self.editor.set_param(self.node_id, name, value)
            self.message.setText("" if ok else msg)
        return commit


# --------------------------------------------------------------------------- the editor
class GraphEditor(QWidget):
    """Palette, node canvas, parameter panel and run controls over one :class:`Graph`.

    Parameters
    ----------
    parent : QWidget, optional
    registry : Registry, optional
        Node types offered (default: every registered plugin, built-in and third-party).
    document : dict, optional
        A graph document to start from (``Graph.to_dict()`` with optional ``"layout"``).

    Signals
    -------
    graph_changed()
        After every edit, undo and redo.
    link_refused(str)
        A link was refused; the graph's reason.
    run_progress(float, str)
        Overall progress of a run.
    run_finished(object)
        ``{node_id: {port: value}}`` of a finished run.
    run_failed(str)
        A run failed or was cancelled (the message says which).
    """

    graph_changed = Signal()
    link_refused = Signal(str)
    run_progress = Signal(float, str)
    run_finished = Signal(object)
    run_failed = Signal(str)
    #: ``(node_id, item, state, why)``: one item of an aggregate node changed state
    item_state_changed = Signal(str, str, str, str)

    def __init__(self, parent: QWidget | None = None, registry: Any = None,
                 document: Mapping | None = None) -> None:
        super().__init__(parent)
        if registry is None:
            from fringescan.plugins.registry import default_registry

            registry = default_registry()
        self.registry = registry
        self.graph = Graph(registry=registry)
        self.layout_pos: dict[str, tuple[float, float]] = {}
        self.undo_stack = QUndoStack(self)
        # a whole-session graph caches ~8 nodes per view: room for 12+ views, bounded by bytes
        self.cache = ResultCache(max_entries=512, max_bytes=2 * 1024**3)
        #: ``{node_id: {item: (state, why)}}``: per-view states of aggregate nodes
        self.item_states: dict[str, dict[str, tuple[str, str]]] = {}
        self.last_results: dict | None = None
        self.last_message = ""
        # what the Run button passes as run-only parameter values (the window fills in
        # the open session for source nodes)
        self.overrides_provider: Callable[[], dict] | None = None
        #: called with a successful run's results on the run's thread, before
        #: :attr:`run_finished`; its value is :attr:`last_prepared`. For the array work
        #: a result's display needs (masks, thinning): numpy releases the GIL there,
        #: while on the GUI thread it would hold the window.
        self.prepare_result: Callable[[dict], Any] | None = None
        self.last_prepared: Any = None
        self.path: Path | None = None
        self._states: dict[str, tuple[str, float]] = {}
        self._order: list[str] = []
        self._worker: Worker | None = None
        self._items: dict[str, _NodeItem] = {}
        self._links: list[_LinkItem] = []

        self.scene = QGraphicsScene(self)
        self.scene.setSceneRect(-2000, -2000, 6000, 4000)
        self.scene.selectionChanged.connect(self._selection_changed)
        self.view = _GraphView(self)

        self.palette = QTreeWidget()
        self.palette.setHeaderLabels(["node types (double-click to add)"])
        self.palette.itemDoubleClicked.connect(self._palette_activated)
        self.filter = QLineEdit()
        self.filter.setPlaceholderText("filter node types")
        self.filter.textChanged.connect(self._fill_palette)
        self._fill_palette()

        self.params_panel = ParamPanel(self)

        self.run_button = QPushButton("Run graph")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.run_button.clicked.connect(lambda: self.run(self.overrides_provider()
                                                         if self.overrides_provider else None))
        self.cancel_button.clicked.connect(self.cancel)
        # the kernels a run calls, loaded while the window starts (the first turn of its
        # event loop) rather than in the first run: preload_kernels
        QTimer.singleShot(0, start_preloading_kernels)
        self.fit_button = QPushButton("Fit")
        self.fit_button.setToolTip("show every node (F); wheel: zoom, middle/right drag or "
                                   "Space + drag: pan, + / -: zoom")
        self.fit_button.clicked.connect(self.fit_view)
        self.zoom_label = QLabel("100 %")
        self.status = QLabel("")
        self.status.setWordWrap(True)

        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        ll.addWidget(self.filter)
        ll.addWidget(self.palette)
        right = QWidget()
        rl = QVBoxLayout(right)
        rl.setContentsMargins(0, 0, 0, 0)
        rl.addWidget(self.params_panel, 1)
        rl.addWidget(self.status)
        # Run, Cancel and Fit sit in a fixed bar above the canvas: long messages go on the
        # canvas (overlay) and below the parameters, so the buttons never move.
        centre = QWidget()
        cl = QVBoxLayout(centre)
        cl.setContentsMargins(0, 0, 0, 0)
        bar = QHBoxLayout()
        for b in (self.run_button, self.cancel_button, self.fit_button):
            bar.addWidget(b)
        bar.addWidget(self.zoom_label)
        bar.addStretch(1)
        cl.addLayout(bar)
        cl.addWidget(self.view, 1)
        split = QSplitter()
        split.addWidget(left)
        split.addWidget(centre)
        split.addWidget(right)
        split.setSizes([230, 700, 290])
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(split)
        if document is not None:
            self._apply(dict(document))
            self.undo_stack.clear()

    # ----------------------------------------------------------------- palette
    def palette_types(self) -> list[str]:
        """Every node type the palette offers (all registered types)."""
        return self.registry.types()

    def _fill_palette(self, *_: Any) -> None:
        self.palette.clear()
        text = self.filter.text().strip().lower()
        groups: dict[str, QTreeWidgetItem] = {}
        for name in self.registry.types():
            cls = self.registry.get(name)
            origin = self.registry.origin(name)
            if text and text not in name.lower() and text not in cls.description.lower():
                continue
            cat = cls.category or name.split(".")[0]
            if origin != "builtin":
                cat = f"{cat} (plugin {origin})"
            if cat not in groups:
                groups[cat] = QTreeWidgetItem(self.palette, [cat])
                groups[cat].setExpanded(True)
            item = QTreeWidgetItem(groups[cat], [name])
            item.setData(0, Qt.UserRole, name)
            item.setToolTip(0, f"{cls.description}\n(from {origin}, version {cls.version})")

    def palette_item(self, type_name: str) -> QTreeWidgetItem | None:
        """The palette entry of ``type_name`` (None when filtered out or unknown)."""
        for i in range(self.palette.topLevelItemCount()):
            top = self.palette.topLevelItem(i)
            for j in range(top.childCount()):
                if top.child(j).data(0, Qt.UserRole) == type_name:
                    return top.child(j)
        return None

    def _palette_activated(self, item: QTreeWidgetItem, column: int = 0) -> None:
        name = item.data(0, Qt.UserRole)
        if name:
            c = self.view.mapToScene(self.view.viewport().rect().center())
            self.add_node(name, pos=(c.x() - NODE_WIDTH / 2, c.y()))

    # ----------------------------------------------------------------- documents
    def document(self) -> dict:
        """The graph as the core's JSON plus ``"layout"`` ``{node_id: [x, y]}``."""
        d = self.graph.to_dict()
        d["layout"] = {n: [float(x), float(y)] for n, (x, y) in self.layout_pos.items()
                       if n in self.graph.node_ids}
        return d

    def graph_copy(self) -> Graph:
        """An independent copy of the graph (what a run executes)."""
        return Graph.from_dict(self.graph.to_dict(), registry=self.registry)

    def _apply(self, doc: Mapping) -> None:
        """Make ``doc`` the model and redraw (the only place the model is replaced)."""
        self.graph = Graph.from_dict(doc, registry=self.registry)
        layout = dict(doc.get("layout") or {})
        self.layout_pos = {n: (float(p[0]), float(p[1])) for n, p in layout.items()
                           if n in self.graph.node_ids}
        missing = [n for n in self.graph.node_ids if n not in self.layout_pos]
        if missing:
            self.layout_pos.update(self._auto_layout(missing))
        self._states = {n: s for n, s in self._states.items() if n in self.graph.node_ids}
        self._rebuild()
        if self.params_panel.node_id in self.graph.node_ids:
            self.params_panel.refresh_values()
        else:
            self.params_panel.show_node(None)
        self.graph_changed.emit()

    def _auto_layout(self, nodes: list[str]) -> dict[str, tuple[float, float]]:
        depth: dict[str, int] = {}
        try:
            order = self.graph.topological_order()
        except GraphError:
            order = self.graph.node_ids
        for n in order:
            ups = [depth[s.split(".")[0]] for s, d in self.graph.links
                   if d.split(".")[0] == n and s.split(".")[0] in depth]
            depth[n] = 1 + max(ups) if ups else 0
        rows: dict[int, int] = {}
        out = {}
        per_band = 4  # long chains snake into bands of 4 columns so they stay legible
        band_height = 150.0 * max([1] + [sum(1 for m in order if depth.get(m) == d)
                                         for d in set(depth.values())]) + 90.0
        for n in order:
            if n in nodes:
                d = depth.get(n, 0)
                r = rows.get(d, 0)
                rows[d] = r + 1
                out[n] = ((d % per_band) * (NODE_WIDTH + 70.0),
                          (d // per_band) * band_height + r * 150.0)
        return out

    def _rebuild(self) -> None:
        selected = {i.node_id for i in self._items.values() if i.isSelected()}
        self.scene.blockSignals(True)
        self.scene.clear()
        self.scene.blockSignals(False)
        self._items, self._links = {}, []
        for n in self.graph.node_ids:
            item = _NodeItem(self, n)
            item.setPos(*self.layout_pos[n])
            self.scene.addItem(item)
            self._items[n] = item
        for src, dst in self.graph.links:
            ptype = "any"
            try:
                ptype = self.graph.node_class(src.split(".")[0]).output(src.split(".")[1]).type
            except (GraphError, KeyError):
                pass
            link = _LinkItem(src, dst, ptype)
            self.scene.addItem(link)
            self._links.append(link)
        self._update_links()
        self.scene.blockSignals(True)
        for n in selected:
            if n in self._items:
                self._items[n].setSelected(True)
        self.scene.blockSignals(False)

    def _update_links(self, node_id: str | None = None) -> None:
        for link in self._links:
            s, sp = link.src.split(".")
            d, dp = link.dst.split(".")
            if node_id is not None and node_id not in (s, d):
                continue
            a = self._items[s].port_pos("out", sp) if s in self._items else None
            b = self._items[d].port_pos("in", dp) if d in self._items else None
            if a is not None and b is not None:
                link.set_ends(a, b)

    def fit_view(self) -> None:
        """Show every node (never zooming in beyond 1:1)."""
        if not self._items:
            return
        rect = QRectF()
        for item in self._items.values():  # nodes only: curve control points reach far
            rect = rect.united(item.sceneBoundingRect())
        rect = rect.adjusted(-40, -40, 40, 40)
        self.view.fitInView(rect, Qt.KeepAspectRatio)
        if self.view.transform().m11() > 1.0:
            self.view.resetTransform()
            self.view.centerOn(rect.center())
        elif self.view.zoom < ZOOM_MIN:
            self.view.zoom_by(1.0)  # clamps
        self._show_zoom()

    def _show_zoom(self) -> None:
        self.zoom_label.setText(f"{100 * self.view.zoom:.0f} %")

    def showEvent(self, event: Any) -> None:  # noqa: D102
        super().showEvent(event)
        if not getattr(self, "_fitted", False):
            self._fitted = True
            self.fit_view()

    def _push(self, text: str, after: dict, merge_key: str | None = None) -> None:
        self.undo_stack.push(_SnapshotCommand(self, text, self.document(), after, merge_key))

    # ----------------------------------------------------------------- edits (all undoable)
    def add_node(self, type_name: str, pos: tuple[float, float] | None = None,
                 params: Mapping | None = None, node_id: str | None = None) -> str:
        """Add a node of ``type_name``; returns its id (KeyError/ValueError from the graph)."""
        g = self.graph_copy()
        nid = g.add_node(type_name, params, node_id=node_id)
        after = g.to_dict()
        layout = self.document()["layout"]
        if pos is None:
            xs = [p[0] for p in layout.values()] or [-NODE_WIDTH - 70.0]
            pos = (max(xs) + NODE_WIDTH + 70.0, 0.0)
        pos = self.free_position(pos, self._node_height(g, nid))
        layout[nid] = [float(pos[0]), float(pos[1])]
        after["layout"] = layout
        self._push(f"add {nid}", after)
        self.view.ensureVisible(self._items[nid], 40, 40)
        return nid

    def _node_height(self, g: Graph, node_id: str) -> float:
        try:
            cls = g.node_class(node_id)
            n = max(len(cls.inputs), len(cls.outputs), 1)
        except GraphError:
            n = 1
        return HEADER + PORT_SPACING * n + 12 + (ITEM_ROW if self.is_aggregate(node_id, g)
                                                 else 0.0)

    def free_position(self, pos: tuple[float, float], height: float,
                      gap: float = 20.0) -> tuple[float, float]:
        """The first place at or below/right of ``pos`` where a node of ``height`` overlaps
        no other node (with ``gap`` px around), searched downwards then rightwards."""
        rects = [it.sceneBoundingRect().adjusted(-gap, -gap, gap, gap)
                 for it in self._items.values()]
        x0, y0 = float(pos[0]), float(pos[1])
        for col in range(40):
            for row in range(40):
                x = x0 + col * (NODE_WIDTH + 2 * gap)
                y = y0 + row * 40.0
                r = QRectF(x, y, NODE_WIDTH, height)
                if not any(r.intersects(o) for o in rects):
                    return x, y
        return x0, y0

    def is_aggregate(self, node_id: str, graph: Graph | None = None) -> bool:
        """True for nodes that run a sub-graph per item (their per-item states are drawn)."""
        g = graph or self.graph
        try:
            return bool(getattr(g.node_class(node_id), "aggregate", False))
        except (KeyError, GraphError):
            return False

    def remove_node(self, node_id: str) -> None:
        """Remove a node with its links."""
        g = self.graph_copy()
        g.remove_node(node_id)
        after = g.to_dict()
        after["layout"] = {k: v for k, v in self.document()["layout"].items() if k != node_id}
        self._push(f"remove {node_id}", after)

    def connect_ports(self, src: str, dst: str) -> bool:
        """Link ``"node.port"`` to ``"node.port"`` if the graph accepts it.

        Returns
        -------
        bool
            False when refused; the graph's reason goes to :attr:`last_message`,
            the status line and :attr:`link_refused`. Nothing is pushed then.
        """
        g = self.graph_copy()
        try:
            g.connect(src, dst)
        except (ValueError, KeyError, GraphError) as exc:
            msg = exc.args[0] if exc.args else str(exc)
            self._refuse(str(msg))
            return False
        after = g.to_dict()
        after["layout"] = self.document()["layout"]
        self._push(f"link {src} -> {dst}", after)
        self._say(f"linked {src} -> {dst}")
        return True

    def disconnect_ports(self, src: str, dst: str) -> None:
        """Remove the link ``src -> dst`` (ValueError if there is none)."""
        g = self.graph_copy()
        g.disconnect(src, dst)
        after = g.to_dict()
        after["layout"] = self.document()["layout"]
        self._push(f"unlink {src} -> {dst}", after)

    def set_param(self, node_id: str, name: str, value: Any) -> tuple[bool, str]:
        """Set a parameter through the graph's validation; returns ``(accepted, message)``.

        Consecutive edits of the same parameter merge into one undo step.
        """
        g = self.graph_copy()
        try:
            g.set_param(node_id, name, value)
        except (ValueError, KeyError) as exc:
            msg = str(exc.args[0] if exc.args else exc)
            self._say(msg, error=True)
            return False, msg
        after = g.to_dict()
        after["layout"] = self.document()["layout"]
        self._push(f"set {node_id}.{name}", after, merge_key=f"{node_id}.{name}")
        self.reset_states_from(node_id)
        return True, ""

    def downstream(self, node_id: str) -> list[str]:
        """``node_id`` and every node fed by it, directly or not."""
        seen, todo = [], [node_id]
        while todo:
            n = todo.pop()
            if n in seen:
                continue
            seen.append(n)
            todo.extend(d.split(".")[0] for s, d in self.graph.links if s.split(".")[0] == n)
        return seen

    def reset_states_from(self, node_id: str) -> None:
        """Forget the run states of ``node_id`` and everything downstream (their results no
        longer match the parameters shown)."""
        for n in self.downstream(node_id):
            self._states.pop(n, None)
            self.item_states.pop(n, None)
            if n in self._items:
                self._items[n].setToolTip(self._items[n].toolTip().split("\n\nlast run")[0])
                self._items[n].update()

    def move_node(self, node_id: str, pos: tuple[float, float]) -> None:
        """Move a node to scene position ``pos`` (one undo step)."""
        after = self.document()
        after["layout"][node_id] = [float(pos[0]), float(pos[1])]
        self._push(f"move {node_id}", after)

    def _commit_moves(self) -> None:
        moved = {n: (it.pos().x(), it.pos().y()) for n, it in self._items.items()
                 if (it.pos().x(), it.pos().y()) != self.layout_pos.get(n)}
        if moved:
            after = self.document()
            for n, p in moved.items():
                after["layout"][n] = [p[0], p[1]]
            self._push("move " + ", ".join(moved), after)

    def delete_selected(self) -> None:
        """Remove the selected nodes and links (one undo step)."""
        g = self.graph_copy()
        nodes = [i.node_id for i in self._items.values() if i.isSelected()]
        links = [(lk.src, lk.dst) for lk in self._links if lk.isSelected()]
        if not nodes and not links:
            return
        for s, d in links:
            if s.split(".")[0] not in nodes and d.split(".")[0] not in nodes:
                g.disconnect(s, d)
        for n in nodes:
            g.remove_node(n)
        after = g.to_dict()
        after["layout"] = {k: v for k, v in self.document()["layout"].items() if k not in nodes}
        self._push("delete selection", after)

    def new_graph(self, document: Mapping | None = None) -> None:
        """Replace the graph by ``document`` (or an empty one) as one undoable edit."""
        doc = dict(document) if document is not None else Graph(registry=self.registry).to_dict()
        Graph.from_dict(doc, registry=self.registry)  # refuse bad documents before pushing
        self._push("replace graph", copy.deepcopy(doc))
        self.fit_view()

    # ----------------------------------------------------------------- files
    def save_graph(self, path: str | os.PathLike) -> Path:
        """Write the graph as the core's JSON (with ``"layout"``); ``Graph.load`` reads it."""
        from fringescan.processing.session import atomic_write_text

        path = Path(path)
        atomic_write_text(path, json.dumps(self.document(), indent=2) + "\n")
        self.path = path
        self.undo_stack.setClean()
        self._say(f"saved {path}")
        return path

    def load_graph(self, path: str | os.PathLike) -> None:
        """Open a graph file (an undoable edit; ValueError for a bad file, naming it)."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            self.new_graph(doc)
        except (json.JSONDecodeError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: {exc}") from None
        self.path = path
        self._say(f"opened {path}")

    def save_dialog(self) -> None:
        """Ask for a file name and save."""
        name, _ = QFileDialog.getSaveFileName(self, "Save graph", os.fspath(self.path or ""),
                                              "Graphs (*.json)")
        if name:
            self.save_graph(name)

    def open_dialog(self) -> None:
        """Ask for a graph file and open it."""
        name, _ = QFileDialog.getOpenFileName(self, "Open graph", "", "Graphs (*.json)")
        if name:
            try:
                self.load_graph(name)
            except ValueError as exc:
                self._say(str(exc), error=True)

    # ----------------------------------------------------------------- selection and messages
    def selected_node(self) -> str | None:
        """The id of the (first) selected node, or None."""
        for n, it in self._items.items():
            if it.isSelected():
                return n
        return None

    def select_node(self, node_id: str) -> None:
        """Select ``node_id`` alone (its parameters appear in the panel)."""
        for n, it in self._items.items():
            it.setSelected(n == node_id)

    def _selection_changed(self) -> None:
        self.params_panel.show_node(self.selected_node())

    def _say(self, text: str, error: bool = False) -> None:
        self.last_message = text
        self.status.setStyleSheet("color: #d04040" if error else "")
        self.status.setText(text)
        self.view.show_message(text, error)

    def _refuse(self, text: str) -> None:
        self._say(f"link refused: {text}", error=True)
        self.link_refused.emit(text)

    # ----------------------------------------------------------------- running
    def node_state(self, node_id: str) -> tuple[str, float]:
        """``(state, fraction)`` of a node in the last or current run (``"idle"`` before)."""
        return self._states.get(node_id, ("idle", 0.0))

    @property
    def is_running(self) -> bool:
        """True while a run is in progress."""
        return self._worker is not None

    def run(self, overrides: Mapping[str, Mapping[str, Any]] | None = None) -> bool:
        """Execute a copy of the graph on a worker thread; returns False if it cannot start.

        Parameters
        ----------
        overrides : {node_id: {param: value}}, optional
            Values for this run only (e.g. the open session for a source node).
        """
        if self._worker is not None:
            self._say("a run is already in progress", error=True)
            return False
        g = self.graph_copy()
        problems = g.validate()
        if problems:
            self._say("the graph cannot run: " + "; ".join(problems), error=True)
            self.run_failed.emit(self.last_message)
            return False
        self._order = g.topological_order()
        self._states = {n: ("idle", 0.0) for n in self._order}
        self.item_states = {}
        cache = self.cache
        ov = copy.deepcopy(dict(overrides or {}))

        prepare = self.prepare_result
        self.last_prepared = None

        def work(progress: QtProgress) -> dict:
            results = g.execute(progress=progress, cache=cache, overrides=ov,
                                observer=lambda *e: w.observed.emit(*e))
            if prepare is not None:
                try:
                    w.prepared = prepare(results)
                except Exception as exc:  # said as the run's failure, naming the step
                    raise GraphError(f"the run's result could not be prepared for display: "
                                     f"{type(exc).__name__}: {exc}") from exc
            return results

        w = Worker(work, self)
        w.progressed.connect(self._on_progress)
        w.observed.connect(self._on_observed)
        w.succeeded.connect(self._on_done)
        w.failed.connect(self._on_failed)
        w.was_cancelled.connect(self._on_cancelled)
        w.finished.connect(self._on_thread_finished)
        self._worker = w
        self.run_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        self._say("running...")
        w.start()
        return True

    def cancel(self) -> None:
        """Ask the current run to stop."""
        if self._worker is not None:
            self._worker.cancel()
            self._say("cancelling...")

    def wait(self, ms: int = 60000) -> bool:
        """Block until the worker thread ends (for scripts and shutdown); True if it ended."""
        return True if self._worker is None else self._worker.wait(ms)

    def _on_progress(self, fraction: float, message: str) -> None:
        found = node_states_from_message(message, fraction, self._order)
        if found:
            node_id, state, local = found
            self._states[node_id] = (state, 1.0 if state != "running" else local)
            if node_id in self._items:
                self._items[node_id].update()
        self.status.setText(f"{fraction * 100:3.0f}% {message}")
        self.run_progress.emit(fraction, message)

    def _on_observed(self, node_id: str, item: Any, state: str, detail: str) -> None:
        if item is None:
            return  # node states come with the progress messages
        self.item_states.setdefault(node_id, {})[str(item)] = (state, detail)
        it = self._items.get(node_id)
        if it is not None:
            base = it.toolTip().split("\n\nlast run")[0]
            it.setToolTip(base + "\n\nlast run:\n" + it.item_tooltip())
            it.update()
        self.item_state_changed.emit(node_id, str(item), state, detail)

    def _finish_states(self, state: str) -> None:
        for n, (s, f) in list(self._states.items()):
            if s == "running" or (s == "idle" and state != "done"):
                self._states[n] = (state if s == "running" else "idle", f)
        for it in self._items.values():
            it.update()

    def _on_done(self, results: dict) -> None:
        self.last_results = results
        self.last_prepared = getattr(self._worker, "prepared", None)
        self._finish_states("done")
        self._say(f"ran {len(results)} nodes (cache: {self.cache.hits} hits)")
        self.run_finished.emit(results)

    def _on_failed(self, message: str, exc: Any) -> None:
        node_id = getattr(exc, "node_id", None)
        if node_id:
            self._states[node_id] = ("failed", 0.0)
        self._finish_states("failed")
        self._say(message, error=True)
        self.run_failed.emit(message)

    def _on_cancelled(self) -> None:
        self._finish_states("cancelled")
        self._say("run cancelled", error=True)
        self.run_failed.emit("cancelled")

    def _on_thread_finished(self) -> None:
        w, self._worker = self._worker, None
        if w is not None:
            w.deleteLater()
        self.run_button.setEnabled(True)
        self.cancel_button.setEnabled(False)

    def closeEvent(self, event: Any) -> None:  # noqa: D102
        self.cancel()
        self.wait(10000)
        super().closeEvent(event)
