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

A chunk goes to the planner in one call, whatever commands it holds: the modal commands
travel inside the machine's run (:meth:`Machine.program`), a stop is a zero-length block in
the planner's arrays, M204/M220 are per-move settings, and a heater command reads the
planner's clock where it stands (resolved once those blocks run). Only an M201/M203/M205
that changes a limit cuts the chunk. So the per-line work is numpy's, not Python's, on any
mix of commands (tests hold it to one command at a time).

Streams: memory is bounded by a chunk and the planner's batch, whatever the file's length.

A program generator that has its moves as numbers (:mod:`fourdmesh.fabrication.gcode`) feeds them to
:meth:`EstimateStream.moves`: the same machine and planner, without writing and re-reading
the text, so the result is the one :func:`estimate_lines` gives on the text.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ..errors import GcodeError
from .safety import open_gcode_text, quoted
from .machine import Machine
from .tokens import CHUNK_LINES, COLUMNS, Chunk, Command, parse_line, read_program, strip_line_number
from .planner import MotionLimits, Planner, trapezoid_time_s  # noqa: F401 - estimate.trapezoid_time_s

_Limits = MotionLimits  # the name tests and older callers use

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

    def _temp(self, name: str, now: float) -> float:
        temp, target, since = self.state[name]
        step = self.rate[name] * max(0.0, now - since)
        return min(target, temp + step) if target >= temp else max(target, temp - step)

    def set(self, name: str, target: float, now: float) -> None:
        self.state[name] = [self._temp(name, now), target, now]

    def wait(self, name: str, target: float, now: float) -> float:
        """Seconds an M109/M190 waits from ``now``; heating only (cooling waits are not modelled)."""
        self.set(name, target, now)
        temp = self.state[name][0]
        return max(0.0, target - temp) / self.rate[name]


_MODES = frozenset(("G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28"))
_STOP_CODES = frozenset(("G4", "M400", "G28", "G29", "M109", "M190"))


class _Reader:
    """Follows the program with a :class:`Machine` and feeds the planner a chunk at a time.

    Within a chunk the modal commands (G90/G91, M82/M83, G20/G21, G92, G28), the stops (G4,
    M400, G28, G29, M109, M190), M204/M220 and the heaters' commands travel with the moves
    as arrays; only M201/M203/M205 that change a limit cut the chunk (the planner reads those
    limits when it takes moves).
    """

    def __init__(self, profile, window: int | None):
        self.limits = MotionLimits.from_profile(profile)
        self.planner = Planner(self.limits, window or profile.motion.planner_moves)
        self.machine = Machine()
        self.heaters = _Heaters()
        self.heat_s = 0.0
        self.heat_waits = 0
        self.heat_events: list[tuple] = []  # (code, target, clock key), in order, until their times are known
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
        n0 = chunk.first
        code, words = chunk.code, chunk.words
        events: list[tuple[int, str, dict]] = []  # (chunk line, code, params) the run carries
        self.commands += int(np.count_nonzero(code >= 0)) + int(np.count_nonzero(code == -4))
        for i, cmd in chunk.commands:
            self._classify(i, cmd, n0, code, words, events)
        start = e0 = 0
        for j, (i, c, p) in enumerate(events):
            if c in _SETTINGS and self._changes(c, p):  # the moves before go with the limits before
                self._segment(chunk, start, i, i + 1, marks, events[e0:j])
                self._setting(c, p)
                start, e0 = i + 1, j + 1
        self._segment(chunk, start, chunk.n_lines, chunk.n_lines, marks, events[e0:])
        self._heat_resolved()

    def _classify(self, i, cmd: Command, n0, code, words, events) -> None:
        c, p = cmd.code, cmd.params
        if not c:
            if cmd.text[:1] in ("N", "n"):  # a numbered line from a host log
                numbered = parse_line(strip_line_number(cmd.text))
                if numbered is not None and numbered.text[:1] not in ("N", "n"):
                    self._classify(i, numbered, n0, code, words, events)
                return
            # A bare modal move ("X10 Y5"); other words (host macros, text) are skipped.
            if cmd.text[0] in "XYZEFxyzef" and all(math.isfinite(v) for v in p.values()):
                c = "G1"
            else:
                return
        self.commands += 1
        if c in ("G0", "G1", "G2", "G3"):  # a move the tokeniser left to the parser: a row after all
            for value in p.values():
                if value != value or value in (math.inf, -math.inf):
                    raise GcodeError(f"line {n0 + i + 1}: a move with a missing or invalid number ({quoted(cmd.text)})")
            code[i] = int(c[1])
            words[i] = [p.get(k, math.nan) for k in COLUMNS]
        elif c in _FOLLOWED or c in _IN_RUN:
            events.append((i, c, p))

    def _changes(self, c: str, p: dict) -> bool:
        lim = self.limits
        before = (dict(lim.max_accel), dict(lim.max_feed), lim.junction_dev, dict(lim.jerk or {}))
        probe = MotionLimits(dict(lim.max_feed), dict(lim.max_accel), lim.print_accel, lim.travel_accel,
                             lim.retract_accel, lim.junction_dev, dict(lim.jerk) if lim.jerk else None,
                             lim.feed_percent)
        _apply_setting(probe, c, p)
        return before != (probe.max_accel, probe.max_feed, probe.junction_dev, dict(probe.jerk or {}))

    def _segment(self, chunk: Chunk, lo: int, hi: int, mark_hi: int, marks: np.ndarray, events) -> None:
        """The moves of chunk lines lo..hi-1, their ``events`` and the checkpoints of lines
        lo..mark_hi-1, to the planner in one call."""
        n0, code = chunk.first, chunk.code
        move_lines = np.flatnonzero(code[lo:hi] >= 0) + lo
        words, codes = chunk.words[move_lines], code[move_lines]
        ev_lines = np.array([e[0] for e in events], np.int64)
        ev_p = np.searchsorted(move_lines, ev_lines).tolist()  # moves before each event
        modal, stops, clocks, settings_at = [], [], [], []
        stop_lines = []
        for (i, c, p), q in zip(events, ev_p):
            if c in _MODES:
                modal.append((q, c, p))
            if c in _SETTINGS:
                self._setting(c, p)  # changes nothing the planner has (else it cut the chunk)
            heat = c in ("M104", "M140", "M109", "M190")
            target = p.get("S", p.get("R")) if heat else None
            if heat and (target is None or math.isnan(target)):
                continue  # a heater command without a temperature does nothing
            if c in _STOP_CODES:
                dwell = 0.0
                if c == "G4":
                    dwell = max(0.0, p.get("S", 0.0) if "S" in p else p.get("P", 0.0) / 1000.0)
                    self.dwell_s += dwell
                stops.append((q, dwell))
                stop_lines.append(i)
            if heat:
                self.clocks += 1
                clocks.append((self.clocks, q, len(stops)))  # after its own stop, for M109/M190
                self.heat_events.append((c, target, self.clocks))
                self.heat_waits += c in ("M109", "M190")
            elif c in ("M204", "M220"):
                before = self._settings()
                self._setting(c, p)
                settings_at.append((q, before, self._settings()))
        run = self.machine.program(words, modal)
        feed = np.where(np.isnan(run.feed), DEFAULT_FEED_MM_MIN, run.feed)  # no F yet: Marlin's default
        dx, dy, dz, de = (run.delta[a] for a in "XYZE")
        arcs = (codes >= 2) & ~(np.isnan(words[:, 5]) & np.isnan(words[:, 6]) & np.isnan(words[:, 7]))
        if arcs.any():
            dx, dy = dx.copy(), dy.copy()
            scale = run.scale if np.ndim(run.scale) == 0 else run.scale[arcs][:, None]
            dx[arcs], dy[arcs] = _arcs_as_chords(codes[arcs], words[arcs], dx[arcs], dy[arcs], scale)
        feed, z = feed / 60.0, run.after["Z"]
        settings = None
        if settings_at:  # the accelerations and feed percent in force at each move
            at = np.array([q for q, _, _ in settings_at], np.int64)
            table = np.array([settings_at[0][1]] + [after for _, _, after in settings_at])
            settings = list(table[np.searchsorted(at, np.arange(len(dx)), side="right")].T)
        # Checkpoints of these lines: before the line's command, after the stops of lines before it.
        m0, m1 = np.searchsorted(marks, [lo, mark_hi])
        here = marks[m0:m1]
        mark_p = np.searchsorted(move_lines, here)
        mark_k = np.searchsorted(np.asarray(stop_lines, np.int64), here)  # stops on lines before the mark
        # Moves that go nowhere are not the planner's.
        moving = (dx != 0) | (dy != 0) | (dz != 0) | (de != 0)
        kept = np.concatenate([[0], np.cumsum(moving)])
        dx, dy, dz, de, z, feed = (a[moving] for a in (dx, dy, dz, de, z, feed))
        if settings is not None:
            settings = [a[moving] for a in settings]
        self._sums(dx, dy, dz, de, z)
        kept_l = kept.tolist()
        self.planner.add(dx, dy, dz, de, feed,
                         [(n0 + int(m), kept_l[p], int(k)) for m, p, k in zip(here, mark_p, mark_k)], settings,
                         [(kept_l[q], d) for q, d in stops], [(key, kept_l[q], k) for key, q, k in clocks])

    def _sums(self, dx, dy, dz, de, z) -> None:
        self.moves += int(len(dx))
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
        """Heater commands whose time the planner knows now, in order (each wait delays the next)."""
        times = self.planner.clock_times
        done = 0
        for c, target, key in self.heat_events:
            if key not in times:
                break
            now = times.pop(key) + self.heat_s
            name = "hotend" if c in ("M104", "M109") else "bed"
            if c in ("M104", "M140"):
                self.heaters.set(name, target, now)
            else:
                self.heat_s += self.heaters.wait(name, target, now)
            done += 1
        del self.heat_events[:done]

    def finish(self) -> None:
        self.planner.flush()
        self._heat_resolved()

    def _settings(self) -> tuple[float, float, float, float]:
        lim = self.limits
        return lim.print_accel, lim.travel_accel, lim.retract_accel, lim.feed_percent

    def _setting(self, code: str, p: dict[str, float]) -> None:
        _apply_setting(self.limits, code, p)


def _apply_setting(lim: MotionLimits, code: str, p: dict[str, float]) -> None:
    if code == "M204":
        if "S" in p:
            lim.print_accel = lim.travel_accel = p["S"]
        lim.print_accel = p.get("P", lim.print_accel)
        lim.travel_accel = p.get("T", lim.travel_accel)
        lim.retract_accel = p.get("R", lim.retract_accel)
    elif code == "M201":
        for axis in "XYZE":
            if axis in p and p[axis] > 0:
                lim.max_accel[axis] = p[axis]
    elif code == "M203":
        for axis in "XYZE":
            if axis in p and p[axis] > 0:
                lim.max_feed[axis] = p[axis]
    elif code == "M205":
        if "J" in p and p["J"] > 0:
            lim.junction_dev = p["J"]
        if lim.jerk is not None:
            for axis in "XYZE":
                if axis in p and p[axis] > 0:
                    lim.jerk[axis] = p[axis]
    elif code == "M220" and "S" in p and p["S"] > 0:
        lim.feed_percent = p["S"]


def _arcs_as_chords(codes, words, dx, dy, scale: float):
    """Arcs planned as one move each, along the chord's direction but the arc's length."""
    chord = np.hypot(dx, dy)
    ijr = words[:, 5:8] * scale
    by_r = ~np.isnan(ijr[:, 2])
    ijr[np.isnan(ijr)] = 0.0
    i, j, r_word = ijr.T
    with np.errstate(all="ignore"):
        r = np.where(by_r, np.abs(r_word), np.hypot(i, j))
        sweep_r = np.where(r > 0, 2 * np.arcsin(np.minimum(1.0, chord / (2 * r))), 0.0)
        a0 = np.arctan2(-j, -i)
        a1 = np.arctan2(dy - j, dx - i)
        sweep_ij = np.where(codes == 3, (a1 - a0) % (2 * math.pi), (a0 - a1) % (2 * math.pi))
        sweep_ij = np.where(sweep_ij < 1e-9, 2 * math.pi, sweep_ij)  # start == end: a full circle
        length = r * np.where(by_r, sweep_r, sweep_ij)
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
        for chunk in read_program(lines, _WANTED):
            chunk.first = self.n
            self._chunk(chunk)
            self.n += chunk.n_lines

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

    @property
    def takes_moves(self) -> bool:
        """Whether :meth:`moves` may be used now: always (the machine reads the words in its modes)."""
        return True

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
                          [], change[(change >= lo) & (change < hi)] - lo, colon[(colon >= lo) & (colon < hi)] - lo)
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
    try:
        with open_gcode_text(path) as fh:
            return estimate_lines(fh, profile, source=str(path), **kw)
    except GcodeError as exc:
        msg = str(exc)
        raise GcodeError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
