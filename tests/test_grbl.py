"""The GRBL turntable through real pyserial against a fake GRBL 1.1 on a pty pair.

The fake (``devices/fake_grbl.py``) answers as GRBL 1.1 documents: ``ok`` /
``error:N`` per line (``\\r`` and ``\\n`` each end one), real-time ``?``/``!``/
``~``/Ctrl-X, queued motion in real time with a delayed cycle start, G-code
locked in ALARM. Its faithfulness is checked first at the byte level, then
the driver is run against it.
"""

from __future__ import annotations

import os
import re
import sys
import time

import pytest

serial = pytest.importorskip("serial", reason="pyserial is the GRBL driver's library")

if not hasattr(os, "openpty"):
    pytest.skip("the fake GRBL needs a pseudo-terminal (POSIX)", allow_module_level=True)

from fringescan.devices.base import DeviceError, DeviceTimeout, RigContext  # noqa: E402
from fringescan.devices.fake_grbl import FakeGrbl  # noqa: E402
from fringescan.devices.grbl import GrblTurntable, parse_status  # noqa: E402
from fringescan.devices.registry import DeviceRegistry  # noqa: E402

STEP = 1 / 35.556  # one step of the fake's X axis, degrees ($100)
FAST = dict(wake_s=0.02, settle_ms=0)


@pytest.fixture
def fake(request):
    opts = getattr(request, "param", {})
    f = FakeGrbl(**{"speedup": 20.0, **opts})
    yield f
    f.close()


def _talk(port, payload: bytes, wait: float = 0.15) -> list[str]:
    """Write raw bytes through pyserial and return the lines that came back."""
    with serial.Serial(port, 115200, timeout=0.05) as s:
        s.reset_input_buffer()
        s.write(payload)
        time.sleep(wait)
        return s.read(10000).decode().split("\r\n")


# --- the fake speaks GRBL 1.1 -------------------------------------------------------------------
def test_fake_grbl_answers_as_the_protocol_documents(fake):
    lines = _talk(fake.port, b"\x18")
    assert "Grbl 1.1h ['$' for help]" in lines
    assert _talk(fake.port, b"\r\n").count("ok") == 2  # \r and \n each end a line
    assert _talk(fake.port, b"G38.2 X1\n") == ["error:20", ""]  # unsupported command
    assert _talk(fake.port, b"G0 A10\n") == ["error:20", ""]  # no A axis on a 3-axis build
    assert _talk(fake.port, b"G1 X10\n") == ["error:22", ""]  # feed rate not set
    assert _talk(fake.port, b"G0 X1 X2\n") == ["error:25", ""]
    assert _talk(fake.port, b"$Q\n") == ["error:3", ""]
    report = _talk(fake.port, b"??")
    assert len([r for r in report if r.startswith("<")]) == 1  # the second '?' is merged
    assert re.fullmatch(r"<Idle\|MPos:0\.000,0\.000,0\.000\|FS:0,0(\|WCO:[-\d.,]+)?>", report[0])
    settings = _talk(fake.port, b"$$\n")
    assert "$100=35.556" in settings and "$22=1" in settings and settings[-2] == "ok"


@pytest.mark.parametrize("fake", [{"alarm_at_start": True}], indirect=True)
def test_fake_grbl_locks_gcode_in_alarm_until_unlocked(fake):
    lines = _talk(fake.port, b"\x18")
    assert lines[-3:] == ["Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]", ""]
    assert _talk(fake.port, b"G0 X5\n") == ["error:9", ""]
    assert _talk(fake.port, b"$X\n") == ["[MSG:Caution: Unlocked]", "ok", ""]
    assert _talk(fake.port, b"G0 X5\n") == ["ok", ""] and fake.state in ("Idle", "Run")


def test_fake_grbl_answers_a_dwell_only_after_the_move():
    with FakeGrbl(speedup=1.0, cycle_start_delay_s=0.05) as f, \
            serial.Serial(f.port, 115200, timeout=0.02) as s:
        s.write(b"G1 X6 F600\n")  # 6 units at 600 units/min: 0.6 s
        assert s.readline() == b"ok\r\n" and f.state == "Idle" and f.moving  # not started yet
        s.write(b"G4 P0.01\n")
        time.sleep(0.3)
        s.write(b"?")
        time.sleep(0.05)
        assert s.readline().startswith(b"<Run|") and s.in_waiting == 0  # no ok while moving
        s.timeout = 2.0
        assert s.readline() == b"ok\r\n"
        assert f.state == "Idle" and abs(f.position("X") - 6) < STEP


# --- the driver ----------------------------------------------------------------------------------
@pytest.mark.parametrize("fake", [{"alarm_at_start": True}], indirect=True)
def test_home_then_30_60_90_degrees(fake):
    with GrblTurntable(fake.port, home_on_open=True, feed_deg_per_min=3600, **FAST) as tt:
        assert tt.homed and tt.angle_deg == 0.0 and fake.state == "Idle"
        home = fake.position("X")
        # GRBL leaves MPos at minus the pull-off ($27) after homing, on a whole step
        assert abs(home + 1.0) <= 0.5 * STEP
        for angle in (30, 60, 90):
            tt.rotate_to(angle)
            # rotate_to returned: the controller has finished, not just accepted, the move
            assert fake.state == "Idle" and not fake.moving
            assert abs(fake.position("X") - (home + angle)) <= 0.5 * STEP + 1e-9
            assert tt.angle_deg == angle
        d = tt.describe()
    lines = fake.received
    assert "$H" in lines and "G90 G21" in lines
    zero = d["zero_units"]  # the work position read after homing is 0 deg
    assert abs(zero - home) < 1e-3
    assert [ln for ln in lines if ln.startswith("G1")] == [
        f"G1 X{zero + a:.4f} F3600.000" for a in (30, 60, 90)]
    assert all("\r" not in ln for ln in lines)  # '\n' only: '\r\n' would be two lines, two oks
    assert d["driver"] == "grbl-serial" and d["model"] == "GRBL 1.1h"
    assert d["firmware"] is None or d["firmware"].startswith("1.1h")
    assert d["settings"]["feed_deg_per_min"] == 3600 and d["homed"] is True
    assert d["controller"]["steps_per_unit"] == 35.556


def test_waits_through_the_delayed_cycle_start():
    # The cycle starts 0.1 s after the ok, in Idle: a driver that polls '?' and stops at the
    # first Idle returns before the table has moved.
    with FakeGrbl(speedup=10.0, cycle_start_delay_s=0.1) as f, \
            GrblTurntable(f.port, feed_deg_per_min=1800, **FAST) as tt:
        t0 = time.monotonic()
        tt.rotate_to(45)
        assert time.monotonic() - t0 > 0.1  # at least the cycle-start delay (no upper bound)
        assert not f.moving and f.state == "Idle" and abs(f.position("X") - 45) <= STEP


@pytest.mark.parametrize("fake", [{"axes": "XYZA"}], indirect=True)
def test_a_axis_and_units_per_degree(fake):
    with GrblTurntable(fake.port, axis="A", units_per_degree=2.0, feed_deg_per_min=3000,
                       **FAST) as tt:
        tt.rotate_to(30)
        tt.rotate_by(-10)
        assert abs(fake.position("A") - 40.0) <= STEP and fake.position("X") == 0.0
    assert "G1 A40.0000 F6000.000" in fake.received


def test_rapid_move_when_no_feed(fake):
    with GrblTurntable(fake.port, feed_deg_per_min=None, **FAST) as tt:
        tt.rotate_to(120)
    assert "G0 X120.0000" in fake.received and abs(fake.position("X") - 120) <= STEP


@pytest.mark.parametrize("fake", [{"settings": {13: 1, 10: 0}}], indirect=True)
def test_work_positions_in_inches_are_understood(fake):
    # $10=0 reports WPos, $13=1 reports inches: the position check must convert both.
    with GrblTurntable(fake.port, feed_deg_per_min=7000, **FAST) as tt:
        tt.rotate_to(50.8)
        assert abs(fake.position("X") - 50.8) <= STEP


def test_axis_missing_on_the_controller(fake):
    with pytest.raises(DeviceError, match=r"no axis A \(no \$103 setting.*axis: X"):
        GrblTurntable(fake.port, axis="A", **FAST).open()


@pytest.mark.parametrize("fake", [{"alarm_at_start": True}], indirect=True)
def test_alarm_at_start_names_the_fix(fake):
    tt = GrblTurntable(fake.port, home_on_open=False, **FAST)
    with pytest.raises(DeviceError, match="ALARM at start-up.*home_on_open: true.*\\$X"):
        tt.open()
    assert not tt.is_open and not any(ln.startswith("G1") for ln in fake.received)


@pytest.mark.parametrize("fake", [{"alarm_at_start": True, "homing_fails": True}],
                         indirect=True)
def test_homing_failure_reports_alarm_9(fake):
    with pytest.raises(DeviceError, match="ALARM:9 while running '\\$H'.*limit switch was not "
                                          "found.*check the home switch"):
        GrblTurntable(fake.port, home_on_open=True, **FAST).open()


@pytest.mark.parametrize("fake", [{"settings": {22: 0}}], indirect=True)
def test_homing_disabled_reports_error_5(fake):
    with GrblTurntable(fake.port, **FAST) as tt:
        with pytest.raises(DeviceError, match=r"'\$H' refused with error:5 \(homing is not "
                                              r"enabled.*\$22=1"):
            tt.home()
        tt.rotate_to(10)  # the stream is still in step after the error
        assert abs(fake.position("X") - 10) <= STEP


@pytest.mark.parametrize("fake", [{"limit_at": {"X": 70.0}}], indirect=True)
def test_hard_limit_during_a_move_then_gcode_locked(fake):
    with GrblTurntable(fake.port, feed_deg_per_min=3600, **FAST) as tt:
        tt.rotate_to(30)
        with pytest.raises(DeviceError, match="ALARM:1 .*hard limit triggered.*limit switch"):
            tt.rotate_to(90)
        assert tt.angle_deg == 30.0 and "\x18" in fake.realtime  # reset after the critical alarm
        with pytest.raises(DeviceError, match="error:9 \\(G-code is locked out during alarm.*"
                                              "home the controller"):
            tt.rotate_to(10)


def test_move_timeout_holds_then_resets_without_alarm():
    with FakeGrbl(speedup=1.0) as f, GrblTurntable(f.port, feed_deg_per_min=60, timeout_s=0.3,
                                                   **FAST) as tt:
        with pytest.raises(DeviceTimeout, match="did not finish within 0.3 s.*feed hold.*"
                                                "timeout_s"):
            tt.rotate_to(90)
        assert f.realtime[-2:] == ["!", "\x18"]  # hold first, reset once stopped
        assert f.state == "Idle" and not f.moving  # a reset in Hold:0 raises no ALARM:3
        stopped = f.position("X")
        assert 0 < stopped < 2 and abs(tt.angle_deg - stopped) <= STEP
        tt.timeout_s = None
        tt.feed_deg_per_min = 3600
        tt.rotate_to(5)  # usable again
        assert abs(f.position("X") - 5) <= STEP


def test_silent_port_times_out_on_open():
    with FakeGrbl(silent=True) as f:
        tt = GrblTurntable(f.port, connect_timeout_s=0.3, **FAST)
        with pytest.raises(DeviceTimeout, match="no GRBL welcome message within 0.3 s.*"
                                                "it sent nothing.*baud rate"):
            tt.open()
        assert not tt.is_open


def test_controller_that_stops_answering(fake):
    with GrblTurntable(fake.port, **FAST) as tt:
        fake.hang()
        with pytest.raises(DeviceTimeout, match="no answer to 'G1 X30.0000.*stopped answering"):
            tt.rotate_to(30)


def test_missing_port_and_no_port():
    with pytest.raises(DeviceError, match="cannot open the port.*dialout"):
        GrblTurntable("/dev/does-not-exist-grbl", **FAST).open()
    with pytest.raises(DeviceError, match="no port set.*emulator"):
        GrblTurntable(None, **FAST).open()


def test_emulator_from_rig_settings():
    settings = GrblTurntable.check_settings({"port": "emulator", "feed_deg_per_min": 36000,
                                             "settle_ms": 0, "home_on_open": True})
    tt = GrblTurntable.from_settings(settings, RigContext())
    tt.emulator_options = {"speedup": 50.0, "alarm_at_start": True}
    with tt:
        tt.rotate_to(30)
        assert tt.angle_deg == 30.0
        d = tt.describe()
    assert d["emulated"] and d["model"] == "GRBL 1.1h" and d["firmware"] == "1.1h.20190830"
    assert d["settings"] == settings and d["axis_point_mm"] == [0.0, 0.0, 1100.0]
    assert not tt.is_open


def test_declaration_settings_and_detect():
    with pytest.raises(ValueError, match="'axis' must be one of X, Y, Z, A"):
        GrblTurntable.check_settings({"port": "emulator", "axis": "B"})
    with pytest.raises(ValueError, match="no setting 'axis_point_mm'"):
        GrblTurntable.check_settings({"axis_point_mm": [0, 0, 0]})
    assert [s.name for s in GrblTurntable.settings] == [
        "port", "baud", "axis", "units_per_degree", "feed_deg_per_min", "home_on_open",
        "settle_ms", "timeout_s"]
    assert GrblTurntable.availability() == (True, "ready")
    found = GrblTurntable.detect()
    assert found[-1].id == "emulator"
    reg = DeviceRegistry()
    assert reg.register(GrblTurntable, "test") and reg.get("turntable", "grbl-serial")


def test_parse_status_rejects_garbage():
    with pytest.raises(ValueError, match="not a GRBL status report"):
        parse_status("ok")
    assert parse_status("<Hold:0|WPos:1.000,2.000,3.000,4.000|Bf:15,128>")["WPos"][3] == 4.0


@pytest.mark.skipif(sys.platform != "linux", reason="timing figures measured on Linux only")
def test_overhead_per_move_is_reported(capsys):
    # Not an assertion on time: prints the protocol overhead of one move for the report (-s).
    with FakeGrbl(speedup=1000.0, cycle_start_delay_s=0.0) as f, \
            GrblTurntable(f.port, feed_deg_per_min=36000, **FAST) as tt:
        t0 = time.perf_counter()
        for k in range(1, 11):
            tt.rotate_to(k * 0.5)
        per = (time.perf_counter() - t0) / 10
    with capsys.disabled():
        print(f"\nGRBL driver: {per * 1000:.2f} ms protocol overhead per move (fake on a pty, "
              "motion and cycle-start delay ~0)")
