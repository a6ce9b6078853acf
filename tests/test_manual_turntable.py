"""The manual turntable asks before every move and can be stopped."""

from __future__ import annotations

import pytest

from fringescan.devices.base import DeviceError
from fringescan.devices.manual import ManualTurntable, console_prompt


def test_manual_turntable_asks_for_every_angle_and_records_it():
    asked = []

    def prompt(current, target):
        asked.append((current, target))
        return True

    tt = ManualTurntable([0, 0, 1100], [0, -1, 0], prompt=prompt)
    with pytest.raises(DeviceError, match="not open"):
        tt.rotate_to(30)
    tt.open()
    for a in (30, 60, 90):
        tt.rotate_to(a)
    assert asked == [(0.0, 30.0), (30.0, 60.0), (60.0, 90.0)]
    assert tt.angle_deg == 90.0 and not tt.is_virtual


def test_manual_turntable_stop_keeps_the_last_angle():
    tt = ManualTurntable([0, 0, 1100], [0, -1, 0], prompt=lambda cur, tgt: tgt < 60)
    tt.open()
    tt.rotate_to(30)
    with pytest.raises(DeviceError, match="stopped by the user before turning to 60 deg"):
        tt.rotate_to(60)
    assert tt.angle_deg == 30.0


def test_console_prompt_refuses_without_a_terminal(monkeypatch):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    with pytest.raises(DeviceError, match="needs a terminal"):
        console_prompt(0.0, 30.0)
