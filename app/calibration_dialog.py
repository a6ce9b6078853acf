"""The window's calibration capture: board poses under Gray code, one button per pose.

:class:`CalibrationCaptureDialog` runs the same plan as ``fringescan calibrate
capture`` (:mod:`fringescan.devices.calibration_capture`): each "Capture pose"
builds the rig from its file in a spawned worker process (the virtual rig's ray
casting holds the GIL; :class:`~fringescan.app.session_panel.ProcessWorker`'s
relay, with the pose job as the child), captures one pose into the folder and
reports whether the board was found. The last white frame is shown; "Done"
closes the dialog with the ``calibrate procam`` command to run on the folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from PySide6.QtWidgets import (
    QDialog,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
)

from fringescan.app.image_views import ImageCanvas, to_display_image
from fringescan.app.session_panel import ProcessWorker, _QueueProgress

__all__ = ["CalibrationCaptureDialog", "PoseWorker"]


def _pose_child(kind: str, kwargs: dict, queue: Any, cancel: Any) -> None:
    """Entry point of the worker process: capture one pose, report through the queue."""
    from fringescan.devices.calibration_capture import run_pose_job
    from fringescan.processing.progress import Cancelled

    try:
        queue.put(("done", run_pose_job(progress=_QueueProgress(queue, cancel), **kwargs)))
    except Cancelled:
        queue.put(("cancelled",))
    except Exception as exc:  # reported in the dialog, never lost in the child
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


def PoseWorker(kind: str, kwargs: dict, parent: Any = None) -> ProcessWorker:  # noqa: N802
    """:class:`ProcessWorker` whose child captures one calibration pose (``run_pose_job``)."""
    return ProcessWorker(kind, kwargs, parent, target=_pose_child)


class CalibrationCaptureDialog(QDialog):
    """Capture board poses with a rig, one "Capture pose" at a time.

    Parameters
    ----------
    rig_file : path
        The rig file (with a virtual scene the board is placed by the rig).
    out_folder : path
        Capture folder; an existing capture in it is continued.
    n_poses : int
        Poses planned (the user can change it in the dialog).
    board : dict, optional
        ``pattern_size``, ``square_mm``, ``kind``; default 9x7 inner corners, 30 mm.
    """

    def __init__(self, rig_file: str | Path, out_folder: str | Path, parent: Any = None, *,
                 n_poses: int = 10, board: dict | None = None) -> None:
        super().__init__(parent)
        from fringescan.devices.calibration_capture import finished_poses

        self.setWindowTitle("Calibration capture")
        self.rig_file, self.out_folder = str(rig_file), str(out_folder)
        self.board = dict(board or {"pattern_size": [9, 7], "square_mm": 30.0,
                                    "kind": "chessboard"})
        self.poses = finished_poses(out_folder)
        self.procam = ""
        self.worker: ProcessWorker | None = None
        self.count = QSpinBox()
        self.count.setRange(3, 100)
        self.count.setValue(max(int(n_poses), len(self.poses), 3))
        self.count.setPrefix("poses: ")
        self.pose_label = QLabel()
        self.capture_button = QPushButton("Capture pose")
        self.done_button = QPushButton("Done")
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.message = QLabel("Place the board in front of the rig, then press Capture pose.")
        self.message.setWordWrap(True)
        self.canvas = ImageCanvas()
        top = QHBoxLayout()
        for w in (self.pose_label, self.count, self.capture_button, self.done_button):
            top.addWidget(w)
        lay = QVBoxLayout(self)
        lay.addLayout(top)
        lay.addWidget(self.progress)
        lay.addWidget(self.message)
        lay.addWidget(self.canvas, 1)
        self.capture_button.clicked.connect(self.capture_pose)
        self.done_button.clicked.connect(self.accept)
        self.count.valueChanged.connect(lambda _: self._update_label())
        self._update_label()

    def next_index(self) -> int:
        """The first pose index not captured yet."""
        i = 0
        while i in self.poses:
            i += 1
        return i

    def _update_label(self) -> None:
        n = self.count.value()
        k = self.next_index()
        self.pose_label.setText(f"pose {k + 1} of {n} ({len(self.poses)} captured)")
        busy = self.worker is not None
        self.capture_button.setEnabled(not busy and k < n)
        self.count.setEnabled(not busy)

    def capture_pose(self) -> None:
        """Capture the next pose in a worker process."""
        if self.worker is not None:
            return
        index = self.next_index()
        kwargs = {"rig_file": self.rig_file, "out": self.out_folder, "index": index,
                  "n_poses": self.count.value(), "board": self.board}
        self.worker = PoseWorker("calibration pose", kwargs, self)
        self.worker.progressed.connect(
            lambda f, m: (self.progress.setValue(int(1000 * f)), self.message.setText(m)))
        self.worker.succeeded.connect(self._finished)
        self.worker.failed.connect(lambda m, _: self._failed(m))
        self.worker.was_cancelled.connect(lambda: self._failed("cancelled"))
        self.message.setText(f"capturing pose {index + 1}...")
        self.worker.start()
        self._update_label()

    def _finished(self, result: dict) -> None:
        from fringescan.processing.session import read_image

        self._release()
        self.poses = list(result.get("poses", self.poses))
        self.message.setText(result["message"])
        if result.get("found") and result.get("white"):
            self.canvas.set_image(to_display_image(read_image(result["white"])))
            self.procam = result.get("procam", self.procam)
        self._update_label()

    def _failed(self, message: str) -> None:
        self._release()
        self.message.setText(f"the capture failed: {message}")
        self._update_label()

    def _release(self) -> None:
        if self.worker is not None:
            self.worker.wait(10000)
            self.worker.deleteLater()
        self.worker = None

    def done(self, result: int) -> None:  # noqa: D102 (closing waits for a running pose)
        if self.worker is not None:
            self.worker.cancel()
            self.worker.wait(30000)
            self.worker = None
        super().done(result)
