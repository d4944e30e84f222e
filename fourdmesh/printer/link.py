"""The serial port to a printer: open it, read its lines in a thread, write bytes, say hello.

A port is a device (``/dev/ttyUSB0``), any pyserial URL (``socket://host:port``,
``rfc2217://...``), or ``fake``: ``python -m fake_printer --pty`` started as a child process
(fourdmesh never imports fake_printer; it only runs it), whose first stdout line is the pty.

:class:`Link` knows bytes and lines, not jobs: every line the printer prints is typed by
:func:`~fourdmesh.printer.protocol.parse_reply` on the reader thread and handed to the
``on_line`` callback; a vanished port is reported once through ``on_closed``.
:func:`connect` opens a link and performs the Marlin greeting (boot banner after a DTR
reset, ``M110 N0``, ``M115`` capabilities).
"""

from __future__ import annotations

import os
import queue
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import serial

from ..errors import PrinterError
from . import protocol

LineCallback = Callable[[str, protocol.Reply], None]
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
        self._on_closed: ClosedCallback | None = None
        self._closing = False
        self._closed_reported = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name=f"link-reader {name}", daemon=True)
        self.bytes_written = 0

    # -- wiring ------------------------------------------------------------------------
    def start(self, on_line: LineCallback, on_closed: ClosedCallback) -> None:
        self._on_line, self._on_closed = on_line, on_closed
        self._reader.start()

    def set_handlers(self, on_line: LineCallback, on_closed: ClosedCallback) -> None:
        """Route lines elsewhere (the greeting hands the link over to a job)."""
        self._on_line, self._on_closed = on_line, on_closed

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
            while b"\n" in buffer:
                raw, buffer = buffer.split(b"\n", 1)
                text = raw.decode("ascii", "replace").strip("\r")
                if text.strip() and self._on_line is not None:
                    self._on_line(text, protocol.parse_reply(text))
            if len(buffer) > 4096:  # a device that never sends a newline is not a printer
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
        reason = getattr(exc, "strerror", None) or str(exc).split(":")[-1].strip() or type(exc).__name__
        raise PrinterError(f"{port}: cannot open the port ({reason})") from None
    return Link(ser, name, child)


# -- the greeting -----------------------------------------------------------------------


@dataclass
class PrinterInfo:
    """What the printer told us while connecting."""

    firmware_name: str = ""
    firmware_fields: dict[str, str] = field(default_factory=dict)
    capabilities: dict[str, bool] = field(default_factory=dict)
    banner: list[str] = field(default_factory=list)
    reset_seen: bool = False

    def has(self, capability: str) -> bool:
        return self.capabilities.get(capability, False)


class _Collector:
    """Queue the link's lines while connecting (before a job takes them over)."""

    def __init__(self):
        self.lines: queue.Queue = queue.Queue()

    def on_line(self, text: str, reply: protocol.Reply) -> None:
        self.lines.put((text, reply))

    def on_closed(self, reason: str) -> None:
        self.lines.put((None, reason))

    def next(self, deadline: float):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        try:
            return self.lines.get(timeout=remaining)
        except queue.Empty:
            return None


def greet(link: Link, *, reset_on_open: bool, timeout_s: float, restart_numbering: bool = True) -> PrinterInfo:
    """Wait out a DTR reboot, then ``M110 N0`` and ``M115``; raises PrinterError if no printer answers.

    Numbering restarts at 0, so the first numbered line after this is ``N1``. A resume keeps
    the printer's numbering (``restart_numbering=False``) to ask it which line it has.
    """
    col = _Collector()
    link.start(col.on_line, col.on_closed)
    info = PrinterInfo()
    deadline = time.monotonic() + timeout_s
    if reset_on_open:
        _wait_boot(link, col, info, min(deadline, time.monotonic() + BOOT_WAIT_S))
    if not restart_numbering and not info.reset_seen:
        # A host that died mid-write may have left half a line in the printer: end it, and
        # let its refusal pass before asking anything.
        link.write(b"\n")
        _wait_boot(link, col, info, time.monotonic() + 0.3)
    if restart_numbering:
        _ask(link, col, info, protocol.plain("M110 N0"), deadline, timeout_s, probe_every_s=1.0)
    _ask(link, col, info, protocol.plain("M115"), deadline, timeout_s,
         probe_every_s=None if restart_numbering else 1.0)
    link.set_handlers(lambda *_: None, lambda *_: None)
    return info


def _wait_boot(link: Link, col: _Collector, info: PrinterInfo, until: float) -> None:
    quiet_after_start_s = 0.15
    while True:
        item = col.next(until)
        if item is None:
            return
        text, reply = item
        if text is None:
            raise PrinterError(f"{link.name}: the port closed while connecting ({reply})")
        info.banner.append(text)
        if isinstance(reply, protocol.Start):
            info.reset_seen = True
            until = time.monotonic() + quiet_after_start_s
        elif info.reset_seen:
            until = time.monotonic() + quiet_after_start_s


def _ask(link, col, info, data: bytes, deadline: float, timeout_s: float, probe_every_s) -> None:
    link.write(data)
    next_probe = time.monotonic() + probe_every_s if probe_every_s else None
    while True:
        wait_until = min(deadline, next_probe) if next_probe else deadline
        item = col.next(wait_until)
        if item is None:
            if time.monotonic() >= deadline:
                raise PrinterError(
                    f"{link.name}: no answer from a printer within {timeout_s:g} s "
                    f"(is it a printer, is it switched on, is the baud rate right?)"
                )
            link.write(data)  # the first probe may have been eaten by the bootloader
            next_probe = time.monotonic() + probe_every_s
            continue
        text, reply = item
        if text is None:
            raise PrinterError(f"{link.name}: the port closed while connecting ({reply})")
        if isinstance(reply, protocol.Ok):
            return
        if isinstance(reply, protocol.Start):
            link.write(data)  # a reboot ate what was sent before it
            info.reset_seen = True
        elif isinstance(reply, protocol.FirmwareInfo):
            info.firmware_name, info.firmware_fields = reply.name, reply.fields
        elif isinstance(reply, protocol.Capability):
            info.capabilities[reply.name] = reply.enabled
        elif isinstance(reply, protocol.PrinterErrorReply) and reply.halted:
            raise PrinterError(
                f"{link.name}: the printer is halted ({reply.message}); fix the cause, "
                f"reset it (M999 or power) and connect again"
            )
        else:
            info.banner.append(text)


def connect(port: str, profile, *, baud: int | None = None, fake_args: list[str] | str | None = None,
            restart_numbering: bool = True) -> tuple[Link, PrinterInfo]:
    """Open ``port`` and greet the printer with the profile's baud and timeouts."""
    conn = profile.connection
    link = open_link(port, baud or conn.baud, fake_args=fake_args)
    try:
        info = greet(link, reset_on_open=conn.reset_on_open or port == "fake", timeout_s=conn.connect_timeout_s,
                     restart_numbering=restart_numbering)
    except BaseException:
        link.close()
        raise
    return link, info


def ask_last_line(link: Link, timeout_s: float) -> int | None:
    """The printer's last accepted line number (Marlin's ``Last Line``), or None if it does not say.

    A line numbered far past anything sent is refused with ``Error:Line Number is not Last Line
    Number+1, Last Line: k``; the printer's numbering is left as it was.
    """
    col = _Collector()
    link.set_handlers(col.on_line, col.on_closed)
    try:
        link.write(f"N{2**31 - 9} M105\n".encode())
        deadline = time.monotonic() + timeout_s
        while True:
            item = col.next(deadline)
            if item is None or item[0] is None:
                return None
            reply = item[1]
            if isinstance(reply, protocol.PrinterErrorReply) and reply.last_line is not None:
                last = reply.last_line
                # Its "Resend" and "ok" follow; take them before a job starts counting.
                col.next(time.monotonic() + 0.3)
                col.next(time.monotonic() + 0.3)
                return last
    finally:
        link.set_handlers(lambda *_: None, lambda *_: None)
