"""The Aravis driver against Aravis's own fake GigE Vision camera.

``arv-fake-gv-camera-0.8`` speaks GVCP/GVSP like a real GigE camera. It runs in a
private network namespace (``unshare -n``) with only the loopback interface up,
so discovery broadcasts and the stream never leave the machine; the checks run
in a child process inside that namespace (the test process itself cannot enter
it) and print JSON that the tests assert on.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from fringescan.devices.aravis_camera import AravisCamera
from fringescan.devices.base import RigContext

FAKE = "arv-fake-gv-camera-0.8"

# Runs inside the namespace: starts the fake camera, drives the real driver, prints JSON.
CHECKS = r'''
import json, subprocess, sys, time, traceback
if sys.argv[2] == "system":
    sys.modules["aravis"] = None  # as if aravis-python were absent: Debian's typelib
import numpy as np
from fringescan.devices.aravis_camera import AravisCamera, image_from_buffer
from fringescan.devices.base import DeviceError, DeviceTimeout

out = {}
fake = subprocess.Popen([sys.argv[1], "-i", "127.0.0.1"], stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL)

ONLY = {"mono16"} if sys.argv[2] == "system" else None

def check(name):
    def run(fn):
        if ONLY is not None and name not in ONLY:
            return
        try:
            out[name] = fn()
        except Exception as exc:
            out[name] = {"error": f"{type(exc).__name__}: {exc}",
                         "traceback": traceback.format_exc()}
    return run

def error_of(fn):
    try:
        fn()
    except Exception as exc:
        return {"type": type(exc).__name__, "is_device_error": isinstance(exc, DeviceError),
                "message": str(exc)}
    return None

try:
    deadline = time.monotonic() + 10
    found = []
    while not found and time.monotonic() < deadline:
        found = AravisCamera.detect()
    out["detect"] = [{"id": d.id, "description": d.description, **d.details} for d in found]
    out["availability"] = AravisCamera.availability()

    @check("mono16")
    def _():
        with AravisCamera(timeout_ms=2000) as cam:
            f = cam.grab({"note": "first"})
            return {"describe": cam.describe(), "shape": list(f.shape),
                    "dtype": str(f.image.dtype), "max": int(f.image.max()),
                    "bit_depth": cam.bit_depth, "resolution": list(cam.resolution),
                    "metadata": {k: v for k, v in f.metadata.items()
                                 if isinstance(v, (int, float, str))}}

    @check("software")
    def _():
        with AravisCamera(serial="GV01", pixel_format="Mono16") as cam:
            ids, stamps, dts = [], [], []
            t0 = time.perf_counter()
            for _ in range(50):
                t = time.perf_counter()
                f = cam.grab()
                dts.append(time.perf_counter() - t)
                ids.append(f.metadata["frame_id"])
                stamps.append(f.metadata["device_timestamp_ns"])
            total = time.perf_counter() - t0
            late = error_of(lambda: cam.pop_frame(timeout_ms=300))
            cam.software_trigger()
            one = cam.pop_frame().metadata["frame_id"]
            after_one = error_of(lambda: cam.pop_frame(timeout_ms=300))
            # The same loop straight on Aravis: trigger, pop, push back (no checks, no copy).
            raw_cam, stream = cam._camera, cam._stream
            raw = []
            for _ in range(50):
                t = time.perf_counter()
                raw_cam.software_trigger()
                buf = stream.timeout_pop_buffer(2_000_000)
                stream.push_buffer(buf)
                raw.append(time.perf_counter() - t)
            raw_cam.software_trigger()
            buf = stream.timeout_pop_buffer(2_000_000)
            w, h = cam.resolution
            t = time.perf_counter()
            for _ in range(50):
                image_from_buffer(buf, w, h, "Mono16")
            convert = (time.perf_counter() - t) / 50
            stream.push_buffer(buf)
            # Overhead with the frame already waiting (the fake sends one per 40 ms tick):
            # pop_frame() against the bare minimum, pop + copy the bytes out + push back.
            pop, bare = [], []
            for k in range(30):
                cam.software_trigger()
                time.sleep(0.1)
                t = time.perf_counter()
                if k % 2:
                    cam.pop_frame()
                    pop.append(time.perf_counter() - t)
                else:
                    buf = stream.timeout_pop_buffer(2_000_000)
                    buf.get_image_data()
                    stream.push_buffer(buf)
                    bare.append(time.perf_counter() - t)
            return {"pop_ms": 1e3 * float(np.median(pop)), "bare_ms": 1e3 * float(np.median(bare)),
                    "ids": ids, "stamps": stamps, "fps": 50 / total,
                    "grab_ms": 1e3 * float(np.mean(dts)), "raw_ms": 1e3 * float(np.mean(raw)),
                    "convert_ms": 1e3 * convert, "late": late, "one": one, "prev": ids[-1],
                    "after_one": after_one}

    @check("exposure_gain")
    def _():
        with AravisCamera(exposure_ms=5.0, gain_db=2.0) as cam:
            first = cam.exposure_ms
            cam.exposure_ms = 3.5
            return {"first": first, "set": cam.exposure_ms,
                    "camera_us": cam._camera.get_exposure_time(),
                    "describe": cam.describe()["settings"],
                    "too_long": error_of(lambda: setattr(cam, "exposure_ms", 50000.0)),
                    "frame_exposure": cam.grab().metadata["exposure_ms"]}

    @check("mono8")
    def _():
        with AravisCamera(pixel_format="Mono8") as cam:
            f = cam.grab()
            return {"shape": list(f.shape), "dtype": str(f.image.dtype),
                    "bit_depth": cam.bit_depth, "format": cam.describe()["settings"]}

    @check("errors")
    def _():
        return {"serial": error_of(lambda: AravisCamera(serial="NOPE42").open()),
                "device_id": error_of(lambda: AravisCamera(device_id="10.9.9.9").open()),
                "mono12": error_of(lambda: AravisCamera(pixel_format="Mono12").open()),
                "bits": error_of(lambda: AravisCamera(pixel_format="Mono8", bit_depth=10).open()),
                "gain": error_of(lambda: AravisCamera(gain_db=99.0).open()),
                "line": error_of(lambda: AravisCamera(trigger="hardware",
                                                      trigger_source="Line7").open())}

    @check("hardware")
    def _():
        with AravisCamera(trigger="hardware", trigger_source="Line0", timeout_ms=300) as cam:
            return {"timeout": error_of(cam.grab),
                    "trigger": error_of(cam.software_trigger)}

    @check("free_run")
    def _():
        with AravisCamera(trigger="free-run", buffers=4) as cam:
            time.sleep(0.5)
            flushed = cam.flush()
            t = time.time_ns()
            frames = [cam.grab() for _ in range(3)]
            cam.trigger_mode = "software"
            sw = cam.grab().metadata["frame_id"]
            return {"flushed": flushed, "t": t,
                    "ids": [f.metadata["frame_id"] for f in frames],
                    "arrived": [f.metadata["system_timestamp_ns"] for f in frames],
                    "exposure_ns": int(cam.exposure_ms * 1e6), "software_after": sw,
                    "late": error_of(lambda: cam.pop_frame(timeout_ms=300))}
finally:
    fake.terminate()
    fake.wait(5)
print("RESULT " + json.dumps(out))
'''


def _next_id(a: int) -> int:
    """The GigE Vision block id after ``a`` (16-bit ids wrap to 1; 0 is never used)."""
    return 1 if a == 0xFFFF else a + 1


def _run_checks(tmp_path_factory, mode: str) -> dict:
    ok, why = AravisCamera.availability()
    if not ok:
        pytest.skip(f"Aravis unavailable: {why}")
    for tool in (FAKE, "unshare", "ip"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not found (apt install aravis-tools util-linux iproute2)")
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a private network namespace: {probe.stderr.strip()}")
    script = tmp_path_factory.mktemp("aravis") / "checks.py"
    script.write_text(textwrap.dedent(CHECKS))
    proc = subprocess.run(
        ["unshare", "-n", "bash", "-c", 'ip link set lo up && exec "$0" "$@"',
         sys.executable, str(script), shutil.which(FAKE), mode],
        capture_output=True, text=True, timeout=180, env=dict(os.environ))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads(lines[-1][len("RESULT "):])
    for name, value in res.items():
        assert not (isinstance(value, dict) and "error" in value), \
            f"{name}: {value.get('traceback', value)}"
    return res


@pytest.fixture(scope="module")
def fake(tmp_path_factory) -> dict:
    """Every check, with Aravis from the aravis-python wheel (or the typelib if that is all)."""
    return _run_checks(tmp_path_factory, "full")


def test_settings_declared() -> None:
    s = AravisCamera.check_settings({"serial": "GV01", "trigger": "hardware",
                                     "trigger_source": "Line1"})
    assert s["pixel_format"] is None and s["exposure_ms"] == 10.0 and s["buffers"] == 8
    cam = AravisCamera.from_settings(s, RigContext())
    assert not cam.is_open and cam.trigger_mode == "hardware"
    with pytest.raises(ValueError, match="Mono8, Mono10, Mono12, Mono16"):
        AravisCamera.check_settings({"pixel_format": "RGB8"})
    with pytest.raises(ValueError, match="no setting 'exposure'"):
        AravisCamera.check_settings({"exposure": 3})


def test_unavailable_without_aravis_or_gi() -> None:
    # Blocking both imports the way an uninstalled package fails.
    code = ("import sys; sys.modules['aravis'] = None; sys.modules['gi'] = None\n"
            "from fringescan.devices.aravis_camera import AravisCamera\n"
            "print(AravisCamera.availability())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "False" in out.stdout and "gi is not installed" in out.stdout
    assert "fringescan[aravis]" in out.stdout
    if importlib.util.find_spec("gi") is None:
        pytest.skip("PyGObject is not installed: the typelib case needs it")
    code = code.replace("sys.modules['gi'] = None", "sys.modules['gi.repository.Aravis'] = None")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert "False" in out.stdout and "gir1.2-aravis-0.8" in out.stdout, out.stdout + out.stderr


@pytest.mark.slow
def test_detects_fake_camera(fake: dict) -> None:
    (d,) = fake["detect"]
    assert (d["id"], d["serial"], d["model"], d["vendor"], d["address"]) == \
        ("GV01", "GV01", "Fake", "Aravis", "127.0.0.1")
    assert d["device_id"] == "Aravis-Fake-GV01" and d["protocol"] == "GigEVision"


@pytest.mark.slow
def test_default_is_deepest_mono_format(fake: dict) -> None:
    r = fake["mono16"]
    assert r["shape"] == [512, 512] and r["dtype"] == "uint16" and r["bit_depth"] == 16
    assert r["resolution"] == [512, 512] and r["max"] > 0
    d = r["describe"]
    assert (d["driver"], d["vendor"], d["model"], d["serial"]) == \
        ("aravis", "Aravis", "Fake", "GV01")
    assert d["settings"]["pixel_format"] == "Mono16" and d["settings"]["packet_size"] >= 576
    md = r["metadata"]
    assert md["note"] == "first" and md["pixel_format"] == "Mono16"
    assert md["frame_id"] > 0 and md["device_timestamp_ns"] > 0


@pytest.mark.slow
def test_one_frame_per_software_trigger(fake: dict) -> None:
    r = fake["software"]
    ids, stamps = r["ids"], r["stamps"]
    assert all(b == _next_id(a) for a, b in zip(ids, ids[1:], strict=False)), ids
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), stamps
    # Nothing arrives without a trigger; an explicit trigger gives exactly one more frame.
    assert r["late"]["type"] == "DeviceTimeout", r["late"]
    assert "GV01" in r["late"]["message"]
    assert r["one"] == _next_id(r["prev"])
    assert r["after_one"]["type"] == "DeviceTimeout"
    print(f"\naravis fake GV camera, Mono16 512x512 software trigger: {r['fps']:.1f} frames/s, "
          f"grab {r['grab_ms']:.2f} ms vs raw Aravis {r['raw_ms']:.2f} ms per frame, "
          f"check + copy {r['convert_ms']:.3f} ms; a waiting frame: pop_frame "
          f"{r['pop_ms']:.3f} ms vs bare pop + copy + push {r['bare_ms']:.3f} ms")


@pytest.mark.slow
def test_exposure_and_gain_read_back(fake: dict) -> None:
    r = fake["exposure_gain"]
    assert r["first"] == pytest.approx(5.0) and r["set"] == pytest.approx(3.5)
    assert r["camera_us"] == pytest.approx(3500.0) and r["frame_exposure"] == pytest.approx(3.5)
    assert r["describe"]["exposure_ms"] == pytest.approx(3.5)
    assert r["describe"]["gain_db"] == pytest.approx(2.0)
    assert r["too_long"]["is_device_error"] and "range" in r["too_long"]["message"]


@pytest.mark.slow
def test_mono8(fake: dict) -> None:
    r = fake["mono8"]
    assert r["shape"] == [512, 512] and r["dtype"] == "uint8" and r["bit_depth"] == 8
    assert r["format"]["pixel_format"] == "Mono8"


@pytest.mark.slow
def test_errors_name_device_and_fix(fake: dict) -> None:
    e = fake["errors"]
    assert all(v is not None and v["is_device_error"] for v in e.values()), e
    assert "NOPE42" in e["serial"]["message"] and "Aravis-Fake-GV01" in e["serial"]["message"]
    assert "GV01" in e["device_id"]["message"]
    assert "Mono8, Mono16" in e["mono12"]["message"]
    assert "bit_depth" in e["bits"]["message"]
    assert "[0, 10]" in e["gain"]["message"]
    assert "Line0" in e["line"]["message"]


@pytest.mark.slow
def test_hardware_trigger_waits_with_timeout(fake: dict) -> None:
    r = fake["hardware"]
    assert r["timeout"]["type"] == "DeviceTimeout" and "Line0" in r["timeout"]["message"]
    assert r["trigger"]["is_device_error"] and "software" in r["trigger"]["message"]


@pytest.mark.slow
def test_free_run_flushes_then_takes_fresh_frames(fake: dict) -> None:
    r = fake["free_run"]
    assert r["flushed"] >= 1
    # Each grab drops what was buffered, so ids skip, but frames are new and in order.
    arrived = r["arrived"]
    assert len(set(r["ids"])) == 3
    assert all(b > a for a, b in zip(arrived, arrived[1:], strict=False))
    assert r["arrived"][0] >= r["t"] + r["exposure_ns"]
    assert r["late"]["type"] == "DeviceTimeout"


@pytest.mark.slow
def test_system_typelib(tmp_path_factory) -> None:
    if shutil.which("dpkg") is None or subprocess.run(
            ["dpkg", "-s", "gir1.2-aravis-0.8"], capture_output=True).returncode != 0:
        pytest.skip("gir1.2-aravis-0.8 is not installed")
    r = _run_checks(tmp_path_factory, "system")
    assert r["availability"][0] and "system typelib" in r["availability"][1]
    assert r["detect"][0]["serial"] == "GV01"
    assert r["mono16"]["dtype"] == "uint16" and r["mono16"]["shape"] == [512, 512]
