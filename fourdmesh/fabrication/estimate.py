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

Streams: memory is bounded by a chunk and the planner's batch, whatever the file's length.

A program generator that has its moves as numbers (:mod:`fourdmesh.fabrication.gcode`) feeds them to
:meth:`EstimateStream.moves`: the same machine and planner, without writing and re-reading
the text, so the result is the one :func:`estimate_lines` gives on the text.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ..errors import GcodeError
from .safety import open_gcode_text
from .machine import CHUNK_LINES, COLUMNS, Chunk, Command, Machine, parse_line, read_program, strip_line_number
from .planner import MotionLimits, Planner, trapezoid_time_s  # noqa: F401 - estimate.trapezoid_time_s

_Limits = MotionLimits  # the name tests and older callers use

# Marlin's feedrate before the first F word (``feedrate_mm_s`` = 1500 mm/min).
DEFAULT_FEED_MM_MIN = 1500.0
# Assumed heater ramps for the heat-up estimate (a 0.8 mm hotend, a large bed).
HOTEND_HEAT_C_PER_S = 2.0
BED_HEAT_C_PER_S = 0.5
AMBIENT_C = 25.0
_PUSH_MOVES = 1 << 15  # moves gathered before they go to the planner
_SETTINGS = ("M201", "M203", "M205")
_STOPS = ("G28", "G29", "M400")
_IN_RUN = ("G92", "M204", "M220")
# What the reader follows; any other code (M73, M106, T0, ...) changes nothing it estimates.
_FOLLOWED = frozenset(("G0", "G1", "G2", "G3", "G4", "G90", "G91", "M82", "M83", "G20", "G21", "M104", "M109",
                       "M140", "M190", *_STOPS, *_SETTINGS))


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


class _Reader:
    """Follows the program with a :class:`Machine` and feeds the planner its moves, in batches."""

    def __init__(self, profile, window: int | None):
        self.limits = MotionLimits.from_profile(profile)
        self.planner = Planner(self.limits, window or profile.motion.planner_moves)
        self.machine = Machine()
        self.heaters = _Heaters()
        self.heat_s = 0.0
        self.heat_waits = 0
        self.dwell_s = 0.0
        self.filament = 0.0
        self.moves = 0
        self.travel = 0.0
        self.extrude = 0.0
        self.commands = 0
        self.max_z_extruded = -math.inf
        self.z_layers = 0
        self.batch: list[tuple] = []  # (dx, dy, dz, de, feed mm/s, z) arrays of moves not yet planned
        self.batch_moves = 0
        self.batch_marks: list[tuple[int, int]] = []  # (line index, moves of the batch before it)
        self.singles: list[tuple] = []  # moves read one by one, not yet in the batch

    @property
    def now(self) -> float:
        self.push()
        return self.planner.time_s + self.heat_s

    # -- moves ------------------------------------------------------------------------
    def mark(self, line_index: int) -> None:
        self._singles_to_batch()
        self.batch_marks.append((line_index, self.batch_moves))

    def run(self, words: np.ndarray, codes: np.ndarray, marks=(), events=()) -> None:
        """Plain moves: word rows (machine.COLUMNS), their codes 0..3; ``marks`` (line, p);
        ``events`` (p, command): G92, M204 or M220 after the first p moves."""
        self._singles_to_batch()
        run = self.machine.run(words, [(p, cmd.params) for p, cmd in events if cmd.code == "G92"])
        feed = np.where(np.isnan(run.feed), DEFAULT_FEED_MM_MIN, run.feed)  # no F yet: Marlin's default
        dx, dy, dz, de = (run.delta[a] for a in "XYZE")
        arcs = (codes >= 2) & ~(np.isnan(words[:, 5]) & np.isnan(words[:, 6]) & np.isnan(words[:, 7]))
        if arcs.any():
            dx, dy = dx.copy(), dy.copy()
            dx[arcs], dy[arcs] = _arcs_as_chords(codes[arcs], words[arcs], dx[arcs], dy[arcs], self.machine.scale)
        feed, z = feed / 60.0, run.after["Z"]
        marks = list(marks)  # (line, p), p increasing
        at = [q for _, q in marks]
        prev = taken = 0
        for p, cmd in [e for e in events if e[1].code != "G92"] + [(len(dx), None)]:
            # Settings apply from their place in the run on: the moves before go as they were.
            if p > prev or cmd is None:
                upto = len(marks) if cmd is None else bisect.bisect_left(at, p, taken)
                mine = [(line, q - prev) for line, q in marks[taken:upto]]
                self._to_batch(dx[prev:p], dy[prev:p], dz[prev:p], de[prev:p], feed[prev:p], z[prev:p], mine)
                prev, taken = p, upto
            if cmd is not None:
                self._setting(cmd.code, cmd.params)

    def move(self, code: str, p: dict[str, float], line_no: int, text: str) -> None:
        for value in p.values():
            if value != value or value in (math.inf, -math.inf):
                raise GcodeError(f"line {line_no}: a move with a missing or invalid number ({text})")
        dx, dy, dz, de = self.machine.move(p)
        if code in ("G2", "G3") and ("I" in p or "J" in p or "R" in p):
            words = np.array([[p.get(c, math.nan) for c in COLUMNS]])
            ax, ay = _arcs_as_chords(np.array([int(code[1])]), words, np.array([dx]), np.array([dy]),
                                     self.machine.scale)
            dx, dy = float(ax[0]), float(ay[0])
        feed = self.machine.feed_mm_min if self.machine.feed_mm_min is not None else DEFAULT_FEED_MM_MIN
        self.singles.append((dx, dy, dz, de, feed / 60.0, self.machine.pos["Z"]))
        if len(self.singles) >= 4096:
            self._singles_to_batch()

    def _singles_to_batch(self) -> None:
        if self.singles:
            cols = np.array(self.singles, dtype=float).T
            self.singles = []
            self._to_batch(*cols)

    def _settings(self) -> tuple[float, float, float, float]:
        lim = self.limits
        return lim.print_accel, lim.travel_accel, lim.retract_accel, lim.feed_percent

    def _to_batch(self, dx, dy, dz, de, feed_mm_s, z, marks=()) -> None:
        base = self.batch_moves
        self.batch_marks.extend((line, base + q) for line, q in marks)
        self.batch.append((dx, dy, dz, de, feed_mm_s, z, self._settings()))
        self.batch_moves += len(dx)
        if self.batch_moves >= _PUSH_MOVES:
            self.push()

    def push(self) -> None:
        """Plan the moves gathered so far (before anything that reads or changes the planner)."""
        self._singles_to_batch()
        if not self.batch:
            for line, _ in self.batch_marks:
                self.planner.mark(line)
            self.batch_marks = []
            return
        parts = self.batch
        dx, dy, dz, de, feed, z = (np.concatenate(c) for c in list(zip(*parts))[:6])
        settings = None
        if any(part[6] != parts[0][6] for part in parts) or parts[0][6] != self._settings():
            sizes = [len(part[0]) for part in parts]
            settings = [np.repeat([part[6][k] for part in parts], sizes) for k in range(4)]
        self.batch, self.batch_moves = [], 0
        moving = (dx != 0) | (dy != 0) | (dz != 0) | (de != 0)
        at = np.concatenate([[0], np.cumsum(moving)])
        marks = [(line, int(at[p])) for line, p in self.batch_marks]
        self.batch_marks = []
        dx, dy, dz, de, z, feed = (a[moving] for a in (dx, dy, dz, de, z, feed))
        if settings is not None:
            settings = [a[moving] for a in settings]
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
            for z_mm in runs.tolist():
                if z_mm > self.max_z_extruded + 1e-6:
                    self.max_z_extruded = z_mm
                    self.z_layers += 1
        # To the planner in slices: its arrays stay cache-sized however long the batch.
        step = _PUSH_MOVES
        m = 0
        for lo in range(0, max(len(dx), 1), step):
            hi = min(lo + step, len(dx))
            last = hi == len(dx)
            mine = []
            while m < len(marks) and (marks[m][1] < hi or last):
                mine.append((marks[m][0], marks[m][1] - lo))
                m += 1
            part = None if settings is None else [a[lo:hi] for a in settings]
            self.planner.add(dx[lo:hi], dy[lo:hi], dz[lo:hi], de[lo:hi], feed[lo:hi], mine, part)

    # -- other commands -------------------------------------------------------------------
    def command(self, cmd: Command, line_no: int) -> None:
        code, p = cmd.code, cmd.params
        if not code:
            if cmd.text[:1] in ("N", "n"):  # a numbered line from a host log
                numbered = parse_line(strip_line_number(cmd.text))
                if numbered is not None and numbered.text[:1] not in ("N", "n"):
                    self.command(numbered, line_no)
                return
            # A bare modal move ("X10 Y5"); other words (host macros, text) are skipped.
            if cmd.text[0] in "XYZEFxyzef" and all(math.isfinite(v) for v in p.values()):
                self.commands += 1
                self.move("G1", p, line_no, cmd.text)
            return
        self.commands += 1
        if code in ("G0", "G1", "G2", "G3"):
            self.move(code, p, line_no, cmd.text)
        elif code in _STOPS:
            self.push()
            self.planner.flush()
            self.machine.apply(code, p)
        elif self.machine.apply(code, p):
            pass
        elif code == "G4":
            self.push()
            dwell = max(0.0, p.get("S", 0.0) if "S" in p else p.get("P", 0.0) / 1000.0)
            self.dwell_s += dwell
            self.planner.dwell(dwell)
        elif code in ("M104", "M140", "M109", "M190"):
            self._heat(code, p)
        elif code in ("M204", "M220"):  # recorded with each move: no need to plan what came before
            self._singles_to_batch()
            self._setting(code, p)
        elif code in _SETTINGS:
            self.push()
            self._setting(code, p)

    def _heat(self, code: str, p: dict[str, float]) -> None:
        name = "hotend" if code in ("M104", "M109") else "bed"
        target = p.get("S", p.get("R"))
        if target is None or math.isnan(target):
            return
        if code in ("M104", "M140"):
            self.heaters.set(name, target, self.now)
            return
        self.push()
        self.planner.flush()
        wait = self.heaters.wait(name, target, self.now)
        self.heat_s += wait
        self.heat_waits += 1

    def _setting(self, code: str, p: dict[str, float]) -> None:
        lim = self.limits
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
        for chunk in read_program(lines):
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
        reader, n0 = self.reader, chunk.first
        self.layer_change += len(chunk.layer_change)
        self.layer_colon += len(chunk.layer_colon)
        marks = np.sort(np.concatenate([chunk.layer_change, chunk.layer_colon,
                                        np.asarray(self._every(n0, chunk.n_lines), np.int64)]), kind="stable")
        code = chunk.code
        move_lines = np.flatnonzero(code >= 0)
        reader.commands += len(move_lines)
        start = 0  # first chunk line not yet followed
        # Commands that cut the moves into runs; G92, M204 and M220 travel inside a run; the
        # rest changes nothing the estimate follows.
        cutting, events = [], []
        for i, cmd in chunk.commands:
            if cmd.code in _IN_RUN:
                events.append((i, cmd))
            elif not cmd.code or cmd.code in _FOLLOWED:
                cutting.append((i, cmd))
        reader.commands += len(chunk.commands) - len(cutting)  # the cutting ones count themselves
        event_lines = np.array([i for i, _ in events], np.int64)
        for i, cmd in cutting + [(chunk.n_lines, None)]:
            # The plain moves before line i, and the checkpoints up to line i (before its command).
            a, b = np.searchsorted(move_lines, [start, i])
            m0, m1 = np.searchsorted(marks, [start, i + 1])
            e0, e1 = np.searchsorted(event_lines, [start, i])
            here = marks[m0:m1]
            lines = move_lines[a:b]
            if b > a or e1 > e0:
                p = np.searchsorted(lines, here)
                at = np.searchsorted(lines, event_lines[e0:e1]).tolist()
                reader.run(chunk.words[lines], code[lines], [(n0 + int(m), int(q)) for m, q in zip(here, p)],
                           [(q, events[e0 + k][1]) for k, q in enumerate(at)])
            else:
                for m in here.tolist():
                    reader.mark(n0 + m)
            if cmd is not None:
                reader.command(cmd, n0 + i + 1)
            start = i + 1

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
        reader.push()
        planner = reader.planner
        planner.flush()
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
