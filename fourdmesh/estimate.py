"""Print time and filament from G-code, planned as Marlin plans it.

Length / feedrate alone is off by 2-3x on the short raster lines of a 4DMesh pattern: the
head never reaches the programmed speed between the 90 and 180 degree turns. So each move
is planned like the firmware's planner does (Marlin ``planner.cpp``):

* nominal speed: the programmed feedrate (times M220), capped so that no axis -- E
  included -- exceeds its maximum feedrate;
* acceleration: print (M204 P) for moves that extrude, travel (M204 T) for the others,
  retract (M204 R, else the E axis limit) for extruder-only moves, then capped so that no
  axis exceeds its own maximum acceleration;
* junction speed between two moves: junction deviation (``v^2 = a * delta * sin(theta/2)
  / (1 - sin(theta/2))``, theta the angle between the moves, plus Marlin's small-segment
  arc limit) or, without it, classic per-axis jerk;
* trapezoidal velocity profiles with look-ahead over a bounded window (the planner's
  buffer, ``motion.planner_moves``): a move is executed -- its speeds frozen -- when the
  window is full, with the newest move planned to stop.

Dwells (G4) and commands that empty the planner (M400, M109, M190, G28, G29) force a stop.
Heating (M109/M190) is estimated apart from the motion time from assumed heating rates,
because it depends on the machine and the room more than on the file.

Streams: memory is bounded by the planner window, whatever the file's length.

A program generator that has its moves as numbers (:mod:`fourdmesh.gcode`) feeds them to
:class:`EstimateStream` as arrays: :meth:`Planner.add_many` plans them in numpy with the
same floating-point steps, so the result equals :func:`estimate_lines` on the text, bit
for bit, at a small fraction of the cost of parsing it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from .errors import GcodeError
from .gcodeparse import open_gcode_text, parse_line

# Marlin's feedrate before the first F word (``feedrate_mm_s`` = 1500 mm/min).
DEFAULT_FEED_MM_MIN = 1500.0
# Assumed heater ramps for the heat-up estimate (a 0.8 mm hotend, a large bed).
HOTEND_HEAT_C_PER_S = 2.0
BED_HEAT_C_PER_S = 0.5
AMBIENT_C = 25.0
_MIN_PLANNER_SPEED = 0.05  # mm/s (Marlin MINIMUM_PLANNER_SPEED)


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


@dataclass
class _Limits:
    """Motion settings, changed on the fly by M201/M203/M204/M205/M220."""

    max_feed: dict[str, float]  # mm/s per axis
    max_accel: dict[str, float]  # mm/s^2 per axis
    print_accel: float
    travel_accel: float
    retract_accel: float
    junction_dev: float | None
    jerk: dict[str, float] | None
    feed_percent: float = 100.0

    @classmethod
    def from_profile(cls, profile) -> "_Limits":
        m = profile.motion
        axes = ("x", "y", "z", "e")
        feed = {a.upper(): float(getattr(m.max_feedrate_mm_s, a)) for a in axes}
        accel = {a.upper(): float(getattr(m.max_accel_mm_s2, a)) for a in axes}
        jerk = {a.upper(): float(getattr(m.jerk_mm_s, a)) for a in axes} if m.jerk_mm_s is not None else None
        jd = float(m.junction_deviation_mm) if m.junction_deviation_mm is not None else None
        return cls(feed, accel, float(m.print_accel_mm_s2), float(m.travel_accel_mm_s2), accel["E"], jd, jerk)


class _Block:
    __slots__ = ("length", "accel", "v_nom", "v_junction", "v_back", "unit")

    def __init__(self, length, accel, v_nom, unit):
        self.length = length
        self.accel = accel
        self.v_nom = v_nom
        self.unit = unit  # (ux, uy, uz, ue) over the move's length
        self.v_junction = 0.0  # the most this block may enter at
        self.v_back = 0.0  # the most it may enter at and still stop by the window's end


def trapezoid_time_s(length_mm: float, v_entry: float, v_exit: float, v_cruise: float, accel: float) -> float:
    """Time of one move: accelerate from v_entry, cruise, decelerate to v_exit (mm, mm/s)."""
    if length_mm <= 0:
        return 0.0
    v_entry, v_exit = min(v_entry, v_cruise), min(v_exit, v_cruise)
    d_acc = (v_cruise * v_cruise - v_entry * v_entry) / (2 * accel)
    d_dec = (v_cruise * v_cruise - v_exit * v_exit) / (2 * accel)
    if d_acc + d_dec <= length_mm:
        return (v_cruise - v_entry) / accel + (v_cruise - v_exit) / accel + (length_mm - d_acc - d_dec) / v_cruise
    # Never reaches cruise: a triangle peaking where the two ramps meet.
    v_peak = math.sqrt(max((2 * accel * length_mm + v_entry * v_entry + v_exit * v_exit) / 2, 0.0))
    v_peak = max(v_peak, v_entry, v_exit)
    return (v_peak - v_entry) / accel + (v_peak - v_exit) / accel


class Planner:
    """Marlin-like look-ahead over a window of ``window`` moves; accumulates executed time."""

    def __init__(self, limits: _Limits, window: int = 16):
        self.limits = limits
        self.window = max(1, int(window))
        self.queue: deque[_Block] = deque()
        self.time_s = 0.0
        self.executed = 0  # blocks executed so far
        self.added = 0
        # Exit speed of the last executed block; inf after a stop, so that a block may start at
        # its own junction speed (0 with junction deviation, the jerk-safe speed with jerk).
        self.v_exec_exit = math.inf
        self.prev: _Block | None = None  # last block added (for the junction)
        self.prev_safe = 0.0
        self.pending: deque[tuple[int, int]] = deque()  # (line index, blocks added before it)
        self.checkpoints: list[tuple[int, float]] = []

    def mark(self, line_index: int) -> None:
        """Record the time at which every move added so far has run (resolved on execution)."""
        if self.executed >= self.added:
            self.checkpoints.append((line_index, self.time_s))
        else:
            self.pending.append((line_index, self.added))

    # -- adding -------------------------------------------------------------------
    def add(self, dx: float, dy: float, dz: float, de: float, feed_mm_s: float) -> None:
        """Queue a move by its axis deltas (mm) at a feedrate (mm/s). Unrolled: this is the hot loop."""
        lim = self.limits
        xyz2 = dx * dx + dy * dy + dz * dz
        if xyz2 > 1e-18:
            length = math.sqrt(xyz2)
            accel = lim.print_accel if de > 1e-12 else lim.travel_accel
        elif de > 1e-9 or de < -1e-9:
            length = abs(de)
            accel = lim.retract_accel
        else:
            return
        inv = 1.0 / length
        ux, uy, uz, ue = dx * inv, dy * inv, dz * inv, de * inv
        v_nom = feed_mm_s * lim.feed_percent * 0.01
        mf, ma = lim.max_feed, lim.max_accel
        if ux:
            au = ux if ux > 0 else -ux
            if v_nom * au > mf["X"]:
                v_nom = mf["X"] / au
            if accel * au > ma["X"]:
                accel = ma["X"] / au
        if uy:
            au = uy if uy > 0 else -uy
            if v_nom * au > mf["Y"]:
                v_nom = mf["Y"] / au
            if accel * au > ma["Y"]:
                accel = ma["Y"] / au
        if uz:
            au = uz if uz > 0 else -uz
            if v_nom * au > mf["Z"]:
                v_nom = mf["Z"] / au
            if accel * au > ma["Z"]:
                accel = ma["Z"] / au
        if ue:
            au = ue if ue > 0 else -ue
            if v_nom * au > mf["E"]:
                v_nom = mf["E"] / au
            if accel * au > ma["E"]:
                accel = ma["E"] / au
        block = _Block(length, accel, v_nom if v_nom > _MIN_PLANNER_SPEED else _MIN_PLANNER_SPEED,
                       (ux, uy, uz, ue))
        block.v_junction = self._junction(block)
        self._push(block)

    def _junction(self, block: _Block) -> float:
        prev = self.prev
        if self.limits.junction_dev is None:
            return self._jerk_junction(block)
        if prev is None:
            return 0.0
        px, py, pz, pe = prev.unit
        bx, by, bz, be = block.unit
        norm2 = (px * px + py * py + pz * pz + pe * pe) * (bx * bx + by * by + bz * bz + be * be)
        cos_theta = -(px * bx + py * by + pz * bz + pe * be) / math.sqrt(norm2)  # Marlin's junction_cos_theta
        v_max = prev.v_nom if prev.v_nom < block.v_nom else block.v_nom
        if cos_theta > 0.999999:  # a full reversal: stop
            return _MIN_PLANNER_SPEED
        if cos_theta < -0.999999:  # straight on
            return v_max
        sin_half = math.sqrt(0.5 * (1.0 - cos_theta))
        v2 = block.accel * self.limits.junction_dev * sin_half / (1.0 - sin_half)
        # Marlin 2.0.9+: a short segment at a gentle turn is part of an arc; cap by its radius.
        if block.length < 1.0 and cos_theta < -0.7071:
            deflection = math.pi - math.acos(cos_theta)
            v2 = min(v2, block.length / max(deflection, 1e-9) * block.accel)
        v = math.sqrt(v2)
        if v > v_max:
            v = v_max
        return v if v > _MIN_PLANNER_SPEED else _MIN_PLANNER_SPEED

    def _jerk_junction(self, block: _Block) -> float:
        """Classic jerk (Marlin without junction deviation): per-axis speed steps <= jerk."""
        jerk = self.limits.jerk
        speeds = [u * block.v_nom for u in block.unit]
        safe = block.v_nom
        for axis, v in zip("XYZE", speeds):
            if abs(v) > jerk[axis]:
                safe = min(safe, block.v_nom * jerk[axis] / abs(v))
        prev = self.prev
        if prev is None:
            self.prev_safe = safe
            return safe
        v_junction = min(prev.v_nom, block.v_nom)
        factor = 1.0
        for i, axis in enumerate("XYZE"):
            v_exit = prev.unit[i] * v_junction
            v_entry = block.unit[i] * v_junction
            step = abs(v_exit - v_entry) if v_exit * v_entry >= 0 else max(abs(v_exit), abs(v_entry))
            if step * factor > jerk[axis]:
                factor = jerk[axis] / step
        v_junction *= factor
        if self.prev_safe > v_junction * 0.99 and safe > v_junction * 0.99:
            v_junction = safe
        self.prev_safe = safe
        return v_junction

    def _push(self, block: _Block) -> None:
        queue = self.queue
        queue.append(block)
        self.prev = block
        self.added += 1
        # Backward pass: the newest block must be able to stop; walk back until nothing changes.
        v_next2 = 0.0
        for b in reversed(queue):
            v_back = math.sqrt(v_next2 + 2.0 * b.accel * b.length)
            if v_back > b.v_junction:
                v_back = b.v_junction
            if v_back == b.v_back and b is not block:
                break
            b.v_back = v_back
            v_next2 = v_back * v_back
        if len(queue) > self.window:
            self._execute_one()

    # -- executing ------------------------------------------------------------------
    def _execute_one(self) -> None:
        b = self.queue.popleft()
        v_entry = self.v_exec_exit if self.v_exec_exit < b.v_back else b.v_back
        v_exit = self.queue[0].v_back if self.queue else 0.0
        reach = math.sqrt(v_entry * v_entry + 2.0 * b.accel * b.length)
        if reach < v_exit:
            v_exit = reach
        if b.v_nom < v_exit:
            v_exit = b.v_nom
        self.time_s += trapezoid_time_s(b.length, v_entry, v_exit, b.v_nom, b.accel)
        self.v_exec_exit = v_exit
        self.executed += 1
        while self.pending and self.pending[0][1] <= self.executed:
            self.checkpoints.append((self.pending.popleft()[0], self.time_s))

    def flush(self) -> None:
        """Run everything queued and come to a stop (dwell, M400, heating, end of file)."""
        while self.queue:
            self._execute_one()
        self.v_exec_exit = math.inf
        self.prev = None
        self.prev_safe = 0.0

    # -- many moves at once -----------------------------------------------------------
    def add_many(self, dx, dy, dz, de, feed_mm_s, marks: Iterable[tuple[int, int]] = ()) -> None:
        """:meth:`add` for arrays of moves, with the same floating-point steps in numpy.

        The result -- executed time, queue, checkpoints -- is bit for bit what calling
        :meth:`add` on each move would give. ``marks`` are ``(line index, p)``: a
        :meth:`mark` made after the first ``p`` of these moves.
        """
        marks = list(marks)
        if self.limits.junction_dev is None or len(dx) < 4 * self.window:
            self._add_each(dx, dy, dz, de, feed_mm_s, marks)
            return
        keep, blk = _blocks(self.limits, dx, dy, dz, de, feed_mm_s)
        before = np.concatenate([[0], np.cumsum(keep)])  # blocks made before move p
        for line, p in marks:
            self._mark_at(line, self.added + int(before[p]))
        if not len(blk["length"]):
            return
        blk["v_junction"] = _jd_junctions(self.limits.junction_dev, blk, self.prev)
        queued = list(self.queue)
        cols = {k: np.concatenate([[getattr(b, k) for b in queued], blk[k]])
                for k in ("length", "accel", "v_nom", "v_junction")}
        n_new = len(blk["length"])
        total = len(queued) + n_new
        n_exec = max(0, total - self.window)
        times = _execute_window(cols, n_exec, self.window, self.v_exec_exit)
        if n_exec:
            exits = times.pop("exit")
            self.v_exec_exit = float(exits[-1])
            cum = np.cumsum(np.concatenate([[self.time_s], times["time"]]))
            executed0 = self.executed
            self.executed += n_exec
            self.time_s = float(cum[-1])
            while self.pending and self.pending[0][1] <= self.executed:
                line, added = self.pending.popleft()
                self.checkpoints.append((line, float(cum[added - executed0])))
        self.added += n_new
        # What is left in the window, as the block objects the scalar path uses.
        tail = []
        for j in range(max(n_exec, len(queued)), total):
            k = j - len(queued)
            b = _Block(float(blk["length"][k]), float(blk["accel"][k]), float(blk["v_nom"][k]),
                       tuple(float(blk[u][k]) for u in ("ux", "uy", "uz", "ue")))
            b.v_junction = float(blk["v_junction"][k])
            tail.append(b)
        self.queue = deque(queued[n_exec:] + tail)
        v_next2 = 0.0
        for b in reversed(self.queue):
            v_back = math.sqrt(v_next2 + 2.0 * b.accel * b.length)
            b.v_back = v_back if v_back <= b.v_junction else b.v_junction
            v_next2 = b.v_back * b.v_back
        self.prev = tail[-1]  # the newest block is never executed before the next arrives

    def _mark_at(self, line_index: int, added: int) -> None:
        if self.executed >= added:
            self.checkpoints.append((line_index, self.time_s))
        else:
            self.pending.append((line_index, added))

    def _add_each(self, dx, dy, dz, de, feed_mm_s, marks) -> None:
        """The scalar path (few moves, or classic jerk): add() one by one."""
        marks = sorted(marks, key=lambda m: m[1])
        j = 0
        rows = zip(np.asarray(dx).tolist(), np.asarray(dy).tolist(), np.asarray(dz).tolist(),
                   np.asarray(de).tolist(), np.asarray(feed_mm_s).tolist())
        for p, row in enumerate(rows):
            while j < len(marks) and marks[j][1] <= p:
                self.mark(marks[j][0])
                j += 1
            self.add(*row)
        for line, _ in marks[j:]:
            self.mark(line)


def _blocks(lim: _Limits, dx, dy, dz, de, feed_mm_s):
    """Planner.add's block parameters for arrays of moves: (moves kept, columns)."""
    dx, dy, dz, de, feed = (np.asarray(a, dtype=float) for a in (dx, dy, dz, de, feed_mm_s))
    xyz2 = dx * dx + dy * dy + dz * dz
    move = xyz2 > 1e-18
    keep = move | (de > 1e-9) | (de < -1e-9)
    dx, dy, dz, de, feed, xyz2, move = (a[keep] for a in (dx, dy, dz, de, feed, xyz2, move))
    length = np.where(move, np.sqrt(xyz2), np.abs(de))
    accel = np.where(move, np.where(de > 1e-12, lim.print_accel, lim.travel_accel), lim.retract_accel)
    inv = 1.0 / length
    unit = {"ux": dx * inv, "uy": dy * inv, "uz": dz * inv, "ue": de * inv}
    v_nom = feed * lim.feed_percent * 0.01
    v_nom = np.array(v_nom, dtype=float)  # own copies: capped in place below
    accel = np.array(accel, dtype=float)
    for axis, u in zip("XYZE", unit.values()):
        au = np.abs(u)
        # An axis that does not move (au == 0) never caps: 0 > limit is false, as add() skips it.
        over = (v_nom * au > lim.max_feed[axis]) & (au > 0)
        if over.any():
            v_nom[over] = lim.max_feed[axis] / au[over]
        over = (accel * au > lim.max_accel[axis]) & (au > 0)
        if over.any():
            accel[over] = lim.max_accel[axis] / au[over]
    v_nom = np.where(v_nom > _MIN_PLANNER_SPEED, v_nom, _MIN_PLANNER_SPEED)
    return keep, {"length": length, "accel": accel, "v_nom": v_nom, **unit}


def _jd_junctions(jd: float, blk: dict, prev: "_Block | None") -> np.ndarray:
    """Planner._junction (junction deviation) for every block, each after the one before."""
    def shifted(a, first):
        return np.concatenate([[first], a[:-1]])

    p_unit = prev.unit if prev is not None else (0.0, 0.0, 0.0, 0.0)
    px, py, pz, pe = (shifted(blk[u], p_unit[i]) for i, u in enumerate(("ux", "uy", "uz", "ue")))
    bx, by, bz, be = blk["ux"], blk["uy"], blk["uz"], blk["ue"]
    v_nom, accel, length = blk["v_nom"], blk["accel"], blk["length"]
    p_nom = shifted(v_nom, prev.v_nom if prev is not None else 1.0)
    with np.errstate(all="ignore"):
        norm2 = (px * px + py * py + pz * pz + pe * pe) * (bx * bx + by * by + bz * bz + be * be)
        cos_theta = -(px * bx + py * by + pz * bz + pe * be) / np.sqrt(norm2)
        v_max = np.where(p_nom < v_nom, p_nom, v_nom)
        sin_half = np.sqrt(0.5 * (1.0 - cos_theta))
        v2 = accel * jd * sin_half / (1.0 - sin_half)
        arc = (length < 1.0) & (cos_theta < -0.7071) & (cos_theta >= -0.999999)
        if arc.any():  # math.acos: numpy's arccos differs in the last bit
            deflection = math.pi - np.fromiter(map(math.acos, cos_theta[arc].tolist()), float)
            v2[arc] = np.minimum(v2[arc], length[arc] / np.maximum(deflection, 1e-9) * accel[arc])
        v = np.sqrt(v2)
    v = np.where(v > v_max, v_max, v)
    v = np.where(v > _MIN_PLANNER_SPEED, v, _MIN_PLANNER_SPEED)
    v = np.where(cos_theta > 0.999999, _MIN_PLANNER_SPEED, np.where(cos_theta < -0.999999, v_max, v))
    if prev is None:
        v[0] = 0.0
    return v


def _execute_window(cols: dict, n_exec: int, window: int, v_exit_before: float) -> dict:
    """Run the first ``n_exec`` blocks as Planner._execute_one does, each when ``window``
    newer blocks are queued: its entry limit from the backward pass over those blocks,
    its entry the previous block's exit."""
    if n_exec == 0:
        return {}
    length, accel, v_nom, v_junction = cols["length"], cols["accel"], cols["v_nom"], cols["v_junction"]
    reach2 = 2.0 * accel * length
    f = np.arange(n_exec)
    v_next2 = np.zeros(n_exec)
    v = np.empty(n_exec)
    for m in range(window, 0, -1):  # the backward pass from the newest block, all windows at once
        np.add(v_next2, reach2[m:m + n_exec], out=v)
        np.sqrt(v, out=v)
        np.minimum(v, v_junction[m:m + n_exec], out=v)  # no NaN here: minimum is "vj if v > vj else v"
        np.multiply(v, v, out=v_next2)
    y = v  # the next block's entry limit: this block's exit limit
    vb = np.sqrt(v_next2 + reach2[:n_exec])
    vb = np.where(vb > v_junction[:n_exec], v_junction[:n_exec], vb)
    vn, r2 = v_nom[:n_exec], reach2[:n_exec]

    def exit_of(idx, prev_exit):
        entry = np.where(prev_exit < vb[idx], prev_exit, vb[idx])
        reach = np.sqrt(entry * entry + r2[idx])
        out = np.where(reach < y[idx], reach, y[idx])
        return entry, np.where(vn[idx] < out, vn[idx], out)

    # Each exit depends on the one before (through the entry); iterate from the upper bound
    # (no acceleration limit) down to the fixed point, recomputing only after a change.
    exits = np.where(vn < y, vn, y)
    idx = f
    while idx.size:
        prev_exit = np.where(idx == 0, v_exit_before, exits[np.maximum(idx - 1, 0)])
        _, new = exit_of(idx, prev_exit)
        changed = idx[new != exits[idx]]
        exits[idx] = new
        idx = changed + 1
        idx = idx[idx < n_exec]
    entry, _ = exit_of(f, np.concatenate([[v_exit_before], exits[:-1]]))
    return {"time": _trapezoid_times(length[:n_exec], entry, exits, vn, accel[:n_exec]), "exit": exits}


def _trapezoid_times(length, v_entry, v_exit, v_cruise, accel) -> np.ndarray:
    """trapezoid_time_s over arrays (lengths > 0), step for step."""
    v_entry = np.where(v_cruise < v_entry, v_cruise, v_entry)
    v_exit = np.where(v_cruise < v_exit, v_cruise, v_exit)
    d_acc = (v_cruise * v_cruise - v_entry * v_entry) / (2 * accel)
    d_dec = (v_cruise * v_cruise - v_exit * v_exit) / (2 * accel)
    cruise = (v_cruise - v_entry) / accel + (v_cruise - v_exit) / accel + (length - d_acc - d_dec) / v_cruise
    v_peak = np.sqrt(np.maximum((2 * accel * length + v_entry * v_entry + v_exit * v_exit) / 2, 0.0))
    v_peak = np.maximum(np.maximum(v_peak, v_entry), v_exit)
    peak = (v_peak - v_entry) / accel + (v_peak - v_exit) / accel
    return np.where(d_acc + d_dec <= length, cruise, peak)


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
    """Follows the G-code state (modes, position, feed) and feeds the planner."""

    def __init__(self, profile, window: int | None):
        self.limits = _Limits.from_profile(profile)
        self.planner = Planner(self.limits, window or profile.motion.planner_moves)
        self.pos = {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}
        self.absolute = True
        self.abs_e = True  # Marlin boots in M82
        self.scale = 1.0  # G20 inches
        self.feed_mm_s = DEFAULT_FEED_MM_MIN / 60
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

    @property
    def now(self) -> float:
        return self.planner.time_s + self.heat_s

    def command(self, code: str, p: dict[str, float], line_no: int, text: str) -> None:
        self.commands += 1
        if code in ("G0", "G1", "G2", "G3"):
            self._move(code, p, line_no, text)
        elif code == "G4":
            self.planner.flush()
            dwell = p.get("S", 0.0) if "S" in p else p.get("P", 0.0) / 1000.0
            self.dwell_s += max(0.0, dwell)
            self.planner.time_s += max(0.0, dwell)
        elif code == "G90":
            self.absolute, self.abs_e = True, True
        elif code == "G91":
            self.absolute, self.abs_e = False, False
        elif code == "M82":
            self.abs_e = True
        elif code == "M83":
            self.abs_e = False
        elif code == "G92":
            for axis in "XYZE":
                if axis in p:
                    self.pos[axis] = p[axis] * (self.scale if axis != "E" else 1.0)
        elif code == "G20":
            self.scale = 25.4
        elif code == "G21":
            self.scale = 1.0
        elif code in ("G28", "G29", "M400"):
            self.planner.flush()
            if code == "G28":
                for axis in [a for a in "XYZ" if a in p] or ["X", "Y", "Z"]:
                    self.pos[axis] = 0.0
        elif code in ("M104", "M140", "M109", "M190"):
            self._heat(code, p)
        else:
            self._setting(code, p)

    def _heat(self, code: str, p: dict[str, float]) -> None:
        name = "hotend" if code in ("M104", "M109") else "bed"
        target = p.get("S", p.get("R"))
        if target is None or math.isnan(target):
            return
        if code in ("M104", "M140"):
            self.heaters.set(name, target, self.now)
            return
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

    def _move(self, code: str, p: dict[str, float], line_no: int, text: str) -> None:
        for value in p.values():
            if value != value or value in (math.inf, -math.inf):
                raise GcodeError(f"line {line_no}: a move with a missing or invalid number ({text})")
        pos = self.pos
        if "F" in p:
            if p["F"] <= 0:
                raise GcodeError(f"line {line_no}: feedrate must be positive ({text})")
            self.feed_mm_s = p["F"] * self.scale / 60.0
        s = self.scale
        x0, y0, z0, e0 = pos["X"], pos["Y"], pos["Z"], pos["E"]
        if self.absolute:
            x = p["X"] * s if "X" in p else x0
            y = p["Y"] * s if "Y" in p else y0
            z = p["Z"] * s if "Z" in p else z0
        else:
            x = x0 + p.get("X", 0.0) * s
            y = y0 + p.get("Y", 0.0) * s
            z = z0 + p.get("Z", 0.0) * s
        if "E" in p:
            e = p["E"] if self.abs_e else e0 + p["E"]
        else:
            e = e0
        dx, dy, dz, de = x - x0, y - y0, z - z0, e - e0
        if code in ("G2", "G3") and ("I" in p or "J" in p or "R" in p):
            dx, dy = self._arc_as_chord(code, p, dx, dy)
        pos["X"], pos["Y"], pos["Z"], pos["E"] = x, y, z, e
        self._advance(dx, dy, dz, de, z)

    def fast_move(self, words: list[str]) -> bool:
        """A G0/G1 of plain X/Y/Z/E/F words in mm, absolute XYZ: the common case, without dicts.

        Returns False (nothing done) for anything else; the general path then handles it.
        """
        if not self.absolute or self.scale != 1.0:
            return False
        pos = self.pos
        x, y, z, e = pos["X"], pos["Y"], pos["Z"], pos["E"]
        e_new, feed = e, None
        try:
            for w in words:
                c, v = w[0], float(w[1:])
                if v != v or v in (math.inf, -math.inf):
                    return False
                if c == "X":
                    x = v
                elif c == "Y":
                    y = v
                elif c == "E":
                    e_new = v if self.abs_e else e + v
                elif c == "Z":
                    z = v
                elif c == "F" and v > 0:
                    feed = v
                else:
                    return False
        except (ValueError, IndexError):
            return False
        if feed is not None:
            self.feed_mm_s = feed / 60.0
        dx, dy, dz, de = x - pos["X"], y - pos["Y"], z - pos["Z"], e_new - e
        pos["X"], pos["Y"], pos["Z"], pos["E"] = x, y, z, e_new
        self._advance(dx, dy, dz, de, z)
        return True

    def _advance(self, dx: float, dy: float, dz: float, de: float, z: float) -> None:
        if dx == 0 and dy == 0 and dz == 0 and de == 0:
            return
        self.moves += 1
        self.filament += de
        xyz = math.sqrt(dx * dx + dy * dy + dz * dz)
        if de > 0 and xyz > 0:
            self.extrude += xyz
            if z > self.max_z_extruded + 1e-6:
                self.max_z_extruded = z
                self.z_layers += 1
        else:
            self.travel += xyz
        self.planner.add(dx, dy, dz, de, self.feed_mm_s)

    def numeric_moves(self, x, y, z, e, f, marks) -> None:
        """fast_move + _advance for arrays of moves (NaN: no such word); see EstimateStream.moves."""
        pos = self.pos
        cols = []
        for axis, a in (("X", x), ("Y", y), ("Z", z)):
            a = np.concatenate([[pos[axis]], np.asarray(a, dtype=float)])
            cols.append(_fill_forward(a))
        e = np.asarray(e, dtype=float)
        e_abs = np.cumsum(np.concatenate([[pos["E"]], np.where(np.isnan(e), 0.0, e)]))  # e + v, in order
        feed_mm_s = _fill_forward(np.concatenate([[self.feed_mm_s], np.asarray(f, dtype=float) / 60.0]))[1:]
        dx, dy, dz, de = (np.diff(a) for a in (*cols, e_abs))
        moving = (dx != 0) | (dy != 0) | (dz != 0) | (de != 0)
        mark_moves = np.concatenate([[0], np.cumsum(moving)])
        marks = [(line, int(mark_moves[p])) for line, p in marks]
        dx, dy, dz, de, zz, fm = (a[moving] for a in (dx, dy, dz, de, cols[2][1:], feed_mm_s))
        self.moves += int(len(dx))
        self.filament = float(np.cumsum(np.concatenate([[self.filament], de]))[-1])
        xyz = np.sqrt(dx * dx + dy * dy + dz * dz)
        printing = (de > 0) & (xyz > 0)
        self.extrude = float(np.cumsum(np.concatenate([[self.extrude], np.where(printing, xyz, 0.0)]))[-1])
        self.travel = float(np.cumsum(np.concatenate([[self.travel], np.where(printing, 0.0, xyz)]))[-1])
        z_print = zz[printing]
        if len(z_print):
            runs = z_print[np.concatenate([[True], z_print[1:] != z_print[:-1]])]
            for z_mm in runs.tolist():
                if z_mm > self.max_z_extruded + 1e-6:
                    self.max_z_extruded = z_mm
                    self.z_layers += 1
        self.planner.add_many(dx, dy, dz, de, fm, marks)
        pos["X"], pos["Y"], pos["Z"] = (float(a[-1]) for a in cols)
        pos["E"] = float(e_abs[-1])
        if len(feed_mm_s):
            self.feed_mm_s = float(feed_mm_s[-1])

    def _arc_as_chord(self, code: str, p: dict[str, float], dx: float, dy: float) -> tuple[float, float]:
        """An arc is planned as one move along the chord's direction but the arc's length."""
        chord = math.hypot(dx, dy)
        if "R" in p:
            r = abs(p["R"] * self.scale)
            sweep = 2 * math.asin(min(1.0, chord / (2 * r))) if r > 0 else 0.0
        else:
            i, j = p.get("I", 0.0) * self.scale, p.get("J", 0.0) * self.scale
            r = math.hypot(i, j)
            a0 = math.atan2(-j, -i)
            a1 = math.atan2(dy - j, dx - i)
            sweep = (a1 - a0) % (2 * math.pi) if code == "G3" else (a0 - a1) % (2 * math.pi)
            if sweep < 1e-9:
                sweep = 2 * math.pi  # start == end: a full circle
        length = r * sweep
        if chord < 1e-9:
            return length, 0.0
        return dx / chord * length, dy / chord * length


def _fill_forward(a: np.ndarray) -> np.ndarray:
    """Each NaN replaced by the last number before it (a[0] must be a number)."""
    idx = np.where(np.isnan(a), 0, np.arange(len(a)))
    return a[np.maximum.accumulate(idx)]


def _fast_words(text: str) -> dict[str, float] | None:
    """Words of a G0/G1 written with spaces between them (what slicers and we write), no regex."""
    parts = text.split()
    if parts[0] not in ("G1", "G0", "g1", "g0"):
        return None
    params = {}
    try:
        for word in parts[1:]:
            params[word[0].upper()] = float(word[1:])
    except (ValueError, IndexError):
        return None
    return params


def estimate_lines(lines: Iterable[str], profile, *, checkpoint_every: int = 1000,
                   window: int | None = None, source: str = "G-code") -> Estimate:
    """Estimate a G-code program line by line.

    ``checkpoints`` holds ``(i, t)``: the time in seconds (motion and dwell, no heating) by
    which the printer has finished every line before 0-based line ``i``; one every
    ``checkpoint_every`` lines and one at each layer-change comment (``;LAYER_CHANGE`` or
    ``;LAYER:n``). ``window`` overrides the profile's planner size.
    """
    stream = EstimateStream(profile, checkpoint_every=checkpoint_every, window=window, source=source)
    stream.lines(lines)
    return stream.finish()


class EstimateStream:
    """:func:`estimate_lines` in pieces: text lines, and runs of moves given as numbers.

    A program generator that knows its moves as arrays (:mod:`fourdmesh.gcode`) estimates
    them with :meth:`moves` instead of writing and re-reading their text; the result is the
    one :func:`estimate_lines` gives on the whole text, to the last bit.
    """

    def __init__(self, profile, *, checkpoint_every: int = 1000, window: int | None = None,
                 source: str = "G-code"):
        self.reader = _Reader(profile, window)
        self.every = checkpoint_every
        self.source = source
        self.layer_change = self.layer_colon = 0
        self.n = 0  # lines read so far

    def lines(self, lines: Iterable[str]) -> None:
        reader, every = self.reader, self.every
        planner = reader.planner
        n = self.n - 1
        for n, line in enumerate(lines, self.n):
            text, sep, comment = line.partition(";")
            if sep:
                comment = comment.lstrip()
                if comment.startswith("LAYER_CHANGE"):
                    self.layer_change += 1
                    planner.mark(n)
                elif comment.startswith("LAYER:"):
                    self.layer_colon += 1
                    planner.mark(n)
            if every and n and n % every == 0:
                planner.mark(n)
            text = text.strip()
            if not text:
                continue
            if text[0] in "Nn":  # a numbered line from a host log: drop the number and checksum
                text = text.split("*", 1)[0].partition(" ")[2].strip()
                if not text:
                    continue
            words = text.split()
            if words[0] in ("G1", "G0") and reader.fast_move(words[1:]):
                reader.commands += 1
                continue
            fast = _fast_words(text)
            if fast is not None:
                reader.commands += 1
                reader._move("G1", fast, n + 1, text)
                continue
            cmd = parse_line(text)
            if cmd is None:
                continue
            if not cmd.code:
                # A bare modal move ("X10 Y5"); other words (host macros, text) are skipped.
                if cmd.text[0] in "XYZEFxyzef" and all(math.isfinite(v) for v in cmd.params.values()):
                    reader.command("G1", cmd.params, n + 1, cmd.text)
                continue
            reader.command(cmd.code, cmd.params, n + 1, cmd.text)
        self.n = n + 1

    @property
    def takes_moves(self) -> bool:
        """Whether :meth:`moves` may be used now (absolute XYZ in mm, relative E)."""
        reader = self.reader
        return reader.absolute and reader.scale == 1.0 and not reader.abs_e

    def moves(self, n_lines: int, move_lines, x, y, z, e, f, *, layer_change=(), layer_colon=()) -> None:
        """``n_lines`` lines of plain ``G0``/``G1`` moves and comments, as numbers.

        ``move_lines`` are the moves' 0-based indices within these lines (increasing);
        ``x, y, z`` absolute mm, ``e`` relative mm, ``f`` mm/min, NaN where the line has no
        such word. ``layer_change`` / ``layer_colon``: indices of the ``;LAYER_CHANGE`` and
        ``;LAYER:n`` comment lines. Needs absolute XYZ in mm and relative E (G90, G21, M83).
        """
        reader, n0 = self.reader, self.n
        if not self.takes_moves:
            raise GcodeError(f"{self.source}: numeric moves need G90, G21 and M83 in effect")
        move_lines = np.asarray(move_lines, dtype=np.int64)
        every = []
        if self.every:
            first = -(-max(n0, 1) // self.every) * self.every  # the first line index n > 0 with n % every == 0
            every = list(range(first - n0, n_lines, self.every))
        marks = sorted([int(i) for i in layer_change] + [int(i) for i in layer_colon] + every)
        self.layer_change += len(layer_change)
        self.layer_colon += len(layer_colon)
        marks_p = np.searchsorted(move_lines, np.asarray(marks, dtype=np.int64), side="left")
        reader.commands += len(move_lines)
        reader.numeric_moves(x, y, z, e, f, [(n0 + m, int(p)) for m, p in zip(marks, marks_p.tolist())])
        self.n = n0 + n_lines

    def finish(self) -> Estimate:
        reader = self.reader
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
