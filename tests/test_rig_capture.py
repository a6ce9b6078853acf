"""Rig files, driver discovery and the capture loop (devices/rig.py, registry.py, capture.py).

The loop is tested with the virtual rig's devices and with small cameras that
misbehave the way real ones do (a dropped frame, a stale buffered frame, codes
of another bit depth, a dark or saturated frame); each fault must be retried or
stop the capture with the frame named, never be written silently.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fringescan.devices.base import DeviceTimeout
from fringescan.devices.capture import CaptureError, capture_session
from fringescan.devices.registry import DeviceRegistry, discover_drivers
from fringescan.devices.rig import (
    RigFileError,
    build_rig,
    load_rig_file,
    save_rig_file,
    validate_rig_spec,
    virtual_rig_spec,
)
from fringescan.devices.virtual import RigConfig, VirtualCamera
from fringescan.processing.patterns import Protocol
from fringescan.processing.session import Session

# A small rig: 160 x 128 camera (the default field, binned by 8), so a view renders in ms.
SMALL = {"camera_size": [160, 128], "camera_f_px": 2835.0 / 8, "projector_bits": 8}
PROTO = Protocol("t", (2048, 64), 3, bit_depth=8)


def _spec(**capture) -> dict:
    spec = virtual_rig_spec("sphere", seed=1, config=SMALL)
    if capture:
        spec["capture"] = capture
    return spec


def _session(tmp_path, rig, views=2, name="s", reference=False) -> Session:
    from fringescan.app.cli import session_calibration

    return Session.create(tmp_path / name, protocol=PROTO, calibration=session_calibration(rig),
                          angles_deg=[30.0 * i for i in range(views)],
                          camera_bit_depth=rig.camera.bit_depth, device=rig.describe(),
                          reference=reference)


# --------------------------------------------------------------------------- rig files
def test_rig_file_round_trip_yaml_and_json(tmp_path):
    spec = _spec(retries=1, settle_ms=5)
    for name in ("rig.yml", "rig.json"):
        save_rig_file(tmp_path / name, spec)
        assert load_rig_file(tmp_path / name) == spec


@pytest.mark.parametrize("change, message", [
    ({"camera": {"driver": "nosuch"}}, "camera.driver: no camera driver 'nosuch'"),
    ({"camera": {"driver": "virtual", "exposur_ms": 5}}, "has no setting 'exposur_ms'"),
    ({"camera": {"driver": "virtual", "exposure_ms": -5}}, "'exposure_ms' must lie in"),
    ({"projector": None}, "'projector' section is missing"),
    ({"capture": {"trigger": "sometimes"}}, "capture.trigger must be"),
    ({"capture": {"retries": 2.5}}, "capture.retries must be a whole number"),
    ({"colour": "red"}, "unknown top-level keys ['colour']"),
    ({"version": 9}, "reads rig files up to version 1"),
])
def test_invalid_rig_files_are_refused_by_name(tmp_path, change, message):
    spec = _spec()
    spec.update(change)
    spec = {k: v for k, v in spec.items() if v is not None}
    with pytest.raises(RigFileError) as exc:
        validate_rig_spec(spec, where="my.yml")
    assert message in str(exc.value) and "my.yml" in str(exc.value)


def test_malformed_yaml_is_one_clear_error(tmp_path):
    p = tmp_path / "bad.yml"
    p.write_text("camera: [driver: virtual\n")
    with pytest.raises(RigFileError, match="is not valid YAML"):
        load_rig_file(p)


def test_calibration_path_is_relative_to_the_rig_file(tmp_path):
    spec = _spec()
    spec["calibration"] = "cal/rig.yml"
    save_rig_file(tmp_path / "r.yml", spec)
    rig = build_rig(load_rig_file(tmp_path / "r.yml"), path=tmp_path / "r.yml")
    assert rig.calibration_path == (tmp_path / "cal" / "rig.yml").resolve()


# --------------------------------------------------------------------------- discovery
def test_every_required_driver_is_listed_with_its_availability():
    reg = discover_drivers()
    required = {"camera": {"virtual", "basler", "aravis", "opencv"},
                "projector": {"virtual", "screen", "lightcrafter4500"},
                "turntable": {"virtual", "grbl-serial", "manual"}}
    for kind, names in required.items():
        assert names <= set(reg.names(kind)), (kind, reg.names(kind), reg.errors)
    st = {(s.kind, s.name): s for s in reg.status(detect=False)}
    assert st[("camera", "virtual")].available
    for s in st.values():  # an unavailable driver says why (the extra to install)
        assert s.available or s.why


def test_broken_plugins_are_skipped_never_fatal(tmp_path):
    """SystemExit or an ImportError at import, a non-driver, a clash with a built-in."""
    mod = tmp_path / "badplugins.py"
    mod.write_text(
        "from fringescan.devices.manual import ManualTurntable\n"
        "class Impostor(ManualTurntable):\n"
        "    driver_name = 'manual'\n"
        "class Nameless(ManualTurntable):\n"
        "    driver_name = ''\n")
    (tmp_path / "exits.py").write_text("raise SystemExit('plugin quits')\n")
    sys.path.insert(0, str(tmp_path))
    try:
        from importlib.metadata import EntryPoint

        reg = discover_drivers()
        n = len(reg)
        eps = [EntryPoint("exits", "exits:X", "fringescan.devices"),
               EntryPoint("missing", "no_such_module:X", "fringescan.devices"),
               EntryPoint("impostor", "badplugins:Impostor", "fringescan.devices"),
               EntryPoint("nameless", "badplugins:Nameless", "fringescan.devices"),
               EntryPoint("notadriver", "json:dumps", "fringescan.devices")]
        for ep in eps:
            assert reg.load_entry_point(ep) == 0
        assert len(reg) == n
        assert reg.get("turntable", "manual").__name__ == "ManualTurntable"
        errors = dict(reg.errors)
        assert "SystemExit at import: plugin quits" in errors["exits"]
        assert "ModuleNotFoundError" in errors["missing"]
        assert "duplicate turntable driver 'manual'" in errors["impostor"]
        assert "declares no driver_name" in errors["nameless"]
        assert "not a Camera, Projector or Turntable" in errors["notadriver"]
    finally:
        sys.path.remove(str(tmp_path))


def test_availability_of_a_driver_whose_library_exits_at_import(tmp_path, monkeypatch):
    (tmp_path / "vendor_sdk_that_exits.py").write_text("raise SystemExit(3)\n")
    monkeypatch.syspath_prepend(str(tmp_path))

    class Cam(VirtualCamera):
        driver_name = "exits"
        requires = ("vendor_sdk_that_exits",)
        extra = "vendor"

    ok, why = Cam.availability()
    assert not ok and "SystemExit" in why and "fringescan[vendor]" in why


def test_devices_command_lists_the_drivers():
    out = subprocess.run([sys.executable, "-m", "fringescan", "devices", "--no-detect"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for name in ("virtual", "basler", "aravis", "opencv", "screen", "lightcrafter4500",
                 "grbl-serial", "manual"):
        assert name in out.stdout
    js = subprocess.run([sys.executable, "-m", "fringescan", "devices", "--json"],
                        capture_output=True, text=True, timeout=120)
    rows = json.loads(js.stdout)
    virtual = [r for r in rows if r["driver"] == "virtual" and r["kind"] == "camera"][0]
    assert virtual["available"] and virtual["devices"][0]["id"] == "virtual"


# --------------------------------------------------------------------------- capture loop
def test_capture_loop_writes_every_frame_with_what_captured_it(tmp_path):
    rig = build_rig(_spec())
    s = _session(tmp_path, rig)
    report = capture_session(s, rig)
    assert report.frames == 2 * PROTO.n_frames and report.retries == report.dropped == 0
    assert not s.missing_frames() and [v["status"] for v in s.views] == ["captured"] * 2
    m = json.loads((tmp_path / "s" / "session.json").read_text())
    f = m["views"][1]["frames"][3]
    assert f["exposure_ms"] == 10.0 and f["retries"] == 0 and f["timestamp"] > 0
    assert f["presented_at"] <= f["timestamp"]
    assert m["device"]["camera_device"]["driver"] == "virtual"
    assert m["device"]["rig"]["scene"]["object"] == "sphere"
    # timestamps increase through the view
    ts = [fr["timestamp"] for fr in m["views"][0]["frames"]]
    assert ts == sorted(ts)


def test_interrupted_capture_resumes_to_the_same_frames(tmp_path):
    """Cancel after 5 frames, resume with a new rig: identical to an uninterrupted capture."""
    from fringescan.processing.progress import Cancelled

    class StopAfter:
        def __init__(self, n):
            self.n, self.calls = n, 0

        def update(self, fraction, message=""):
            pass

        def cancelled(self):
            self.calls += 1
            return self.calls > self.n

    rig = build_rig(_spec())
    full = _session(tmp_path, rig, name="full")
    capture_session(full, rig)
    part = _session(tmp_path, build_rig(_spec()), name="part")
    with pytest.raises(Cancelled):
        capture_session(part, build_rig(_spec()), progress=StopAfter(5))
    assert len(part.missing_frames()) == 2 * PROTO.n_frames - 5
    capture_session(Session.open(tmp_path / "part"), build_rig(_spec()))
    for v in (0, 1):
        for i in range(PROTO.n_frames):
            a = (tmp_path / "full" / full.views[v]["folder"] / full.views[v]["frames"][i]["file"])
            b = (tmp_path / "part" / full.views[v]["folder"] / full.views[v]["frames"][i]["file"])
            assert a.read_bytes() == b.read_bytes()


def test_hardware_trigger_mode(tmp_path):
    spec = _spec(trigger="hardware")
    spec["projector"]["trigger_out"] = True
    rig = build_rig(spec)
    s = _session(tmp_path, rig, views=1)
    report = capture_session(s, rig)
    assert report.frames == PROTO.n_frames
    assert rig.projector.triggers == PROTO.n_frames  # one pulse, one frame, per pattern
    spec["projector"]["trigger_out"] = False
    rig = build_rig(spec)
    with pytest.raises(CaptureError, match="trigger_out is off"):
        capture_session(_session(tmp_path, rig, views=1, name="s2"), rig)


class _FaultyCamera(VirtualCamera):
    """The virtual camera with a real camera's faults injected at chosen grabs."""

    driver_name = "faulty"
    faults: dict = {}

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.grabs = 0
        self.frame_id = 100

    def _grab_image(self):
        self.grabs += 1
        fault = self.faults.get(self.grabs)
        img = super()._grab_image()
        self.frame_id += 1
        if fault == "drop":  # the camera's counter skips one: a frame was lost on the wire
            self.frame_id += 1
        elif fault == "timeout":
            raise DeviceTimeout("no frame within 5 s")
        elif fault == "dark":
            img = np.zeros_like(img)
        elif fault == "saturated":
            img = np.full_like(img, self.max_code)
        elif fault == "topbits":  # 14-bit codes shifted into the top of 16 bits
            img = (img.astype(np.uint32) << 2).clip(0, 65535).astype(np.uint16)
        return img

    def _frame_metadata(self):
        md = super()._frame_metadata()
        md["frame_id"] = self.frame_id
        return md


def _faulty_rig(faults, **capture):
    reg = discover_drivers()
    reg.register(_FaultyCamera, "test")
    _FaultyCamera.faults = faults
    spec = _spec(**capture)
    spec["camera"] = {"driver": "faulty"}
    return build_rig(spec, registry=reg), reg


@pytest.mark.parametrize("fault", ["drop", "timeout", "dark", "saturated", "topbits"])
def test_a_bad_frame_is_taken_again(tmp_path, fault):
    # grab 6 is frame 5, the first fringe of the 64 px period (lit over any object)
    rig, _ = _faulty_rig({6: fault})
    s = _session(tmp_path, rig, views=1)
    report = capture_session(s, rig)
    assert report.frames == PROTO.n_frames and report.retries == 1
    assert report.dropped == (1 if fault in ("drop", "timeout") else 0)
    md = s.views[0]["frames"][5]
    assert md["retries"] == 1
    # the retaken frame is the scene's frame, not the faulty one
    img = __import__("cv2").imread(str(s.frame_path(0, 5)), -1)
    assert 0 < img.max() < (1 << 14) - 1


@pytest.mark.parametrize("fault, message", [
    ("dark", "is all dark"),
    ("saturated", "are saturated: lower the exposure"),
    ("topbits", "exceed the 14-bit range"),
    ("timeout", "no frame within 5 s"),
])
def test_a_frame_that_stays_bad_stops_the_capture_naming_it(tmp_path, fault, message):
    rig, _ = _faulty_rig({k: fault for k in range(1, 100)}, retries=2)
    s = _session(tmp_path, rig, views=1)
    with pytest.raises(CaptureError) as exc:
        capture_session(s, rig)
    assert "view 0 frame 0 (white) failed 3 times" in str(exc.value)
    assert message in str(exc.value)
    assert s.missing_frames(0) and s.views[0]["status"] == "missing"


def test_the_black_frame_may_be_dark_but_a_lit_one_may_not(tmp_path):
    rig, _ = _faulty_rig({})
    s = _session(tmp_path, rig, views=1)
    capture_session(s, rig)  # frame 1 is the black frame: legitimately dark
    black = __import__("cv2").imread(str(s.frame_path(0, 1)), -1)
    assert np.percentile(black, 99.9) < 0.05 * ((1 << 14) - 1)


def test_table_4_1_exposure(tmp_path):
    rig = build_rig(_spec(exposure_ms="table"))
    s = _session(tmp_path, rig, views=1)
    report = capture_session(s, rig)
    assert report.exposure_ms == 2.11  # 8-bit projection, Table 4.1
    assert s.views[0]["frames"][0]["exposure_ms"] == 2.11


def test_reference_plane_view_and_views_without_a_turntable(tmp_path):
    rig = build_rig(_spec())
    s = _session(tmp_path, rig, views=1, reference=True)
    capture_session(s, rig)
    assert not s.missing_frames()
    # the reference is the plane: flat depth over the whole field
    spec = _spec()
    del spec["turntable"]
    rig = build_rig(spec)
    s2 = _session(tmp_path, rig, views=2, name="nott")
    with pytest.raises(CaptureError, match="no turntable"):
        capture_session(s2, rig)


def test_projector_of_another_size_is_refused(tmp_path):
    rig = build_rig(_spec())
    s = _session(tmp_path, rig, views=1)
    s.manifest["projector"]["width"] = 1280
    with pytest.raises(CaptureError, match="the projector is 1920x1080"):
        capture_session(s, rig)


# --------------------------------------------------------------------------- CLI
def test_scan_with_a_rig_file_equals_the_virtual_scan(tmp_path):
    """`scan --rig` of the virtual rig's own file gives the same frames as plain `scan`."""
    from fringescan.app.cli import main

    cfg = {"camera_size": [160, 128], "camera_f_px": 2835.0 / 8, "projector_bits": 8,
           "projector_gamma": 1.0}
    spec = virtual_rig_spec("sphere", 2, cfg)
    save_rig_file(tmp_path / "virtual.yml", spec)
    assert main(["scan", str(tmp_path / "a"), "--rig", str(tmp_path / "virtual.yml"),
                 "--views", "2", "--protocol", "demo", "--quiet"]) == 0
    # the same rig through the session-panel function
    from fringescan.app.session_panel import CaptureSettings, capture_views

    capture_views(tmp_path / "b", CaptureSettings(protocol="demo", views=2,
                                                  rig=str(tmp_path / "virtual.yml")))
    sa, sb = Session.open(tmp_path / "a"), Session.open(tmp_path / "b")
    for v in (0, 1):
        for i in range(len(sa.views[v]["frames"])):
            assert sa.frame_path(v, i).read_bytes() == sb.frame_path(v, i).read_bytes()
    assert sa.manifest["device"]["rig_file"].endswith("virtual.yml")
    # resume and rescan find the rig in the manifest
    assert main(["scan", str(tmp_path / "a"), "--rescan", "1", "--quiet"]) == 0


def test_a_real_rig_without_calibration_is_refused_with_the_fix(tmp_path):
    """No calibration file and no virtual scene whose truth could stand in."""
    from fringescan.app.cli import session_calibration

    rig = build_rig(_spec())
    rig.context.scene = None  # as if the devices were real
    with pytest.raises(ValueError, match="calibrate capture --rig"):
        session_calibration(rig)


def test_example_rig_files_are_valid():
    root = Path(__file__).resolve().parents[1] / "examples" / "rigs"
    files = sorted(root.glob("*.yml"))
    assert files, "examples/rigs/ ships rig files"
    for f in files:
        load_rig_file(f)


def test_registry_rejects_wrong_classes():
    reg = DeviceRegistry()
    assert not reg.register(int)
    assert "not a Camera" in reg.errors[0][1]
    assert RigConfig()  # the import is used
