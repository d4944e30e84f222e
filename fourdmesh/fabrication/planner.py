"""The planner: Marlin's look-ahead, for arrays of moves (the one planner of the estimator).

Each move is planned like the firmware's planner does (Marlin ``planner.cpp``):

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

Moves come in as arrays (:meth:`Planner.add`) and are planned in numpy. Blocks wait in the
queue until many are there, then run together (:meth:`Planner._run`): a block is executed as
the firmware executes it, when ``window`` newer blocks are queued -- the backward pass over
exactly those blocks -- so when it runs does not change its time. A stop (:meth:`flush`)
runs everything. Memory is bounded by the batch size, whatever the program's length.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .machine import at_or_before

_MIN_PLANNER_SPEED = 0.05  # mm/s (Marlin MINIMUM_PLANNER_SPEED)
_BATCH = 1 << 15  # blocks queued before a run: big enough that numpy's per-call cost vanishes
_NEAR = 4  # blocks the backward pass looks at first (most chains meet a junction cap by then)
_COLS = ("length", "accel", "v_nom", "v_junction")
_QCOLS = _COLS + ("pad", "dwell")  # a pad: the zero-length block of a stop, no speed crosses it
_PAD = {"length": 0.0, "accel": 1.0, "v_nom": 1.0, "v_junction": 0.0}


@dataclass
class MotionLimits:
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
    def from_profile(cls, profile) -> "MotionLimits":
        m = profile.motion
        axes = ("x", "y", "z", "e")
        feed = {a.upper(): float(getattr(m.max_feedrate_mm_s, a)) for a in axes}
        accel = {a.upper(): float(getattr(m.max_accel_mm_s2, a)) for a in axes}
        jerk = {a.upper(): float(getattr(m.jerk_mm_s, a)) for a in axes} if m.jerk_mm_s is not None else None
        jd = float(m.junction_deviation_mm) if m.junction_deviation_mm is not None else None
        return cls(feed, accel, float(m.print_accel_mm_s2), float(m.travel_accel_mm_s2), accel["E"], jd, jerk)

    def apply(self, code: str, p: dict[str, float]) -> None:
        """Follow M201/M203/M204/M205/M220 with words ``p``; other codes change nothing."""
        if code == "M204":
            if "S" in p:
                self.print_accel = self.travel_accel = p["S"]
            self.print_accel = p.get("P", self.print_accel)
            self.travel_accel = p.get("T", self.travel_accel)
            self.retract_accel = p.get("R", self.retract_accel)
        elif code == "M201":
            for axis in "XYZE":
                if axis in p and p[axis] > 0:
                    self.max_accel[axis] = p[axis]
        elif code == "M203":
            for axis in "XYZE":
                if axis in p and p[axis] > 0:
                    self.max_feed[axis] = p[axis]
        elif code == "M205":
            if "J" in p and p["J"] > 0:
                self.junction_dev = p["J"]
            if self.jerk is not None:
                for axis in "XYZE":
                    if axis in p and p[axis] > 0:
                        self.jerk[axis] = p[axis]
        elif code == "M220" and "S" in p and p["S"] > 0:
            self.feed_percent = p["S"]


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

    def __init__(self, limits: MotionLimits, window: int = 16):
        self.limits = limits
        self.window = max(1, int(window))
        self.queue: list[dict] = []  # column blocks not yet executed, oldest first
        self.queued = 0
        self._time_s = 0.0
        self.executed = 0  # blocks executed so far
        self.added = 0
        # Exit speed of the last executed block; inf after a stop, so that a block may start at
        # its own junction speed (0 with junction deviation, the jerk-safe speed with jerk).
        self.v_exec_exit = math.inf
        self.prev: tuple | None = None  # (unit (4,), v_nom, jerk-safe speed) of the last block added
        self.pending: deque[tuple[int, int]] = deque()  # (line index, blocks added before it)
        self.checkpoints: list[tuple[int, float]] = []
        self.added_real = 0  # blocks added, stops' pads not counted
        self.stop_real = self.stop_padded = 0  # blocks (real, all) added up to the last stop
        self.pending_clocks: deque[tuple] = deque()  # (key, blocks executed when it is read)
        self.clock_times: dict = {}

    @property
    def time_s(self) -> float:
        """Time of the blocks executed so far -- all but the last ``window`` since a stop -- and dwells."""
        self._run(self.window)
        return self._time_s

    def mark(self, line_index: int) -> None:
        """Record the time at which every move added so far has run (resolved on execution)."""
        self._mark_at(line_index, self.added)

    def _mark_at(self, line_index: int, added: int) -> None:
        if self.executed >= added:
            self.checkpoints.append((line_index, self._time_s))
        else:
            self.pending.append((line_index, added))

    def dwell(self, seconds: float) -> None:
        """G4: stop, then wait."""
        self.flush()
        self._time_s += max(0.0, seconds)

    def add(self, dx, dy, dz, de, feed_mm_s, marks: Iterable[tuple] = (), settings=None,
            stops: Iterable[tuple[int, float]] = (), clocks: Iterable[tuple] = ()) -> None:
        """Queue moves by their axis deltas (mm) at their feedrates (mm/s): arrays (or numbers).

        ``marks`` are ``(line index, p)`` or ``(line index, p, k)``: a :meth:`mark` made after
        the first ``p`` of these moves and the first ``k`` stops (default: the stops before
        move ``p``). ``settings``: per-move (print, travel, retract accel, feed percent), see
        :func:`_blocks`. ``stops`` are ``(p, dwell s)``: a stop (as :meth:`flush`, then a
        dwell) after the first ``p`` moves, in order (or a (k, 2) array of them) -- planned inside the arrays, as a
        zero-length block that no speed crosses. ``clocks`` are ``(key, p, k)``: the time the
        firmware has executed when it reads a command there (:meth:`clock`), into
        :attr:`clock_times` once known.
        """
        moves = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (dx, dy, dz, de, feed_mm_s))
        keep, blk = _blocks(self.limits, *moves, settings=settings)
        stops = np.asarray(stops if len(stops) else np.zeros((0, 2)), dtype=float).reshape(-1, 2)
        stop_p = stops[:, 0].astype(np.int64)
        before = np.concatenate([[0], np.cumsum(keep)])  # blocks made before move p
        stop_at = before[stop_p]  # real blocks of this add before each stop
        n = len(blk["length"])
        lim = self.limits
        if n:
            if lim.junction_dev is not None:
                blk["v_junction"] = _jd_junctions(lim.junction_dev, blk, self.prev)
                safe = None
            else:
                blk["v_junction"], safe = _jerk_junctions(lim.jerk, blk, self.prev)
            after_stop = stop_at[stop_at < n]  # the block after a stop starts as after flush(): no previous block
            blk["v_junction"][after_stop] = 0.0 if safe is None else safe[after_stop]
            last = n - 1
            self.prev = (tuple(float(blk[u][last]) for u in ("ux", "uy", "uz", "ue")), float(blk["v_nom"][last]),
                         float(safe[last]) if safe is not None else 0.0)
        if len(stop_at) and stop_at[-1] >= n:
            self.prev = None
        cols = {k: blk[k] for k in _COLS if n} if n else {k: np.zeros(0) for k in _COLS}
        cols["pad"] = np.zeros(n, bool)
        cols["dwell"] = np.zeros(n)
        if len(stop_at):  # the pads among the blocks: each block moves up by the stops before it
            at = at_or_before(stop_at, n) + np.arange(n)
            for k, value in (*_PAD.items(), ("pad", True), ("dwell", 0.0)):
                col = np.full(n + len(stop_at), value, dtype=cols[k].dtype)
                col[at] = cols[k]
                cols[k] = col
            cols["dwell"][stop_at + np.arange(len(stop_at))] = np.where(stops[:, 1] > 0, stops[:, 1], 0.0)
        # Where marks and clocks fall among the blocks and pads of this add.
        base, base_real = self.added, self.added_real
        stop_padded = (base + stop_at + np.arange(len(stop_at)) + 1).tolist()  # just after each pad
        stop_real = (base_real + stop_at).tolist()
        for mark in marks:
            line, p = mark[0], mark[1]
            k = mark[2] if len(mark) > 2 else int(np.searchsorted(stop_p, p))
            self._mark_at(line, base + int(before[p]) + k)
        clocks = list(clocks)
        if clocks:
            keys, p, k = zip(*clocks)
            k = np.asarray(k, np.int64)
            q_real = base_real + before[np.asarray(p, np.int64)]
            # After the last stop before each (its k-th), or the last one before this add.
            last_real = np.asarray([self.stop_real] + stop_real, np.int64)[k]
            last_padded = np.asarray([self.stop_padded] + stop_padded, np.int64)[k]
            run = q_real - self.window  # the firmware runs a block once `window` newer ones are queued
            at = np.where(run <= last_real, last_padded, run + (last_padded - last_real)).tolist()
            for key, a in zip(keys, at):
                if self.executed >= a:
                    self.clock_times[key] = self._time_at(a)
                else:
                    self.pending_clocks.append((key, a))
        if len(stop_at):
            self.stop_real, self.stop_padded = stop_real[-1], stop_padded[-1]
        total = len(cols["length"])
        if not total:
            return
        self.queue.append(cols)
        self.queued += total
        self.added += total
        self.added_real += n
        if self.queued >= _BATCH:
            self._run(self.window)

    def clock(self, key) -> None:
        """What :meth:`add`'s ``clocks`` record, here: the executed time as a command read now sees it."""
        self.add(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), clocks=[(key, 0, 0)])

    def _time_at(self, at: int) -> float:
        # Only the last executed time is kept; a clock is resolved at or before it executes.
        return self._time_s

    def flush(self) -> None:
        """Run everything queued and come to a stop (dwell, M400, heating, end of file)."""
        self._run(0)
        self.v_exec_exit = math.inf
        self.prev = None
        self.stop_real, self.stop_padded = self.added_real, self.added

    def _run(self, keep: int) -> None:
        """Execute all but the newest ``keep`` queued blocks."""
        n_exec = self.queued - keep
        if n_exec <= 0:
            return
        w = self.window
        pad = {"length": np.zeros(w), "accel": np.ones(w), "v_nom": np.ones(w), "v_junction": np.zeros(w),
               "pad": np.zeros(w, bool), "dwell": np.zeros(w)}
        cols = {k: np.concatenate([q[k] for q in self.queue] + [pad[k]]) for k in _QCOLS}
        times, exits = _execute_window(cols, n_exec, w, self.v_exec_exit)
        cum = np.cumsum(np.concatenate([[self._time_s], times]))
        executed0 = self.executed
        self.executed += n_exec
        self._time_s = float(cum[-1])
        self.v_exec_exit = float(exits[-1])
        while self.pending and self.pending[0][1] <= self.executed:
            line, added = self.pending.popleft()
            self.checkpoints.append((line, float(cum[added - executed0])))
        while self.pending_clocks and self.pending_clocks[0][1] <= self.executed:
            key, at = self.pending_clocks.popleft()
            self.clock_times[key] = float(cum[at - executed0])
        total = self.queued
        self.queued = total - n_exec
        self.queue = [{k: cols[k][n_exec:total] for k in _QCOLS}] if self.queued else []


def _blocks(lim: MotionLimits, dx, dy, dz, de, feed_mm_s, settings=None):
    """Planner.add's block parameters for arrays of moves: (moves kept, columns).

    ``settings``: (print, travel, retract accel, feed percent) per move (arrays, or a number for
    one that is the same for all), when M204 or M220 changed them among these moves; else the
    limits' own.
    """
    dx, dy, dz, de, feed = (np.asarray(a, dtype=float) for a in (dx, dy, dz, de, feed_mm_s))
    xyz2 = dx * dx + dy * dy + dz * dz
    move = xyz2 > 1e-18
    keep = move | (de > 1e-9) | (de < -1e-9)
    every = bool(keep.all())
    if not every:
        dx, dy, dz, de, feed, xyz2, move = (a[keep] for a in (dx, dy, dz, de, feed, xyz2, move))
    if settings is None:
        p_acc, t_acc, r_acc, percent = lim.print_accel, lim.travel_accel, lim.retract_accel, lim.feed_percent
    else:
        p_acc, t_acc, r_acc, percent = (a if np.ndim(a) == 0 or every else np.asarray(a, dtype=float)[keep]
                                        for a in settings)
    length = np.where(move, np.sqrt(xyz2), np.abs(de))
    accel = np.where(move, np.where(de > 1e-12, p_acc, t_acc), r_acc)
    inv = 1.0 / length
    unit = {"ux": dx * inv, "uy": dy * inv, "uz": dz * inv, "ue": de * inv}
    v_nom = np.array(feed * percent * 0.01, dtype=float)  # own arrays: capped in place below
    accel = np.array(accel, dtype=float, copy=None)
    for axis, u in zip("XYZE", unit.values()):
        au = np.abs(u)
        # An axis that does not move (au == 0) never caps: 0 > limit is false (limits are positive).
        over = v_nom * au > lim.max_feed[axis]
        if over.any():
            v_nom[over] = lim.max_feed[axis] / au[over]
        over = accel * au > lim.max_accel[axis]
        if over.any():
            accel[over] = lim.max_accel[axis] / au[over]
    v_nom = np.where(v_nom > _MIN_PLANNER_SPEED, v_nom, _MIN_PLANNER_SPEED)
    return keep, {"length": length, "accel": accel, "v_nom": v_nom, **unit}


def _jd_junctions(jd: float, blk: dict, prev: tuple | None) -> np.ndarray:
    """Planner._junction (junction deviation) for every block, each after the one before."""
    def shifted(a, first):
        return np.concatenate([[first], a[:-1]])

    p_unit = prev[0] if prev is not None else (0.0, 0.0, 0.0, 0.0)
    px, py, pz, pe = (shifted(blk[u], p_unit[i]) for i, u in enumerate(("ux", "uy", "uz", "ue")))
    bx, by, bz, be = blk["ux"], blk["uy"], blk["uz"], blk["ue"]
    v_nom, accel, length = blk["v_nom"], blk["accel"], blk["length"]
    p_nom = shifted(v_nom, prev[1] if prev is not None else 1.0)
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


def _execute_window(cols: dict, n_exec: int, window: int, v_exit_before: float) -> tuple[np.ndarray, np.ndarray]:
    """Run the first ``n_exec`` blocks as Planner._execute_one does, each when ``window``
    newer blocks are queued: its entry limit from the backward pass over those blocks,
    its entry the previous block's exit."""
    if n_exec == 0:
        return np.zeros(0), np.zeros(0)
    length, accel, v_nom, v_junction = cols["length"], cols["accel"], cols["v_nom"], cols["v_junction"]
    reach2 = 2.0 * accel * length
    f = np.arange(n_exec)
    v_next2 = np.zeros(n_exec)
    v = np.empty(n_exec)
    # The backward pass from the newest block, all windows at once -- first over the nearest
    # few blocks only. A chain that meets a junction cap there has the cap's exact value from
    # that block on, whatever lies beyond it (the pass is monotone, and the full window only
    # starts higher): only the chains that met none are run over the whole window.
    near = min(window, _NEAR)
    capped = np.zeros(n_exec, bool)
    for m in range(near, 0, -1):
        np.add(v_next2, reach2[m:m + n_exec], out=v)
        np.sqrt(v, out=v)
        capped |= v >= v_junction[m:m + n_exec]
        np.minimum(v, v_junction[m:m + n_exec], out=v)  # no NaN here: minimum is "vj if v > vj else v"
        np.multiply(v, v, out=v_next2)
    if near < window and not capped.all():
        sub = np.flatnonzero(~capped)
        sub_next2 = np.zeros(len(sub))
        for m in range(window, 0, -1):
            at = sub + m
            sub_v = np.minimum(np.sqrt(sub_next2 + reach2[at]), v_junction[at])
            sub_next2 = sub_v * sub_v
        v[sub], v_next2[sub] = sub_v, sub_next2
    y = v  # the next block's entry limit: this block's exit limit
    vb = np.sqrt(v_next2 + reach2[:n_exec])
    vb = np.where(vb > v_junction[:n_exec], v_junction[:n_exec], vb)
    vn, r2 = v_nom[:n_exec], reach2[:n_exec]

    pads = cols["pad"][:n_exec]
    any_pad = bool(pads.any())

    def exit_of(idx, prev_exit):
        every = idx is f  # all blocks: the columns themselves, not picked
        b, yi, ni = (vb, y, vn) if every else (vb[idx], y[idx], vn[idx])
        entry = np.where(prev_exit < b, prev_exit, b)
        reach = np.sqrt(entry * entry + (r2 if every else r2[idx]))
        out = np.where(reach < yi, reach, yi)
        out = np.where(ni < out, ni, out)
        if any_pad:  # after a stop's pad the next block may start at its own limit, as after flush()
            out = np.where(pads if every else pads[idx], math.inf, out)
        return entry, out

    # Each exit depends on the one before (through the entry); iterate from the upper bound
    # (no acceleration limit) down to the fixed point, recomputing only after a change.
    exits = np.where(vn < y, vn, y)
    if any_pad:
        exits[pads] = math.inf
    # A block's entry is kept from its last recomputation: that one saw its predecessor's final exit.
    entry, new = exit_of(f, np.concatenate([[v_exit_before], exits[:-1]]))  # the first round: every block
    idx = np.flatnonzero(new != exits) + 1
    exits = new
    idx = idx[idx < n_exec]
    while idx.size:
        prev_exit = np.where(idx == 0, v_exit_before, exits[np.maximum(idx - 1, 0)])
        entry[idx], new = exit_of(idx, prev_exit)
        changed = idx[new != exits[idx]]
        exits[idx] = new
        idx = changed + 1
        idx = idx[idx < n_exec]
    times = _trapezoid_times(length[:n_exec], entry, exits, vn, accel[:n_exec])
    if any_pad:
        times = np.where(pads, cols["dwell"][:n_exec], times)
    return times, exits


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


def _jerk_junctions(jerk: dict, blk: dict, prev: tuple | None) -> tuple[np.ndarray, np.ndarray]:
    """Junction speeds with classic jerk (Marlin without junction deviation): per-axis speed
    steps at most the axis's jerk; and each block's jerk-safe speed from a stop."""
    v_nom = blk["v_nom"]
    units = [blk[u] for u in ("ux", "uy", "uz", "ue")]
    safe = v_nom
    for axis, u in zip("XYZE", units):
        v = np.abs(u * v_nom)
        safe = np.where(v > jerk[axis], np.minimum(safe, v_nom * jerk[axis] / np.where(v > 0, v, 1.0)), safe)

    def shifted(a, first):
        return np.concatenate([[first], a[:-1]])

    p_unit, p_nom, p_safe = prev if prev is not None else ((0.0, 0.0, 0.0, 0.0), 1.0, 0.0)
    v_junction = np.where(shifted(v_nom, p_nom) < v_nom, shifted(v_nom, p_nom), v_nom)  # min(prev, this)
    factor = np.ones(len(v_nom))
    for i, (axis, u) in enumerate(zip("XYZE", units)):
        v_exit = shifted(u, p_unit[i]) * v_junction
        v_entry = u * v_junction
        step = np.where(v_exit * v_entry >= 0, np.abs(v_exit - v_entry),
                        np.maximum(np.abs(v_exit), np.abs(v_entry)))
        over = step * factor > jerk[axis]
        factor = np.where(over, jerk[axis] / np.where(over, step, 1.0), factor)
    v_junction = v_junction * factor
    prev_safe = shifted(safe, p_safe)
    v_junction = np.where((prev_safe > v_junction * 0.99) & (safe > v_junction * 0.99), safe, v_junction)
    if prev is None:
        v_junction[0] = safe[0]
    return v_junction, safe
