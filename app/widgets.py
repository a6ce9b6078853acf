"""Small widgets the window's panels share."""

from __future__ import annotations

from PySide6.QtWidgets import QDoubleSpinBox

__all__ = ["exposure_spin_box"]


def exposure_spin_box(hint: str) -> QDoubleSpinBox:
    """The camera exposure in ms (0.01 to 1000, default 10); ``hint`` ends its tooltip.

    10 ms is the virtual rig's default: a white, albedo-1 surface facing the
    projector then fills 0.8 x 1.02 = 82 % of the full well (white level plus
    ambient, :class:`~fringescan.devices.virtual.RigConfig`)."""
    box = QDoubleSpinBox()
    box.setRange(0.01, 1000.0)
    box.setDecimals(2)
    box.setValue(10.0)
    box.setSuffix(" ms")
    box.setToolTip(f"camera exposure: 10 ms fills 82 % of the full well on white; {hint}")
    return box
