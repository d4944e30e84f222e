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
from .machine import MOVE_CODES, Machine
from .tokens import COLUMNS, Command, parse_line, read_program, strip_line_number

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
        """``volume``, ``hotend``, ``bed``, ``number`` or ``unchecked`` (a command the scan does
        not follow): what sort of problem this is."""
        if _NOT_FOLLOWED in self.problem:
            return "unchecked"
        if "build volume" in self.problem:
            return "volume"
        if self.problem.startswith(("hotend", "bed")):
            return self.problem.split()[0]
        return "number"


_KIND_WORDS = {"volume": ("move outside the build volume", "moves outside the build volume"),
               "hotend": ("hotend temperature over the limit", "hotend temperatures over the limit"),
               "bed": ("bed temperature over the limit", "bed temperatures over the limit"),
               "number": ("move without a valid number", "moves without a valid number"),
               "unchecked": ("command the scan cannot follow", "commands the scan cannot follow")}
_NOT_FOLLOWED = "the safety scan does not follow"
_QUOTE_CHARS = 80  # of a command quoted in a one-line message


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
    axis is known. Arcs (XY plane) are checked by their extent, as Marlin draws them
    (:func:`arc_box`). Heater targets: M104/M109/M140/M190, M303's autotune, G10/M568 (RepRap).
    A G/M command with X/Y/Z that the scan does not follow (G5, G53 G0, G6, G38, M206, M92, ...)
    and commands that shift coordinates (G55-G59, G92.1, G18/G19) are violations: the scan
    cannot tell where they put the nozzle.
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
                problem = _temperature_violation(cmd, limits) or _unfollowed(cmd)
                if problem:
                    problems.append((i, cmd.text, problem))
            elif code in _MOVES_AND_MODES or not code:
                if code != "G92" or any(a in cmd.params for a in "XYZ"):  # G92 E: not a volume axis
                    cutting.append((i, cmd))
            else:
                problem = _unfollowed(cmd)
                if problem:
                    problems.append((i, cmd.text, problem))
        start = 0
        for i, cmd in cutting + [(chunk.n_lines, None)]:
            plain = np.flatnonzero(chunk.code[start:i] >= 0) + start
            if len(plain) > _SHORT_RUN:
                problems.extend((no, chunk.text(no), problem)
                                for no, problem in _run_violations(machine, chunk, plain, bounds, tol))
            else:  # a few moves between commands: one by one (numpy's cost per call is more)
                for no in plain.tolist():
                    problem = _command_violation(machine, _row_command(chunk, no), limits, bounds)
                    if problem:
                        problems.append((no, chunk.text(no), problem))
            if cmd is not None:
                problem = _command_violation(machine, cmd, limits, bounds)
                if problem:
                    problems.append((i, cmd.text, problem))
            start = i + 1
        for no, text, problem in sorted(problems, key=lambda p: p[0]):
            yield Violation(chunk.first + no + 1, quoted(text), problem)
            found += 1
            if found >= max_violations:
                return


_SHORT_RUN = 16  # plain moves between two commands followed one by one rather than as arrays
_TEMPERATURES = ("M104", "M109", "M140", "M190", "M303", "G10", "M568")
_MOVES_AND_MODES = (*MOVE_CODES, "G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28")
# Codes whose X/Y/Z words set something other than where the nozzle goes (stepper flags, limits,
# currents), or whose probing the firmware keeps inside its own probe limits (G29).
_AXIS_SETTINGS = frozenset(("G29", "M17", "M18", "M84", "M122", "M201", "M203", "M205", "M350", "M351", "M425",
                            "M569", "M593", "M906", "M907", "M913", "M914"))
# Commands that change what a coordinate means, or move to where the scan cannot know, without X/Y/Z.
_SHIFTS = frozenset(("G18", "G19", "G55", "G56", "G57", "G58", "G59", "G59.1", "G59.2", "G59.3", "G61",
                     "G92.1", "G92.2", "G92.9", "M428"))
_TAU = 2 * math.pi


def quoted(text: str) -> str:
    """A command as a one-line message quotes it: at most 80 characters."""
    return text if len(text) <= _QUOTE_CHARS else text[:_QUOTE_CHARS - 3] + "..."


def _unfollowed(cmd: Command) -> str | None:
    """Why the scan refuses a G/M command it does not model but which may move the nozzle."""
    code = cmd.code
    if code[:1] not in ("G", "M") or code in _MOVES_AND_MODES or code in _AXIS_SETTINGS:
        return None
    if code in ("G18", "G19"):
        return f"{code} puts arcs in another plane and {_NOT_FOLLOWED} arcs outside XY (G17)"
    if code in _SHIFTS:
        return f"{code} changes coordinates or moves the nozzle in a way {_NOT_FOLLOWED}"
    axes = "/".join(a for a in "XYZ" if a in cmd.params)
    if axes:
        return f"{code} with {axes} may move the nozzle, and {_NOT_FOLLOWED} {code}"
    return None


def _temperature_violation(cmd: Command, limits: SafetyLimits) -> str | None:
    """A heater target above the profile's limits: M104/M109 S (or R) and B (AUTOTEMP's
    maximum), M140/M190 S (or R), M303 S (PID autotune heats to it; E-1 and below: the bed or
    chamber, held to the bed's limit), G10 and M568 S and R (RepRapFirmware's tool temperatures)."""
    code, p = cmd.code, cmd.params

    def given(letter):  # a word without a number sets nothing: the firmware keeps its default
        value = p.get(letter)
        return None if value is None or math.isnan(value) else value

    if code in ("M104", "M109", "M140", "M190"):
        bed = code in ("M140", "M190")
        checked = [p.get("S", p.get("R"))] + ([] if bed else [given("B")])  # "M104 S" (NaN) is refused
    else:
        e = given("E")
        bed = code == "M303" and e is not None and e < 0
        checked = [given("S")] + ([] if code == "M303" else [given("R")])
    limit = limits.bed_max_c if bed else limits.hotend_max_c
    for temp in checked:
        if temp is not None and (math.isnan(temp) or temp > limit):
            return f"{'bed' if bed else 'hotend'} temperature {temp:g} C is above the profile's limit {limit:g} C"
    return None


def _out_of_bounds(axis: str, machine_mm: float, offset: float, bound: float, tol: float) -> str | None:
    if machine_mm < -tol or machine_mm > bound + tol:
        return f"move to {axis}{machine_mm - offset:g} leaves the build volume (0..{bound:g} mm)"
    return None


def _run_violations(machine: Machine, chunk, lines: np.ndarray, bounds: dict, tol: float):
    """(chunk line, problem) for the plain moves of ``lines``, in order."""
    offsets = dict(machine.offset)
    start = (machine.pos["X"], machine.pos["Y"], machine.known["X"] and machine.known["Y"])
    scale = machine.scale
    words = chunk.words[lines]
    run = machine.run(words)
    hits = []
    for col, axis in enumerate("XYZ"):
        known = run.known[axis]
        at = run.after[axis] + offsets[axis]
        out = known & ~np.isnan(words[:, col]) & ((at < -tol) | (at > bounds[axis] + tol))
        for k in np.flatnonzero(out).tolist():
            hits.append((k, "XYZ".index(axis), _out_of_bounds(axis, float(at[k]), offsets[axis], bounds[axis], tol)))
    arcs = np.flatnonzero(chunk.code[lines] >= 2)
    if len(arcs):
        x0 = np.concatenate([[start[0]], run.after["X"][:-1]])[arcs]
        y0 = np.concatenate([[start[1]], run.after["Y"][:-1]])[arcs]
        known = (np.concatenate([[start[2]], (run.known["X"] & run.known["Y"])[:-1]]))[arcs]
        box = arc_box(x0, y0, run.after["X"][arcs], run.after["Y"][arcs], words[arcs, 5:8] * scale,
                      chunk.code[lines][arcs] == 2, np.zeros(len(arcs)))
        for k, problem in _arc_problems(box, known, offsets, bounds, tol):
            hits.append((int(arcs[k]), 3, problem))  # after an end point's problem on the same line
    seen = set()
    for k, _, problem in sorted(hits):
        if k not in seen:  # one problem a line, the first axis's
            seen.add(k)
            yield int(lines[k]), problem


def arc_box(x0, y0, x1, y1, ijr, clockwise, turns):
    """(x min, x max, y min, y max) of G2/G3 arcs from (x0, y0) to (x1, y1) (arrays, mm), as
    Marlin draws them: the center I J from the start, or R's (which wins when given, a negative
    R taking the long way round); on the circle through the start, its points at 0, 90, 180 and
    270 degrees that lie in the sweep and the point at the end's angle; and the end points. The
    same start and end (or P turns) make a full circle. An arc of no radius is Marlin's error,
    no arc: its end points alone."""
    i, j, r = (ijr[:, k] for k in range(3))
    by_r = np.isfinite(r)
    i, j, r = (np.where(np.isfinite(v), v, 0.0) for v in (i, j, r))
    hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
    half = np.hypot(hx, hy)
    with np.errstate(all="ignore"):  # R's center: on the chord's perpendicular bisector
        side = np.where(clockwise ^ (r < 0), -1.0, 1.0)
        h = np.sqrt(np.maximum((r - half) * (r + half), 0.0))
        k = np.where((half > 0) & (r != 0), side * h / np.where(half > 0, half, 1.0), 0.0)
    use_r = (half > 0) & (r != 0)
    ci = np.where(by_r, np.where(use_r, hx - hy * k, 0.0), i)
    cj = np.where(by_r, np.where(use_r, hy + hx * k, 0.0), j)
    cx, cy, radius = x0 + ci, y0 + cj, np.hypot(ci, cj)
    a0 = np.arctan2(-cj, -ci)
    a1 = np.arctan2(y1 - cy, x1 - cx)
    travel = np.where(clockwise, (a0 - a1) % _TAU, (a1 - a0) % _TAU)
    full = ((np.abs(x1 - x0) < 1e-3) & (np.abs(y1 - y0) < 1e-3)) | (turns >= 1)
    travel = np.where(full, _TAU, travel)
    # Marlin draws the arc at the start's radius and ends with a straight segment to the end (which
    # need not be on that circle): the circle's point at the end's angle is on the way.
    xs = [x0, x1, cx + radius * np.cos(a1)]
    ys = [y0, y1, cy + radius * np.sin(a1)]
    for n, (dx, dy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):  # the circle's extremes the sweep passes
        angle = n * math.pi / 2
        along = np.where(clockwise, (a0 - angle) % _TAU, (angle - a0) % _TAU)
        reached = (along <= travel + 1e-12) & (radius > 0)
        xs.append(np.where(reached, cx + dx * radius, x0))
        ys.append(np.where(reached, cy + dy * radius, y0))
    return np.minimum.reduce(xs), np.maximum.reduce(xs), np.minimum.reduce(ys), np.maximum.reduce(ys)


def _arc_problems(box, known, offsets: dict, bounds: dict, tol: float):
    """(arc, problem) for arcs whose extent (:func:`arc_box`, logical mm) leaves the volume."""
    for n, (axis, low) in enumerate((("X", True), ("X", False), ("Y", True), ("Y", False))):
        at = box[n] + offsets[axis]
        out = known & ((at < -tol) if low else (at > bounds[axis] + tol))
        for k in np.flatnonzero(out).tolist():
            yield k, (f"arc reaches {axis}{float(at[k]) - offsets[axis]:.6g} between its end points and leaves "
                      f"the build volume (0..{bounds[axis]:g} mm)")


def _row_command(chunk, i: int) -> Command:
    """Plain move ``i`` of a chunk as a command (its text is the chunk's, for messages)."""
    row = chunk.words[i].tolist()
    return Command(f"G{int(chunk.code[i])}", {c: v for c, v in zip(COLUMNS, row) if v == v}, "")


def _command_violation(machine: Machine, cmd: Command, limits: SafetyLimits, bounds: dict) -> str | None:
    code, p = cmd.code, cmd.params
    if code in MOVE_CODES or code == "":
        for axis in ("X", "Y", "Z"):
            value = p.get(axis)
            if value is not None and (math.isnan(value) or math.isinf(value)):
                return f"{axis} has no valid number"
        x0, y0 = machine.pos["X"], machine.pos["Y"]
        known = machine.known["X"] and machine.known["Y"]
        machine.move(p)
        for axis in ("X", "Y", "Z"):
            at = machine.machine_mm(axis)
            if axis in p and at is not None:
                problem = _out_of_bounds(axis, at, machine.offset[axis], bounds[axis], limits.tolerance_mm)
                if problem:
                    return problem
        if code in ("G2", "G3") and known:
            ijr = np.array([[p.get(w, math.nan) * machine.scale for w in "IJR"]])
            turns = p.get("P", 0.0)
            box = arc_box(np.array([x0]), np.array([y0]), np.array([machine.pos["X"]]), np.array([machine.pos["Y"]]),
                          ijr, np.array([code == "G2"]), np.array([turns if math.isfinite(turns) else 0.0]))
            for _, problem in _arc_problems(box, np.array([True]), machine.offset, bounds, limits.tolerance_mm):
                return problem
    elif machine.apply(code, p):
        pass
    return None


@contextlib.contextmanager
def open_gcode_text(path, *, binary: bool = False) -> Iterator[IO]:
    """Open a G-code file as text, refusing (GcodeError, one line) a missing file, a folder,
    a binary file, or text that is not UTF-8 -- also when the bad bytes come late in the file.

    ``binary``: the file's bytes, undecoded, for :func:`~fourdmesh.fabrication.tokens.read_program`
    (which checks them as it reads; its GcodeError has no path).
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
        with open(path, "rb") if binary else open(path, encoding="utf-8", errors="strict") as fh:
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
