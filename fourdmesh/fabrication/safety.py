"""The safety check run before anything is sent, and opening G-code files.

Words and modal state come from the one G-code machine (:mod:`fourdmesh.fabrication.machine`; its
:func:`parse_line`, :func:`strip_comment` and :class:`Command` are re-exported here), so the
scan follows G20/G21, G91, M83, G92 and partial G28 exactly as the estimator and the job do.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import IO, Iterable, Iterator

import numpy as np

from ..errors import GcodeError
from .machine import (  # noqa: F401
    MOVE_CODES, Command, Machine, parse_line, read_program, strip_comment, strip_line_number,
)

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

    @property
    def kind(self) -> str:
        """``volume``, ``hotend``, ``bed`` or ``number``: what sort of problem this is."""
        if "build volume" in self.problem:
            return "volume"
        if self.problem.startswith(("hotend", "bed")):
            return self.problem.split()[0]
        return "number"


_KIND_WORDS = {"volume": ("move outside the build volume", "moves outside the build volume"),
               "hotend": ("hotend temperature over the limit", "hotend temperatures over the limit"),
               "bed": ("bed temperature over the limit", "bed temperatures over the limit"),
               "number": ("move without a valid number", "moves without a valid number")}


def safety_warnings(lines: Iterable[str], profile) -> list[str]:
    """One line per kind of problem the pre-send scan finds in ``lines`` (a file's text),
    with how many and the first: what ``print`` would refuse, for commands that only read."""
    first: dict[str, Violation] = {}
    count: dict[str, int] = {}
    for v in scan_safety(lines, limits_from_profile(profile), max_violations=math.inf):
        first.setdefault(v.kind, v)
        count[v.kind] = count.get(v.kind, 0) + 1
    out = []
    for kind, (one, many) in _KIND_WORDS.items():
        if kind in count:
            n = count[kind]
            out.append(f"{n} {one if n == 1 else many} for '{profile.name}', the first at {first[kind]}; "
                       f"fourdmesh print would refuse this file")
    return out


def limits_from_profile(profile) -> SafetyLimits:
    v = profile.build_volume
    t = profile.temperatures
    return SafetyLimits(v.x_mm, v.y_mm, v.z_mm, t.hotend_max_c, t.bed_max_c)


def scan_safety(lines: Iterable[str], limits: SafetyLimits, *, max_violations: int = 20) -> Iterator[Violation]:
    """Follow the nozzle through the file; yield moves that leave the build volume and
    temperatures above the profile's hard limits.

    The position is the :class:`~fourdmesh.fabrication.machine.Machine`'s, in machine coordinates (after
    G92 offsets, in mm after G20). It starts unknown: a relative move before any absolute
    position or home is not checked against the volume, but its target is as soon as the
    axis is known. Arcs are checked at their end points.
    """
    machine = Machine(known=False)
    bounds = {"X": limits.x_mm, "Y": limits.y_mm, "Z": limits.z_mm}
    tol = limits.tolerance_mm
    found = 0
    for chunk in read_program(lines):
        # Moves the tokeniser left to the parser and modal commands cut the plain moves into
        # runs; temperatures are checked in place; anything else cannot leave the volume.
        cutting, problems = [], []
        for i, cmd in chunk.commands:
            if not cmd.code and cmd.text[:1] in ("N", "n"):  # a host log's "N5 M104 S999*7": its command
                numbered = parse_line(strip_line_number(cmd.text))
                if numbered is not None and numbered.text[:1] not in ("N", "n"):
                    cmd = numbered
            code = cmd.code
            if code in _TEMPERATURES:
                problem = _command_violation(machine, cmd, limits, bounds)
                if problem:
                    problems.append((i, cmd.text, problem))
            elif code in _MOVES_AND_MODES or not code:
                if code != "G92" or any(a in cmd.params for a in "XYZ"):  # G92 E: not a volume axis
                    cutting.append((i, cmd))
        start = 0
        for i, cmd in cutting + [(chunk.n_lines, None)]:
            plain = np.flatnonzero(chunk.code[start:i] >= 0) + start
            if len(plain):
                problems.extend((no, chunk.text(no), problem)
                                for no, problem in _run_violations(machine, chunk, plain, bounds, tol))
            if cmd is not None:
                problem = _command_violation(machine, cmd, limits, bounds)
                if problem:
                    problems.append((i, cmd.text, problem))
            start = i + 1
        for no, text, problem in sorted(problems, key=lambda p: p[0]):
            yield Violation(chunk.first + no + 1, text, problem)
            found += 1
            if found >= max_violations:
                return


_TEMPERATURES = ("M104", "M109", "M140", "M190")
_MOVES_AND_MODES = (*MOVE_CODES, "G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28")


def _out_of_bounds(axis: str, machine_mm: float, offset: float, bound: float, tol: float) -> str | None:
    if machine_mm < -tol or machine_mm > bound + tol:
        return f"move to {axis}{machine_mm - offset:g} leaves the build volume (0..{bound:g} mm)"
    return None


def _run_violations(machine: Machine, chunk, lines: np.ndarray, bounds: dict, tol: float):
    """(chunk line, problem) for the plain moves of ``lines``, in order."""
    offsets = dict(machine.offset)
    run = machine.run(chunk.words[lines])
    hits = []
    for col, axis in enumerate("XYZ"):
        known = run.known[axis]
        at = run.after[axis] + offsets[axis]
        out = known & ~np.isnan(chunk.words[lines, col]) & ((at < -tol) | (at > bounds[axis] + tol))
        for k in np.flatnonzero(out).tolist():
            hits.append((k, "XYZ".index(axis), _out_of_bounds(axis, float(at[k]), offsets[axis], bounds[axis], tol)))
    seen = set()
    for k, _, problem in sorted(hits):
        if k not in seen:  # one problem a line, the first axis's
            seen.add(k)
            yield int(lines[k]), problem


def _command_violation(machine: Machine, cmd: Command, limits: SafetyLimits, bounds: dict) -> str | None:
    code, p = cmd.code, cmd.params
    if code in MOVE_CODES or code == "":
        for axis in ("X", "Y", "Z"):
            value = p.get(axis)
            if value is not None and (math.isnan(value) or math.isinf(value)):
                return f"{axis} has no valid number"
        machine.move(p)
        for axis in ("X", "Y", "Z"):
            at = machine.machine_mm(axis)
            if axis in p and at is not None:
                problem = _out_of_bounds(axis, at, machine.offset[axis], bounds[axis], limits.tolerance_mm)
                if problem:
                    return problem
    elif machine.apply(code, p):
        pass
    elif code in ("M104", "M109"):
        temp = p.get("S", p.get("R"))
        if temp is not None and (math.isnan(temp) or temp > limits.hotend_max_c):
            return f"hotend temperature {temp:g} C is above the profile's limit {limits.hotend_max_c:g} C"
    elif code in ("M140", "M190"):
        temp = p.get("S", p.get("R"))
        if temp is not None and (math.isnan(temp) or temp > limits.bed_max_c):
            return f"bed temperature {temp:g} C is above the profile's limit {limits.bed_max_c:g} C"
    return None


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
