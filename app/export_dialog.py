"""The export options the window asks for: resolution and frame, with what will be written.

Before a mesh is exported the user sees how many triangles the mesh has and
how many the file will hold (STEP defaults to
:data:`~fringescan.processing.model.STEP_DEFAULT_TRIANGLES`, one CAD face per
triangle), the frame of the coordinates (the object frame: +Z along the
turntable axis, the base at z = 0; or view 0's camera frame) with how its axis
was found, the units, and how much of the surface was filled rather than
measured (``model/mesh.json``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QFormLayout,
    QLabel,
    QSpinBox,
    QVBoxLayout,
)

__all__ = ["ExportOptions", "export_summary", "export_result_text"]


def _mesh_info(session_path: str | os.PathLike) -> dict:
    from fringescan.processing.model import model_paths

    path = model_paths(session_path)["mesh_info"]
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def export_summary(session_path: str | os.PathLike, fmt: str, triangles: int,
                   frame: str) -> str:
    """The lines the dialog shows: triangles written, frame, units, filled surface.

    ``triangles`` 0 means every triangle.
    """
    info = _mesh_info(session_path)
    total = int(info.get("triangles", 0))
    written = total if not triangles or triangles >= total else int(triangles)
    lines = [f"the mesh has {total:,} triangles; the file will hold "
             f"{'all of them' if written == total else f'{written:,} (decimated)'}"]
    if fmt == "step":
        lines.append("STEP: one CAD face per triangle, one solid per component; read back "
                     "and checked (volume and area within 0.1 %)")
    if frame == "object":
        lines.append("coordinates: the object frame, +Z along the turntable axis (up), origin "
                     "on the axis, the base at z = 0")
    else:
        lines.append("coordinates: view 0's camera frame (x right, y down, z along the "
                     "optical axis)")
    lines.append("units: metres, +Y up (glTF's convention)" if fmt == "glb" else "units: mm")
    if "filled_share" in info:
        lines.append(f"filled, not measured: {info['filled_area_mm2']:,.0f} mm² "
                     f"({info['filled_share']:.1%} of the surface)"
                     + ("; marked in the file" if fmt in ("ply", "obj", "glb") else
                        "; not marked in STL/STEP (see the sidecar)"))
    return "\n".join(lines)


def export_result_text(files: list[str]) -> str:
    """A line about a finished export from its sidecar (the last file)."""
    if not files:
        return "nothing exported"
    try:
        side = json.loads(Path(files[-1]).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return f"exported {Path(files[0]).name}"
    extra = side.get("extra") or {}
    res = extra.get("resolution") or {}
    text = f"exported {Path(files[0]).name}"
    if res:
        text += (f": {int(res.get('triangles_written', 0)):,} of "
                 f"{int(res.get('triangles_in_mesh', 0)):,} triangles")
    frame = extra.get("frame") or {}
    if frame.get("name"):
        text += f", {frame['name']} frame"
    check = extra.get("step_check")
    if check:
        text += (f"; STEP read back: {check['solids']} solid(s), volume "
                 f"{check['volume_mm3']:,.1f} mm³ (mesh {check['mesh_volume_mm3']:,.1f})")
    return text


class ExportOptions(QDialog):
    """Resolution, frame and texture of one export; :meth:`options` gives the choices."""

    def __init__(self, session_path: str | os.PathLike, fmt: str, parent: Any = None) -> None:
        from fringescan.processing.model import STEP_DEFAULT_TRIANGLES

        super().__init__(parent)
        self.setObjectName("export_options")
        self.setWindowTitle(f"Export {fmt.upper()}")
        self.session_path = Path(session_path)
        self.fmt = fmt
        total = int(_mesh_info(session_path).get("triangles", 0))
        self.triangles = QSpinBox()
        self.triangles.setRange(0, max(total, 1))
        self.triangles.setSpecialValueText("all")
        self.triangles.setSingleStep(1000)
        self.triangles.setValue(min(STEP_DEFAULT_TRIANGLES, total) if fmt == "step" else 0)
        self.triangles.setToolTip("triangles the file holds (all: no decimation); each "
                                  "component keeps its share")
        self.frame = QComboBox()
        self.frame.addItem("object (turntable axis up, base at z = 0)", "object")
        self.frame.addItem("camera (view 0)", "camera")
        self.texture = QCheckBox("bake a 2048 px texture")
        self.texture.setChecked(fmt in ("obj", "glb"))
        self.texture.setVisible(fmt in ("obj", "glb"))
        self.summary = QLabel()
        self.summary.setWordWrap(True)
        form = QFormLayout()
        form.addRow("triangles", self.triangles)
        form.addRow("frame", self.frame)
        if fmt in ("obj", "glb"):
            form.addRow("", self.texture)
        buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel, parent=self)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        lay = QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.summary)
        lay.addWidget(buttons)
        self.triangles.valueChanged.connect(self._update)
        self.frame.currentIndexChanged.connect(self._update)
        self._update()

    def _update(self, *_: Any) -> None:
        o = self.options()
        self.summary.setText(export_summary(self.session_path, self.fmt, o["triangles"],
                                            o["frame"]))

    def options(self) -> dict:
        """``triangles`` (0: all), ``frame`` and ``texture_px``."""
        return {"triangles": int(self.triangles.value()), "frame": self.frame.currentData(),
                "texture_px": 2048 if self.texture.isChecked() and self.fmt in ("obj", "glb")
                else 0}
