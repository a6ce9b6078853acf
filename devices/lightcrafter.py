"""TI DLP LightCrafter 4500 (DLPC350 controller) over USB HID, with pyusb.

Our own small command layer for the DLPC350, written from TI's *DLPC350
Programmer's Guide* (literature number DLPU010, revision E): no vendored code
(pycrafter4500 is GPL-3 and declares 6 LUT entries but writes 3, and never
detaches the kernel's HID driver).

Transport (DLPU010E 1.2 "USB Interface", 1.2.1 transaction sequence, 1.2.2
read, 1.2.3 write): the board is a HID device, VID 0x0451, PID 0x6401, with
64-byte reports on interrupt endpoints 0x01 (OUT) and 0x81 (IN). A report is
``flags, sequence, length (2 bytes LE), command (2 bytes LE), data``. The
report-ID 0 that the guide's hidapi examples put first is not part of the
interrupt transfer (a HID device without report IDs), so it is not sent here.

* flags: bit 7 read (1) / write (0), bit 6 reply wanted, bit 5 error (set by the
  board in a NACK), bits 2:0 destination (0, projector control).
* length: bytes of payload after the length field (command + data of a
  request; data only in a read answer). A payload over 60 bytes continues in
  raw 64-byte reports without a header.
* command: the guide's 16-bit USB command (CMD2 << 8 | CMD3) little-endian on
  the wire, i.e. CMD3 first: Display Mode 0x1A1B goes out as ``1B 1A``.

Commands used (DLPU010E chapter 2, "DLPC350 Control Commands"; USB opcode,
data bytes of a write; each is named in every error message):

==========  =====  ============================================================
USB         bytes  guide entry
==========  =====  ============================================================
0x0205      read   Get Version (application firmware: major.minor.patch)
0x1A0A/B/C  read   2.1 Status commands: Hardware, System, Main Status
0x1A1A      1      Validate Data (read: bits 0-4 status, bit 7 busy)
0x1A1B      1      Display Mode Selection (0 video, 1 pattern sequence)
0x1A1D      3      Trigger Out1 Control (polarity, rising, falling delay)
0x1A22      1      Pattern Display Data Input Source (0 video port, 3 flash)
0x1A23      1      Pattern Trigger Mode Selection (0: VSYNC)
0x1A24      1      Pattern Display Start/Stop (0 stop, 1 pause, 2 start)
0x1A29      8      Pattern Exposure Time and Frame Period (2 x uint32 us)
0x1A31      4      Pattern Display LUT Control (entries-1, repeat,
                   patterns-for-TRIG_OUT_2 minus 1, images-1)
0x1A32      1      Pattern Display LUT Offset Pointer (mailbox offset)
0x1A33      1      Pattern Display LUT Access Control (0 close, 2 pattern LUT)
0x1A34      n      Pattern Display LUT Data (3 bytes per entry, LE)
==========  =====  ============================================================

A pattern LUT entry (Pattern Display LUT Data) is 24 bits: 1:0 trigger type
(0 internal / VSYNC, 3 continue from the previous), 7:2 pattern number (bit
plane), 11:8 bit depth (1..8), 14:12 LEDs (b0 red, b1 green, b2 blue), 16
invert, 17 insert black, 18 buffer swap, 19 TRIG_OUT_1 shared with the previous
pattern (clear: a TRIG_OUT_1 pulse per pattern). Bit planes of the 24-bit video
frame: 1-bit patterns 0..7 are G0..G7, 8..15 R0..R7, 16..23 B0..B7; 8-bit
patterns 0, 1, 2 are G, R, B.

Examples
--------
Against the fake board that speaks the guide's protocol:

>>> from fringescan.devices.fake_dlpc350 import FakeDLPC350Backend
>>> backend = FakeDLPC350Backend()
>>> with LightCrafter4500(mode="pattern", backend=backend) as lcr:
...     _ = lcr.configure_sequence(6, 1, exposure_us=8000, period_us=8333)
...     lcr.start_sequence()
...     print(lcr.firmware_version(), lcr.status()["sequencer_running"])
3.0.0 True
>>> len(backend.board.lut_entries()), backend.board.detach_count
(6, 1)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from fringescan.devices.base import (
    DetectedDevice,
    DeviceError,
    DeviceTimeout,
    Projector,
    RigContext,
    Setting,
)

__all__ = ["VID", "PID", "COMMANDS", "LightCrafter4500", "DLPC350", "LutEntry",
           "pack_patterns", "lut_for_sequence", "usb_backend"]

log = logging.getLogger("fringescan.devices.lightcrafter")

VID = 0x0451
PID = 0x6401
EP_OUT = 0x01
EP_IN = 0x81
REPORT = 64
DMD_SIZE = (912, 1140)  # (width, height) of the DLP4500 DMD, native pattern resolution

#: USB commands: code -> (guide name, data bytes of a write or None for variable).
COMMANDS: dict[int, tuple[str, int | None]] = {
    0x0205: ("Get Version", None),
    0x1A0A: ("Hardware Status", None),
    0x1A0B: ("System Status", None),
    0x1A0C: ("Main Status", None),
    0x1A1A: ("Validate Data", 1),
    0x1A1B: ("Display Mode Selection", 1),
    0x1A1D: ("Trigger Out1 Control", 3),
    0x1A22: ("Pattern Display Data Input Source", 1),
    0x1A23: ("Pattern Trigger Mode Selection", 1),
    0x1A24: ("Pattern Display Start/Stop", 1),
    0x1A29: ("Pattern Exposure Time and Frame Period", 8),
    0x1A31: ("Pattern Display LUT Control", 4),
    0x1A32: ("Pattern Display LUT Offset Pointer", 1),
    0x1A33: ("Pattern Display LUT Access Control", 1),
    0x1A34: ("Pattern Display LUT Data", None),
}

#: Validate Data status bits: bit -> (meaning, whether it blocks the start).
VALIDATION_BITS: dict[int, tuple[str, bool]] = {
    0: ("exposure or frame period setting invalid (exposure must not exceed the period)", True),
    1: ("pattern numbers in the LUT invalid (a bit plane outside the frame or bit depth)", True),
    2: ("TRIG_OUT_1 warning: continuous request or overlapping black sectors", False),
    3: ("post vector warning: no black pattern before an externally triggered one", False),
    4: ("frame period minus exposure is below 230 us (make them equal or 230 us apart)",
        True),
}

LED_CODES = {"red": 1, "green": 2, "blue": 4, "white": 7}
MAX_LUT = 128

#: pyusb backend used when none is passed (tests point it at the fake board).
usb_backend: Any = None


class LutEntry:
    """One Pattern Display LUT entry (24 bits).

    Examples
    --------
    >>> e = LutEntry(pattern=2, bit_depth=8, led=7, buffer_swap=True)
    >>> hex(e.word), LutEntry.from_word(e.word) == e
    ('0x47808', True)
    """

    __slots__ = ("trigger", "pattern", "bit_depth", "led", "invert", "insert_black",
                 "buffer_swap", "trig_out_prev")

    def __init__(self, pattern: int, bit_depth: int, led: int = 7, trigger: int = 0,
                 invert: bool = False, insert_black: bool = False, buffer_swap: bool = False,
                 trig_out_prev: bool = False) -> None:
        if not 0 <= trigger <= 3:
            raise ValueError(f"trigger type must be 0..3, got {trigger}")
        if not 0 <= pattern <= 0x3F:
            raise ValueError(f"pattern number must be 0..63, got {pattern}")
        if not 1 <= bit_depth <= 8:
            raise ValueError(f"bit depth must be 1..8, got {bit_depth}")
        if not 0 <= led <= 7:
            raise ValueError(f"LED select must be 0..7, got {led}")
        self.trigger, self.pattern, self.bit_depth, self.led = trigger, pattern, bit_depth, led
        self.invert, self.insert_black = bool(invert), bool(insert_black)
        self.buffer_swap, self.trig_out_prev = bool(buffer_swap), bool(trig_out_prev)

    @property
    def word(self) -> int:
        """The 24-bit LUT word."""
        return (self.trigger | self.pattern << 2 | self.bit_depth << 8 | self.led << 12
                | self.invert << 16 | self.insert_black << 17 | self.buffer_swap << 18
                | self.trig_out_prev << 19)

    @classmethod
    def from_word(cls, word: int) -> LutEntry:
        """Decode a 24-bit LUT word (``ValueError`` on a reserved bit depth)."""
        return cls(pattern=(word >> 2) & 0x3F, bit_depth=(word >> 8) & 0xF,
                   led=(word >> 12) & 7, trigger=word & 3, invert=bool(word >> 16 & 1),
                   insert_black=bool(word >> 17 & 1), buffer_swap=bool(word >> 18 & 1),
                   trig_out_prev=bool(word >> 19 & 1))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LutEntry) and self.word == other.word

    def __repr__(self) -> str:
        return (f"LutEntry(pattern={self.pattern}, bit_depth={self.bit_depth}, led={self.led}, "
                f"trigger={self.trigger}, buffer_swap={self.buffer_swap}, "
                f"trig_out_prev={self.trig_out_prev})")


def _per_frame(bit_depth: int) -> int:
    if bit_depth not in (1, 8):
        raise ValueError(f"bit_depth must be 1 or 8, got {bit_depth}")
    return 24 // bit_depth


def lut_for_sequence(n_patterns: int, bit_depth: int, trigger_out: bool = True,
                     led: int = 7) -> list[LutEntry]:
    """The LUT entries that show ``n_patterns`` packed video frames in order.

    Parameters
    ----------
    n_patterns : int
        1..128 patterns; 24 (1-bit) or 3 (8-bit) come from each video frame.
    bit_depth : {1, 8}
    trigger_out : bool
        True: a TRIG_OUT_1 pulse per pattern; False: one pulse per video frame
        (later patterns of a frame share the first one's).
    led : int
        LED select, b0 red, b1 green, b2 blue (7 white).

    Returns
    -------
    list of LutEntry
        The first pattern of each frame waits for VSYNC (trigger 0) and swaps
        the frame buffer; the others continue from the previous (trigger 3).

    Examples
    --------
    >>> [(e.pattern, e.trigger, e.buffer_swap) for e in lut_for_sequence(4, 8)]
    [(0, 0, True), (1, 3, False), (2, 3, False), (0, 0, True)]
    """
    per = _per_frame(bit_depth)
    if not 1 <= n_patterns <= MAX_LUT:
        raise ValueError(f"n_patterns must be 1..{MAX_LUT}, got {n_patterns}")
    out = []
    for k in range(n_patterns):
        first = k % per == 0
        out.append(LutEntry(pattern=k % per, bit_depth=bit_depth, led=led,
                            trigger=0 if first else 3, buffer_swap=first,
                            trig_out_prev=not trigger_out and not first))
    return out


def pack_patterns(patterns: np.ndarray, bit_depth: int) -> np.ndarray:
    """Pack patterns into 24-bit RGB video frames, the board's bit-plane order.

    Parameters
    ----------
    patterns : (n, H, W) array
        For ``bit_depth`` 1: booleans or values in [0, 1] (>= 0.5 is on); for 8:
        floats in [0, 1] (rounded to 0..255) or uint8.
    bit_depth : {1, 8}

    Returns
    -------
    (m, H, W, 3) uint8
        RGB frames, ``m = ceil(n / (24 // bit_depth))``. 1-bit pattern ``k`` of a
        frame is bit ``k % 8`` of channel G, R, B for ``k // 8`` = 0, 1, 2; 8-bit
        pattern 0, 1, 2 fills G, R, B.

    Examples
    --------
    >>> p = np.zeros((10, 1, 2)); p[9, 0, 1] = 1; p[0, 0, 0] = 1
    >>> pack_patterns(p, 1)[0].tolist()       # pattern 0 -> G bit 0, pattern 9 -> R bit 1
    [[[0, 1, 0], [2, 0, 0]]]
    """
    per = _per_frame(bit_depth)
    p = np.asarray(patterns)
    if p.ndim != 3 or p.shape[0] == 0:
        raise ValueError(f"patterns must be (n, H, W) with n >= 1, got shape {p.shape}")
    if p.dtype != np.uint8 and not np.all(np.isfinite(p)):
        raise ValueError("patterns contain NaN or inf")
    n, h, w = p.shape
    if bit_depth == 1:
        planes = (p >= 128) if p.dtype == np.uint8 else (p >= 0.5)
        planes = planes.astype(np.uint8)
    else:
        planes = p if p.dtype == np.uint8 else np.rint(np.clip(p, 0, 1) * 255).astype(np.uint8)
    m = -(-n // per)
    frames = np.zeros((m, h, w, 3), np.uint8)
    channel_of = (1, 0, 2)  # G, R, B -> index in RGB
    for k in range(n):
        f, j = divmod(k, per)
        if bit_depth == 1:
            frames[f, :, :, channel_of[j // 8]] |= planes[k] << (j % 8)
        else:
            frames[f, :, :, channel_of[j]] = planes[k]
    return frames


class DLPC350:
    """The DLPC350 command layer over an opened pyusb device.

    Parameters
    ----------
    dev : usb.core.Device
        Configured, interface 0 claimed.
    timeout_ms : int
        Longest wait for one report.
    name : str
        How error messages name the board.
    """

    def __init__(self, dev: Any, timeout_ms: int = 1000, name: str = "LightCrafter 4500"
                 ) -> None:
        self.dev = dev
        self.timeout_ms = int(timeout_ms)
        self.name = name
        self._seq = 0

    def _describe(self, cmd: int) -> str:
        return f"{COMMANDS.get(cmd, ('unknown command', None))[0]} (USB {cmd:#06x})"

    def _xfer_out(self, report: bytes, cmd: int) -> None:
        import usb.core

        try:
            n = self.dev.write(EP_OUT, report, self.timeout_ms)
        except usb.core.USBTimeoutError as exc:
            raise DeviceTimeout(f"{self.name}: no room to send {self._describe(cmd)} within "
                                f"{self.timeout_ms} ms; check the USB cable, power-cycle the "
                                "board or raise timeout_ms") from exc
        except usb.core.USBError as exc:
            raise DeviceError(f"{self.name}: sending {self._describe(cmd)} failed ({exc}); "
                              "check the USB cable and that no other program (TI's GUI) "
                              "holds the board") from exc
        if n != len(report):
            raise DeviceError(f"{self.name}: {self._describe(cmd)}: {n} of {len(report)} bytes "
                              "sent")

    def _xfer_in(self, cmd: int) -> bytes:
        import usb.core

        try:
            return bytes(self.dev.read(EP_IN, REPORT, self.timeout_ms))
        except usb.core.USBTimeoutError as exc:
            raise DeviceTimeout(f"{self.name}: no answer to {self._describe(cmd)} within "
                                f"{self.timeout_ms} ms; the board may be busy or hung: "
                                "power-cycle it or raise timeout_ms") from exc
        except usb.core.USBError as exc:
            raise DeviceError(f"{self.name}: reading the answer to {self._describe(cmd)} "
                              f"failed ({exc}); check the USB cable") from exc

    def transact(self, cmd: int, data: bytes = b"", read: bool = False) -> bytes:
        """Send one request; return the answer's data (b"" for an acknowledged write).

        Raises
        ------
        DeviceError
            On a NACK (naming the command), a wrong sequence number or a short answer.
        DeviceTimeout
            When the board does not answer within ``timeout_ms``.
        """
        name, length = COMMANDS.get(cmd, (None, None))
        if name is None:
            raise ValueError(f"unknown DLPC350 command {cmd:#06x}")
        data = bytes(data)
        if not read and length is not None and len(data) != length:
            raise ValueError(f"{name} takes {length} data bytes, got {len(data)}")
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        flags = 0xC0 if read else 0x40  # always ask for the reply: ACK/NACK of each write
        payload = cmd.to_bytes(2, "little") + data
        head = bytes([flags, seq]) + len(payload).to_bytes(2, "little")
        stream = head + payload
        self._xfer_out(stream[:REPORT].ljust(REPORT, b"\0"), cmd)
        for k in range(REPORT, len(stream), REPORT):  # continuation reports
            self._xfer_out(stream[k:k + REPORT].ljust(REPORT, b"\0"), cmd)
        answer = self._xfer_in(cmd)
        if len(answer) < 4:
            raise DeviceError(f"{self.name}: answer to {self._describe(cmd)} is {len(answer)} "
                              "bytes, not a DLPC350 report")
        if answer[1] != seq:
            raise DeviceError(f"{self.name}: answer to {self._describe(cmd)} carries sequence "
                              f"{answer[1]}, expected {seq}; another program may be talking to "
                              "the board (close TI's LightCrafter 4500 GUI)")
        if answer[0] & 0x20:
            raise DeviceError(f"{self.name} refused (NACK) {self._describe(cmd)} with data "
                              f"{data.hex(' ') or 'none'}: the command is not valid in the "
                              "board's current state (stop the pattern sequence, select pattern "
                              "mode first) or the value is out of range")
        n = answer[2] | answer[3] << 8
        body = answer[4:4 + n]
        while len(body) < n:  # long answers continue in raw reports
            body += self._xfer_in(cmd)[:n - len(body)]
        return body

    def write(self, cmd: int, data: bytes | Sequence[int]) -> None:
        """A write, acknowledged by the board."""
        self.transact(cmd, bytes(data), read=False)

    def read(self, cmd: int, n: int | None = None) -> bytes:
        """A read; ``n``: the data bytes expected (DeviceError when fewer arrive)."""
        body = self.transact(cmd, b"", read=True)
        if n is not None and len(body) < n:
            raise DeviceError(f"{self.name}: {self._describe(cmd)} answered {len(body)} bytes, "
                              f"expected {n}")
        return body

    def read_u8(self, cmd: int) -> int:
        """A one-byte read."""
        return self.read(cmd, 1)[0]


class LightCrafter4500(Projector):
    """TI DLP LightCrafter 4500 (DLPC350) driven over USB; 912 x 1140 DMD, 8 bits.

    Parameters
    ----------
    serial : str, optional
        USB serial number, or ``"bus:address"`` (``fringescan devices`` lists
        both); None takes the first board.
    mode : {"video", "pattern"}
        ``video``: the board is an HDMI display. ``pattern``: pattern sequence
        mode with the video port as source, VSYNC-triggered; each :meth:`show`
        is one 8-bit pattern in the green channel, and :meth:`configure_sequence`
        sets up packed sequences of up to 24 1-bit or 3 8-bit patterns per frame.
    exposure_us, period_us : int
        Pattern exposure and frame period (pattern mode).
    trigger_out : bool
        A TRIG_OUT_1 pulse per pattern (for a hardware-triggered camera).
    led : {"white", "red", "green", "blue"}
    screen : int, optional
        The X screen that is the board's HDMI input (recorded; the image goes
        through ``display``).
    latency_ms : float
        Wait after a pattern is presented before the light is steady.
    timeout_ms : int
        Longest wait for one USB report.
    display : object, optional
        ``display.show(image uint8 (H, W) or (H, W, 3)) -> timestamp or None``:
        puts the image on the board's HDMI input.
    backend : pyusb backend, optional
        Default: :data:`usb_backend`, else pyusb's (libusb1).

    Raises
    ------
    DeviceError
        At :meth:`open`: no board, permission denied, board refuses a command;
        at :meth:`show`: no display attached.
    """

    driver_name = "lightcrafter4500"
    summary = "TI DLP LightCrafter 4500 (DLPC350) over USB HID: video or pattern-sequence mode"
    requires = ("usb",)
    extra = "lightcrafter"
    settings = (
        Setting("serial", "str", None,
                description="USB serial number or bus:address of the board; auto: the first"),
        Setting("mode", "choice", "video", choices=("video", "pattern"),
                description="video: an HDMI display; pattern: DLPC350 pattern sequence mode"),
        Setting("exposure_us", "int", 16000, range=(235, 2_000_000), unit="us",
                description="pattern exposure time (pattern mode)"),
        Setting("period_us", "int", 16667, range=(235, 2_000_000), unit="us",
                description="pattern frame period; equal to the exposure or >= 230 us longer"),
        Setting("trigger_out", "bool", True,
                description="a TRIG_OUT_1 pulse per pattern for the camera trigger"),
        Setting("led", "choice", "white", choices=tuple(LED_CODES),
                description="LEDs lit in pattern mode"),
        Setting("screen", "int", None, range=(0, 64),
                description="X screen that is the board's HDMI input (the pattern content)"),
        Setting("latency_ms", "float", 50.0, range=(0.0, 10000.0), unit="ms",
                description="wait after a pattern is presented before capturing"),
        Setting("timeout_ms", "int", 1000, range=(10, 60000), unit="ms",
                description="longest wait for one USB report from the board"),
    )

    def __init__(self, serial: str | None = None, mode: str = "video",
                 exposure_us: int = 16000, period_us: int = 16667, trigger_out: bool = True,
                 led: str = "white", screen: int | None = None, latency_ms: float = 50.0,
                 timeout_ms: int = 1000, display: Any = None, backend: Any = None) -> None:
        super().__init__(DMD_SIZE, 8)
        if mode not in ("video", "pattern"):
            raise ValueError(f"mode must be 'video' or 'pattern', got {mode!r}")
        if led not in LED_CODES:
            raise ValueError(f"led must be one of {', '.join(LED_CODES)}, got {led!r}")
        self.serial = serial
        self.mode = mode
        self.exposure_us = int(exposure_us)
        self.period_us = int(period_us)
        self.trigger_out = bool(trigger_out)
        self.led = led
        self.screen = screen
        self.latency_ms = float(latency_ms)
        self.timeout_ms = int(timeout_ms)
        self.display = display
        self._backend = backend
        self._dev: Any = None
        self._cmd: DLPC350 | None = None
        self._detached = False
        self._firmware: str | None = None
        self._usb_id = ""
        self._board_serial: str | None = None
        self._sequence: dict | None = None
        self.last_validation: int | None = None

    # ------------------------------------------------------------ declaration
    @classmethod
    def from_settings(cls, settings: dict, context: RigContext) -> LightCrafter4500:
        """Build from checked rig-file settings.

        With ``screen`` set, the board's HDMI input is that screen of the display
        (the board is a 912 x 1140 monitor to the computer): a
        :class:`~fringescan.devices.screen.ScreenProjector` shows the content,
        gray in video mode and packed RGB frames in pattern mode.
        """
        lcr = cls(**settings)
        if settings.get("screen") is not None:
            from fringescan.devices.screen import ScreenProjector

            lcr.display = _ScreenDisplay(ScreenProjector(
                screen=int(settings["screen"]), width=DMD_SIZE[0], height=DMD_SIZE[1]))
        return lcr

    @classmethod
    def detect(cls, backend: Any = None) -> list[DetectedDevice]:
        """The boards on the USB now (``id`` is the serial, else ``bus:address``)."""
        import usb.core

        be = backend if backend is not None else usb_backend
        try:
            devs = list(usb.core.find(find_all=True, idVendor=VID, idProduct=PID, backend=be))
        except usb.core.NoBackendError as exc:
            raise DeviceError("LightCrafter 4500: pyusb finds no USB backend; install libusb "
                              "(apt install libusb-1.0-0)") from exc
        out = []
        for d in devs:
            sn = _serial_of(d)
            where = f"{d.bus}:{d.address}"
            out.append(DetectedDevice(sn or where, "TI DLP LightCrafter 4500 (DLPC350)",
                                      {"serial": sn, "usb": where, "resolution": "912x1140"}))
        return out

    def describe(self) -> dict:
        """Driver, model, serial, firmware and the settings in force."""
        return {"driver": self.driver_name, "model": "TI DLP LightCrafter 4500 (DLPC350)",
                "serial": self._board_serial, "usb": self._usb_id, "firmware": self._firmware,
                "settings": {"serial": self.serial, "mode": self.mode,
                             "exposure_us": self.exposure_us, "period_us": self.period_us,
                             "trigger_out": self.trigger_out, "led": self.led,
                             "screen": self.screen,
                             "latency_ms": self.latency_ms, "timeout_ms": self.timeout_ms},
                "sequence": dict(self._sequence) if self._sequence else None,
                "validation_status": self.last_validation}

    # ------------------------------------------------------------ USB plumbing
    @property
    def command(self) -> DLPC350:
        """The command layer (DeviceError when the board is not open)."""
        if self._cmd is None:
            raise DeviceError("LightCrafter 4500 is not open (call open() or use it as a "
                              "context manager)")
        return self._cmd

    def _find(self) -> Any:
        import usb.core

        be = self._backend if self._backend is not None else usb_backend
        try:
            devs = list(usb.core.find(find_all=True, idVendor=VID, idProduct=PID, backend=be))
        except usb.core.NoBackendError as exc:
            raise DeviceError("LightCrafter 4500: pyusb finds no USB backend; install libusb "
                              "(apt install libusb-1.0-0)") from exc
        if not devs:
            raise DeviceError("LightCrafter 4500: no board on USB (VID 0451, PID 6401); plug it "
                              "in, power it (its own supply), or check `lsusb`")
        if self.serial is None:
            return devs[0]
        seen = []
        for d in devs:
            sn, where = _serial_of(d), f"{d.bus}:{d.address}"
            if self.serial in (sn, where):
                return d
            seen.append(sn or where)
        raise DeviceError(f"LightCrafter 4500: no board with serial or bus:address "
                          f"{self.serial!r}; boards found: {', '.join(seen)} (fix the rig "
                          "file's `serial`)")

    def _open(self) -> None:
        import usb.core
        import usb.util

        if hasattr(self.display, "open"):  # the board's HDMI input: a screen of the display
            self.display.open()
        dev = self._find()
        self._usb_id = f"{dev.bus}:{dev.address}"
        self._board_serial = _serial_of(dev) or None
        try:
            # Linux binds usbhid to the board; libusb cannot claim it until detached.
            try:
                if dev.is_kernel_driver_active(0):
                    dev.detach_kernel_driver(0)
                    self._detached = True
            except NotImplementedError:  # Windows/macOS backends have no kernel driver API
                pass
            try:
                dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
            usb.util.claim_interface(dev, 0)
        except usb.core.USBError as exc:
            hint = ("add a udev rule: SUBSYSTEM==\"usb\", ATTR{idVendor}==\"0451\", "
                    "ATTR{idProduct}==\"6401\", MODE=\"0666\"" if exc.errno == 13 else
                    "close TI's LightCrafter 4500 GUI or any program holding the board")
            self._release(dev)
            raise DeviceError(f"LightCrafter 4500 at USB {self._usb_id}: cannot claim the HID "
                              f"interface ({exc}); {hint}") from exc
        self._dev = dev
        self._cmd = DLPC350(dev, self.timeout_ms)
        try:
            self._firmware = self.firmware_version()
            self.stop_sequence()
            if self.mode == "video":
                self.set_mode("video")
            else:
                self.set_mode("pattern")
                # One 8-bit pattern per video frame (green channel) for show().
                self.configure_sequence(1, 8, self.exposure_us, self.period_us, self.trigger_out)
                self.start_sequence()
        except BaseException:
            self._close()
            raise

    def _release(self, dev: Any) -> None:
        import usb.core
        import usb.util

        try:
            usb.util.release_interface(dev, 0)
        except usb.core.USBError:
            pass
        usb.util.dispose_resources(dev)
        if self._detached:
            try:  # give the board back to usbhid, as we found it
                dev.attach_kernel_driver(0)
            except (usb.core.USBError, NotImplementedError) as exc:
                log.warning("LightCrafter 4500: could not reattach the kernel HID driver: %s",
                            exc)
            self._detached = False

    def _close(self) -> None:
        if hasattr(self.display, "close"):
            try:
                self.display.close()
            except DeviceError as exc:  # the board is released all the same
                log.warning("LightCrafter 4500: closing the HDMI screen failed: %s", exc)
        dev, self._dev = self._dev, None
        if self._cmd is not None and self.mode == "pattern":
            try:
                self.stop_sequence()
            except DeviceError as exc:  # closing must not fail on a board that went away
                log.warning("LightCrafter 4500: stop at close failed: %s", exc)
        self._cmd = None
        if dev is not None:
            self._release(dev)

    # ------------------------------------------------------------ board commands
    def firmware_version(self) -> str:
        """Application firmware version ``"major.minor.patch"`` (Get Version, 0x0205)."""
        app = int.from_bytes(self.command.read(0x0205, 4)[:4], "little")
        return f"{app >> 24}.{(app >> 16) & 0xFF}.{app & 0xFFFF}"

    def status(self) -> dict:
        """Hardware, system and main status bytes, decoded (DLPU010E 2.1).

        Returns
        -------
        dict
            ``hardware``, ``system``, ``main`` (raw bytes) and ``init_done``,
            ``drc_error``, ``forced_swap_error``, ``sequence_abort``,
            ``sequence_error``, ``memory_test_ok``, ``dmd_parked``,
            ``sequencer_running``.
        """
        c = self.command
        hw, sys_, main = c.read_u8(0x1A0A), c.read_u8(0x1A0B), c.read_u8(0x1A0C)
        return {"hardware": hw, "system": sys_, "main": main,
                "init_done": bool(hw & 0x01), "drc_error": bool(hw & 0x04),
                "forced_swap_error": bool(hw & 0x08), "sequence_abort": bool(hw & 0x40),
                "sequence_error": bool(hw & 0x80), "memory_test_ok": bool(sys_ & 0x01),
                "dmd_parked": bool(main & 0x01), "sequencer_running": bool(main & 0x02)}

    def set_mode(self, mode: str) -> None:
        """``"video"`` or ``"pattern"`` (Display Mode Selection 0x1A1B), read back."""
        if mode not in ("video", "pattern"):
            raise ValueError(f"mode must be 'video' or 'pattern', got {mode!r}")
        c = self.command
        self.stop_sequence()
        want = 1 if mode == "pattern" else 0
        c.write(0x1A1B, [want])
        got = c.read_u8(0x1A1B)
        if got != want:
            raise DeviceError(f"LightCrafter 4500: Display Mode Selection reads back {got}, "
                              f"expected {want}; power-cycle the board")
        self.mode = mode
        self._sequence = None

    def stop_sequence(self) -> None:
        """Stop the pattern sequence (Pattern Display Start/Stop 0x1A24 = 0)."""
        self.command.write(0x1A24, [0])

    def configure_sequence(self, n_patterns: int, bit_depth: int, exposure_us: int,
                           period_us: int, trigger_out: bool = True) -> list[LutEntry]:
        """Program a VSYNC-triggered pattern sequence from the video port and validate it.

        Parameters
        ----------
        n_patterns : int
            1..128; frames carry 24 (1-bit) or 3 (8-bit) patterns each
            (:func:`pack_patterns`).
        bit_depth : {1, 8}
        exposure_us, period_us : int
            Exposure and period of each pattern (microseconds).
        trigger_out : bool
            A TRIG_OUT_1 pulse per pattern.

        Returns
        -------
        list of LutEntry
            What was written, read back from the board and compared.

        Raises
        ------
        DeviceError
            On a NACK, a read-back that differs, or a validation failure (the
            message names the failing status bit).
        """
        if self.mode != "pattern":
            raise DeviceError("LightCrafter 4500: configure_sequence needs pattern mode; set "
                              "mode: pattern in the rig file or call set_mode('pattern')")
        entries = lut_for_sequence(n_patterns, bit_depth, trigger_out, LED_CODES[self.led])
        exposure_us, period_us = int(exposure_us), int(period_us)
        if not (0 < exposure_us < 2**32 and 0 < period_us < 2**32):
            raise ValueError("exposure_us and period_us must be positive 32-bit integers")
        c = self.command
        self.stop_sequence()
        c.write(0x1A22, [0])  # input source: video port (the HDMI frames)
        c.write(0x1A23, [0])  # trigger mode 0: VSYNC starts each frame's patterns
        c.write(0x1A29, exposure_us.to_bytes(4, "little") + period_us.to_bytes(4, "little"))
        # TRIG_OUT_1: active high, no extra rising/falling delay (0xBB = 0 us).
        c.write(0x1A1D, [0, 0xBB, 0xBB])
        frames = -(-n_patterns // (24 // bit_depth))
        c.write(0x1A31, [n_patterns - 1, 1, n_patterns - 1, frames - 1])
        lut = b"".join(e.word.to_bytes(3, "little") for e in entries)
        c.write(0x1A33, [2])  # open the pattern-definition mailbox
        try:
            c.write(0x1A32, [0])
            c.write(0x1A34, lut)
            c.write(0x1A32, [0])
            back = c.read(0x1A34, len(lut))[:len(lut)]
        finally:
            c.write(0x1A33, [0])
        if back != lut:
            raise DeviceError(f"LightCrafter 4500: the pattern LUT reads back differently "
                              f"({back.hex(' ')} instead of {lut.hex(' ')}); stop the sequence "
                              "and retry, or power-cycle the board")
        cfg = c.read(0x1A31, 4)[:4]
        timing = c.read(0x1A29, 8)[:8]
        if cfg[0] != n_patterns - 1 or int.from_bytes(timing[:4], "little") != exposure_us \
                or int.from_bytes(timing[4:8], "little") != period_us:
            raise DeviceError("LightCrafter 4500: LUT control or exposure/period read back "
                              f"wrong ({cfg.hex(' ')}, {timing.hex(' ')}); power-cycle the board")
        self._sequence = {"n_patterns": n_patterns, "bit_depth": bit_depth,
                          "exposure_us": exposure_us, "period_us": period_us,
                          "trigger_out": bool(trigger_out), "frames": frames}
        self.validate()
        return entries

    def validate(self) -> int:
        """Run Validate Data (0x1A1A), poll until done, refuse an invalid sequence.

        Returns
        -------
        int
            The status bits (only warnings, bits 2 and 3, may be set).

        Raises
        ------
        DeviceError
            Naming each failing bit (0 exposure/period, 1 pattern numbers,
            4 period minus exposure below 230 us).
        DeviceTimeout
            When the validation is still busy after ``timeout_ms``.
        """
        c = self.command
        c.write(0x1A1A, [0])
        deadline = time.monotonic() + self.timeout_ms / 1000.0
        while True:
            st = c.read_u8(0x1A1A)
            if not st & 0x80:
                break
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"LightCrafter 4500: Validate Data still busy after "
                                    f"{self.timeout_ms} ms; raise timeout_ms or power-cycle")
            time.sleep(0.005)  # the guide polls the busy bit; 5 ms spares the USB
        self.last_validation = st
        errors = [f"bit {b}: {m}" for b, (m, fatal) in VALIDATION_BITS.items()
                  if st >> b & 1 and fatal]
        for b, (m, fatal) in VALIDATION_BITS.items():
            if st >> b & 1 and not fatal:
                log.warning("LightCrafter 4500 validation warning, bit %d: %s", b, m)
        if errors:
            seq = self._sequence or {}
            raise DeviceError(f"LightCrafter 4500 refuses the pattern sequence (Validate Data "
                              f"status {st:#04x}): {'; '.join(errors)}. Sequence: exposure "
                              f"{seq.get('exposure_us')} us, period {seq.get('period_us')} us; "
                              "fix exposure_us / period_us in the rig file")
        return st

    def start_sequence(self) -> None:
        """Start the validated sequence (0x1A24 = 2) and check that it runs."""
        if self.mode != "pattern" or self._sequence is None:
            raise DeviceError("LightCrafter 4500: no validated pattern sequence to start; call "
                              "configure_sequence() first")
        self.command.write(0x1A24, [2])
        if not self.status()["sequencer_running"]:
            raise DeviceError("LightCrafter 4500: the sequencer does not run after start; "
                              "check the HDMI source (is the board's screen connected?)")

    # ------------------------------------------------------------ content
    def _show(self, pattern: np.ndarray) -> float | None:
        if self.display is None:
            raise DeviceError("LightCrafter 4500: no display attached for the board's HDMI "
                              "input; set `screen` in the rig file to the X screen of the board "
                              "(with a screen driver) or pass display=")
        img = np.rint(pattern * 255.0).astype(np.uint8)
        if self.mode == "pattern":
            frame = np.zeros(img.shape + (3,), np.uint8)
            frame[:, :, 1] = img  # 8-bit pattern 0 of a frame is the green channel
            return self.display.show(frame)
        return self.display.show(img)

    def show_frames(self, frames: np.ndarray) -> list[float | None]:
        """Send packed RGB frames (:func:`pack_patterns`) to the display, in order."""
        self._require_open()
        if self.display is None:
            raise DeviceError("LightCrafter 4500: no display attached; set `screen` or pass "
                              "display=")
        f = np.asarray(frames)
        w, h = self.resolution
        if f.ndim != 4 or f.shape[1:] != (h, w, 3) or f.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 (m, {h}, {w}, 3), got {f.dtype} {f.shape}")
        return [self.display.show(fr) for fr in f]


class _ScreenDisplay:
    """The board's HDMI input as a screen: opened and closed with the board."""

    def __init__(self, screen: Any) -> None:
        self.screen = screen

    def open(self) -> None:
        self.screen.open()

    def close(self) -> None:
        self.screen.close()

    def show(self, image: np.ndarray) -> float:
        return self.screen.show_image(image)


def _serial_of(dev: Any) -> str:
    """The USB serial string, "" when the board has none or it cannot be read."""
    import usb.core

    try:
        return (dev.serial_number or "") if dev.iSerialNumber else ""
    except (usb.core.USBError, ValueError, NotImplementedError):
        return ""

