"""Saying hello to a Marlin-like firmware: wait out the DTR reboot, ``M110 N0``, ``M115``.

:func:`connect` opens a link (:func:`~fourdmesh.printer.link.open_link`) and greets. A
firmware that refuses an unnumbered line (it demands a checksum on every line) is told
apart by its refusal and greeted with numbered, checksummed lines instead; the job then
numbers its host commands too (``PrinterInfo.requires_checksum``). Errors the printer prints
while connecting are reported in its own words.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

from ..errors import PrinterError
from . import protocol
from .link import BOOT_WAIT_S, Link, open_link


@dataclass
class PrinterInfo:
    """What the printer told us while connecting."""

    firmware_name: str = ""
    firmware_fields: dict[str, str] = field(default_factory=dict)
    capabilities: dict[str, bool] = field(default_factory=dict)
    banner: list[str] = field(default_factory=list)
    reset_seen: bool = False
    requires_checksum: bool = False   # refused an unnumbered line: number everything
    line_no: int = 0                  # the printer's last line number after the greeting
    errors: list[str] = field(default_factory=list)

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


class _Refused(Exception):
    """The printer refused an unnumbered line (it wants a checksum on every line)."""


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
    try:
        if restart_numbering:
            _ask(link, col, info, protocol.plain("M110 N0"), deadline, timeout_s, probe_every_s=1.0)
        _ask(link, col, info, protocol.plain("M115"), deadline, timeout_s,
             probe_every_s=None if restart_numbering else 1.0)
    except _Refused:
        info.requires_checksum = True
        _drain_refusal(col, info)
        # "N0 M110 N0" is taken whatever number the printer expected; then N1 M115.
        _ask(link, col, info, protocol.frame(0, "M110 N0"), deadline, timeout_s, probe_every_s=1.0)
        _ask(link, col, info, protocol.frame(1, "M115"), deadline, timeout_s, probe_every_s=None)
        info.line_no = 1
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


def _drain_refusal(col: _Collector, info: PrinterInfo) -> None:
    """Let the rest of a refusal (its Resend and ok, if the firmware prints them) go by."""
    until = time.monotonic() + 0.3
    while (item := col.next(until)) is not None:
        if item[0] is None:
            return
        if isinstance(item[1], protocol.Ok):
            until = time.monotonic() + 0.1


def _ask(link, col, info, data: bytes, deadline: float, timeout_s: float, probe_every_s) -> None:
    link.write(data)
    numbered = data.startswith(b"N")
    next_probe = time.monotonic() + probe_every_s if probe_every_s else None
    while True:
        wait_until = min(deadline, next_probe) if next_probe else deadline
        item = col.next(wait_until)
        if item is None:
            if time.monotonic() >= deadline:
                said = f"; it said only {info.errors[-1]!r}" if info.errors else \
                    " (is it a printer, is it switched on, is the baud rate right?)"
                raise PrinterError(f"{link.name}: no answer from a printer within {timeout_s:g} s{said}")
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
        elif isinstance(reply, protocol.PrinterErrorReply):
            if reply.halted:
                raise PrinterError(
                    f"{link.name}: the printer is halted ({reply.message}); fix the cause, "
                    f"reset it (M999 or power) and connect again"
                )
            info.errors.append(f"Error:{reply.message}")
            low = reply.message.lower()
            if not numbered and (reply.is_line_error or "checksum" in low or "line number" in low):
                raise _Refused()
        elif isinstance(reply, protocol.Resend) and not numbered:
            raise _Refused()
        else:
            info.banner.append(text)


def connect(port: str, profile, *, baud: int | None = None, fake_args: list[str] | str | None = None,
            restart_numbering: bool = True, reset_on_open: bool | None = None) -> tuple[Link, PrinterInfo]:
    """Open ``port`` and greet the printer with the profile's baud and timeouts.

    ``reset_on_open`` (default: the profile's, always for ``fake``) waits out a DTR reboot."""
    conn = profile.connection
    if reset_on_open is None:
        reset_on_open = conn.reset_on_open or port == "fake"
    link = open_link(port, baud or conn.baud, fake_args=fake_args)
    try:
        info = greet(link, reset_on_open=reset_on_open, timeout_s=conn.connect_timeout_s,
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
        link.write(protocol.frame(2**31 - 9, "M105"))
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
