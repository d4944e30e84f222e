"""Print time and filament from G-code, planned as Marlin plans it.

Length / feedrate alone is off by 2-3x on the short raster lines of a 4DMesh pattern: the
head never reaches the programmed speed between the 90 and 180 degree turns. So each move
goes through :class:`fourdmesh.fabrication.planner.Planner` (Marlin's look-ahead, junction deviation or
jerk, trapezoids over the planner's window).

The program is read by the one G-code machine (:mod:`fourdmesh.fabrication.machine`): tokenised in
chunks, plain moves as arrays, so that the position (G90/G91, M82/M83, G92, G20/G21, G28)
is what the safety scan and the job's journal see too. Dwells (G4) and commands that empty
the planner (M400, M109, M190, G28, G29) force a stop. Heating (M109/M190) is estimated
apart from the motion time from assumed heating rates, because it depends on the machine
and the room more than on the file.

A chunk goes to the planner in one call, whatever commands it holds: the tokeniser gives the
commands as arrays (:class:`~fourdmesh.fabrication.tokens.CommandTable`: code keys, a words
matrix, which words are there); the modal commands travel inside the machine's run
(:meth:`Machine.program`, as :class:`ModalEvents` arrays), a stop is a zero-length block in
the planner's arrays, M204/M220 are per-move settings filled forward, and a heater command
reads the planner's clock where it stands (resolved once those blocks run). Only an
M201/M203/M205 that changes a limit cuts the chunk. So the per-line work is numpy's, not
Python's, on any mix of commands (tests hold it to a reader of one line at a time).

Streams: memory is bounded by a chunk and the planner's batch, whatever the file's length.

A program generator that has its moves as numbers (:mod:`fourdmesh.fabrication.gcode`) feeds them to
:meth:`EstimateStream.moves`: the same machine and planner, without writing and re-reading
the text, so the result is the one :func:`estimate_lines` gives on the text.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ..errors import GcodeError
from .safety import open_gcode_text, quoted
from .machine import MOVE_CODES, ChunkRun, Machine, ModalEvents, at_or_before, joined_runs
from .tokens import (CHUNK_LINES, COLUMNS, LETTERS, Chunk, CommandTable, code_key, key_in, parse_line, read_program,
                     strip_line_number)
from .planner import MotionLimits, Planner


# Marlin's feedrate before the first F word (``feedrate_mm_s`` = 1500 mm/min).
DEFAULT_FEED_MM_MIN = 1500.0
# Assumed heater ramps for the heat-up estimate (a 0.8 mm hotend, a large bed).
HOTEND_HEAT_C_PER_S = 2.0
BED_HEAT_C_PER_S = 0.5
AMBIENT_C = 25.0
_SETTINGS = ("M201", "M203", "M205")
_STOPS = ("G28", "G29", "M400")
_IN_RUN = ("G92", "M204", "M220")
# What the reader follows; any other code (M73, M106, T0, ...) changes nothing it estimates.
_FOLLOWED = frozenset(("G0", "G1", "G2", "G3", "G4", "G90", "G91", "M82", "M83", "G20", "G21", "M104", "M109",
                       "M140", "M190", *_STOPS, *_SETTINGS))
_WANTED = _FOLLOWED | frozenset(_IN_RUN)  # the tokeniser does not parse the other codes


@dataclass
class Estimate:
    """What the estimator found; ``time_s`` excludes heating (see ``heat_up_s``)."""

    time_s: float  # motion + dwell
    filament_mm: float  # net extruded filament length
    moves: int  # planned moves (G0/G1/G2/G3 that go somewhere)
    layers: int
    checkpoints: list[tuple[int, float]] = field(default_factory=list)  # (0-based line index, s before it)
    heat_up_s: float = 0.0
    heat_waits: int = 0  # M109 / M190 commands
    dwell_s: float = 0.0
    lines: int = 0
    travel_mm: float = 0.0
    extrude_mm: float = 0.0  # nozzle path length while extruding

    @property
    def total_s(self) -> float:
        return self.time_s + self.heat_up_s

    def as_dict(self) -> dict:
        return {
            "time_s": round(self.time_s, 3), "heat_up_s": round(self.heat_up_s, 3),
            "total_s": round(self.total_s, 3), "filament_mm": round(self.filament_mm, 3),
            "moves": self.moves, "layers": self.layers, "lines": self.lines,
            "heat_waits": self.heat_waits, "dwell_s": round(self.dwell_s, 3),
            "travel_mm": round(self.travel_mm, 3), "extrude_mm": round(self.extrude_mm, 3),
        }


class _Heaters:
    """Heater temperatures ramping toward their targets, for the heat-up estimate."""

    def __init__(self):
        self.state = {"hotend": [AMBIENT_C, AMBIENT_C, 0.0], "bed": [AMBIENT_C, AMBIENT_C, 0.0]}  # temp, target, since
        self.rate = {"hotend": HOTEND_HEAT_C_PER_S, "bed": BED_HEAT_C_PER_S}


_K = {c: code_key(c) for c in (*_FOLLOWED, *_IN_RUN)}
_MOVE_KEYS = (_K["G0"], _K["G3"])
_EVENT_KEYS = np.array(sorted(v for c, v in _K.items() if c not in MOVE_CODES), np.int64)
_STOP_KEYS = np.array(sorted(_K[c] for c in ("G4", "M400", "G28", "G29", "M109", "M190")), np.int64)
_HEAT_KEYS = np.array(sorted(_K[c] for c in ("M104", "M140", "M109", "M190")), np.int64)
_SETTING_KEYS = np.array(sorted(_K[c] for c in _SETTINGS), np.int64)
_COL = {c: LETTERS.index(c) for c in LETTERS}


class _Reader:
    """Follows the program with a :class:`Machine` and feeds the planner a chunk at a time.

    Within a chunk the modal commands (G90/G91, M82/M83, G20/G21, G92, G28), the stops (G4,
    M400, G28, G29, M109, M190), M204/M220 and the heaters' commands travel with the moves
    as arrays (the tokeniser's :class:`CommandTable`); only M201/M203/M205 that change a limit
    cut the chunk (the planner reads those limits when it takes moves).
    """

    def __init__(self, profile, window: int | None):
        self.limits = MotionLimits.from_profile(profile)
        self.planner = Planner(self.limits, window or profile.motion.planner_moves)
        # Known-ness and offsets as the safety scan follows them (no axis known before a home or
        # an absolute move): the positions and deltas do not depend on them, and a reader of the
        # same chunk (the estimate verb's scan) can take the run (``runs``) as its own.
        self.machine = Machine(known=False)
        self.runs: list | None = None  # (move lines, words, Machine.program(detail=True)) of each segment, when kept
        self.heaters = _Heaters()
        self.heat_s = 0.0
        self.heat_waits = 0
        self.heat_events: list[tuple] = []  # (code key, target, clock key), in order, until their times are known
        self.clocks = 0
        self.dwell_s = 0.0
        self.filament = 0.0
        self.moves = 0
        self.travel = 0.0
        self.extrude = 0.0
        self.commands = 0
        self.max_z_extruded = -math.inf
        self.z_layers = 0

    # -- a chunk ------------------------------------------------------------------------
    def chunk(self, chunk: Chunk, marks: np.ndarray) -> None:
        """Follow the chunk's lines; ``marks``: chunk lines that get a checkpoint, sorted."""
        n0, n = chunk.first, chunk.n_lines
        code, words = chunk.code, chunk.words
        table = chunk.table
        self.commands += int(np.count_nonzero(code >= 0)) + int(np.count_nonzero(code == -4)) + len(table)
        texts = {}
        if chunk.parsed:
            table, texts = self._with_parsed(table, chunk.parsed)
        # Moves in the table: a word the planner does not read ("G1 X1 S0"), or one without a number.
        move = (table.key >= _MOVE_KEYS[0]) & (table.key <= _MOVE_KEYS[1])
        if move.any():
            rows = np.flatnonzero(move)
            wrong = (table.has[rows] & ~np.isfinite(table.values[rows])).any(axis=1)
            if wrong.any():
                j = int(rows[np.argmax(wrong)])
                i = int(table.line[j])
                text = texts.get(i) or chunk.data[table.span[j, 0]:table.span[j, 1]].decode("latin-1").strip()
                raise GcodeError(f"line {n0 + i + 1}: a move with a missing or invalid number ({quoted(text)})")
            code[table.line[rows]] = table.key[rows] - _MOVE_KEYS[0]
            words[table.line[rows]] = table.values[rows, :len(COLUMNS)]
        followed = key_in(table.key, _EVENT_KEYS)
        ev = table if followed.all() else table.take(np.flatnonzero(followed))  # a copy of its (m, 26) words
        start = e0 = 0
        for j in np.flatnonzero(key_in(ev.key, _SETTING_KEYS)).tolist():
            c, p = ev.name(j), ev.params(j)
            if self._changes(c, p):  # the moves before go with the limits before
                i = int(ev.line[j])
                self._segment(chunk, start, i, i + 1, marks, ev.take(slice(e0, j)))
                self._setting(c, p)
                start, e0 = i + 1, j + 1
        self._segment(chunk, start, n, n, marks, ev.take(slice(e0, None)))
        self._heat_resolved()

    def _with_parsed(self, table: CommandTable, parsed) -> tuple[CommandTable, dict]:
        """The table with the commands the parser read (a host log's numbered lines, bare modal
        moves, ...) as rows; and their texts."""
        lines, keys, rows, texts = [], [], [], {}
        for i, cmd in parsed:
            if not cmd.code and cmd.text[:1] in ("N", "n"):  # a numbered line from a host log
                cmd = parse_line(strip_line_number(cmd.text))
                if cmd is None or cmd.text[:1] in ("N", "n"):
                    continue
            c, p = cmd.code, cmd.params
            if not c:  # a bare modal move ("X10 Y5"); other words (host macros, text) are skipped
                if cmd.text[0] not in "XYZEFxyzef" or not all(math.isfinite(v) for v in p.values()):
                    continue
                c = "G1"
            self.commands += 1
            key = code_key(c)
            if key >= 0:
                row = [math.nan] * (2 * len(LETTERS))
                for letter, value in p.items():
                    row[_COL[letter]], row[len(LETTERS) + _COL[letter]] = value, 1.0
                lines.append(i)
                keys.append(key)
                rows.append(row)
                texts[i] = cmd.text
        if not lines:
            return table, texts
        rows = np.array(rows, float).reshape(-1, 2 * len(LETTERS))
        n_col = len(LETTERS)
        line = np.concatenate([table.line, lines])
        order = np.argsort(line, kind="stable")
        merged = CommandTable(line, np.concatenate([table.key, keys]), np.concatenate([table.values, rows[:, :n_col]]),
                              np.concatenate([table.has, rows[:, n_col:] == 1.0]),
                              np.concatenate([table.span, np.zeros((len(lines), 2), np.int64)]))
        return merged.take(order), texts

    def _changes(self, c: str, p: dict) -> bool:
        lim = self.limits
        before = (dict(lim.max_accel), dict(lim.max_feed), lim.junction_dev, dict(lim.jerk or {}))
        probe = MotionLimits(dict(lim.max_feed), dict(lim.max_accel), lim.print_accel, lim.travel_accel,
                             lim.retract_accel, lim.junction_dev, dict(lim.jerk) if lim.jerk else None,
                             lim.feed_percent)
        probe.apply(c, p)
        return before != (probe.max_accel, probe.max_feed, probe.junction_dev, dict(probe.jerk or {}))

    def _segment(self, chunk: Chunk, lo: int, hi: int, mark_hi: int, marks: np.ndarray, ev: CommandTable) -> None:
        """The moves of chunk lines lo..hi-1, their commands ``ev`` (rows of the followed codes)
        and the checkpoints of lines lo..mark_hi-1, to the planner in one call."""
        n0, code = chunk.first, chunk.code
        move_lines = np.flatnonzero(code[lo:hi] >= 0) + lo
        words, codes = chunk.words.T[:, move_lines].T, code[move_lines]  # each letter's column contiguous
        key, val, has = ev.key, ev.values, ev.has
        q = np.searchsorted(move_lines, ev.line)  # moves before each command
        word = {c: (val[:, _COL[c]], has[:, _COL[c]]) for c in "SRPT"}
        (s_val, s_has), (r_val, r_has) = word["S"], word["R"]
        # Heater commands: a temperature (S, else R), or nothing done at all (no stop either).
        heat = key_in(key, _HEAT_KEYS)
        target = np.where(s_has, s_val, np.where(r_has, r_val, np.nan))
        heat_ok = heat & ~np.isnan(target)
        stop = key_in(key, _STOP_KEYS) & (heat_ok | ~heat)
        dwell = np.zeros(len(key))
        g4 = stop & (key == _K["G4"])
        if g4.any():
            p_val, p_has = word["P"]
            d = np.where(s_has, s_val, np.where(p_has, p_val / 1000.0, 0.0))
            dwell = np.where(g4 & (d > 0), d, 0.0)  # NaN and negative: no wait
            self.dwell_s = float(np.cumsum(np.concatenate([[self.dwell_s], dwell[g4]]))[-1])  # in order, as +=
        stop_q, stop_d, stop_lines = q[stop], dwell[stop], ev.line[stop]
        clocks = []
        hk = np.flatnonzero(heat_ok)
        if len(hk):
            clock_keys = (self.clocks + 1 + np.arange(len(hk))).tolist()
            self.clocks += len(hk)
            clocks = list(zip(clock_keys, q[hk].tolist(), np.cumsum(stop)[hk].tolist()))  # after its own stop
            self.heat_events.extend(zip(key[hk].tolist(), target[hk].tolist(), clock_keys))
            self.heat_waits += int(np.count_nonzero((key[hk] == _K["M109"]) | (key[hk] == _K["M190"])))
        settings_at = self._settings_at(key, q, word)
        run = self.machine.program(words, ModalEvents.from_table(ev, q), detail=self.runs is not None)
        if self.runs is not None:
            self.runs.append((move_lines, words, run))
        feed = np.where(np.isnan(run.feed), DEFAULT_FEED_MM_MIN, run.feed)  # no F yet: Marlin's default
        dx, dy, dz, de = (run.delta[a] for a in "XYZE")
        arcs = (codes >= 2) & ~(np.isnan(words[:, 5]) & np.isnan(words[:, 6]) & np.isnan(words[:, 7]))
        if arcs.any():
            dx, dy = dx.copy(), dy.copy()
            scale = run.scale if np.ndim(run.scale) == 0 else run.scale[arcs][:, None]
            dx[arcs], dy[arcs] = _arcs_as_chords(codes[arcs], words[arcs], dx[arcs], dy[arcs], scale)
        feed, z = feed / 60.0, run.after["Z"]
        settings = None
        if settings_at is not None:  # the accelerations and feed percent in force at each move
            at, table = settings_at
            seg = at_or_before(at, len(dx))
            # A setting no command here changes is one number (M204 P per feature leaves R and M220's alone).
            settings = [float(col[0]) if (col == col[0]).all() else col[seg] for col in table.T]
        # Checkpoints of these lines: before the line's command, after the stops of lines before it.
        m0, m1 = np.searchsorted(marks, [lo, mark_hi])
        here = marks[m0:m1]
        mark_p = np.searchsorted(move_lines, here)
        mark_k = np.searchsorted(stop_lines, here)  # stops on lines before the mark
        # Moves that go nowhere are not counted (the planner leaves them out itself, and sums
        # do not change by adding zeros).
        self.moves += int(np.count_nonzero((dx != 0) | (dy != 0) | (dz != 0) | (de != 0)))
        self._sums(dx, dy, dz, de, z)
        self.planner.add(dx, dy, dz, de, feed,
                         [(n0 + int(m), int(p), int(k)) for m, p, k in zip(here, mark_p, mark_k)], settings,
                         np.column_stack([stop_q, stop_d]), clocks)

    def _settings_at(self, key, q, word):
        """M204/M220 among the commands: (moves before each, the settings after each, row 0 the
        ones before) -- print, travel, retract accel, feed percent, as :meth:`MotionLimits.apply`
        sets them one by one -- and the limits left as the last sets them; None if there are none."""
        st = np.flatnonzero((key == _K["M204"]) | (key == _K["M220"]))
        if not len(st):
            return None
        start = self._settings()
        m204 = key[st] == _K["M204"]
        (s, hs), (p, hp), (t, ht), (r, hr) = ((v[st], h[st]) for v, h in (word[c] for c in "SPTR"))

        def fill(sets, value, before):
            idx = np.where(sets, np.arange(len(st)), -1)
            np.maximum.accumulate(idx, out=idx)
            return np.where(idx >= 0, value[np.maximum(idx, 0)], before)

        table = np.empty((len(st) + 1, 4))
        table[0] = start
        table[1:, 0] = fill(m204 & (hp | hs), np.where(hp, p, s), start[0])
        table[1:, 1] = fill(m204 & (ht | hs), np.where(ht, t, s), start[1])
        table[1:, 2] = fill(m204 & hr, r, start[2])
        table[1:, 3] = fill(~m204 & hs & (s > 0), s, start[3])
        lim = self.limits
        lim.print_accel, lim.travel_accel, lim.retract_accel, lim.feed_percent = (float(v) for v in table[-1])
        return q[st], table

    def _sums(self, dx, dy, dz, de, z) -> None:
        # Running sums in order, as adding each move in turn would give.
        self.filament = float(np.cumsum(np.concatenate([[self.filament], de]))[-1])
        xyz = np.sqrt(dx * dx + dy * dy + dz * dz)
        printing = (de > 0) & (xyz > 0)
        self.extrude = float(np.cumsum(np.concatenate([[self.extrude], np.where(printing, xyz, 0.0)]))[-1])
        self.travel = float(np.cumsum(np.concatenate([[self.travel], np.where(printing, 0.0, xyz)]))[-1])
        z_print = z[printing]
        if len(z_print):
            runs = z_print[np.concatenate([[True], z_print[1:] != z_print[:-1]])]
            for z_mm in runs[runs > self.max_z_extruded + 1e-6].tolist():
                if z_mm > self.max_z_extruded + 1e-6:
                    self.max_z_extruded = z_mm
                    self.z_layers += 1

    def _heat_resolved(self) -> None:
        """Heater commands whose time the planner knows now, in order (each wait delays the next).

        The ramps are followed in one loop: a file may set a temperature every few lines."""
        times = self.planner.clock_times
        state, rate = self.heaters.state, self.heaters.rate
        hotend, sets = (_K["M104"], _K["M109"]), (_K["M104"], _K["M140"])
        heat_s, done = self.heat_s, 0
        for c, target, key in self.heat_events:
            at = times.pop(key, None)
            if at is None:
                break
            now = at + heat_s
            name = "hotend" if c in hotend else "bed"
            temp, old, since = state[name]
            step = rate[name] * max(0.0, now - since)
            temp = min(old, temp + step) if old >= temp else max(old, temp - step)
            state[name] = [temp, target, now]
            if c not in sets:  # M109/M190: the wait to reach it (heating only)
                heat_s += max(0.0, target - temp) / rate[name]
            done += 1
        self.heat_s = heat_s
        del self.heat_events[:done]

    def finish(self) -> None:
        self.planner.flush()
        self._heat_resolved()

    def _settings(self) -> tuple[float, float, float, float]:
        lim = self.limits
        return lim.print_accel, lim.travel_accel, lim.retract_accel, lim.feed_percent

    def _setting(self, code: str, p: dict[str, float]) -> None:
        self.limits.apply(code, p)


def _arcs_as_chords(codes, words, dx, dy, scale: float):
    """Arcs planned as one move each, along the chord's direction but the arc's length."""
    chord = np.hypot(dx, dy)
    ijr = words[:, 5:8] * scale
    by_r = ~np.isnan(ijr[:, 2])
    ijr[np.isnan(ijr)] = 0.0
    i, j, r_word = ijr.T
    with np.errstate(all="ignore"):
        r = np.where(by_r, np.abs(r_word), np.hypot(i, j))
        sweep = np.empty(len(r))
        rr, cr = r[by_r], chord[by_r]  # by R: the sweep of the chord at that radius
        sweep[by_r] = np.where(rr > 0, 2 * np.arcsin(np.minimum(1.0, cr / (2 * rr))), 0.0)
        ij = ~by_r  # by I J: from the start's angle about the center to the end's
        i, j, ex, ey = i[ij], j[ij], dx[ij], dy[ij]
        a0 = np.arctan2(-j, -i)
        a1 = np.arctan2(ey - j, ex - i)
        turn = np.where(codes[ij] == 3, a1 - a0, a0 - a1) % (2 * math.pi)  # x - y is -(y - x) exactly
        sweep[ij] = np.where(turn < 1e-9, 2 * math.pi, turn)  # start == end: a full circle
        length = r * sweep
        short = chord < 1e-9
        safe = np.where(short, 1.0, chord)
        return np.where(short, length, dx / safe * length), np.where(short, 0.0, dy / safe * length)


def estimate_lines(lines: Iterable[str], profile, *, checkpoint_every: int = 1000,
                   window: int | None = None, source: str = "G-code") -> Estimate:
    """Estimate a G-code program (a text file or an iterable of lines).

    ``checkpoints`` holds ``(i, t)``: the time in seconds (motion and dwell, no heating) by
    which the printer has finished every line before 0-based line ``i``; one every
    ``checkpoint_every`` lines and one at each layer-change comment (``;LAYER_CHANGE`` or
    ``;LAYER:n``). ``window`` overrides the profile's planner size.
    """
    stream = EstimateStream(profile, checkpoint_every=checkpoint_every, window=window, source=source)
    stream.lines(lines)
    return stream.finish()


class EstimateStream:
    """:func:`estimate_lines` in pieces: text lines, and runs of moves given as numbers."""

    def __init__(self, profile, *, checkpoint_every: int = 1000, window: int | None = None,
                 source: str = "G-code"):
        self.reader = _Reader(profile, window)
        self.every = checkpoint_every
        self.source = source
        self.layer_change = self.layer_colon = 0
        self.n = 0  # lines read so far

    def lines(self, lines: Iterable[str]) -> None:
        for chunk in read_program(lines, _WANTED, as_run=True):
            self.chunk(chunk)

    def chunk(self, chunk: Chunk, *, share: bool = False) -> ChunkRun | None:
        """The next lines of the program, as a chunk another reader has tokenised already (as
        :func:`read_program` with ``as_run=True`` does; codes the estimator does not follow may
        be parsed or not). It writes the chunk's table moves into ``chunk.code`` and ``chunk.words``.

        ``share``: return the machine's run over the chunk's moves (:class:`ChunkRun`), for the
        safety scan of the same chunk (:meth:`SafetyTally.chunk`)."""
        chunk.first = self.n
        reader = self.reader
        start = reader.machine.xyz_state() if share else None
        reader.runs = [] if share else None
        self._chunk(chunk)
        runs, reader.runs = reader.runs, None
        self.n += chunk.n_lines
        if not share:
            return None
        lines, words = (runs[0][k] if len(runs) == 1 else np.concatenate([r[k] for r in runs]) for k in (0, 1))
        end = Machine()
        end.take_state(reader.machine)
        return ChunkRun(lines, words, joined_runs([r for _, _, r in runs]), start, end)

    def _every(self, n0: int, n_lines: int) -> list[int]:
        """Chunk lines that get a checkpoint for being every ``every``-th line (not line 0)."""
        if not self.every:
            return []
        first = -(-max(n0, 1) // self.every) * self.every
        return list(range(first - n0, n_lines, self.every))

    def _chunk(self, chunk: Chunk) -> None:
        self.layer_change += len(chunk.layer_change)
        self.layer_colon += len(chunk.layer_colon)
        marks = np.sort(np.concatenate([chunk.layer_change, chunk.layer_colon,
                                        np.asarray(self._every(chunk.first, chunk.n_lines), np.int64)]), kind="stable")
        self.reader.chunk(chunk, marks)

    def moves(self, n_lines: int, move_lines, x, y, z, e, f, *, layer_change=(), layer_colon=()) -> None:
        """``n_lines`` lines of plain ``G0``/``G1`` moves and comments, as numbers.

        ``move_lines`` are the moves' 0-based indices within these lines (increasing);
        ``x, y, z, e, f`` the numbers of their words, NaN where the line has no such word
        (read in the machine's current modes, as the printer would). ``layer_change`` /
        ``layer_colon``: indices of the ``;LAYER_CHANGE`` and ``;LAYER:n`` comment lines.
        """
        move_lines = np.asarray(move_lines, dtype=np.int64)
        change, colon = np.asarray(layer_change, np.int64), np.asarray(layer_colon, np.int64)
        cols = [np.asarray(a, dtype=float) for a in (x, y, z, e, f)]
        step = CHUNK_LINES  # in chunks, as text would come: the arrays stay cache-sized
        for lo in range(0, max(n_lines, 1), step):
            hi = min(lo + step, n_lines)
            a, b = np.searchsorted(move_lines, [lo, hi])
            here = move_lines[a:b] - lo
            chunk = Chunk(self.n, hi - lo, np.full(hi - lo, -2, np.int8), np.full((hi - lo, len(COLUMNS)), np.nan),
                          change[(change >= lo) & (change < hi)] - lo, colon[(colon >= lo) & (colon < hi)] - lo)
            chunk.code[here] = 1
            for k, c in enumerate(cols):
                chunk.words[here, k] = c[a:b]
            self._chunk(chunk)
            self.n += hi - lo

    def finish(self) -> Estimate:
        reader = self.reader
        reader.finish()
        planner = reader.planner
        if reader.commands == 0:
            raise GcodeError(f"{self.source}: no G-code commands found (is it a G-code file?)")
        layers = max(self.layer_change, self.layer_colon) or reader.z_layers
        return Estimate(
            time_s=planner.time_s, filament_mm=max(0.0, reader.filament), moves=reader.moves, layers=layers,
            checkpoints=sorted(planner.checkpoints), heat_up_s=reader.heat_s, heat_waits=reader.heat_waits,
            dwell_s=reader.dwell_s, lines=self.n, travel_mm=reader.travel, extrude_mm=reader.extrude,
        )


def estimate_file(path, profile, **kw) -> Estimate:
    """:func:`estimate_lines` over a file, streamed (constant memory)."""
    with file_errors(path), open_gcode_text(path, binary=True) as fh:
        return estimate_lines(fh, profile, source=str(path), **kw)


@contextlib.contextmanager
def file_errors(path):
    """A :class:`GcodeError` raised inside says which file, once, at its start."""
    try:
        yield
    except GcodeError as exc:
        msg = str(exc)
        raise GcodeError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
