"""Position bookkeeping and a planner that drains in simulated time.

Simulated time runs `1 / time_scale` times faster than real time. With time_scale 0 motion
takes no real time at all: the simulated clock then only advances by the work done, so the
planner is always empty by the time anything looks at it.
"""

from __future__ import annotations

import math
from collections import deque

AXES = ("x", "y", "z", "e")
XYZ = ("x", "y", "z")
_KEYS = tuple((a, a.upper()) for a in AXES)


def move_time_s(length_mm: float, feed_mm_s: float, accel_mm_s2: float) -> float:
    """Rest-to-rest trapezoid (or triangle when the move is too short to reach feed)."""
    if length_mm <= 0 or feed_mm_s <= 0:
        return 0.0
    if length_mm >= feed_mm_s * feed_mm_s / accel_mm_s2:
        return length_mm / feed_mm_s + feed_mm_s / accel_mm_s2
    return 2.0 * math.sqrt(length_mm / accel_mm_s2)


class Planner:
    """Moves as a queue of simulated end times.

    `slots` is BLOCK_BUFFER_SIZE; Marlin's ring keeps one entry free, so slots - 1 moves fit.
    """

    def __init__(self, slots: int, time_scale: float, real0: float):
        self.capacity = slots - 1
        self.time_scale = time_scale
        self.real0 = real0
        self._ends_s: deque[float] = deque()
        self.tail_s = 0.0
        self.underruns = 0
        self.starved_s = 0.0  # simulated seconds the planner stood empty in those underruns
        self._moved = False
        self._excused = True

    def sim_now(self, t: float) -> float:
        if self.time_scale <= 0:
            return self.tail_s
        return (t - self.real0) / self.time_scale

    def real_at(self, sim_s: float) -> float:
        return self.real0 + sim_s * self.time_scale

    def occupancy(self, t: float) -> int:
        now_s = self.sim_now(t)
        while self._ends_s and self._ends_s[0] <= now_s + 1e-9:
            self._ends_s.popleft()
        return len(self._ends_s)

    def free(self, t: float) -> int:
        return self.capacity - self.occupancy(t)

    def next_slot_real(self, t: float) -> float:
        """Real time at which a planner slot is free (t if one is free now)."""
        if self.free(t) > 0:
            return t
        return self.real_at(self._ends_s[0])

    def drained_real(self, t: float) -> float:
        return max(t, self.real_at(self.tail_s)) if self.time_scale > 0 else t

    def add(self, duration_s: float, t: float, *, is_move: bool = True) -> float:
        """Plan a block; returns its simulated end time. The caller checks free() first."""
        now_s = self.sim_now(t)
        idle = now_s > self.tail_s + 1e-9
        if is_move:
            # An underrun: the planner ran dry while the host still had moves to send. Before
            # the first move and after a deliberate drain (M400, G28, heating) it is expected.
            if idle and self._moved and not self._excused and self.time_scale > 0:
                self.underruns += 1
                self.starved_s += now_s - self.tail_s
            self._moved = True
            self._excused = False
        start_s = max(now_s, self.tail_s)
        self.tail_s = start_s + duration_s
        self._ends_s.append(self.tail_s)
        return self.tail_s

    def excuse_drain(self) -> None:
        self._excused = True

    def clear(self, t: float) -> None:
        now_s = self.sim_now(t)
        self._ends_s.clear()
        self.tail_s = now_s
        self._excused = True


class Motion:
    """Marlin's current_position (native) plus the G92 workspace shift (logical = native + shift)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.homed: set[str] = set()
        self.native = {a: 0.0 for a in AXES}
        self.shift = {a: 0.0 for a in XYZ}
        self.relative_xyz = False
        self.relative_e = False
        self.feed_mm_s = 25.0  # Marlin's power-on feedrate (1500 mm/min)
        self.feed_percent = 100.0
        self.accel_mm_s2 = self.cfg.accel_mm_s2  # M204 changes it until the next reset
        if not hasattr(self, "extents"):  # survives resets: a safety figure for the whole run
            self.extents = {a: [math.inf, -math.inf] for a in XYZ}
            self.soft_endstop_clamps = 0

    def logical(self) -> dict:
        native, shift = self.native, self.shift
        return {"x": round(native["x"] + shift["x"], 5), "y": round(native["y"] + shift["y"], 5),
                "z": round(native["z"] + shift["z"], 5), "e": round(native["e"], 5)}

    def counts(self) -> dict:
        return {a: round(self.native[a] * self.cfg.steps_per_mm[a]) for a in XYZ}

    def linear_move(self, words: dict) -> float:
        """Apply a G0/G1; returns its simulated duration in s."""
        if "F" in words and words["F"] > 0:
            self.feed_mm_s = words["F"] / 60.0
        native = self.native
        old = dict(native)
        for axis, key in _KEYS:
            if key not in words:
                continue
            relative = self.relative_e if axis == "e" else self.relative_xyz
            if relative:
                native[axis] += words[key]
            else:
                native[axis] = words[key] - (self.shift[axis] if axis != "e" else 0.0)
        if self.cfg.build_volume_mm:
            self._apply_soft_endstops()
        self._note_extents(old)
        delta = {a: native[a] - old[a] for a in AXES}
        return self._duration_s(delta)

    def _apply_soft_endstops(self) -> None:
        """Marlin's apply_motion_limits(): homed axes are clamped to [0, size] without a word."""
        volume = self.cfg.build_volume_mm
        if not volume:
            return
        for axis, size_mm in zip(XYZ, volume):
            if axis in self.homed:
                clamped = min(max(self.native[axis], 0.0), size_mm)
                if abs(clamped - self.native[axis]) > 1e-9:
                    self.soft_endstop_clamps += 1
                    self.native[axis] = clamped

    def _note_extents(self, old: dict) -> None:
        native, extents = self.native, self.extents
        for axis in XYZ:
            span, a, b = extents[axis], old[axis], native[axis]
            lo, hi = (a, b) if a <= b else (b, a)
            if lo < span[0]:
                span[0] = lo
            if hi > span[1]:
                span[1] = hi

    def extents_mm(self) -> dict:
        """Machine-coordinate range each axis has visited (None before any motion)."""
        return {a: ([round(v, 5) for v in span] if span[0] <= span[1] else None)
                for a, span in self.extents.items()}

    def _duration_s(self, delta: dict) -> float:
        xyz_mm = math.sqrt(sum(delta[a] ** 2 for a in XYZ))
        length_mm = xyz_mm if xyz_mm > 1e-9 else abs(delta["e"])
        if length_mm <= 1e-9:
            return 0.0
        feed = self.feed_mm_s * self.feed_percent / 100.0
        # Limit the feed so that no axis exceeds its own maximum (Marlin scales the whole block).
        for axis in AXES:
            axis_speed = feed * abs(delta[axis]) / length_mm
            limit = self.cfg.max_feedrate_mm_s[axis]
            if axis_speed > limit > 0:
                feed *= limit / axis_speed
        return move_time_s(length_mm, feed, self.accel_mm_s2)

    def set_position(self, words: dict) -> None:
        """G92: XYZ move the workspace shift (native unchanged), E sets the extruder position."""
        for axis in XYZ:
            key = axis.upper()
            if key in words:
                self.shift[axis] = words[key] - self.native[axis]
        if "E" in words:
            self.native["e"] = words["E"]
        if not any(a.upper() in words for a in AXES):
            for axis in XYZ:
                self.shift[axis] = -self.native[axis]
            self.native["e"] = 0.0

    def home(self, words: dict) -> float:
        """G28 [X] [Y] [Z]; returns the homing time in simulated s."""
        axes = [a for a in XYZ if a.upper() in words] or list(XYZ)
        time_s = 0.0
        for axis in axes:
            time_s += abs(self.native[axis]) / self.cfg.homing_feedrate_mm_s[axis]
            # Marlin re-bumps each endstop at reduced speed; about 5 mm at half speed.
            time_s += 10.0 / self.cfg.homing_feedrate_mm_s[axis]
            self.native[axis] = 0.0
            self.shift[axis] = 0.0
            self.homed.add(axis)
        return time_s
