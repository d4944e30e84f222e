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

PACE_AFTER_S = 0.5         # the pace is trusted after this many seconds ...
PACE_AFTER_FRACTION = 0.01  # ... and this much of the job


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
