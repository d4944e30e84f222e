"""The G-code machine: one tokeniser and one model of the modal state a program sets.

Everything that follows a program -- the pre-send safety scan (:mod:`fourdmesh.fabrication.safety`),
the estimator (:mod:`fourdmesh.fabrication.estimate`), the job's journal and resume
(:class:`fourdmesh.printer.journal.ModalState`) and the emitter's check of its start template
(:mod:`fourdmesh.fabrication.gcode`) -- reads words with :func:`parse_line` / :func:`read_program` and
keeps position and modes in a :class:`Machine`, the way Klipper's ``gcode_move`` owns the
modal state for the rest of the host. So G20 (inches), G91, M83, G92 and partial G28 mean
the same thing to all of them.

The modal state, as Marlin keeps it:

* G90/G91 absolute/relative XYZ -- and E, as Marlin's G90/G91 also set the extruder mode;
  M82/M83 the extruder alone;
* G20/G21 inches/millimetres: every linear word (XYZ, E, I/J/R and F) is scaled by 25.4, as
  Marlin's ``linear_unit_factor`` does;
* G92 sets the logical position; the machine position stays (the offset between them is
  kept, so the scan knows where the nozzle really is);
* G28 homes the named axes (all when none is named) to 0, clearing their offsets;
* F, the feedrate (mm/min), modal; Marlin ignores F that is not positive, and so does this.

Positions are logical millimetres. A :class:`Machine` made with ``known=False`` (the scan's)
does not assume where the nozzle starts: an axis becomes known on its first absolute move or
its homing; before that a relative move cannot be checked.

The words are read by the one tokeniser, :mod:`fourdmesh.fabrication.tokens`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .tokens import code_key, key_in

INCH_MM = 25.4
AXES = "XYZE"
MOVE_CODES = ("G0", "G1", "G2", "G3")


# -- the modal state ----------------------------------------------------------------------------


class Machine:
    """Position (logical mm), modes and feedrate, followed command by command or in runs."""

    def __init__(self, *, known: bool = True):
        self.pos = {a: 0.0 for a in AXES}  # logical position, mm
        self.offset = {a: 0.0 for a in "XYZ"}  # machine = logical + offset (G92 shifts them)
        self.known = {a: known for a in "XYZ"}  # whether the machine position is known
        self.absolute = True  # G90 / G91 (XYZ)
        self.absolute_e = True  # M82 / M83; Marlin boots in M82
        self.scale = 1.0  # mm per program unit: 25.4 after G20
        self.feed_mm_min: float | None = None

    def xyz_state(self) -> tuple:
        """What a run's X, Y and Z follow from besides its words and events."""
        return (self.pos["X"], self.pos["Y"], self.pos["Z"], *self.offset.values(), *self.known.values(),
                self.absolute, self.scale)

    def take_state(self, other: "Machine") -> None:
        """Become where ``other`` is: position, offsets, known-ness, modes and feedrate."""
        self.pos, self.offset, self.known = dict(other.pos), dict(other.offset), dict(other.known)
        self.absolute, self.absolute_e, self.scale = other.absolute, other.absolute_e, other.scale
        self.feed_mm_min = other.feed_mm_min

    @property
    def inches(self) -> bool:
        return self.scale != 1.0

    def machine_mm(self, axis: str) -> float | None:
        """Where the nozzle is on a linear axis in machine coordinates, None when unknown."""
        return self.pos[axis] + self.offset[axis] if self.known[axis] else None

    def apply(self, code: str, p: dict[str, float]) -> bool:
        """Follow a modal command; False when ``code`` is not one (moves included)."""
        if code == "G90":
            self.absolute = self.absolute_e = True
        elif code == "G91":
            self.absolute = self.absolute_e = False
        elif code == "M82":
            self.absolute_e = True
        elif code == "M83":
            self.absolute_e = False
        elif code == "G20":
            self.scale = INCH_MM
        elif code == "G21":
            self.scale = 1.0
        elif code == "G92":
            for axis in AXES:
                v = p.get(axis)
                if v is None or not math.isfinite(v):
                    continue
                v *= self.scale
                if axis != "E" and self.known[axis]:
                    self.offset[axis] += self.pos[axis] - v  # the nozzle does not move
                self.pos[axis] = v
        elif code == "G28":
            for axis in [a for a in "XYZ" if a in p] or ["X", "Y", "Z"]:
                self.pos[axis] = self.offset[axis] = 0.0
                self.known[axis] = True
        else:
            return False
        return True

    def move(self, p: dict[str, float]) -> tuple[float, float, float, float]:
        """Follow one G0-G3 (non-finite words are ignored); returns (dx, dy, dz, de) in mm."""
        f = p.get("F")
        if f is not None and f > 0 and math.isfinite(f):
            self.feed_mm_min = f * self.scale
        pos, s = self.pos, self.scale
        deltas = []
        for axis in AXES:
            v = p.get(axis)
            old = pos[axis]
            delta = 0.0
            if v is not None and math.isfinite(v):
                if not (self.absolute_e if axis == "E" else self.absolute):
                    pos[axis] = old + v * s
                    delta = v * s  # a relative move moves by its word (as Machine.run)
                else:
                    pos[axis] = v * s
                    delta = pos[axis] - old
                    if axis != "E":
                        self.known[axis] = True
            deltas.append(delta)
        return deltas[0], deltas[1], deltas[2], deltas[3]

    def run(self, words: np.ndarray) -> "Run":
        """Follow a run of moves given as word rows (:data:`COLUMNS`, NaN: no such word), in
        the modes in force (no modal command among them: :meth:`program`)."""
        run = Run({}, {}, None, {}, self.scale)
        for k, axis in enumerate(AXES):
            self._plain_axis(run, axis, words[:, k], self.absolute_e if axis == "E" else self.absolute, self.scale)
        self._follow_feed(run, words, self.scale)
        return run

    def _follow_feed(self, run: "Run", words: np.ndarray, scale) -> None:
        """The feedrate at each move (mm/min; Marlin ignores F that is not positive), into ``run``."""
        f = words[:, 4]
        f = np.where(f > 0, f * scale, np.nan)
        run.feed = _fill_forward(np.concatenate([[np.nan if self.feed_mm_min is None else self.feed_mm_min], f]))[1:]
        if len(words) and not math.isnan(run.feed[-1]):
            self.feed_mm_min = float(run.feed[-1])

    def _plain_axis(self, run: "Run", axis: str, words: np.ndarray, absolute: bool, s: float) -> None:
        """One axis of a run no event touches: the positions and deltas of its moves, into ``run``."""
        v = words * s if s != 1.0 else words
        start = self.pos[axis]
        if absolute:
            a = _fill_forward(np.concatenate([[start], v]))
            run.after[axis], run.delta[axis] = a[1:], np.diff(a)
        else:
            step = np.where(np.isnan(v), 0.0, v)
            a = np.cumsum(np.concatenate([[start], step]))
            run.after[axis], run.delta[axis] = a[1:], step
        if axis != "E":
            if self.known[axis]:  # known stays known (after the first home, always)
                run.known[axis] = np.ones(len(v), bool)
            else:
                run.known[axis] = np.logical_or.accumulate(~np.isnan(v)) if absolute else np.zeros(len(v), bool)
            if len(v):
                self.known[axis] = bool(run.known[axis][-1])
        self.pos[axis] = float(a[-1])

    def _axis_in_modes(self, run: "Run", axis: str, v: np.ndarray, absolute: np.ndarray, detail: bool) -> None:
        """An axis whose position no event sets, in modes that change (``absolute`` at each
        move; ``v`` its words in mm): :meth:`program`'s sums over the moves alone. The events'
        rows there add +0.0 to sums that are never -0.0, so the numbers are the same."""
        has = ~np.isnan(v)
        sets, relative = has & absolute, has & ~absolute
        n = len(v)
        set_val, add = np.empty(n + 1), np.empty(n + 1)
        set_val[0], add[0] = self.pos[axis], 0.0
        set_val[1:], add[1:] = np.where(sets, v, 0.0), np.where(relative, v, 0.0)
        last = np.arange(n + 1)
        last[1:][~sets] = 0
        np.maximum.accumulate(last, out=last)
        total = np.cumsum(add)
        pos = set_val[last] + (total - total[last])
        run.after[axis], before = pos[1:], pos[:-1]
        run.delta[axis] = np.where(relative, v, run.after[axis] - before)
        if axis != "E":
            known = np.concatenate([[self.known[axis]], sets])
            known = np.ones(n + 1, bool) if known[0] else np.logical_or.accumulate(known)
            run.known[axis] = known[1:]
            if detail:
                run.before[axis], run.known_before[axis] = before, known[:-1]
                run.offset[axis] = np.full(n, self.offset[axis])
            self.known[axis] = bool(known[-1])
        self.pos[axis] = float(pos[-1])

    def program(self, words: np.ndarray, events=(), *, detail: bool = False, axes: str = AXES) -> "Run":
        """:meth:`run` with modal commands among the moves: ``events`` are ``(p, code,
        params)`` -- G90, G91, M82, M83, G20, G21, G92 or G28 after the first ``p`` moves, in
        order -- or the same as :class:`ModalEvents` arrays, followed where they stand without
        cutting the run.

        Positions are sums from the last absolute position, so after relative moves they may
        differ from :meth:`move`'s one-by-one sums in the last bits; a relative move's delta
        is its word itself.

        ``detail``: also :attr:`Run.before`, :attr:`Run.known_before` and :attr:`Run.offset`
        for X/Y/Z (what the safety scan checks: machine = logical + the offset at that move).
        ``axes``: the axes followed when there are events ("XYZ": the scan, which never reads E;
        the others are then left as they were).
        """
        if not isinstance(events, ModalEvents):
            events = ModalEvents.of(events)
        if not len(events.at):
            if not detail:
                return self.run(words)
            start = {a: (self.pos[a], self.known[a], self.offset[a]) for a in "XYZ"}
            run = self.run(words)
            for a, (pos, known, offset) in start.items():
                _plain_detail(run, a, pos, known, offset)
            return run
        n, k = len(words), len(events.at)
        at, kind = events.at, events.kind
        # Modes after each event: each event sets some of them, the others carry on (row 0: before the run).
        modes = np.full((k + 1, 3), np.nan)  # absolute XYZ, absolute E, scale
        modes[0] = float(self.absolute), float(self.absolute_e), self.scale
        for c, sets in enumerate(_MODE_SETS):
            for code, value in sets.items():
                modes[1:, c][kind == MODAL_CODES.index(code)] = value
            modes[:, c] = _fill_forward(modes[:, c])
        seg = at_or_before(at, n)  # events before each move
        absolute, absolute_e, scale = (modes[seg, c] for c in range(3))
        # Rows: the moves, and each event after its p moves; event j at row p_j + j.
        rows = n + k
        ev_row = at + np.arange(k)
        is_move = np.ones(rows, bool)
        is_move[ev_row] = False
        move_row = np.flatnonzero(is_move)
        run = Run({}, {}, None, {}, scale)
        g92 = np.where(np.isfinite(events.g92) & (kind == MODAL_CODES.index("G92"))[:, None], events.g92, np.nan)
        homes = events.homes & (kind == MODAL_CODES.index("G28"))[:, None]
        g92 *= modes[1:, 2:3]
        ev_index = 1 + ev_row
        move_index = 1 + move_row
        row_numbers = np.arange(rows + 1)
        unit = float(modes[0, 2]) if (modes[:, 2] == modes[0, 2]).all() else scale  # mm per program unit
        for c, axis in enumerate(AXES):
            if axis not in axes:
                continue
            mode = modes[:, 1 if axis == "E" else 0]
            untouched = np.isnan(g92[:, c]).all() and (axis == "E" or not homes[:, c].any())
            if untouched and (mode == mode[0]).all() and (modes[:, 2] == modes[0, 2]).all():
                # No event touches this axis (a slicer's "G92 E0" leaves X, Y, Z alone).
                before = (self.pos[axis], self.known[axis], self.offset[axis]) if axis != "E" else None
                self._plain_axis(run, axis, words[:, c], bool(mode[0]), float(modes[0, 2]))
                if detail and before is not None:
                    _plain_detail(run, axis, *before)
                continue
            if axis == "E" and mode[0] == 1 and (mode == 1).all() and np.ndim(unit) == 0:
                # Absolute E reset by G92 (a slicer's every layer): each G92 a row of the run,
                # filled forward and dropped (no known position, no offset for E).
                sel = ~np.isnan(g92[:, c])
                cuts = at[sel]
                v = words[:, c] if unit == 1.0 else words[:, c] * unit
                a = _fill_forward(np.concatenate([[self.pos[axis]], np.insert(v, cuts, g92[sel, c])]))
                keep = np.ones(len(a) - 1, bool)
                keep[cuts + np.arange(len(cuts))] = False
                run.after[axis], run.delta[axis] = a[1:][keep], np.diff(a)[keep]
                self.pos[axis] = float(a[-1])
                continue
            v = words[:, c] if np.ndim(unit) == 0 and unit == 1.0 else words[:, c] * unit
            absolute_axis = (absolute_e if axis == "E" else absolute) > 0
            if untouched:  # only the modes change under it (Z among G90/G91 and G92 X Y)
                self._axis_in_modes(run, axis, v, absolute_axis, detail)
                continue
            has = ~np.isnan(v)
            is_set = np.zeros(rows + 1, bool)
            set_val = np.zeros(rows + 1)
            add = np.zeros(rows + 1)
            is_set[0], set_val[0] = True, self.pos[axis]
            sets = has & absolute_axis
            relative = has & ~absolute_axis
            is_set[move_index] = sets
            set_val[move_index] = np.where(sets, v, 0.0)
            add[move_index] = np.where(relative, v, 0.0)
            g92_set = ~np.isnan(g92[:, c])
            homed = homes[:, c] if axis != "E" else np.zeros(k, bool)
            is_set[ev_index] = g92_set | homed
            set_val[ev_index] = np.where(g92_set, g92[:, c], 0.0)
            last = np.where(is_set, row_numbers, 0)
            np.maximum.accumulate(last, out=last)
            total = np.cumsum(add)
            pos = set_val[last] + (total - total[last])
            after = pos[1:][move_row]
            # A relative move moves by its word (not by a difference of sums, which would depend
            # on where the run began).
            run.after[axis] = after
            before = pos[:-1][move_row]
            run.delta[axis] = np.where(relative, v, after - before)
            if axis != "E":
                # Known after an absolute move or a homing; G92 shifts the offset only where known.
                if self.known[axis]:
                    known_row = np.ones(rows + 1, bool)
                else:
                    known_row = np.zeros(rows + 1, bool)
                    known_row[move_index] = sets
                    known_row[ev_index] |= homed
                    known_row = np.logical_or.accumulate(known_row)
                run.known[axis] = known_row[1:][move_row]
                shift = np.where(g92_set & ~homed & known_row[ev_index - 1],
                                 pos[ev_index - 1] - set_val[ev_index], 0.0)
                last_home = np.flatnonzero(homed)
                if detail:
                    run.before[axis] = before
                    run.known_before[axis] = known_row[:-1][move_row]
                    run.offset[axis] = _offsets(self.offset[axis], shift, last_home)[seg]
                offset = 0.0 if len(last_home) else self.offset[axis]
                rest = shift[last_home[-1] + 1:] if len(last_home) else shift
                self.offset[axis] = float(np.cumsum(np.concatenate([[offset], rest]))[-1])  # in order, as += would
                self.known[axis] = bool(known_row[-1])
            self.pos[axis] = float(pos[-1])
        self.absolute, self.absolute_e = bool(modes[-1, 0]), bool(modes[-1, 1])
        self.scale = float(modes[-1, 2])
        self._follow_feed(run, words, scale)
        return run


MODAL_CODES = ("G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28")  # ModalEvents.kind indexes these
MODAL_KEYS = np.sort(np.array([code_key(c) for c in MODAL_CODES], np.int64))  # their code keys, sorted (key_in)
_MODAL_KIND = np.array([MODAL_CODES.index(c) for c in sorted(MODAL_CODES, key=code_key)], np.int64)  # of a sorted key
_MODE_SETS = ({"G90": 1.0, "G91": 0.0}, {"G90": 1.0, "G91": 0.0, "M82": 1.0, "M83": 0.0},
              {"G20": INCH_MM, "G21": 1.0})  # what each code sets: absolute XYZ, absolute E, scale


@dataclass
class ModalEvents:
    """Modal commands among a run's moves, as arrays (:meth:`Machine.program`): event ``j`` comes
    after the first ``at[j]`` moves; ``kind[j]`` indexes :data:`MODAL_CODES`; ``g92[j]`` a G92's
    X Y Z E words (NaN: not set), ``homes[j]`` the X Y Z a G28 homes (all three when it names none)."""

    at: np.ndarray
    kind: np.ndarray
    g92: np.ndarray
    homes: np.ndarray

    @classmethod
    def of(cls, events) -> "ModalEvents":
        """From ``(p, code, params)`` tuples."""
        events = list(events)
        g92 = [[p.get(a, math.nan) for a in AXES] if c == "G92" else [math.nan] * 4 for _, c, p in events]
        named = [[a in p for a in "XYZ"] for _, c, p in events]
        homes = [h if any(h) else [True] * 3 for h in named]
        return cls(np.array([e[0] for e in events], np.int64), np.array([MODAL_CODES.index(e[1]) for e in events], np.int64),
                   np.array(g92, float).reshape(-1, 4), np.array(homes, bool).reshape(-1, 3))

    @classmethod
    def from_table(cls, table, at) -> "ModalEvents":
        """The modal commands among the rows of a :class:`~fourdmesh.fabrication.tokens.CommandTable`
        (the others left out), row ``j`` after the first ``at[j]`` moves (its columns: X Y Z E first)."""
        modal = np.flatnonzero(key_in(table.key, MODAL_KEYS))
        homes = table.has[modal, :3]
        homes[~homes.any(axis=1)] = True
        return cls(np.asarray(at)[modal], _MODAL_KIND[np.searchsorted(MODAL_KEYS, table.key[modal])],
                   table.values[modal, :4], homes)

    @classmethod
    def merged(cls, *parts: "ModalEvents") -> "ModalEvents":
        """Events of several sources as one, in the order of their ``at`` (a stable sort)."""
        at = np.concatenate([p.at for p in parts])
        order = np.argsort(at, kind="stable")
        return cls(at[order], *(np.concatenate([getattr(p, f) for p in parts])[order] for f in ("kind", "g92", "homes")))


@dataclass
class Run:
    """What a run of moves did: per axis the logical position after each move and each
    move's delta (mm), the feedrate (mm/min, NaN before any F), and for X/Y/Z whether the
    machine position is known after each move."""

    after: dict
    delta: dict
    feed: np.ndarray | None
    known: dict
    scale: float | np.ndarray = 1.0  # mm per program unit at each move (one number when it did not change)
    # Machine.program(detail=True), X/Y/Z: the logical position and known-ness before each move,
    # and the G92 offset in force at it (machine = logical + offset).
    before: dict = field(default_factory=dict)
    known_before: dict = field(default_factory=dict)
    offset: dict = field(default_factory=dict)


@dataclass
class ChunkRun:
    """One reader's machine run over a chunk's moves, for another reader of the same chunk (the
    estimate verb's scan takes its positions from the estimator's, :class:`~fourdmesh.fabrication.safety.SafetyTally`):
    ``lines`` the moves' chunk lines, ``words`` theirs (:data:`~fourdmesh.fabrication.tokens.COLUMNS`),
    ``run`` their :meth:`Machine.program` with ``detail``, ``start`` the machine's
    :meth:`Machine.xyz_state` before them, ``machine`` where the machine was after them (a copy)."""

    lines: np.ndarray
    words: np.ndarray
    run: Run
    start: tuple
    machine: Machine


def joined_runs(runs: list) -> Run:
    """Consecutive :class:`Run` s (of :meth:`Machine.program`, alike in detail) as one."""
    if len(runs) == 1:
        return runs[0]

    def cat(name):
        return {a: np.concatenate([getattr(r, name)[a] for r in runs]) for a in getattr(runs[0], name)}

    scales = [r.scale for r in runs]
    if all(np.ndim(s) == 0 for s in scales) and len({float(s) for s in scales}) == 1:
        scale = scales[0]
    else:
        scale = np.concatenate([np.broadcast_to(s, len(r.feed)) for s, r in zip(scales, runs)])
    return Run(cat("after"), cat("delta"), np.concatenate([r.feed for r in runs]), cat("known"), scale,
               cat("before"), cat("known_before"), cat("offset"))


def _plain_detail(run: Run, axis: str, pos: float, known: bool, offset: float) -> None:
    """Run.before/known_before/offset of an axis no event touched, from where it started."""
    after, k = run.after[axis], run.known[axis]
    run.before[axis] = np.concatenate([[pos], after[:-1]])[:len(after)]  # a run of no moves: none
    run.known_before[axis] = np.concatenate([[known], k[:-1]])[:len(after)]
    run.offset[axis] = np.full(len(after), offset)


def _offsets(base: float, shift: np.ndarray, homes: np.ndarray) -> np.ndarray:
    """The offset before the events (row 0) and after each: ``base`` plus the G92 shifts in
    order (as += adds them), back to 0 at each homing."""
    out = np.empty(len(shift) + 1)
    out[0] = base
    cuts = [0, *homes.tolist(), len(shift)]
    for n, (lo, hi) in enumerate(zip(cuts[:-1], cuts[1:])):
        start = base if n == 0 else 0.0
        out[lo + 1:hi + 1] = np.cumsum(np.concatenate([[start], shift[lo:hi]]))[1:]
    return out


def at_or_before(at: np.ndarray, n: int) -> np.ndarray:
    """For each m in range(n), how many of ``at`` (sorted, 0..n) are at most m: searchsorted(at,
    arange(n), "right"), counted in one pass."""
    return np.cumsum(np.bincount(at, minlength=n + 1)[:n])


def _fill_forward(a: np.ndarray) -> np.ndarray:
    """Each NaN replaced by the last number before it (NaN before the first number)."""
    idx = np.where(np.isnan(a), 0, np.arange(len(a)))
    np.maximum.accumulate(idx, out=idx)
    return a[idx]
