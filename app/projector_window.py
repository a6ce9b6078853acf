"""The screen projector's helper process: a borderless full-screen window that shows patterns.

Run by :class:`fringescan.devices.screen.ScreenProjector` as::

    python -m fringescan.app.projector_window --screen 1 [--screen-name NAME]
    python -m fringescan.app.projector_window --list

Qt lives here, in its own process, so ``devices/`` never imports it and a
window that hangs or crashes never takes the capture loop with it.

Protocol (pipes; the driver writes stdin, reads stdout)
------------------------------------------------------
Driver to helper, one JSON header line, then the payload it announces:

- ``{"cmd": "show", "width": W, "height": H[, "channels": 3]}`` then ``W*H`` bytes
  (``3*W*H`` for RGB frames, e.g. a DMD's packed bit planes): the pattern as
  uint8 gray levels, row-major ``(H, W)``;
- ``{"cmd": "quit"}``: close the window and exit 0.

Helper to driver, one line each:

- ``ready {JSON}`` once the window is mapped and exposed full screen: the screen
  (index, name, geometry in device pixels, device pixel ratio) and the window's
  backing store size in device pixels;
- ``presented <time.time()>`` after each ``show`` (see below);
- ``error <message>`` for a request or a set-up the helper refuses (then it
  exits 2 if it had no window yet).

With ``--list`` the helper prints one JSON line, ``{"screens": [...]}``, and exits.
The helper's own stdout is kept for the protocol: anything else that writes to
file descriptor 1 (a library's ``printf``) is sent to stderr.

What "presented" means
----------------------
The pattern was drawn into the window's raster backing store, the backing store
was flushed to the window system, and :meth:`QGuiApplication.sync` made a round
trip to the X server (xcb: ``GetInputFocus``), which answers only after it has
executed every earlier request of this client, the image upload included. So
the pixels are in the X server's frame buffer for this window when the line is
written. What it does not cover: a compositing manager still has to copy the
window to the screen, and a real display scans out at its next vertical
blank and adds its own input lag (the driver's ``latency_ms``). Xvfb has no
vertical blank: there, presented is on screen.

Device pixels
-------------
The pattern is drawn 1:1 into device pixels whatever ``QT_SCALE_FACTOR`` or the
screen's device pixel ratio: the ``QImage`` carries the window's device pixel
ratio (so Qt's high-DPI transform and the image's own ratio cancel), the
composition mode is *source*, smooth transforms are off and no colour space is
set on the image (no colour management). The helper refuses to start when the
backing store is not exactly the screen's device size (a fractional scale
factor can make it one pixel short).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, BinaryIO

__all__ = ["main", "parse_args", "read_request"]

#: Largest pattern side accepted (a header is refused before its payload is read).
MAX_SIDE = 16384


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line arguments of the helper.

    Examples
    --------
    >>> a = parse_args(["--screen", "1"])
    >>> a.screen, a.screen_name, a.list, a.draw
    (1, None, False, 'device')
    """
    p = argparse.ArgumentParser(prog="python -m fringescan.app.projector_window",
                                description="Full-screen pattern window of the screen projector.")
    p.add_argument("--screen", type=int, default=0, help="QScreen index (default 0)")
    p.add_argument("--screen-name", default=None, help="QScreen name (overrides --screen)")
    p.add_argument("--list", action="store_true", help="print the screens as JSON and exit")
    # "logical" is the naive drawing (no device pixel ratio on the image): the tests'
    # negative control, which shows that a scaled window fails the pixel comparison.
    p.add_argument("--draw", choices=("device", "logical"), default="device",
                   help=argparse.SUPPRESS)
    return p.parse_args(argv)


def read_request(stream: BinaryIO) -> tuple[dict, bytes] | None:
    """Read one request (JSON header line and its payload); ``None`` at end of input.

    Raises
    ------
    ValueError
        For a header that is not JSON, an unknown command, a bad size or a
        payload cut short.

    Examples
    --------
    >>> import io
    >>> read_request(io.BytesIO(b'{"cmd": "show", "width": 3, "height": 1}\\n\\x00\\x7f\\xff'))
    ({'cmd': 'show', 'width': 3, 'height': 1}, b'\\x00\\x7f\\xff')
    >>> read_request(io.BytesIO(b'')) is None
    True
    """
    line = stream.readline()
    if not line:
        return None
    try:
        header = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"header is not JSON: {line[:80]!r}") from exc
    if not isinstance(header, dict):
        raise ValueError(f"header must be a JSON object, got {line[:80]!r}")
    cmd = header.get("cmd")
    if cmd == "quit":
        return header, b""
    if cmd != "show":
        raise ValueError(f"unknown command {cmd!r} (known: show, quit)")
    w, h = header.get("width"), header.get("height")
    if not all(isinstance(v, int) and 0 < v <= MAX_SIDE for v in (w, h)):
        raise ValueError(f"show needs integer width and height in 1..{MAX_SIDE}, got {w!r}, {h!r}")
    channels = header.get("channels", 1)
    if channels not in (1, 3):
        raise ValueError(f"channels must be 1 (gray) or 3 (RGB), got {channels!r}")
    n = w * h * channels
    payload = stream.read(n)
    if len(payload) != n:
        raise ValueError(f"payload cut short: {len(payload)} of {n} bytes")
    return header, payload


def _screen_info(index: int, screen: Any) -> dict:
    """A QScreen in device pixels (its geometry times its device pixel ratio)."""
    dpr = screen.devicePixelRatio()
    g = screen.geometry()
    return {"index": index, "name": screen.name(), "manufacturer": screen.manufacturer(),
            "model": screen.model(), "serial": screen.serialNumber(),
            "x": round(g.x() * dpr), "y": round(g.y() * dpr),
            "width": round(g.width() * dpr), "height": round(g.height() * dpr),
            "device_pixel_ratio": dpr, "depth": screen.depth(),
            "refresh_hz": screen.refreshRate()}


def _pick_screen(screens: list, index: int, name: str | None) -> int:
    if name is not None:
        hits = [k for k, s in enumerate(screens) if s.name() == name]
        if len(hits) != 1:
            names = ", ".join(f"{k}: {s.name()!r}" for k, s in enumerate(screens))
            what = "no screen" if not hits else f"{len(hits)} screens"
            raise ValueError(f"{what} named {name!r} (screens {names}); choose by index")
        return hits[0]
    if not 0 <= index < len(screens):
        names = ", ".join(f"{k}: {s.name()!r}" for k, s in enumerate(screens))
        raise ValueError(f"no screen {index}; this display has {len(screens)} ({names})")
    return index


def _protocol_stream() -> BinaryIO:
    """The real stdout for protocol lines; fd 1 then points to stderr (stray prints)."""
    fd = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return os.fdopen(fd, "wb", buffering=0)


def _say(out: BinaryIO, line: str) -> None:
    out.write(line.encode() + b"\n")


def main(argv: list[str] | None = None) -> int:
    """Run the helper; returns the exit status (0 after ``quit`` or end of input)."""
    args = parse_args(argv)
    out = _protocol_stream()
    from PySide6.QtCore import QEventLoop, QObject, QPoint, QRect, Qt, QThread, Signal
    from PySide6.QtGui import (
        QBackingStore,
        QGuiApplication,
        QImage,
        QPainter,
        QRegion,
        QSurface,
        QWindow,
    )

    app = QGuiApplication([sys.argv[0]])
    screens = app.screens()
    if args.list:
        _say(out, json.dumps({"platform": app.platformName(),
                              "screens": [_screen_info(k, s) for k, s in enumerate(screens)]}))
        return 0
    try:
        index = _pick_screen(screens, args.screen, args.screen_name)
    except ValueError as exc:
        _say(out, f"error {exc}")
        return 2
    screen = screens[index]

    class Reader(QThread):
        """Reads requests off stdin so the GUI thread keeps handling window events."""

        request = Signal(object, bytes)
        failed = Signal(str)

        def run(self) -> None:
            while True:
                try:
                    req = read_request(sys.stdin.buffer)
                except ValueError as exc:
                    self.failed.emit(str(exc))
                    return
                if req is None:
                    self.request.emit({"cmd": "quit"}, b"")
                    return
                self.request.emit(req[0], req[1])
                if req[0]["cmd"] == "quit":
                    return

    class PatternWindow(QWindow):
        """Frameless, always on top, no cursor; paints its image synchronously."""

        def __init__(self) -> None:
            super().__init__(screen)
            self.setSurfaceType(QSurface.SurfaceType.RasterSurface)
            self.setFlags(Qt.WindowType.Window | Qt.WindowType.FramelessWindowHint
                          | Qt.WindowType.WindowStaysOnTopHint)
            self.setCursor(Qt.CursorShape.BlankCursor)
            self.setTitle("fringescan projector")
            self.store = QBackingStore(self)
            self.image = QImage()

        def render(self) -> QImage:
            """Draw the image, flush, round trip to the server; returns the paint device."""
            self.store.resize(self.size())
            region = QRegion(QRect(QPoint(0, 0), self.size()))
            self.store.beginPaint(region)
            device = self.store.paintDevice()
            painter = QPainter(device)
            painter.setCompositionMode(QPainter.CompositionMode.CompositionMode_Source)
            painter.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform, False)
            if self.image.isNull():
                painter.fillRect(QRect(QPoint(0, 0), self.size()), Qt.GlobalColor.black)
            else:
                painter.drawImage(QPoint(0, 0), self.image)
            painter.end()
            self.store.endPaint()
            self.store.flush(region)
            QGuiApplication.sync()
            return device

        def exposeEvent(self, event) -> None:  # noqa: N802 - Qt's name
            if self.isExposed():
                self.render()

    window = PatternWindow()
    window.setGeometry(screen.geometry())
    window.showFullScreen()
    deadline = time.monotonic() + 10.0
    while not window.isExposed() and time.monotonic() < deadline:
        app.processEvents(QEventLoop.ProcessEventsFlag.AllEvents, 50)
    info = _screen_info(index, screen)
    status = 0
    if not window.isExposed():
        _say(out, f"error the window on screen {index} ({screen.name()!r}) was never exposed "
                  "(no window system drawing it?)")
        status = 2
    else:
        device = window.render()
        size = (device.width(), device.height())
        if size != (info["width"], info["height"]) or window.screen() is not screen:
            _say(out, f"error the window is {size[0]}x{size[1]} device pixels on "
                      f"{window.screen().name()!r}, the screen {index} ({screen.name()!r}) is "
                      f"{info['width']}x{info['height']}: a fractional QT_SCALE_FACTOR or a "
                      "window manager that refuses full screen; unset QT_SCALE_FACTOR")
            status = 2
    if status:
        window.store = None
        window.destroy()
        return status
    info.update(window_width=size[0], window_height=size[1], platform=app.platformName(),
                qt=__import__("PySide6.QtCore").QtCore.qVersion(), draw=args.draw)
    _say(out, "ready " + json.dumps(info))

    class Handler(QObject):
        def __init__(self, window: PatternWindow) -> None:
            super().__init__()
            self.window = window

        def on_request(self, header: dict, payload: bytes) -> None:
            if header["cmd"] == "quit":
                app.quit()
                return
            w, h = header["width"], header["height"]
            if header.get("channels", 1) == 3:  # RGB frames (a DMD's packed bit planes)
                image = QImage(payload, w, h, 3 * w, QImage.Format.Format_RGB888).copy()
            else:
                image = QImage(payload, w, h, w, QImage.Format.Format_Grayscale8).copy()
            if args.draw == "device":
                # The image's ratio cancels Qt's high-DPI scaling: one pattern pixel, one
                # device pixel.
                image.setDevicePixelRatio(self.window.devicePixelRatio())
            self.window.image = image
            self.window.render()
            _say(out, f"presented {time.time():.6f}")

        def on_failed(self, message: str) -> None:
            _say(out, f"error {message}")
            app.exit(2)

    handler = Handler(window)
    reader = Reader()
    reader.request.connect(handler.on_request, Qt.ConnectionType.QueuedConnection)
    reader.failed.connect(handler.on_failed, Qt.ConnectionType.QueuedConnection)
    reader.start()
    status = app.exec()
    # Tear down in order (backing store, window, then the application), or Qt crashes at exit.
    window.hide()
    window.store = None
    window.destroy()
    handler.window = window = None
    if not reader.wait(100):
        # The reader blocks on stdin (a parent that keeps the pipe open): leave it to the exit.
        out.flush()
        os._exit(status)
    return status


if __name__ == "__main__":
    sys.exit(main())
