"""What a running job tells: its journal on disk, its state changes, progress and temperatures.

A mixin of :class:`~fourdmesh.printer.job.JobManager` (job thread only): the journal is
rewritten atomically on state changes, layer changes and every second; progress carries the
wall-clock and printer-clock ETA (:mod:`~fourdmesh.printer.eta`).
"""

from __future__ import annotations

import dataclasses
import time

from . import protocol
from .eta import WallPace
from .events import Event, JobState, PrinterMessage, Progress, StateChanged, Temperatures

PROGRESS_EVERY_S = 0.2


class JobReporting:
    """Journal, events and progress of a JobManager."""

    def _write_journal(self, force: bool = False) -> None:
        j = self.journal
        if j is None or (not force and not self._journal_dirty):
            return
        if self._acked_line is not None:
            j.acked_line = self._acked_line.index
            j.acked_offset = self._acked_line.end_offset
            j.acked_file_line = self._acked_line.file_line
        elif j.acked_line == 0:
            sp = self.start_point
            j.acked_line, j.acked_offset, j.acked_file_line = sp.index - 1, sp.offset, sp.file_line - 1
        j.modal = dataclasses.replace(self._modal)
        j.state = self._journal_state()
        j.message = self.status.message
        try:
            j.write()
        except OSError as exc:
            self._emit(PrinterMessage(self._elapsed(), f"cannot write the journal {j.path}: {exc}", "error"))
        self._last_journal_t = time.monotonic()
        self._journal_dirty = False

    def _journal_state(self) -> str:
        if self._state.final:
            return self._state.value
        return "paused" if self._state == JobState.PAUSED else "printing"

    def _elapsed(self) -> float:
        return round(time.monotonic() - self._t0, 3)

    def _emit(self, event: Event) -> None:
        for callback in list(self._subscribers):
            try:
                callback(event)
            except Exception:  # a broken display must never stop a print
                pass

    def _set_state(self, state: JobState, message: str = "") -> None:
        previous = self._state
        if state == previous and not message:
            return
        self._pace_clock(previous)
        self._state = state
        self.status.state = state
        if message:
            self.status.message = message
        journal = str(self.journal.path) if self.journal is not None else None
        self.status.journal = journal
        if state.final or state == JobState.PAUSED:
            self._write_journal(force=True)
            self._emit_progress(force=True)
        self._emit(StateChanged(self._elapsed(), state, previous, message, journal))

    def _pace_clock(self, leaving: JobState) -> None:
        """Seconds spent streaming, for the pace: heating waits and pauses do not count."""
        now = time.monotonic()
        if leaving == JobState.PRINTING:
            self._streaming_s += now - self._since_state_t
        self._since_state_t = now

    def _streaming_elapsed(self, now: float) -> float:
        return self._streaming_s + (now - self._since_state_t if self._state == JobState.PRINTING else 0.0)

    def _emit_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (self._state.final or now - self._last_progress_t < PROGRESS_EVERY_S):
            return
        self._last_progress_t = now
        line = self._acked_line
        size = max(1, self._file_size())
        offset = line.end_offset if line else self.start_point.offset
        file_line = line.file_line if line else self.start_point.file_line - 1
        fraction = min(1.0, offset / size)
        if self._pace is None:
            self._pace = WallPace(max(0, self.start_point.file_line - 2), self.start_point.offset / size)
        if self._startup_done:
            self._startup_done = False
            self._pace.rebase()
        eta, eta_printer = self._pace.sample(self.eta, max(0, file_line - 1), fraction,
                                             self._streaming_elapsed(now))
        self._emit(Progress(self._elapsed(), self.status.lines_sent, self.status.lines_acked,
                            self.status.lines_total, self.status.layer, self.layers_total,
                            fraction, eta, file_line, eta_printer))

    def _file_size(self) -> int:
        if not hasattr(self, "_size"):
            self._size = self.gcode_path.stat().st_size
        return self._size

    def _emit_temperatures(self, report: protocol.TemperatureReport) -> None:
        h, b = report.hotend, report.bed
        self.status.hotend_c = h.actual_c if h else None
        self.status.bed_c = b.actual_c if b else None
        self._emit(Temperatures(self._elapsed(), h.actual_c if h else None, h.target_c if h else None,
                                b.actual_c if b else None, b.target_c if b else None))


