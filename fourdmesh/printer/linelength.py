"""Lines too long for the firmware's line buffer, found before a byte is sent.

Marlin keeps at most ``MAX_CMD_SIZE - 1`` (95) characters of a line, ``N<n>`` and ``*<checksum>``
included, and skips the rest: the checksum of a longer line is lost, the printer asks for it
again, and the host resends the same too-long line for ever (a long ``M117`` message is enough).
So such a line is refused up front, naming it, rather than hanging the print at it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GcodeError
from . import protocol
from .journal import clean_command, read_job_lines

# The numbering adds "N", the number and " " before the command, "*" and the checksum (0-255) after it.
_FRAMING_WITHOUT_NUMBER = 6  # at most: "N", " ", "*", three checksum digits


@dataclass(frozen=True)
class LongLine:
    file_line: int
    index: int          # the job line number it is sent as
    chars: int          # its length as sent, number and checksum included
    text: str


def framed_chars(line_no: int, command: str) -> int:
    """Length of ``N<line_no> <command>*<cs>`` without the newline: what the firmware buffers."""
    return len(protocol.frame(line_no, command)) - 1


def first_long_line(path, max_chars: int, *, start_index: int = 1) -> LongLine | None:
    """The first command of ``path`` longer than ``max_chars`` once numbered, or None.

    A command that could not reach the limit even as the file's last possible line number
    (``start_index`` + its line count) is never looked at, so a file with no long commands costs
    one pass of numpy over its bytes; only when one could be too long is the file read command by
    command to learn the number it is sent as."""
    suspects, n_lines = _raw_lines_longer_than(path, max_chars - _FRAMING_WITHOUT_NUMBER - 20)
    number_digits = len(str(start_index + n_lines))
    shortest_suspect = max_chars - _FRAMING_WITHOUT_NUMBER - number_digits
    if not any(len(clean_command(raw)) > shortest_suspect for raw in suspects):
        return None   # no long commands (comments are not sent)
    for line in read_job_lines(path, start_index=start_index):
        if len(line.text) > shortest_suspect:
            chars = framed_chars(line.index, line.text)
            if chars > max_chars:
                return LongLine(line.file_line, line.index, chars, line.text)
    return None


def check_line_lengths(path, max_chars: int, *, start_index: int = 1) -> None:
    """Refuse (one line, GcodeError) a file with a line the firmware cannot read whole."""
    long = first_long_line(path, max_chars, start_index=start_index)
    if long is None:
        return
    head = long.text if len(long.text) <= 40 else long.text[:37] + "..."
    raise GcodeError(
        f"{path}:{long.file_line}: this line is {long.chars} characters as sent (with N{long.index} and its "
        f"checksum), longer than the {max_chars} the firmware reads ({head}), so it would be resent for ever: "
        f"shorten it (a long M117 message?) or, if the firmware's MAX_CMD_SIZE is larger, raise "
        f"connection.max_line_chars in the profile; nothing was sent")


def _raw_lines_longer_than(path, limit: int, block_bytes: int = 1 << 22) -> tuple[list[str], int]:
    """The raw text of every line (CR, LF or CR LF ended) over ``limit`` bytes, and how many
    line ends the file has (at least its lines: a CR LF counts twice)."""
    found: list[str] = []
    n_ends = 0
    tail = b""
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(block_bytes), b""):
            data = tail + block
            arr = np.frombuffer(data, dtype=np.uint8)
            ends = np.flatnonzero((arr == 10) | (arr == 13))
            n_ends += len(ends)
            starts = np.concatenate(([0], ends + 1))
            lengths = ends - starts[:-1]
            for k in np.flatnonzero(lengths > limit):
                found.append(data[starts[k]:ends[k]].decode("utf-8", "replace"))
            tail = data[starts[-1]:]
            if len(tail) > 1 << 24:   # one line of 16 MB: no G-code; keep the memory bounded
                found.append(tail[:limit + 1].decode("utf-8", "replace"))
                tail = b""
    if len(tail) > limit:
        found.append(tail.decode("utf-8", "replace"))
    return found, n_ends + 1
