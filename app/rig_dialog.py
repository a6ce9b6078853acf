"""A dialog that builds a rig file from the devices detected now (the session panel's
"new rig from the detected devices...").

Detection (``DeviceRegistry.status``: every driver's library and the devices it
sees) runs on a thread, so a slow bus scan never freezes the window. The user
picks a driver and a device for the camera, the projector and (optionally) the
turntable, and a calibration file; the dialog writes a rig file that
``fringescan scan --rig`` and the panel both use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from PySide6.QtCore import QThread, Signal
from PySide6.QtWidgets import (
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

__all__ = ["RigDialog", "rig_spec_from_choices"]

_ID_KEYS = ("serial", "screen", "port", "device", "device_id")


def rig_spec_from_choices(registry: Any, choices: dict, calibration: str = "",
                          name: str = "rig") -> dict:
    """A rig spec from ``{kind: (driver, device id or "")}`` (turntable may be None).

    The device id goes into the driver's first identifying setting (serial,
    screen, port, device); a virtual camera or projector adds the default scene.

    Examples
    --------
    >>> from fringescan.devices.registry import discover_drivers
    >>> spec = rig_spec_from_choices(discover_drivers(), {"camera": ("virtual", ""),
    ...     "projector": ("virtual", ""), "turntable": ("manual", "")})
    >>> spec["turntable"], spec["scene"]["object"]
    ({'driver': 'manual'}, 'bunny')
    """
    spec: dict = {"format": "fringescan-rig", "version": 1, "name": name}
    for kind, choice in choices.items():
        if choice is None:
            continue
        driver, dev_id = choice
        section: dict = {"driver": driver}
        cls = registry.get(kind, driver)
        keys = [s for s in cls.settings if s.name in _ID_KEYS]
        if dev_id and keys and driver not in ("virtual", "manual"):
            value: Any = dev_id
            if keys[0].type == "int":
                value = int(dev_id)
            section[keys[0].name] = value
        spec[kind] = section
    if calibration:
        spec["calibration"] = calibration
    if any(spec.get(k, {}).get("driver") == "virtual" for k in ("camera", "projector")):
        spec["scene"] = {"object": "bunny", "seed": 0}
    return spec


class _Detector(QThread):
    done = Signal(object, object)

    def run(self) -> None:  # noqa: D102
        from fringescan.devices.registry import discover_drivers

        reg = discover_drivers()
        self.done.emit(reg, reg.status(detect=True))


class RigDialog(QDialog):
    """Pick detected devices and save them as a rig file (``saved_path`` after ``exec``)."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("New rig from the detected devices")
        self.saved_path: str | None = None
        self.registry: Any = None
        self.statuses: list = []
        self.driver: dict[str, QComboBox] = {}
        self.device: dict[str, QComboBox] = {}
        form = QFormLayout()
        for kind in ("camera", "projector", "turntable"):
            d, dev = QComboBox(), QComboBox()
            dev.setEditable(True)
            dev.setToolTip("the device to use: a serial number, a screen index, a port")
            d.currentIndexChanged.connect(lambda _i, k=kind: self._driver_changed(k))
            row = QHBoxLayout()
            row.addWidget(d, 1)
            row.addWidget(dev, 1)
            form.addRow(kind, row)
            self.driver[kind], self.device[kind] = d, dev
        self.calibration = QLineEdit()
        self.calibration.setPlaceholderText("calibration file (optional; see calibrate capture)")
        browse = QPushButton("...")
        browse.clicked.connect(self._browse_calibration)
        row = QHBoxLayout()
        row.addWidget(self.calibration, 1)
        row.addWidget(browse)
        form.addRow("calibration", row)
        self.info = QLabel("detecting devices...")
        self.info.setWordWrap(True)
        self.buttons = QDialogButtonBox(QDialogButtonBox.Save | QDialogButtonBox.Cancel)
        self.buttons.button(QDialogButtonBox.Save).setEnabled(False)
        self.buttons.accepted.connect(self._save)
        self.buttons.rejected.connect(self.reject)
        lay = QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.info)
        lay.addWidget(self.buttons)
        self._detector = _Detector(self)
        self._detector.done.connect(self._detected)
        self._detector.start()

    def _detected(self, registry: Any, statuses: list) -> None:
        self.registry, self.statuses = registry, statuses
        for kind, combo in self.driver.items():
            combo.blockSignals(True)
            combo.clear()
            if kind == "turntable":
                combo.addItem("none (one view)", None)
            for st in statuses:
                if st.kind == kind:
                    label = st.name + ("" if st.available else " (not installed)")
                    combo.addItem(label, st.name)
                    if not st.available:
                        combo.setItemData(combo.count() - 1, st.why, 3)  # Qt.ToolTipRole
            combo.blockSignals(False)
            self._driver_changed(kind)
        found = sum(len(st.devices) for st in statuses if st.name not in ("virtual", "manual"))
        self.info.setText(f"{found} devices found; unavailable drivers say which extra to "
                          "install (pip install 'fringescan[hardware]')")
        self.buttons.button(QDialogButtonBox.Save).setEnabled(True)

    def _driver_changed(self, kind: str) -> None:
        name = self.driver[kind].currentData()
        dev = self.device[kind]
        dev.clear()
        for st in self.statuses:
            if st.kind == kind and st.name == name:
                for d in st.devices:
                    dev.addItem(d.id)
                    dev.setItemData(dev.count() - 1, d.description, 3)

    def _browse_calibration(self) -> None:
        name, _ = QFileDialog.getOpenFileName(self, "Calibration file", "",
                                              "OpenCV FileStorage (*.yml *.yaml *.xml)")
        if name:
            self.calibration.setText(name)

    def choices(self) -> dict:
        out: dict = {}
        for kind in ("camera", "projector", "turntable"):
            name = self.driver[kind].currentData()
            out[kind] = None if name is None else (name, self.device[kind].currentText().strip())
        return out

    def spec(self, name: str = "rig") -> dict:
        """The rig spec of the current choices."""
        return rig_spec_from_choices(self.registry, self.choices(),
                                     self.calibration.text().strip(), name)

    def save_to(self, path: str) -> None:
        """Write the rig file (RigFileError if the choices are not a valid rig)."""
        from fringescan.devices.rig import save_rig_file

        cal = self.calibration.text().strip()
        spec = self.spec(Path(path).stem)
        if cal:
            try:  # relative to the rig file, so the pair can be moved together
                spec["calibration"] = str(Path(cal).resolve().relative_to(
                    Path(path).resolve().parent))
            except ValueError:
                spec["calibration"] = str(Path(cal).resolve())
        save_rig_file(path, spec)
        self.saved_path = str(path)

    def _save(self) -> None:
        name, _ = QFileDialog.getSaveFileName(self, "Save the rig file", "rig.yml",
                                              "Rig files (*.yml *.yaml *.json)")
        if not name:
            return
        try:
            self.save_to(name)
        except ValueError as exc:
            self.info.setText(f"not saved: {exc}")
            return
        self.accept()

    def done(self, result: int) -> None:  # noqa: D102 - wait for the detector before closing
        self._detector.wait(10000)
        super().done(result)
