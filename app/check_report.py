"""The check report of a session in the window: the findings of ``fringescan check`` as a tree.

:class:`CheckReportWidget` shows a :class:`fringescan.processing.checks.Report`: one
branch per view (the session and calibration first), errors first, each finding's
level coloured, what it is about, the message, and the fix as its child row.
:class:`CheckReportDialog` wraps it for a session folder; the checks read every
frame, so :meth:`CheckReportDialog.run_checks` runs them on a worker thread and
the GUI thread only fills the tree.
"""

from __future__ import annotations

from pathlib import Path

from PySide6.QtCore import QObject, Qt, QThread, Signal
from PySide6.QtGui import QBrush, QColor
from PySide6.QtWidgets import (
    QDialog,
    QDialogButtonBox,
    QLabel,
    QTreeWidget,
    QTreeWidgetItem,
    QVBoxLayout,
    QWidget,
)

from fringescan.processing.checks import Report

#: Colours of the levels (error red, warning amber, info grey-blue).
LEVEL_COLOURS = {"error": "#c62828", "warning": "#b26a00", "info": "#455a64"}


class CheckReportWidget(QWidget):
    """A tree of a report's findings, grouped by view, errors first, the fix beneath each.

    Columns: level, where (frame file, manifest key or calibration key), message.
    """

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.summary = QLabel("no report", self)
        self.summary.setWordWrap(True)
        self.tree = QTreeWidget(self)
        self.tree.setColumnCount(3)
        self.tree.setHeaderLabels(["level", "where", "message"])
        self.tree.setWordWrap(True)
        self.tree.setAlternatingRowColors(True)
        lay = QVBoxLayout(self)
        lay.addWidget(self.summary)
        lay.addWidget(self.tree)
        self.report: Report | None = None

    def set_report(self, report: Report) -> None:
        """Show ``report`` (replacing what was shown)."""
        self.report = report
        self.tree.clear()
        ne, nw = len(report.errors), len(report.warnings)
        verdict = "OK: no errors" if report.ok else "NOT OK: processing would give a wrong " \
                                                   "or empty result"
        self.summary.setText(f"{verdict} ({ne} errors, {nw} warnings)")
        self.summary.setStyleSheet(f"color: {LEVEL_COLOURS['error' if ne else 'info']};")
        for group, items in report.grouped():
            ge = sum(f.level == "error" for f in items)
            gw = sum(f.level == "warning" for f in items)
            top = QTreeWidgetItem([group, "", f"{ge} errors, {gw} warnings"])
            self.tree.addTopLevelItem(top)
            for f in items:
                row = QTreeWidgetItem([f.level, f.where, f.message])
                brush = QBrush(QColor(LEVEL_COLOURS[f.level]))
                row.setForeground(0, brush)
                row.setData(0, Qt.ItemDataRole.UserRole, f.code)
                row.setToolTip(2, f.message)
                top.addChild(row)
                if f.fix:
                    fix = QTreeWidgetItem(["fix", "", f.fix])
                    fix.setToolTip(2, f.fix)
                    row.addChild(fix)
                    row.setExpanded(True)
            top.setExpanded(True)
        for c in range(2):
            self.tree.resizeColumnToContents(c)

    def rows(self) -> list[tuple[str, str, str]]:
        """Every finding row as ``(level, where, message)`` in display order (for tests)."""
        out = []
        for i in range(self.tree.topLevelItemCount()):
            top = self.tree.topLevelItem(i)
            for j in range(top.childCount()):
                r = top.child(j)
                out.append((r.text(0), r.text(1), r.text(2)))
        return out


class _CheckWorker(QObject):
    finished = Signal(object)
    failed = Signal(str)

    def __init__(self, root: Path) -> None:
        super().__init__()
        self.root = root

    def run(self) -> None:
        from fringescan.processing.checks import check_session
        from fringescan.processing.session import Session

        try:
            self.finished.emit(check_session(Session.open(self.root)))
        except (ValueError, OSError) as exc:  # SessionError is a ValueError
            self.failed.emit(str(exc))


class CheckReportDialog(QDialog):
    """``fringescan check`` for a session folder, shown in a dialog.

    Call :meth:`run_checks` to check on a worker thread; ``done_checking`` is emitted
    with the report (or ``None`` and the reason shown when the session cannot be read).
    """

    done_checking = Signal(object)

    def __init__(self, session_root: str | Path, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.root = Path(session_root)
        self.setWindowTitle(f"Check {self.root.name}")
        self.resize(900, 500)
        self.view = CheckReportWidget(self)
        buttons = QDialogButtonBox(QDialogButtonBox.StandardButton.Close, self)
        buttons.rejected.connect(self.reject)
        lay = QVBoxLayout(self)
        lay.addWidget(self.view)
        lay.addWidget(buttons)
        self._thread: QThread | None = None
        self._worker: _CheckWorker | None = None

    def run_checks(self) -> None:
        """Check the session on a worker thread; the tree fills when it is done."""
        self.view.summary.setText(f"checking {self.root} ...")
        self._thread = QThread(self)
        self._worker = _CheckWorker(self.root)
        self._worker.moveToThread(self._thread)
        self._thread.started.connect(self._worker.run)
        self._worker.finished.connect(self._show)
        self._worker.failed.connect(self._failed)
        self._worker.finished.connect(self._thread.quit)
        self._worker.failed.connect(self._thread.quit)
        self._thread.start()

    def _join(self) -> None:
        # The worker has emitted its last signal: let its thread end before anything can
        # delete the dialog (a QThread destroyed while running aborts the process).
        if self._thread is not None:
            self._thread.quit()
            self._thread.wait(10000)

    def _show(self, report: Report) -> None:
        self._join()
        self.view.set_report(report)
        self.done_checking.emit(report)

    def _failed(self, message: str) -> None:
        self._join()
        self.view.tree.clear()
        self.view.summary.setText(f"cannot check {self.root}: {message}")
        self.view.summary.setStyleSheet(f"color: {LEVEL_COLOURS['error']};")
        self.done_checking.emit(None)

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt's name
        self._join()
        super().closeEvent(event)
