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
from .machine import MODAL_CODES, MODAL_KEYS, MOVE_CODES, ChunkRun, Machine, ModalEvents
from .tokens import (FREE_TEXT, COLUMNS, KEY_BASE, LETTERS, Command, code_key, key_in, parse_line, read_program,
                     strip_line_number)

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
    tally = SafetyTally(profile)
    for chunk in scan_chunks(lines):
        tally.chunk(chunk)
    return tally.warnings()


class SafetyTally:
    """:func:`safety_warnings` a chunk at a time (chunks of :func:`scan_chunks`, in order), for a
    reader that has the chunks anyway (``fourdmesh estimate`` tokenises the file once for both)."""

    def __init__(self, profile):
        self.profile, self.limits = profile, limits_from_profile(profile)
        self.machine = Machine(known=False)
        self.first: dict[str, Violation] = {}
        self.count: dict[str, int] = {}

    def chunk(self, chunk, shared: ChunkRun | None = None) -> None:
        """Follow one chunk. ``shared``: an estimator's run over it (``EstimateStream.chunk(chunk,
        share=True)``, called first), whose positions the scan takes as its own when it follows
        the same moves from the same state; else (after a bare "I5 X10", which the estimator
        skips) the scan runs its own machine."""
        limits = self.limits
        problems, hits = _chunk_violations(self.machine, chunk, limits, (limits.x_mm, limits.y_mm, limits.z_mm),
                                           shared)
        first, count = self.first, self.count
        for no, text, problem in problems:
            v = Violation(chunk.first + no + 1, quoted(text), problem)
            first.setdefault(v.kind, v)
            count[v.kind] = count.get(v.kind, 0) + 1
        if len(hits.line):  # counted without a message each (a file may have 100,000s)
            if "volume" not in first:
                first["volume"] = Violation(chunk.first + int(hits.line[0]) + 1, quoted(hits.text(0)), hits.problem(0))
            count["volume"] = count.get("volume", 0) + len(hits.line)

    def warnings(self) -> list[str]:
        out = []
        for kind, (one, many) in _KIND_WORDS.items():
            if kind in self.count:
                n = self.count[kind]
                out.append(f"{n} {one if n == 1 else many} for '{self.profile.name}', the first at {self.first[kind]}; "
                           f"fourdmesh print would refuse this file")
        return out


def scan_chunks(lines: Iterable[str]):
    """The program's :class:`~fourdmesh.fabrication.tokens.Chunk` s as the scan reads them: as the
    printer runs the lines (a host log's "N5 G1 X1*71" is G1 X1, a bare "X10 Y5" a G1), so that
    the tokeniser's arrays hold nearly every line, and free text (M117 ...) not parsed."""
    return read_program(lines, _SCANNED_KEYS, as_run=True)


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
    found, machine, bounds = 0, Machine(known=False), (limits.x_mm, limits.y_mm, limits.z_mm)
    for chunk in scan_chunks(lines):
        problems, hits = _chunk_violations(machine, chunk, limits, bounds)
        k, lines_hit = 0, hits.line.tolist()
        for no, text, problem in problems + [(math.inf, "", "")]:  # the two lists merged in line order
            while k < len(lines_hit) and lines_hit[k] < no:
                yield Violation(chunk.first + lines_hit[k] + 1, quoted(hits.text(k)), hits.problem(k))
                k, found = k + 1, found + 1
                if found >= max_violations:
                    return
            if no == math.inf:
                break
            yield Violation(chunk.first + no + 1, quoted(text), problem)
            found += 1
            if found >= max_violations:
                return


def _chunk_violations(machine: Machine, chunk, limits: SafetyLimits, bounds: tuple, shared: ChunkRun | None = None):
    """The command problems as (chunk line, text, problem), in line order, and the moves' :class:`_Hits`:
    the moves and modal commands through one :meth:`Machine.program` (or ``shared``'s), the bounds as
    arrays; Python only for commands that may be a problem (temperatures, unfollowed codes) and hits."""
    t = chunk.table
    key, has, values = t.key, t.has, t.values
    problems = []

    def table_text(j):
        return chunk.data[t.span[j, 0]:t.span[j, 1]].decode("latin-1").strip()

    tmove = (key >= _K_MOVES[0]) & (key <= _K_MOVES[1])
    tmode = key_in(key, MODAL_KEYS)
    ttemp = key_in(key, _TEMP_KEYS)
    xyz = has[:, :3].any(axis=1)
    gm = ((key // KEY_BASE) == _G_COL) | ((key // KEY_BASE) == _M_COL)
    tother = gm & ~tmove & ~tmode & ~ttemp & ~key_in(key, _QUIET_KEYS) & (xyz | key_in(key, _SHIFT_KEYS))
    for j in np.flatnonzero(_maybe_too_hot(key, values, has, ttemp, xyz, limits) | tother).tolist():
        cmd = Command(t.name(j), t.params(j), table_text(j))
        problem = (_temperature_violation(cmd, limits) if ttemp[j] else None) or _unfollowed(cmd)
        if problem:
            problems.append((int(t.line[j]), cmd.text, problem))
    parsed_moves, parsed_events = [], []
    for i, cmd in chunk.parsed:
        if not cmd.code and cmd.text[:1] in ("N", "n"):  # "N5.5 M104 S999": its command
            numbered = parse_line(strip_line_number(cmd.text))
            if numbered is not None and numbered.text[:1] not in ("N", "n"):
                cmd = numbered
        code, p, problem = cmd.code, cmd.params, None
        if code in _TEMPERATURES:
            problem = _temperature_violation(cmd, limits) or _unfollowed(cmd)
        elif code in MOVE_CODES or not code:
            parsed_moves.append((i, cmd))
        elif code in MODAL_CODES:
            parsed_events.append((i, code, p))
        elif code in _SHIFTS or "X" in p or "Y" in p or "Z" in p:  # else nothing to refuse (M117 text)
            problem = _unfollowed(cmd)
        if problem:
            problems.append((i, cmd.text, problem))
    # The moves: the tokeniser's plain lines, the table's (words it does not read: "G1 X1 S0",
    # "G2 ... P2", a word without a number) and the parser's (a bare "I5", "G1X5"). A word there
    # but not a number is refused, and the move not followed.
    rows = np.flatnonzero(tmove)
    m_line, m_words, m_code, m_turns = [t.line[rows]], [values[rows, :len(COLUMNS)]], [key[rows] - _K_MOVES[0]], \
        [values[rows, _P_COL]]
    m_bad = [has[rows, :3] & ~np.isfinite(values[rows, :3])]
    if parsed_moves:
        m_line.append(np.array([i for i, _ in parsed_moves], np.int64))
        m_words.append(np.array([[c.params.get(w, math.nan) for w in COLUMNS] for _, c in parsed_moves]))
        m_code.append(np.array([MOVE_CODES.index(c.code) if c.code else 1 for _, c in parsed_moves], np.int64))
        m_turns.append(np.array([c.params.get("P", 0.0) for _, c in parsed_moves]))
        present = np.array([[w in c.params for w in "XYZ"] for _, c in parsed_moves], bool)
        m_bad.append(present & ~np.isfinite(m_words[-1][:, :3]))
    parsed_text = {i: c.text for i, c in parsed_moves}

    def text(i):  # of a move, for a message
        j = int(np.searchsorted(t.line, i))
        found = j < len(t) and t.line[j] == i and tmove[j] and table_text(j)
        return found or parsed_text.get(i) or chunk.text(i)

    shared_words = _shared_words(machine, chunk, shared, m_line, m_bad)
    if shared_words is not None:
        # The same moves from the same state: the estimator's run is this one's.
        line, words, run = shared.lines, shared_words, shared.run
        code = chunk.code[line]
        turns = np.zeros(len(line))
        turns[np.searchsorted(line, m_line[0])] = m_turns[0]
        if len(m_line) > 1:  # the parser's moves; those refused are not followed
            followed = ~m_bad[1].any(axis=1)
            turns[np.searchsorted(line, m_line[1][followed])] = m_turns[1][followed]
            _bad_numbers(problems, m_line[1], m_bad[1], text)
        machine.take_state(shared.machine)
    else:
        line, words, code, turns, run = _own_run(machine, chunk, t, parsed_events, m_line, m_words, m_code,
                                                 m_turns, m_bad, problems, text)
    turns = np.where(np.isfinite(turns), turns, 0.0)
    problems.sort(key=lambda p: p[0])
    return problems, _Hits(run, line, words, code, turns, bounds, limits.tolerance_mm, text)


def _shared_words(machine: Machine, chunk, shared: ChunkRun | None, m_line, m_bad):
    """The words of ``shared``'s moves if they are the moves the scan follows, from where its
    ``machine`` stands; else None. The estimator took the plain lines, the table's moves (it
    refuses a file where one has a word without a number) and the parser's but the bare lines
    it skips ("I5 X10", "X5 E"): the scan's are the same when each of the parser's it follows
    is one the estimator took (a plain line's numbers have at most 15 digits: none is refused)."""
    if shared is None or m_bad[0].any() or machine.xyz_state() != shared.start:
        return None
    if len(m_line) > 1 and ((chunk.code[m_line[1]] >= 0) == m_bad[1].any(axis=1)).any():
        return None
    return shared.words


def _bad_numbers(problems: list, line, bad, text) -> None:
    """A problem for each move with an X/Y/Z word that is not a number."""
    for k in np.flatnonzero(bad[:, 0] | bad[:, 1] | bad[:, 2]).tolist():
        i = int(line[k])
        problems.append((i, text(i), f"{'XYZ'[int(np.argmax(bad[k]))]} has no valid number"))


def _own_run(machine: Machine, chunk, t, parsed_events, m_line, m_words, m_code, m_turns, m_bad, problems, text):
    """The chunk's moves (line, words, code, turns) and their run through the scan's own machine:
    the plain lines' with the table's and the parser's (``m_*``), those refused for a word that is
    not a number left out (their problems into ``problems``)."""
    # Plain lines: not the table's or the parser's moves, which an estimator that read the chunk
    # first wrote into chunk.code and chunk.words too.
    plain = chunk.code >= 0
    for g in range(len(m_line)):
        plain[m_line[g]] = False
    plain = np.flatnonzero(plain)
    plain_words = chunk.words[plain]
    groups = [g for g in range(len(m_line)) if len(m_line[g])]
    m_line, m_words, m_code, m_turns, m_bad = ([a] + [b[g] for g in groups] for a, b in (
        (plain, m_line), (plain_words, m_words), (chunk.code[plain].astype(np.int64), m_code),
        (np.zeros(len(plain)), m_turns), (np.isinf(plain_words[:, :3]), m_bad)))  # a plain word: too long a number
    line, words, code, turns, bad = (np.concatenate(a) if len(a) > 1 else a[0]
                                     for a in (m_line, m_words, m_code, m_turns, m_bad))
    if len(m_line) > 1:
        order = np.argsort(line, kind="stable")
        line, words, code, turns, bad = line[order], words[order], code[order], turns[order], bad[order]
    _bad_numbers(problems, line, bad, text)
    wrong = bad[:, 0] | bad[:, 1] | bad[:, 2]
    if wrong.any():
        keep = ~wrong
        line, words, code, turns = line[keep], words[keep], code[keep], turns[keep]
    events = ModalEvents.merged(ModalEvents.from_table(t, t.line), ModalEvents.of(parsed_events))  # at: their lines
    events.at = np.searchsorted(line, events.at)
    return line, words, code, turns, machine.program(words, events, detail=True, axes="XYZ")


def _maybe_too_hot(key, values, has, temp, xyz, limits: SafetyLimits) -> np.ndarray:
    """The table's temperature rows :func:`_temperature_violation` or :func:`_unfollowed` may
    refuse: M104/M109/M140/M190 whose S (else R) is not a number or over the limit, or whose B
    is, or with X/Y/Z; every M303/G10/M568 (rare: the functions decide)."""
    heat = key_in(key, _HEAT_KEYS)
    bed = (key == _K_M140) | (key == _K_M190)
    s, r, b = (values[:, LETTERS.index(c)] for c in "SRB")
    has_s, has_r, has_b = (has[:, LETTERS.index(c)] for c in "SRB")
    target = np.where(has_s, s, r)
    limit = np.where(bed, limits.bed_max_c, limits.hotend_max_c)
    with np.errstate(invalid="ignore"):
        hot = (has_s | has_r) & (np.isnan(target) | (target > limit))
        hot |= ~bed & has_b & (b > limits.hotend_max_c)
    return (temp & ~heat) | (heat & (hot | xyz))


def _may_leave(arcs, run, words, bounds, tol) -> np.ndarray:
    """Which ``arcs`` may reach outside the volume: those whose whole circle's box is not inside it
    (I/J: the center and radius; R: a circle through the start of radius |R| or half the chord,
    the larger, lies within twice that of the start). Marlin's arc ends on that circle and then
    straight to the end point, which is checked as one; :func:`arc_box` then says where."""
    s = run.scale if np.ndim(run.scale) == 0 else run.scale[arcs]
    x0, y0 = run.before["X"][arcs] + run.offset["X"][arcs], run.before["Y"][arcs] + run.offset["Y"][arcs]
    i, j, r = (words[arcs, c] if np.ndim(s) == 0 and s == 1.0 else words[arcs, c] * s for c in (5, 6, 7))
    by_r = np.isfinite(r)
    if by_r.any():
        i, j = np.where(np.isfinite(i) & ~by_r, i, 0.0), np.where(np.isfinite(j) & ~by_r, j, 0.0)
        half = np.hypot(run.after["X"][arcs] - run.before["X"][arcs], run.after["Y"][arcs] - run.before["Y"][arcs]) / 2
        reach = np.where(by_r, 2 * np.maximum(np.abs(np.where(by_r, r, 0.0)), half), np.hypot(i, j))
    else:  # I/J only (a slicer's arc fitting)
        i, j = np.where(np.isfinite(i), i, 0.0), np.where(np.isfinite(j), j, 0.0)
        reach = np.hypot(i, j)
    reach = reach * (1 + 1e-9) + 1e-9
    cx, cy = x0 + i, y0 + j
    return ((cx - reach < -tol) | (cx + reach > bounds[0] + tol) | (cy - reach < -tol) | (cy + reach > bounds[1] + tol))


class _Hits:
    """A chunk's moves that leave the volume (their end point on an axis, else an arc's extent),
    as arrays: ``line`` their chunk lines in order; the message of the k-th made when asked."""

    def __init__(self, run, line, words, code, turns, bounds, tol, text):
        self.at = [run.after[a] + run.offset[a] for a in "XYZ"]  # machine coordinates, an axis at a time
        self.out = [(at < -tol) | (at > bound + tol) for at, bound in zip(self.at, bounds)]
        for c, a in enumerate("XYZ"):
            if self.out[c].any():  # most chunks have none: only then the known axes' words
                self.out[c] &= run.known[a] & ~np.isnan(words[:, c])
        self.run, self.bounds, self._text = run, bounds, text
        hit = self.out[0] | self.out[1] | self.out[2]
        self.arcs = np.flatnonzero((code >= 2) & run.known_before["X"] & run.known_before["Y"] & ~hit)
        self.arc_at = self.arc_out = None
        if len(self.arcs):
            self.arcs = self.arcs[_may_leave(self.arcs, run, words, bounds, tol)]
        if len(self.arcs):
            a = self.arcs
            scale = run.scale if np.ndim(run.scale) == 0 else run.scale[a][:, None]
            box = arc_box(run.before["X"][a], run.before["Y"][a], run.after["X"][a], run.after["Y"][a],
                          words[a, 5:8] * scale, code[a] == 2, turns[a])
            ox, oy = run.offset["X"][a], run.offset["Y"][a]
            self.arc_at = np.stack([box[0] + ox, box[1] + ox, box[2] + oy, box[3] + oy], axis=1)
            self.arc_out = np.stack([self.arc_at[:, 0] < -tol, self.arc_at[:, 1] > bounds[0] + tol,
                                     self.arc_at[:, 2] < -tol, self.arc_at[:, 3] > bounds[1] + tol], axis=1)
            hit[a] |= self.arc_out.any(axis=1)
        self.rows = np.flatnonzero(hit)
        self.line = line[self.rows]

    def text(self, k: int) -> str:
        return self._text(int(self.line[k]))

    def problem(self, k: int) -> str:
        row = int(self.rows[k])
        out = [bool(o[row]) for o in self.out]
        if any(out):
            c = out.index(True)
            axis, at, offset = "XYZ"[c], float(self.at[c][row]), float(self.run.offset["XYZ"[c]][row])
            return f"move to {axis}{at - offset:g} leaves the build volume (0..{self.bounds[c]:g} mm)"
        a = int(np.searchsorted(self.arcs, row))
        n = int(np.argmax(self.arc_out[a]))
        axis = "XXYY"[n]
        at, offset = float(self.arc_at[a, n]), float(self.run.offset[axis][row])
        return (f"arc reaches {axis}{at - offset:.6g} between its end points and leaves the build volume "
                f"(0..{self.bounds['XY'.index(axis)]:g} mm)")


_K_MOVES = (code_key("G0"), code_key("G3"))
_HEAT_KEYS = np.sort(np.array([code_key(c) for c in ("M104", "M109", "M140", "M190")], np.int64))
_K_M140, _K_M190 = code_key("M140"), code_key("M190")
# Every G/M/T code but those of free text (M117 X99 is a message): their lines are not parsed.
_SCANNED_KEYS = np.setdiff1d(np.concatenate([code_key(c) + np.arange(KEY_BASE) for c in ("G0", "M0", "T0")]),
                             [code_key(c) for c in FREE_TEXT])
_G_COL, _M_COL, _P_COL = code_key("G0") // KEY_BASE, code_key("M0") // KEY_BASE, LETTERS.index("P")
_TEMPERATURES = ("M104", "M109", "M140", "M190", "M303", "G10", "M568")
_MOVES_AND_MODES = (*MOVE_CODES, *MODAL_CODES)
# Codes whose X/Y/Z words set something other than where the nozzle goes (stepper flags, limits,
# currents), or whose probing the firmware keeps inside its own probe limits (G29).
_AXIS_SETTINGS = frozenset(("G29", "M17", "M18", "M84", "M122", "M201", "M203", "M205", "M350", "M351", "M425",
                            "M569", "M593", "M906", "M907", "M913", "M914"))
# Commands that change what a coordinate means, or move to where the scan cannot know, without X/Y/Z.
_SHIFTS = frozenset(("G18", "G19", "G55", "G56", "G57", "G58", "G59", "G59.1", "G59.2", "G59.3", "G61",
                     "G92.1", "G92.2", "G92.9", "M428"))
_TAU = 2 * math.pi
_TEMP_KEYS = np.sort(np.array([code_key(c) for c in _TEMPERATURES], np.int64))
_QUIET_KEYS = np.sort(np.array([code_key(c) for c in (*_MOVES_AND_MODES, *_AXIS_SETTINGS)], np.int64))
_SHIFT_KEYS = np.sort(np.array([k for k in (code_key(c) for c in ("G18", "G19", *_SHIFTS)) if k >= 0], np.int64))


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
