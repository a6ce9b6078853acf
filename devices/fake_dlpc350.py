"""A fake TI DLPC350 (LightCrafter 4500) behind a custom pyusb backend.

:class:`FakeDLPC350Backend` implements pyusb's backend interface
(:class:`usb.backend.IBackend`), so a driver reaches the fake board through
real pyusb (``usb.core.find(backend=...)``, ``dev.write``/``dev.read``,
``usb.util.claim_interface``, string descriptors over control transfers).
:class:`FakeDLPC350` is the board: it checks every 64-byte interrupt-OUT
report against the framing of the DLPC350 Programmer's Guide (DLPU010E,
section 1.2 "USB Interface") and answers ACK/NACK as the board does, keeping
the state a driver can read back (display mode, input source, trigger mode,
exposure and frame period, pattern configuration, the pattern LUT written
through the mailbox, TRIG_OUT_1, validation status, sequencer running).

The command table here is written independently of the driver's
(``devices/lightcrafter.py``) so a wrong opcode or length on either side fails
the tests instead of agreeing with itself.

Framing (one 64-byte report per interrupt transfer; the report-ID 0 that
TI's hidapi examples prepend is not part of the transfer on the wire)::

    byte 0   flags: bit 7 read(1)/write(0), bit 6 reply wanted, bit 5 error (NACK,
             device to host only), bits 4:3 reserved (0), bits 2:0 destination (0)
    byte 1   sequence number (echoed in the answer)
    byte 2-3 length, little-endian: bytes of payload that follow (command + data
             for a request, data only for a read answer)
    byte 4-5 command, little-endian (CMD3 first, then CMD2: 0x1A1B is 1B 1A)
    byte 6.. data; a payload longer than 60 bytes continues in further raw
             64-byte reports without a header

Examples
--------
>>> import usb.core
>>> backend = FakeDLPC350Backend()
>>> dev = usb.core.find(idVendor=VID, idProduct=PID, backend=backend)
>>> hex(dev.idProduct), dev.serial_number
('0x6401', 'FAKE4500-0001')
>>> dev.detach_kernel_driver(0)          # usbhid holds it, as on Linux
>>> _ = dev.write(0x01, bytes([0xC0, 7, 2, 0, 0x1B, 0x1A]) + bytes(58))
>>> list(dev.read(0x81, 64)[:5])          # read of display mode: 0 = video
[192, 7, 1, 0, 0]
"""

from __future__ import annotations

import array
from dataclasses import dataclass, field
from typing import Any

try:
    from usb.backend import IBackend as _IBackend
except ImportError:  # pyusb missing: the module imports, the fake cannot be used
    _IBackend = object

__all__ = ["VID", "PID", "ProtocolViolation", "FakeDLPC350", "FakeDLPC350Backend"]

VID = 0x0451
PID = 0x6401
EP_OUT = 0x01
EP_IN = 0x81
REPORT = 64
#: Payload bytes (command + data) that fit in the first report after the 4 header bytes.
FIRST_PAYLOAD = REPORT - 4

# flags byte (DLPU010E 1.2.2 / 1.2.3)
F_READ = 0x80
F_REPLY = 0x40
F_ERROR = 0x20

# Validation status bits (Validate Data Command Response, USB 0x1A1A)
V_EXPOSURE = 0x01  # exposure or frame period invalid
V_PATTERN = 0x02  # pattern numbers in the LUT invalid
V_TRIGOUT1 = 0x04  # continuous TRIG_OUT_1 request or overlapping black sectors
V_POST = 0x08  # post vector not inserted before an externally triggered vector
V_DIFF = 0x10  # frame period minus exposure below 230 us
V_BUSY = 0x80  # validation still running

MAX_LUT = 128


class ProtocolViolation(AssertionError):
    """A report that the DLPC350 would reject: a bug of the host driver."""


@dataclass(frozen=True)
class _Cmd:
    name: str
    write_len: int | None  # data bytes of a write; None: variable (mailbox data)
    read_len: int | None  # data bytes of a read answer; None: not readable
    writable: bool = True


# USB command table of the DLPC350 Programmer's Guide (DLPU010E), the commands
# the LightCrafter driver uses, keyed by the 16-bit USB command (CMD2 << 8 | CMD3).
COMMANDS: dict[int, _Cmd] = {
    0x0205: _Cmd("Get Version", None, 16, writable=False),
    0x1A0A: _Cmd("Hardware Status", None, 1, writable=False),
    0x1A0B: _Cmd("System Status", None, 1, writable=False),
    0x1A0C: _Cmd("Main Status", None, 1, writable=False),
    0x1A1A: _Cmd("Validate Data", 1, 1),
    0x1A1B: _Cmd("Display Mode Selection", 1, 1),
    0x1A1D: _Cmd("Trigger Out1 Control", 3, 3),
    0x1A22: _Cmd("Pattern Display Data Input Source", 1, 1),
    0x1A23: _Cmd("Pattern Trigger Mode Selection", 1, 1),
    0x1A24: _Cmd("Pattern Display Start/Stop", 1, 1),
    0x1A29: _Cmd("Pattern Exposure Time and Frame Period", 8, 8),
    0x1A31: _Cmd("Pattern Display LUT Control", 4, 4),
    0x1A32: _Cmd("Pattern Display LUT Offset Pointer", 1, 1),
    0x1A33: _Cmd("Pattern Display LUT Access Control", 1, 1),
    0x1A34: _Cmd("Pattern Display LUT Data", None, 0),
}


@dataclass
class FakeDLPC350:
    """The board: state, framing checks and ACK/NACK answers.

    Parameters
    ----------
    serial : str
        The USB serial-number string (``""``: the board reports none).
    bus, address : int
        Where it sits on the (fake) USB.
    firmware : (int, int, int)
        Application firmware version (major, minor, patch), answered by Get Version.
    strict : bool
        Raise :class:`ProtocolViolation` on a malformed report (the default, so a
        driver bug fails the test at the offending write); else record it in
        :attr:`protocol_errors` and NACK, as the board would.

    Attributes
    ----------
    nack : set of int
        USB commands the board answers with NACK (to test the error path).
    force_validation : int or None
        Status bits the next validations report instead of the computed ones.
    lut : list of int
        The 24-bit pattern LUT words as written through the mailbox.
    kernel_driver_active, detach_count : bool, int
        usbhid's hold on interface 0 and how often a host detached it.
    commands : list of (str, int, bytes)
        ``("r"|"w", command, data)`` of each well-formed request, in order.
    """

    serial: str = "FAKE4500-0001"
    bus: int = 1
    address: int = 7
    firmware: tuple[int, int, int] = (3, 0, 0)
    strict: bool = True
    nack: set = field(default_factory=set)
    force_validation: int | None = None
    # board state (names follow the guide)
    display_mode: int = 0  # 0 video, 1 pattern
    input_source: int = 3  # 0 video port (RGB/FPD-link), 3 internal flash
    trigger_mode: int = 1
    running: int = 0  # 0 stop, 1 pause, 2 start
    exposure_us: int = 0
    period_us: int = 0
    pat_config: bytes = bytes(4)
    trig_out1: bytes = bytes([0, 0xBB, 0xBB])
    mailbox: int = 0  # 0 closed, 1 image index, 2 pattern definition
    mbox_offset: int = 0
    lut: list = field(default_factory=lambda: [0] * MAX_LUT)
    validation: int = V_EXPOSURE | V_PATTERN
    validated: bool = False
    kernel_driver_active: bool = True
    detach_count: int = 0
    attach_count: int = 0
    claimed: bool = False
    commands: list = field(default_factory=list)
    reports: list = field(default_factory=list)
    protocol_errors: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._out: list[bytes] = []
        self._pending: dict[str, Any] | None = None

    # ------------------------------------------------------------------ framing
    def _violation(self, message: str) -> None:
        self.protocol_errors.append(message)
        if self.strict:
            raise ProtocolViolation(f"fake DLPC350: {message}")

    def receive(self, report: bytes) -> None:
        """One interrupt-OUT transfer from the host."""
        report = bytes(report)
        self.reports.append(report)
        if len(report) != REPORT:
            self._violation(f"report of {len(report)} bytes, the HID report is {REPORT}")
            return
        if self._pending is not None:  # continuation of a long payload
            p = self._pending
            take = min(REPORT, p["length"] - len(p["payload"]))
            p["payload"] += report[:take]
            if len(p["payload"]) >= p["length"]:
                self._pending = None
                self._request(p["flags"], p["seq"], p["payload"])
            return
        flags, seq = report[0], report[1]
        length = report[2] | report[3] << 8
        if flags & F_ERROR:
            self._violation(f"host set the error bit (flags {flags:#04x})")
        if flags & 0x18:
            self._violation(f"reserved flag bits 4:3 set (flags {flags:#04x})")
        if flags & 0x07:
            self._violation(f"destination {flags & 7} (only 0, the projector control, exists)")
        if flags & F_READ and not flags & F_REPLY:
            self._violation("a read without the reply bit gets no answer")
        if length < 2:
            self._violation(f"length {length} leaves no room for the 2-byte command")
            self._answer(flags, seq, b"", nack=True)
            return
        if length > FIRST_PAYLOAD:
            self._pending = {"flags": flags, "seq": seq, "length": length,
                             "payload": report[4:REPORT]}
            return
        if any(report[4 + length:]):
            self._violation("bytes after the declared length are not zero: wrong length field?")
        self._request(flags, seq, report[4:4 + length])

    def _answer(self, flags: int, seq: int, data: bytes, nack: bool = False) -> None:
        if not flags & F_REPLY:
            return
        out = bytes([(flags & ~F_ERROR & 0xFF) | (F_ERROR if nack else 0), seq,
                     len(data) & 0xFF, len(data) >> 8]) + data
        # An answer longer than one report continues in raw 64-byte reports.
        first, rest = out[:REPORT], out[REPORT:]
        self._out.append(first.ljust(REPORT, b"\0"))
        for k in range(0, len(rest), REPORT):
            self._out.append(rest[k:k + REPORT].ljust(REPORT, b"\0"))

    def _request(self, flags: int, seq: int, payload: bytes) -> None:
        cmd = payload[0] | payload[1] << 8
        data = payload[2:]
        spec = COMMANDS.get(cmd)
        if spec is None:
            self._violation(f"unknown command {cmd:#06x}")
            self._answer(flags, seq, b"", nack=True)
            return
        read = bool(flags & F_READ)
        if read:
            if spec.read_len is None:
                self._violation(f"{spec.name} ({cmd:#06x}) cannot be read")
                self._answer(flags, seq, b"", nack=True)
                return
            if data:
                self._violation(f"read of {spec.name} carries {len(data)} data bytes")
        else:
            if not spec.writable:
                self._violation(f"{spec.name} ({cmd:#06x}) cannot be written")
                self._answer(flags, seq, b"", nack=True)
                return
            if spec.write_len is not None and len(data) != spec.write_len:
                self._violation(f"{spec.name} ({cmd:#06x}) takes {spec.write_len} data bytes, "
                                f"got {len(data)}")
                self._answer(flags, seq, b"", nack=True)
                return
        self.commands.append(("r" if read else "w", cmd, bytes(data)))
        if cmd in self.nack:
            self._answer(flags, seq, b"", nack=True)
            return
        try:
            reply = self._read(cmd) if read else self._write(cmd, bytes(data))
        except _Nack:
            self._answer(flags, seq, b"", nack=True)
            return
        self._answer(flags, seq, reply if read else b"")

    # ------------------------------------------------------------------ commands
    def _lut_entries(self) -> int:
        return self.pat_config[0] + 1

    def _compute_validation(self) -> int:
        if self.force_validation is not None:
            return self.force_validation
        bits = 0
        exp, per = self.exposure_us, self.period_us
        if exp <= 0 or per <= 0 or exp > per:
            bits |= V_EXPOSURE
        elif 0 < per - exp < 230:
            bits |= V_DIFF
        n = self._lut_entries()
        for k, word in enumerate(self.lut[:n]):
            depth = (word >> 8) & 0xF
            pat = (word >> 2) & 0x3F
            # bit depth 0 is reserved (an entry never written reads as zeros)
            if not 1 <= depth <= 8 or pat > (24 // depth if depth else 0):
                bits |= V_PATTERN
            if k and word & (1 << 19) and word & (1 << 17):
                bits |= V_TRIGOUT1  # TRIG_OUT_1 shared with a black-fill pattern
        return bits

    def _write(self, cmd: int, data: bytes) -> None:
        v = data[0] if data else 0
        pattern_cmds = (0x1A22, 0x1A23, 0x1A29, 0x1A31, 0x1A32, 0x1A33, 0x1A34, 0x1A1A)
        if cmd in pattern_cmds and self.display_mode != 1:
            raise _Nack  # pattern settings only exist in pattern display mode
        if cmd in pattern_cmds[:-1] or cmd == 0x1A1D:
            if self.running == 2:
                raise _Nack  # the guide: stop the sequence before changing it
            self.validated = False
        if cmd == 0x1A1B:
            if v not in (0, 1):
                raise _Nack
            if self.running == 2 and v == 0:
                self.running = 0
            self.display_mode = v
            self.validated = False
        elif cmd == 0x1A22:
            if v not in (0, 3):
                raise _Nack
            self.input_source = v
        elif cmd == 0x1A23:
            if v > 4:
                raise _Nack
            self.trigger_mode = v
        elif cmd == 0x1A24:
            if v == 2:
                if self.display_mode != 1 or not self.validated or self.validation & 0x13:
                    raise _Nack  # start needs pattern mode and a clean validation
            elif v > 2:
                raise _Nack
            self.running = v
        elif cmd == 0x1A29:
            self.exposure_us = int.from_bytes(data[:4], "little")
            self.period_us = int.from_bytes(data[4:], "little")
        elif cmd == 0x1A31:
            if data[0] + 1 > MAX_LUT:
                raise _Nack
            self.pat_config = data
        elif cmd == 0x1A1D:
            self.trig_out1 = data
        elif cmd == 0x1A33:
            if v > 3:
                raise _Nack
            self.mailbox = v
            self.mbox_offset = 0
        elif cmd == 0x1A32:
            self.mbox_offset = v
        elif cmd == 0x1A34:
            if self.mailbox != 2:
                raise _Nack  # only the pattern-definition mailbox is modelled
            if not data or len(data) % 3:
                self._violation(f"pattern LUT data of {len(data)} bytes is not whole 24-bit "
                                "entries")
                raise _Nack
            n = len(data) // 3
            if self.mbox_offset + n > MAX_LUT:
                raise _Nack
            for k in range(n):
                self.lut[self.mbox_offset + k] = int.from_bytes(data[3 * k:3 * k + 3], "little")
            self.mbox_offset += n
        elif cmd == 0x1A1A:
            self.validation = self._compute_validation()
            self.validated = True

    def _read(self, cmd: int) -> bytes:
        if cmd == 0x0205:
            major, minor, patch = self.firmware
            app = (major << 24) | (minor << 16) | patch
            return app.to_bytes(4, "little") + bytes(12)
        if cmd == 0x1A0A:  # bit 0 init done; errors would be bits 2, 3, 6, 7
            return bytes([0x01])
        if cmd == 0x1A0B:  # bit 0 internal memory test passed
            return bytes([0x01])
        if cmd == 0x1A0C:  # bit 1 sequencer running
            return bytes([0x02 if self.running == 2 else 0x00])
        if cmd == 0x1A1A:
            return bytes([self.validation if self.validated else V_BUSY | self.validation])
        if cmd == 0x1A1B:
            return bytes([self.display_mode])
        if cmd == 0x1A1D:
            return self.trig_out1
        if cmd == 0x1A22:
            return bytes([self.input_source])
        if cmd == 0x1A23:
            return bytes([self.trigger_mode])
        if cmd == 0x1A24:
            return bytes([self.running])
        if cmd == 0x1A29:
            return self.exposure_us.to_bytes(4, "little") + self.period_us.to_bytes(4, "little")
        if cmd == 0x1A31:
            return self.pat_config
        if cmd == 0x1A32:
            return bytes([self.mbox_offset])
        if cmd == 0x1A33:
            return bytes([self.mailbox])
        if cmd == 0x1A34:
            if self.mailbox != 2:
                raise _Nack
            n = self._lut_entries()
            return b"".join(w.to_bytes(3, "little") for w in self.lut[:n])
        raise _Nack  # pragma: no cover - every readable command is handled above

    def send(self) -> bytes | None:
        """The next interrupt-IN report, or None when the board has nothing to say."""
        return self._out.pop(0) if self._out else None

    # ------------------------------------------------------------------ views
    def lut_entries(self) -> list[dict]:
        """The configured LUT entries decoded (Pattern Display LUT Data layout)."""
        out = []
        for w in self.lut[:self._lut_entries()]:
            out.append({"trigger": w & 3, "pattern": (w >> 2) & 0x3F, "bit_depth": (w >> 8) & 0xF,
                        "led": (w >> 12) & 7, "invert": bool(w >> 16 & 1),
                        "insert_black": bool(w >> 17 & 1), "buffer_swap": bool(w >> 18 & 1),
                        "trig_out_prev": bool(w >> 19 & 1)})
        return out


class _Nack(Exception):
    """Internal: the board answers this request with the error bit."""


# ---------------------------------------------------------------------- backend
class _Desc:
    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)


class _Handle:
    def __init__(self, board: FakeDLPC350) -> None:
        self.board = board


def _usb_error(message: str, errno: int):
    import usb.core

    return usb.core.USBError(message, errno, errno)


class FakeDLPC350Backend(_IBackend):
    """A pyusb backend whose USB holds fake LightCrafter 4500 boards.

    Parameters
    ----------
    boards : list of FakeDLPC350, optional
        Default: one board with the default serial.

    Notes
    -----
    ``claim_interface`` fails with "Resource busy" (errno 16, as libusb) while
    the board's ``kernel_driver_active`` is set, so a driver that forgets to
    detach usbhid fails here as on Linux. A read with nothing to answer
    raises pyusb's ``USBTimeoutError``.
    """

    def __init__(self, boards: list[FakeDLPC350] | None = None) -> None:
        self.boards = list(boards) if boards is not None else [FakeDLPC350()]

    @property
    def board(self) -> FakeDLPC350:
        """The first board (the usual single-board test)."""
        return self.boards[0]

    def enumerate_devices(self):
        return iter(self.boards)

    def get_device_descriptor(self, dev: FakeDLPC350):
        return _Desc(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0,
                     bDeviceSubClass=0, bDeviceProtocol=0, bMaxPacketSize0=64,
                     idVendor=VID, idProduct=PID, bcdDevice=0x0100, iManufacturer=1,
                     iProduct=2, iSerialNumber=3 if dev.serial else 0, bNumConfigurations=1,
                     address=dev.address, bus=dev.bus, port_number=1, port_numbers=(1,),
                     speed=2)

    def get_configuration_descriptor(self, dev: FakeDLPC350, config: int):
        if config != 0:
            raise IndexError(config)
        return _Desc(bLength=9, bDescriptorType=2, wTotalLength=41, bNumInterfaces=1,
                     bConfigurationValue=1, iConfiguration=0, bmAttributes=0xC0,
                     bMaxPower=50, extra_descriptors=[])

    def get_interface_descriptor(self, dev: FakeDLPC350, intf: int, alt: int, config: int):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError((intf, alt, config))
        return _Desc(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
                     bNumEndpoints=2, bInterfaceClass=3, bInterfaceSubClass=0,
                     bInterfaceProtocol=0, iInterface=0, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev: FakeDLPC350, ep: int, intf: int, alt: int,
                                config: int):
        if ep not in (0, 1):
            raise IndexError(ep)
        return _Desc(bLength=7, bDescriptorType=5, bEndpointAddress=(EP_IN, EP_OUT)[ep],
                     bmAttributes=3, wMaxPacketSize=REPORT, bInterval=1, bRefresh=0,
                     bSynchAddress=0, extra_descriptors=[])

    def open_device(self, dev: FakeDLPC350) -> _Handle:
        return _Handle(dev)

    def close_device(self, dev_handle: _Handle) -> None:
        dev_handle.board.claimed = False

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        if config_value != 1:
            raise _usb_error("Invalid configuration", 22)

    def get_configuration(self, dev_handle: _Handle) -> int:
        return 1

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        if (intf, altsetting) != (0, 0):
            raise _usb_error("Invalid interface", 22)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        b = dev_handle.board
        if b.kernel_driver_active:
            raise _usb_error("Resource busy", 16)
        b.claimed = True

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        dev_handle.board.claimed = False

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return dev_handle.board.kernel_driver_active

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        b = dev_handle.board
        if not b.kernel_driver_active:
            raise _usb_error("Entity not found", 2)
        b.kernel_driver_active = False
        b.detach_count += 1

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        b = dev_handle.board
        if b.claimed:
            raise _usb_error("Resource busy", 16)
        b.kernel_driver_active = True
        b.attach_count += 1

    def intr_write(self, dev_handle: _Handle, ep: int, intf: int, data, timeout: int) -> int:
        b = dev_handle.board
        if ep != EP_OUT:
            raise _usb_error("Invalid endpoint", 22)
        if not b.claimed:
            raise _usb_error("interface not claimed", 16)
        b.receive(bytes(data))
        return len(data)

    def intr_read(self, dev_handle: _Handle, ep: int, intf: int, buff, timeout: int) -> int:
        import usb.core

        b = dev_handle.board
        if ep != EP_IN:
            raise _usb_error("Invalid endpoint", 22)
        out = b.send()
        if out is None:
            raise usb.core.USBTimeoutError("Operation timed out", 110, 110)
        n = min(len(buff), len(out))
        buff[:n] = array.array("B", out[:n])
        return n

    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int, wValue: int,
                      wIndex: int, data, timeout: int) -> int:
        # Only GET_DESCRIPTOR(string), which pyusb uses for serial_number and product.
        if bmRequestType != 0x80 or bRequest != 0x06 or wValue >> 8 != 3:
            raise _usb_error("Pipe error", 32)
        b = dev_handle.board
        index = wValue & 0xFF
        strings = {1: "Texas Instruments", 2: "DLPC350", 3: b.serial}
        if index == 0:
            body = (0x0409).to_bytes(2, "little")
        elif index in strings and strings[index]:
            body = strings[index].encode("utf-16-le")
        else:
            raise _usb_error("Pipe error", 32)
        desc = bytes([2 + len(body), 3]) + body
        n = min(len(data), len(desc))
        data[:n] = array.array("B", desc[:n])
        return n
