"""Marlin's serial line input: the emergency parser, line assembly and the N/checksum rules.

A mixin of :class:`fake_printer.firmware.Firmware` (Marlin 2.1 queue.cpp, gcode.cpp,
emergency_parser.cpp): a byte taken from the RX buffer is assembled into a line (comments
dropped, long lines truncated); a numbered line is checked, number before checksum, and any
error empties the RX buffer and asks for a resend. The emergency parser sees every byte.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

MAX_CMD_SIZE = 96  # Marlin's line buffer; the rest of a longer line is skipped
_INT_RE = re.compile(rb"\s*([+-]?\d+)")
_N_PREFIX_RE = re.compile(r"N[+-]?\d*\s*")
_EMERGENCY_RE = re.compile(rb"^[ ]*(?:N[0-9 -]*)?M(108|112|410)(?![0-9])")

ERR_LINE_NO = "Line Number is not Last Line Number+1, Last Line: "
ERR_CHECKSUM = "checksum mismatch, Last Line: "
ERR_NO_CHECKSUM = "No Checksum with line number, Last Line: "
ERR_NO_LINE_NUMBER = "No Line Number with checksum, Last Line: "
ERR_NEEDS_CHECKSUM = "Line Number and Checksum required, Last Line: "


def _strtol(data: bytes) -> int:
    """C strtol(): leading integer, 0 when there is none."""
    m = _INT_RE.match(data)
    return int(m.group(1)) if m else 0


def checksum(data: bytes) -> int:
    cs = 0
    for byte in data:
        cs ^= byte
    return cs


@dataclass
class Command:
    n: int | None  # line number, None for an unnumbered line
    text: str  # without N<n> and *<checksum>


class LinesMixin:
    def _emergency(self, byte: int, t: float) -> bool:
        """Marlin's EMERGENCY_PARSER runs in the RX interrupt on every byte, stored or not."""
        if byte not in (10, 13):
            if len(self._ep_line) < 24:
                self._ep_line.append(byte)
            return False
        m = _EMERGENCY_RE.match(bytes(self._ep_line)) if b"M" in self._ep_line else None
        self._ep_line.clear()
        if not m or self.state != "running":
            return False
        if m.group(1) == b"112":
            self._kill()
            return True
        if m.group(1) == b"108" and self.block is not None and self.block.kind == "heat":
            self.block.until = lambda _t, at=t: at
        if m.group(1) == b"410":
            self.planner.clear(t)
        return False

    def _assemble(self, byte: int, t: float) -> None:
        """process_stream_char(): comments dropped, long lines truncated."""
        if byte in (10, 13):
            line = bytes(self.line)
            self.line.clear()
            self._in_comment = self._line_overflow = False
            if line:
                self._line_complete(line, t)
            return
        if self._in_comment or self._line_overflow:
            return
        if byte == ord(";"):
            self._in_comment = True
            return
        self.line.append(byte)
        if len(self.line) >= MAX_CMD_SIZE - 1:
            self._line_overflow = True

    def _assemble_run(self, body: bytes) -> None:
        """`_assemble` of bytes with no line end among them, at once."""
        if self._in_comment or self._line_overflow:
            return
        semi = body.find(b";")
        part = body if semi < 0 else body[:semi]
        self.line += part[:MAX_CMD_SIZE - 1 - len(self.line)]
        if len(self.line) >= MAX_CMD_SIZE - 1:
            self._line_overflow = True
        elif semi >= 0:
            self._in_comment = True

    def _line_complete(self, line: bytes, t: float) -> None:
        line = line.lstrip(b" ")
        if not line:
            return
        self.stats.lines_received += 1
        number = None
        if line.startswith(b"N"):
            line = self._maybe_corrupt(line)
            number = self._check_numbered(line)
            if number is None:
                return
            if self._line_faults(number, t):
                return
        elif self.cfg.require_checksum:
            self.stats.unnumbered_refused += 1
            self._line_error(ERR_NEEDS_CHECKSUM)
            return
        self.queue.append(Command(number, _command_text(line)))

    def _check_numbered(self, line: bytes) -> int | None:
        """Marlin's N/checksum rules; None when the line is refused (or a silent duplicate)."""
        is_m110 = b"M110" in line
        npos = 0
        if is_m110:
            n2 = line.find(b"N", 4)
            npos = n2 if n2 >= 0 else 0
        number = _strtol(line[npos + 1 :])
        if number != self.last_n + 1 and not is_m110:
            if self.last_n - 1 <= number <= self.last_n:
                self.stats.duplicates_ignored += 1
                return None
            self.stats.line_number_errors += 1
            return self._line_error(ERR_LINE_NO)
        star = line.rfind(b"*")
        if star < 0:
            if self.cfg.lenient_checksum:
                self.stats.lenient_lines += 1
                self.last_n = number
                return number
            self.stats.missing_checksum_errors += 1
            return self._line_error(ERR_NO_CHECKSUM)
        if _strtol(line[star + 1 :]) != checksum(line[:star]):
            self.stats.checksum_errors += 1
            return self._line_error(ERR_CHECKSUM)
        if is_m110:
            self.last_n = number
            return number
        if self.cfg.resend_rate > 0 and self._rng["resend"].random() < self.cfg.resend_rate:
            self.stats.forced_resends += 1
            return self._line_error(ERR_CHECKSUM)
        if self.cfg.missing_lineno_rate > 0 and self._rng["lineno"].random() < self.cfg.missing_lineno_rate:
            # OctoPrint's virtual printer "missing_lineno": the error alone, no Resend, no ok.
            self.stats.missing_lineno_errors += 1
            self._out.append(f"Error:{ERR_NO_LINE_NUMBER}{self.last_n}")
            return None
        self.last_n = number
        return number

    def _line_error(self, message: str) -> None:
        self._out.append(f"Error:{message}{self.last_n}")
        self.stats.rx_flushed_on_error += len(self.rx)
        self.rx.clear()
        self.line.clear()
        self._out.append(f"Resend: {self.last_n + 1}")
        if not self.cfg.broken_resend:
            self._out.append(self._garble("ok"))
        self.stats.resends_requested += 1
        return None


def _command_text(line: bytes) -> str:
    """The command without its N<n> prefix and *<checksum> suffix (GCodeParser::parse)."""
    text = line.decode("latin-1")
    if text.startswith("N"):
        text = text[_N_PREFIX_RE.match(text).end() :]
    star = text.rfind("*")
    if star >= 0:
        text = text[:star]
    return text.strip()
