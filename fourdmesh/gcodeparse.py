"""Reading G-code: words of a line, and the safety check run before anything is sent.

Shared by the streamer (strip comments, refuse unsafe jobs), the estimator and the tests.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass
from typing import IO, Iterable, Iterator

from .errors import GcodeError

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)?")


def strip_comment(line: str) -> str:
    """The command part of a line: no ``;`` comment, no ``( )`` comment, no blanks."""
    if ";" in line:
        line = line.split(";", 1)[0]
    if "(" in line:
        line = re.sub(r"\([^)]*\)", "", line)
    return line.strip()


@dataclass(frozen=True)
class Command:
    """A parsed command: ``code`` like ``G1`` or ``M104``, ``params`` letter -> value."""

    code: str
    params: dict[str, float]
    text: str  # the command as it will be sent (comment stripped)

    def get(self, letter: str, default: float | None = None) -> float | None:
        return self.params.get(letter, default)


def parse_line(line: str) -> Command | None:
    """Parse one line; None for a blank or comment-only line.

    M117/M118 carry free text, so their parameters are not parsed.
    """
    text = strip_comment(line)
    if not text:
        return None
    m = re.match(r"([GMTgmt])\s*(\d+)(?:\.(\d+))?", text)
    if not m:
        # Words such as a bare "X10" (modal move) or "T0": keep the text, no code.
        return Command("", _params(text), text)
    code = m.group(1).upper() + str(int(m.group(2))) + (f".{m.group(3)}" if m.group(3) else "")
    rest = text[m.end():]
    if code in ("M117", "M118", "M23", "M28", "M30", "M32"):
        return Command(code, {}, text)
    return Command(code, _params(rest), text)


def _params(rest: str) -> dict[str, float]:
    params: dict[str, float] = {}
    for letter, value in _WORD.findall(rest):
        params[letter.upper()] = float(value) if value else math.nan
    return params


def _plain_move_params(line: str) -> dict[str, float] | None:
    """Words of a plain ``G0``/``G1`` line (the bulk of any print), without the regex
    parser; None when the line needs the full parser (comments, other codes, odd spacing).
    """
    if not line.startswith(("G1 ", "G0 ")) or ";" in line or "(" in line:
        return None
    params: dict[str, float] = {}
    try:
        for word in line.split()[1:]:
            params[word[0]] = float(word[1:])
    except (ValueError, IndexError):
        return None
    if not all(k.isupper() for k in params):
        return None
    return params


@dataclass
class SafetyLimits:
    x_mm: float
    y_mm: float
    z_mm: float
    hotend_max_c: float
    bed_max_c: float
    tolerance_mm: float = 1e-6


@dataclass(frozen=True)
class Violation:
    line_no: int  # 1-based line of the file
    text: str
    problem: str

    def __str__(self) -> str:
        return f"line {self.line_no}: {self.problem} ({self.text})"


def limits_from_profile(profile) -> SafetyLimits:
    v = profile.build_volume
    t = profile.temperatures
    return SafetyLimits(v.x_mm, v.y_mm, v.z_mm, t.hotend_max_c, t.bed_max_c)


def scan_safety(lines: Iterable[str], limits: SafetyLimits, *, max_violations: int = 20) -> Iterator[Violation]:
    """Follow the nozzle through the file; yield moves that leave the build volume and
    temperatures above the profile's hard limits.

    Tracks G90/G91, G92 and G28 (homing goes to 0 on the homed axes). Position starts
    unknown: a relative move before any absolute position or home is not checked
    against the volume, but its target is as soon as the axis is known.
    """
    pos: dict[str, float | None] = {"X": None, "Y": None, "Z": None}
    offset = {"X": 0.0, "Y": 0.0, "Z": 0.0}  # G92 shifts logical vs machine coordinates
    relative = False
    bounds = {"X": limits.x_mm, "Y": limits.y_mm, "Z": limits.z_mm}
    found = 0
    for no, line in enumerate(lines, 1):
        params = _plain_move_params(line)
        if params is not None:
            cmd, code = None, "G1"
        else:
            cmd = parse_line(line)
            if cmd is None:
                continue
            code, params = cmd.code, cmd.params
        problem = None
        if code in ("G0", "G1", "G2", "G3", ""):
            for axis in ("X", "Y", "Z"):
                value = params.get(axis)
                if value is None:
                    continue
                if math.isnan(value) or math.isinf(value):
                    problem = f"{axis} has no valid number"
                    break
                if relative:
                    if pos[axis] is None:
                        continue
                    pos[axis] = pos[axis] + value
                else:
                    pos[axis] = value + offset[axis]
                machine = pos[axis]
                if machine < -limits.tolerance_mm or machine > bounds[axis] + limits.tolerance_mm:
                    problem = (
                        f"move to {axis}{machine - offset[axis]:g} leaves the build volume "
                        f"(0..{bounds[axis]:g} mm)"
                    )
                    break
        elif code == "G90":
            relative = False
        elif code == "G91":
            relative = True
        elif code == "G28":
            axes = [a for a in ("X", "Y", "Z") if a in cmd.params] or ["X", "Y", "Z"]
            for axis in axes:
                pos[axis] = 0.0
                offset[axis] = 0.0
        elif code == "G92":
            for axis in ("X", "Y", "Z"):
                if axis in cmd.params and pos[axis] is not None:
                    offset[axis] = pos[axis] - cmd.params[axis]
        elif code in ("M104", "M109"):
            temp = cmd.params.get("S", cmd.params.get("R"))
            if temp is not None and (math.isnan(temp) or temp > limits.hotend_max_c):
                problem = f"hotend temperature {temp:g} C is above the profile's limit {limits.hotend_max_c:g} C"
        elif code in ("M140", "M190"):
            temp = cmd.params.get("S", cmd.params.get("R"))
            if temp is not None and (math.isnan(temp) or temp > limits.bed_max_c):
                problem = f"bed temperature {temp:g} C is above the profile's limit {limits.bed_max_c:g} C"
        if problem:
            yield Violation(no, cmd.text if cmd else strip_comment(line), problem)
            found += 1
            if found >= max_violations:
                return


@contextlib.contextmanager
def open_gcode_text(path) -> Iterator[IO[str]]:
    """Open a G-code file as text, refusing (GcodeError, one line) a missing file, a folder,
    a binary file, or text that is not UTF-8 -- also when the bad bytes come late in the file.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except FileNotFoundError:
        raise GcodeError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise GcodeError(f"{path}: is a folder, not a G-code file") from None
    except OSError as exc:
        raise GcodeError(f"{path}: cannot read ({exc.strerror})") from None
    if b"\0" in head:
        raise GcodeError(f"{path}: looks binary, not G-code text (a .bgcode or an image?)")
    try:
        with open(path, encoding="utf-8", errors="strict") as fh:
            yield fh
    except UnicodeDecodeError:
        raise GcodeError(f"{path}: not UTF-8/ASCII text; G-code is plain text") from None


def check_gcode_file(path, profile) -> None:
    """Refuse a G-code file that is unreadable, binary, or unsafe for ``profile``.

    Reads the file once, lazily; raises :class:`GcodeError` with the first problem.
    """
    limits = limits_from_profile(profile)
    with open_gcode_text(path) as fh:
        for violation in scan_safety(fh, limits, max_violations=1):
            raise GcodeError(
                f"{path}: {violation}; refusing to send it to '{profile.name}' "
                f"(fix the file or use --force if you know better)"
            )
