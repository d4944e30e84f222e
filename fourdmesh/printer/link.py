"""The serial port to a printer: open it, read its lines in a thread, write bytes, say hello.

A port is a device (``/dev/ttyUSB0``), any pyserial URL (``socket://host:port``,
``rfc2217://...``), or ``fake``: ``python -m fake_printer --pty`` started as a child process
(fourdmesh never imports fake_printer; it only runs it), whose first stdout line is the pty.

:class:`Link` knows bytes and lines, not jobs nor Marlin: every line the printer prints is
typed by :func:`~fourdmesh.printer.protocol.parse_reply` on the reader thread and handed to the
``on_line`` callback; a vanished port is reported once through ``on_closed``. The greeting
(boot banner, ``M110``, ``M115``) is :mod:`~fourdmesh.printer.handshake`.
"""

from __future__ import annotations

import os
import errno
import queue
import re
import shlex
import subprocess
import sys
import threading
from typing import Callable

import serial

from ..errors import PrinterError
from . import protocol

LineCallback = Callable[[str, protocol.Reply], None]
LinesCallback = Callable[[list[tuple[str, protocol.Reply]]], None]
ClosedCallback = Callable[[str], None]

# A board that resets on open prints "start" within this long (Marlin boots in ~1-2 s).
BOOT_WAIT_S = 2.5


class Link:
    """One open port. Thread-safe ``write``; a daemon thread reads and types lines."""

    def __init__(self, port: serial.SerialBase, name: str, child: subprocess.Popen | None = None):
        self.name = name
        self._port = port
        self._child = child
        self._write_lock = threading.Lock()
        self._on_line: LineCallback | None = None
        self._on_lines: LinesCallback | None = None
        self._on_closed: ClosedCallback | None = None
        self._closing = False
        self._closed_reported = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name=f"link-reader {name}", daemon=True)
        self.bytes_written = 0

    # -- wiring ------------------------------------------------------------------------
    def start(self, on_line: LineCallback, on_closed: ClosedCallback) -> None:
        self._on_line, self._on_closed = on_line, on_closed
        self._reader.start()

    def set_handlers(self, on_line: LineCallback, on_closed: ClosedCallback, *,
                     on_lines: LinesCallback | None = None) -> None:
        """Route lines elsewhere (the greeting hands the link over to a job). ``on_lines``, when
        given, takes all the lines of one read at once (in order) instead of ``on_line``."""
        self._on_line, self._on_closed, self._on_lines = on_line, on_closed, on_lines

    @property
    def closed(self) -> bool:
        return self._closing or self._closed_reported.is_set()

    # -- I/O ---------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Write all of ``data``; a failed write reports the link closed and raises PrinterError."""
        with self._write_lock:
            try:
                self._port.write(data)
                self.bytes_written += len(data)
            except (serial.SerialException, OSError) as exc:
                self._report_closed(f"write failed ({exc})")
                # Same words as a disconnect seen by the reader: which side notices first is a race.
                raise PrinterError(f"{self.name}: the printer disconnected (write failed: {exc}); "
                                   f"check the cable and power, then resume from the journal") from None

    def _read_loop(self) -> None:
        buffer = b""
        parse = protocol.parse_reply
        while not self._closing:
            try:
                chunk = self._port.read(max(1, getattr(self._port, "in_waiting", 0) or 1))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial's reader racing close() on some backends.
                if not self._closing:
                    self._report_closed(f"read failed ({exc})")
                return
            if not chunk:
                if self._child is not None and self._child.poll() is not None:
                    self._report_closed(f"the simulated printer exited (status {self._child.returncode})")
                    return
                continue
            buffer += chunk
            if b"\n" not in chunk:
                if len(buffer) > 4096:  # a device that never sends a newline is not a printer
                    buffer = b""
                continue
            *raws, buffer = buffer.split(b"\n")
            replies = []
            for raw in raws:
                text = raw.decode("ascii", "replace").strip("\r")
                if text.strip():
                    replies.append((text, parse(text)))
            if not replies:
                continue
            on_lines, on_line = self._on_lines, self._on_line
            if on_lines is not None:
                on_lines(replies)
            elif on_line is not None:
                for text, reply in replies:
                    on_line(text, reply)
            if len(buffer) > 4096:
                buffer = b""

    def _report_closed(self, reason: str) -> None:
        if self._closed_reported.is_set():
            return
        self._closed_reported.set()
        if self._on_closed is not None and not self._closing:
            self._on_closed(reason)

    def close(self) -> None:
        """Close the port (and stop a fake printer this link started). Idempotent."""
        if self._closing:
            return
        self._closing = True
        try:
            self._port.close()
        except Exception:  # closing a port that already vanished
            pass
        if self._reader.is_alive() and threading.current_thread() is not self._reader:
            self._reader.join(timeout=1.0)
        if self._child is not None:
            _stop_child(self._child)


def _stop_child(child: subprocess.Popen) -> None:
    if child.poll() is None:
        child.terminate()
        try:
            child.wait(timeout=3)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait(timeout=3)
    for stream in (child.stdout, child.stderr):
        if stream is not None:
            stream.close()


def _start_fake(baud: int, fake_args: list[str]) -> tuple[str, subprocess.Popen]:
    cmd = [sys.executable, "-m", "fake_printer", "--pty", "--exit-with-parent"]
    if baud and "--baud" not in fake_args:
        cmd += ["--baud", str(baud)]
    cmd += fake_args
    try:
        # Its own session: a Ctrl-C at the terminal must pause the job, not kill the "printer".
        # Link.close() stops the child; --exit-with-parent stops it if this host is killed.
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True)
    except OSError as exc:
        raise PrinterError(f"fake: cannot start the simulated printer ({exc})") from None
    first = _readline_within(child, 10.0)
    if not first or not first.startswith("/"):
        _stop_child(child)
        detail = (child.stderr.read() if child.stderr else "").strip().splitlines()
        why = detail[-1] if detail else f"it printed {first!r}"
        raise PrinterError(f"fake: the simulated printer did not start ({why}); is fake_printer installed?")
    return first, child


def _readline_within(child: subprocess.Popen, timeout_s: float) -> str:
    box: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: box.put(child.stdout.readline()), daemon=True).start()
    try:
        return box.get(timeout=timeout_s).strip()
    except queue.Empty:
        return ""


def open_link(port: str, baud: int, *, fake_args: list[str] | str | None = None) -> Link:
    """Open ``port`` (device, pyserial URL or ``fake``) at ``baud``; raises PrinterError."""
    if isinstance(fake_args, str):
        fake_args = shlex.split(fake_args)
    child = None
    name = port
    if port == "fake":
        port, child = _start_fake(baud, list(fake_args or []))
        name = f"fake ({port})"
    elif "://" not in port and not os.path.exists(port):
        raise PrinterError(f"{port}: no such port (see 'fourdmesh ports' for the ones present)")
    try:
        ser = serial.serial_for_url(port, baudrate=baud, timeout=0.05, write_timeout=10)
    except (serial.SerialException, OSError, ValueError) as exc:
        if child is not None:
            _stop_child(child)
        raise PrinterError(f"{port}: cannot open the port: {os_error_words(exc)}") from None
    return Link(ser, name, child)


_ERRNO_IN_TEXT = re.compile(r"\[Errno (\d+)\]|\((\d+), '")
_ERRNO_HINTS = {
    errno.ENOTTY: "it is not a serial port",
    errno.EACCES: "add yourself to the port's group (often 'dialout') or check its permissions",
    errno.EBUSY: "another program (a slicer, OctoPrint, a terminal) holds it; close that first",
    errno.ENOENT: "see 'fourdmesh ports' for the ports present",
    errno.ENXIO: "the device is gone; check the cable",
    errno.EIO: "the device is gone; check the cable",
}


def os_error_words(exc: BaseException) -> str:
    """An OS error in words (pyserial wraps errno tuples in its message): what and what to do."""
    code = getattr(exc, "errno", None)
    if not isinstance(code, int):
        match = _ERRNO_IN_TEXT.search(str(exc))
        code = int(match.group(1) or match.group(2)) if match else None
    if code is None:
        return str(exc).strip() or type(exc).__name__
    words = os.strerror(code).lower()
    hint = _ERRNO_HINTS.get(code)
    return f"{words}; {hint}" if hint else words
