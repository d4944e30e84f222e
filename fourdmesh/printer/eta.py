"""How long a print has left, on the wall clock and on the printer's clock.

The estimator (:func:`fourdmesh.fabrication.estimate.estimate_file`) says how long the printer's motion and
heating take: that is the printer's clock (a simulated printer's simulated seconds). The wall
clock is what the user waits: a real printer follows its motion, a simulated one (or a slow
link) may be bound by the serial exchange instead. So once a little of the job has run, the
wall-clock ETA is the pace so far, by both measures of progress -- the estimator's seconds and
the file's bytes -- taking the slower; before that it is the estimate itself. The job passes
the seconds it spent streaming: heating waits and pauses are not pace.
"""

from __future__ import annotations

import bisect
from collections import deque

PACE_AFTER_S = 0.5         # the pace is trusted after this many seconds ...
PACE_AFTER_FRACTION = 0.01  # ... and this much of the job
PACE_ORIGIN_FRACTION = 0.01  # the pace is measured from this share of the file on (homing, heating behind)
RECENT_PACE_S = 5.0          # the pace of the last stretch too: at least this long,
RECENT_PACE_SHARE = 0.25     # ... or this share of the time since the origin


class CheckpointEta:
    """``(file line index, seconds before it)`` checkpoints -> remaining seconds at a line."""

    def __init__(self, points: list[tuple[int, float]], total_s: float):
        self.keys = [i for i, _ in points]
        self.times = [t for _, t in points]
        self.total_s = total_s

    def done_s(self, line_index: int) -> float:
        k = bisect.bisect_right(self.keys, line_index) - 1
        if k < 0:
            return 0.0
        if k + 1 < len(self.keys):
            i0, i1, t0, t1 = self.keys[k], self.keys[k + 1], self.times[k], self.times[k + 1]
            return t0 + (t1 - t0) * (line_index - i0) / max(1, i1 - i0)
        return self.times[k]

    def __call__(self, line_index: int, elapsed_s: float) -> float:
        """Remaining printer seconds, scaled by the pace so far once there is one (old API)."""
        done_s = self.done_s(line_index)
        remaining_s = max(0.0, self.total_s - done_s)
        if done_s > 30 and elapsed_s > 30:
            remaining_s *= elapsed_s / done_s  # the printer's real pace (heating, slowdowns)
        return remaining_s

    def remaining(self, line_index: int, elapsed_s: float, fraction: float,
                  start: tuple[int, float] = (0, 0.0)) -> tuple[float | None, float]:
        """(wall-clock seconds left, printer-clock seconds left) at ``line_index``.

        ``fraction``: share of the file's bytes acknowledged; ``start``: the line index and byte
        fraction the job started at (a resume)."""
        done_s = self.done_s(line_index)
        printer_left = max(0.0, self.total_s - done_s)
        time_share = (done_s - self.done_s(start[0])) / self.total_s if self.total_s > 0 else 0.0
        wall = pace_remaining(elapsed_s, fraction, start[1], time_share=time_share,
                              time_left_share=printer_left / self.total_s if self.total_s > 0 else 0.0)
        return (printer_left if wall is None else wall), printer_left


def pace_remaining(elapsed_s: float, fraction: float, start_fraction: float = 0.0, *,
                   time_share: float | None = None, time_left_share: float | None = None) -> float | None:
    """Wall-clock seconds left at the pace so far, or None before there is a pace.

    Bytes: ``fraction`` of the file acknowledged (``start_fraction`` at the start of this run).
    Time: ``time_share`` of the estimated printer time done in this run, ``time_left_share``
    still to do. The slower of the two paces governs (motion-bound or link-bound)."""
    done = fraction - start_fraction
    if elapsed_s < PACE_AFTER_S or done < PACE_AFTER_FRACTION:
        return None
    by_bytes = elapsed_s * (1.0 - fraction) / done
    if time_share is None or time_left_share is None or time_share <= PACE_AFTER_FRACTION / 10:
        return max(0.0, by_bytes)
    by_time = elapsed_s * time_left_share / time_share
    return max(0.0, by_bytes, by_time)


class WallPace:
    """The wall-clock ETA of a running job from its pace, sample by sample (pure: no clock).

    Each :meth:`sample` gives where the job is -- file line, share of the file's bytes
    acknowledged, seconds spent streaming (heating waits and pauses left out) -- and returns
    (wall seconds left, printer seconds left).

    - **Origin.** The pace is measured from the first sample past ``PACE_ORIGIN_FRACTION`` of
      the file (homing and the first heating are then behind). :meth:`rebase` moves it to the
      next sample: the host calls it when the work it did alongside the first lines (counting
      the file, the estimate) is over, as that work slows the first stretch of a print bound by
      the host's own speed; the new origin takes over as soon as it gives a pace of its own.
    - **The last stretch.** The ETA is the mean of the pace since the origin and the pace of
      the last stretch (``RECENT_PACE_S``, or ``RECENT_PACE_SHARE`` of the time since the
      origin): a print whose pace changes (a busier machine, a stretch bound by motion) is
      followed within a stretch, and a passing slowdown moves it only half as far.
    - Each pace is the slower of two measures of progress -- the file's bytes and the
      estimator's seconds -- so that a print bound by the link and one bound by its motion are
      both followed (:func:`pace_remaining`).
    """

    def __init__(self, start_line: int = 0, start_fraction: float = 0.0):
        self.start = (start_line, start_fraction)
        self.origin: tuple[int, float, float] | None = None
        self._candidate: tuple[int, float, float] | None = None
        self._rebase = False
        self._recent: deque[tuple[int, float, float]] = deque()

    def rebase(self) -> None:
        self._rebase = True

    def sample(self, eta, line_index: int, fraction: float, streamed_s: float) -> tuple[float | None, float | None]:
        here = (line_index, fraction, streamed_s)
        if self.origin is None and fraction - self.start[1] >= PACE_ORIGIN_FRACTION:
            self.origin = here
        if self._rebase:
            # Before the origin, the origin to come is already after the start-up work.
            self._rebase = False
            if self.origin is not None:
                self._candidate = here
        base = self.origin or (self.start[0], fraction, streamed_s)
        wall, printer = remaining_times(eta, line_index, streamed_s - base[2], fraction, base[:2])
        if self._candidate is not None and self._candidate is not here:
            c = self._candidate
            moved, _ = remaining_times(eta, line_index, streamed_s - c[2], fraction, c[:2])
            if moved is not None and fraction - c[1] >= PACE_ORIGIN_FRACTION:
                self.origin, self._candidate, wall = c, None, moved
                self._recent = deque(r for r in self._recent if r[2] >= c[2])
        if self.origin is None:
            return wall, printer
        recent = self._recent
        window = max(RECENT_PACE_S, RECENT_PACE_SHARE * (streamed_s - self.origin[2]))
        while len(recent) > 2 and recent[1][2] <= streamed_s - window:
            recent.popleft()
        if recent and wall is not None and streamed_s - recent[0][2] >= RECENT_PACE_S / 2:
            lately, _ = remaining_times(eta, line_index, streamed_s - recent[0][2], fraction, recent[0][:2])
            if lately is not None:
                wall = 0.5 * (wall + lately)
        recent.append(here)
        return wall, printer


def remaining_times(eta, line_index: int, elapsed_s: float, fraction: float,
                    start: tuple[int, float] = (0, 0.0)) -> tuple[float | None, float | None]:
    """(wall, printer) seconds left from whatever ETA object a job has (None: the pace alone)."""
    try:
        if eta is None:
            return pace_remaining(elapsed_s, fraction, start[1]), None
        if hasattr(eta, "remaining"):
            return eta.remaining(line_index, elapsed_s, fraction, start)
        return eta(line_index, elapsed_s), None
    except Exception:  # an estimate is a nicety; never stop a print over it
        return None, None
