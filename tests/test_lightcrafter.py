"""LightCrafter 4500 driver against the fake DLPC350 behind a pyusb backend.

Every request goes through real pyusb (``usb.core.find``, claim, interrupt
transfers, string descriptors) into :class:`FakeDLPC350`, which checks each
64-byte report against the DLPC350 framing (strict: a malformed report raises
in the test) and answers ACK/NACK with the board's state.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

usb = pytest.importorskip("usb", reason="pyusb is not installed (pip install pyusb)")

from fringescan.devices.base import DeviceError, DeviceTimeout  # noqa: E402
from fringescan.devices.fake_dlpc350 import (  # noqa: E402
    FakeDLPC350,
    FakeDLPC350Backend,
    ProtocolViolation,
)
from fringescan.devices.lightcrafter import (  # noqa: E402
    LightCrafter4500,
    LutEntry,
    lut_for_sequence,
    pack_patterns,
)


class RecordingDisplay:
    """The display seam: keeps what it was asked to show."""

    def __init__(self) -> None:
        self.shown: list[np.ndarray] = []

    def show(self, image: np.ndarray) -> float:
        self.shown.append(image.copy())
        return 123.0


@pytest.fixture
def backend():
    return FakeDLPC350Backend()


def open_pattern(backend, **kw):
    lcr = LightCrafter4500(mode="pattern", backend=backend, **kw)
    lcr.open()
    return lcr


def test_availability_and_declaration():
    ok, why = LightCrafter4500.availability()
    assert ok and why == "ready"
    s = LightCrafter4500.check_settings({"mode": "pattern", "exposure_us": 8000})
    assert s["period_us"] == 16667 and s["serial"] is None and s["trigger_out"] is True
    with pytest.raises(ValueError, match="mode"):
        LightCrafter4500.check_settings({"mode": "hdmi"})


def test_availability_without_pyusb(monkeypatch):
    # None in sys.modules makes `import usb` raise ModuleNotFoundError, as if uninstalled.
    monkeypatch.setitem(sys.modules, "usb", None)
    ok, why = LightCrafter4500.availability()
    assert not ok and why == "usb is not installed: pip install 'fringescan[lightcrafter]'"


def test_detect_lists_boards_through_pyusb():
    be = FakeDLPC350Backend([FakeDLPC350(serial="A1", address=5), FakeDLPC350(serial="",
                                                                              address=9)])
    found = LightCrafter4500.detect(backend=be)
    assert [d.id for d in found] == ["A1", "1:9"]
    assert found[0].details["usb"] == "1:5"
    assert LightCrafter4500.detect(backend=FakeDLPC350Backend([])) == []


def test_open_detaches_kernel_driver_and_reattaches_on_close(backend):
    board = backend.board
    assert board.kernel_driver_active
    with LightCrafter4500(mode="video", backend=backend) as lcr:
        assert board.detach_count == 1 and not board.kernel_driver_active and board.claimed
        assert lcr.firmware_version() == "3.0.0"
        assert lcr.describe()["serial"] == "FAKE4500-0001"
    assert board.kernel_driver_active and board.attach_count == 1 and not board.claimed
    assert board.protocol_errors == []


def test_select_board_by_serial_or_bus_address():
    be = FakeDLPC350Backend([FakeDLPC350(serial="A1", address=5),
                             FakeDLPC350(serial="B2", address=6)])
    with LightCrafter4500(serial="1:6", backend=be) as lcr:
        assert lcr.describe()["serial"] == "B2" and lcr.describe()["usb"] == "1:6"
    assert be.boards[1].detach_count == 1 and be.boards[0].detach_count == 0
    with pytest.raises(DeviceError, match="A1, B2"):
        LightCrafter4500(serial="ZZ", backend=be).open()
    with pytest.raises(DeviceError, match="no board on USB"):
        LightCrafter4500(backend=FakeDLPC350Backend([])).open()


def test_six_pattern_sequence_writes_all_six_lut_entries(backend):
    lcr = open_pattern(backend)
    entries = lcr.configure_sequence(6, 1, exposure_us=8000, period_us=8333, trigger_out=True)
    board = backend.board
    got = board.lut_entries()
    assert len(got) == 6  # the pycrafter4500 bug: 6 declared, 3 written
    assert [e["pattern"] for e in got] == [0, 1, 2, 3, 4, 5]
    assert all(e["bit_depth"] == 1 and e["led"] == 7 for e in got)
    assert [e["trigger"] for e in got] == [0, 3, 3, 3, 3, 3]
    assert [e["buffer_swap"] for e in got] == [True] + [False] * 5
    assert not any(e["trig_out_prev"] for e in got)  # a TRIG_OUT_1 pulse per pattern
    assert [LutEntry.from_word(w) for w in board.lut[:6]] == entries
    assert board.pat_config[0] == 5 and (board.exposure_us, board.period_us) == (8000, 8333)
    assert board.trig_out1 == bytes([0, 0xBB, 0xBB])
    assert (board.display_mode, board.input_source, board.trigger_mode) == (1, 0, 0)
    # validation written, then read back before the start
    kinds = [(k, c) for k, c, _ in board.commands]
    assert kinds.index(("w", 0x1A1A)) < kinds.index(("r", 0x1A1A))
    assert lcr.last_validation == 0
    lcr.start_sequence()
    assert board.running == 2 and lcr.status()["sequencer_running"]
    lcr.stop_sequence()
    assert board.running == 0
    lcr.close()
    assert board.protocol_errors == []


def test_24_one_bit_patterns_span_continuation_reports(backend):
    lcr = open_pattern(backend)
    lcr.configure_sequence(30, 1, exposure_us=500, period_us=500, trigger_out=False)
    got = backend.board.lut_entries()
    assert len(got) == 30  # 90 bytes of LUT: three 64-byte reports out, two back
    assert [e["pattern"] for e in got] == list(range(24)) + list(range(6))
    assert [k for k, e in enumerate(got) if e["buffer_swap"]] == [0, 24]
    # trigger_out=False: one TRIG_OUT_1 per frame, the rest share it
    assert [k for k, e in enumerate(got) if not e["trig_out_prev"]] == [0, 24]
    assert backend.board.pat_config[3] == 1  # two frames
    lcr.close()


def test_exposure_longer_than_period_is_refused_before_start(backend):
    lcr = open_pattern(backend)
    with pytest.raises(DeviceError, match=r"bit 0: exposure or frame period.*exposure 9000 us, "
                                          r"period 8000 us"):
        lcr.configure_sequence(3, 8, exposure_us=9000, period_us=8000)
    assert backend.board.validation & 0x01
    assert backend.board.running == 0  # never started
    # the board itself also refuses a start after a failed validation (NACK)
    with pytest.raises(DeviceError, match="NACK"):
        lcr.command.write(0x1A24, [2])
    lcr.close()


def test_period_too_close_to_exposure_is_refused(backend):
    lcr = open_pattern(backend)
    with pytest.raises(DeviceError, match="bit 4: frame period minus exposure"):
        lcr.configure_sequence(2, 8, exposure_us=8000, period_us=8100)
    lcr.close()


def test_validation_warning_does_not_block(backend):
    lcr = open_pattern(backend)
    backend.board.force_validation = 0x08  # post-vector warning only
    assert lcr.configure_sequence(2, 8, 8000, 8333) and lcr.last_validation == 0x08
    lcr.start_sequence()
    lcr.close()


def test_nack_becomes_device_error_naming_the_command(backend):
    backend.board.nack.add(0x1A29)
    lcr = LightCrafter4500(mode="pattern", backend=backend)
    with pytest.raises(DeviceError, match=r"NACK.*Pattern Exposure Time and Frame Period "
                                          r"\(USB 0x1a29\)"):
        lcr.open()
    assert not lcr.is_open
    assert backend.board.kernel_driver_active and not backend.board.claimed  # cleaned up


def test_video_pattern_mode_switch_and_display_seam(backend):
    disp = RecordingDisplay()
    lcr = LightCrafter4500(mode="video", backend=backend, display=disp)
    lcr.open()
    board = backend.board
    assert board.display_mode == 0
    # pattern-only commands are refused by the board in video mode
    with pytest.raises(DeviceError, match="NACK"):
        lcr.command.write(0x1A33, [2])
    p = np.linspace(0, 1, 912)[None, :].repeat(1140, 0)
    lcr.show(p)
    assert disp.shown[-1].shape == (1140, 912) and disp.shown[-1].dtype == np.uint8
    assert lcr.presented_at == 123.0
    lcr.set_mode("pattern")
    assert board.display_mode == 1
    lcr.configure_sequence(1, 8, 16000, 16667)
    lcr.start_sequence()
    lcr.show(p)
    frame = disp.shown[-1]
    assert frame.shape == (1140, 912, 3)
    assert frame[0, -1].tolist() == [0, 255, 0]  # green channel is 8-bit pattern 0
    lcr.set_mode("video")
    assert board.display_mode == 0 and board.running == 0
    lcr.close()
    assert board.protocol_errors == []


def test_show_without_display_names_the_setting(backend):
    with LightCrafter4500(mode="video", backend=backend) as lcr:
        with pytest.raises(DeviceError, match="screen"):
            lcr.show(np.zeros((1140, 912)))


def test_no_answer_is_a_timeout(backend):
    with LightCrafter4500(mode="video", backend=backend, timeout_ms=50) as lcr:
        lcr.command.dev.write(0x01, bytes([0x00, 0, 3, 0, 0x1B, 0x1A, 0]) + bytes(57))
        # a write without the reply bit gets no answer: the next read waits out the timeout
        with pytest.raises(DeviceTimeout, match="no answer"):
            lcr.command._xfer_in(0x1A1B)


def test_fake_rejects_malformed_reports(backend):
    dev = usb.core.find(idVendor=0x0451, idProduct=0x6401, backend=backend)
    dev.detach_kernel_driver(0)
    with pytest.raises(ProtocolViolation, match="64"):
        dev.write(0x01, bytes([0xC0, 0, 2, 0, 0x1B, 0x1A]))  # short report
    with pytest.raises(ProtocolViolation, match="takes 8 data bytes"):
        dev.write(0x01, bytes([0x40, 1, 4, 0, 0x29, 0x1A, 1, 2]) + bytes(56))
    with pytest.raises(ProtocolViolation, match="unknown command"):
        dev.write(0x01, bytes([0xC0, 2, 2, 0, 0x1A, 0x1B]) + bytes(58))  # byte order swapped
    lax = FakeDLPC350Backend([FakeDLPC350(strict=False)])
    d2 = usb.core.find(idVendor=0x0451, idProduct=0x6401, backend=lax)
    d2.detach_kernel_driver(0)
    d2.write(0x01, bytes([0xC0, 3, 2, 0, 0x1A, 0x1B]) + bytes(58))
    answer = d2.read(0x81, 64)
    assert answer[0] & 0x20 and answer[1] == 3  # NACK, sequence echoed
    assert lax.board.protocol_errors


def test_pack_patterns_bit_planes_round_trip():
    rng = np.random.default_rng(0)
    p = rng.random((30, 4, 5)) > 0.5
    frames = pack_patterns(p, 1)
    assert frames.shape == (2, 4, 5, 3)
    g, r, b = frames[..., 1], frames[..., 0], frames[..., 2]
    for k in range(30):
        f, j = divmod(k, 24)
        ch = (g, r, b)[j // 8]
        assert np.array_equal((ch[f] >> (j % 8)) & 1, p[k].astype(np.uint8))
    q = rng.random((3, 2, 2))
    f8 = pack_patterns(q, 8)[0]
    assert np.array_equal(f8[..., 1], np.rint(q[0] * 255)) and np.array_equal(
        f8[..., 0], np.rint(q[1] * 255))
    with pytest.raises(ValueError, match="bit_depth"):
        pack_patterns(q, 4)


def test_lut_words_round_trip():
    for e in lut_for_sequence(25, 1, trigger_out=False, led=4):
        assert LutEntry.from_word(e.word) == e
    with pytest.raises(ValueError, match="1..128"):
        lut_for_sequence(129, 1)
