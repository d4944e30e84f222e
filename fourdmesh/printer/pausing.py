"""Pause, resume, cancel and emergency stop: the host sequences around a running job.

A mixin of :class:`~fourdmesh.printer.job.JobManager` (it runs on the job thread and uses the
manager's ``_host`` / ``_probe`` / ``_set_state``); the state of a pause is :class:`PauseState`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..fabrication.tokens import fmt_num
from .events import JobState
from .journal import ModalState
from .resume import restore_lines


@dataclass
class PauseState:
    """Where a pause left the head, and the modes to restore on resume."""

    x_mm: float | None = None    # as the printer reported it (M114), until parked
    y_mm: float | None = None
    z_mm: float | None = None
    e_mm: float | None = None
    modal: ModalState | None = None
    lift_mm: float = 0.0
    broke_heating: bool = False  # the pause ended an M109/M190 wait (M108): resume reheats

    @property
    def reported(self) -> bool:
        return self.x_mm is not None

    def position(self) -> dict:
        return {"x_mm": self.x_mm, "y_mm": self.y_mm, "z_mm": self.z_mm, "e_mm": self.e_mm}


class PauseControl:
    """Job-thread handlers of pause / resume / cancel / stop (mixed into JobManager)."""

    def _on_control(self, action: str) -> None:
        st = self._state
        if action == "estop":
            self._host_queue.clear()
            self._set_state(JobState.STOPPED, "emergency stop (M112): the printer halted; reset it "
                                              "(power cycle or M999) before using it again; the journal "
                                              "can resume the job")
        elif action == "pause" and st in (JobState.PRINTING, JobState.HEATING):
            self._start_pause(heating=st == JobState.HEATING)
        elif action == "resume" and st == JobState.PAUSED:
            self._start_resume()
        elif action == "cancel" and not st.final and st != JobState.CANCELLING:
            self._start_cancel()

    def _start_pause(self, heating: bool = False) -> None:
        self._set_state(JobState.PAUSING)
        self._pause = PauseState(broke_heating=heating)
        if heating:
            # M109/M190 would hold the queue until the heater is hot; M108 ends the wait at once
            # (Marlin's emergency parser acts on it as it arrives). The resume reheats.
            self._urgent("M108")
        self._probe()
        # Once every job line sent has run, wait for the moves (M400) and read where we are.
        self._finish_then = self._pause_read_position

    def _pause_read_position(self) -> None:
        self._host("M400")
        self._host("M114", on_ok=self._pause_park)

    def _on_position(self, pos) -> None:
        if self._pause is not None and not self._pause.reported:
            p = self._pause
            p.x_mm, p.y_mm, p.z_mm, p.e_mm = pos.x_mm, pos.y_mm, pos.z_mm, pos.e_mm

    def _pause_park(self) -> None:
        p, prof, m = self._pause, self.profile, self._modal
        exact = (m.x_mm, m.y_mm, m.z_mm)
        # M114 prints 2 decimals; the file's own coordinates are exact. Trust the printer only
        # when it disagrees (a G92 or a move the host did not see).
        if not p.reported or all(abs(a - b) <= 0.0051 for a, b in zip((p.x_mm, p.y_mm, p.z_mm), exact)):
            p.x_mm, p.y_mm, p.z_mm, p.e_mm = m.x_mm, m.y_mm, m.z_mm, m.e_mm
        p.modal = dataclasses.replace(self._modal)
        p.lift_mm = max(0.0, min(prof.pause_z_lift_mm, prof.build_volume.z_mm - p.z_mm))
        for line in prof.render("pause", z_lift_mm=p.lift_mm, x_mm=p.x_mm, y_mm=p.y_mm, z_mm=p.z_mm):
            self._host(line)
        standby = prof.temperatures.standby_c
        if standby is not None and self._modal.hotend_target_c > 0:
            self._host(f"M104 S{fmt_num(standby)}")
        self.status.paused_at = p.position()
        self._finish_then = lambda: self._set_state(JobState.PAUSED)

    def _start_resume(self) -> None:
        self._set_state(JobState.RESUMING)
        p = self._pause
        for line in restore_lines(self.profile, p.modal, x_mm=p.x_mm, y_mm=p.y_mm, z_mm=p.z_mm,
                                  e_mm=p.e_mm, home_xy=False):
            self._host(line)
        self._finish_then = self._resumed

    def _resumed(self) -> None:
        self._pause = None
        self.status.paused_at = None
        self._set_state(JobState.PRINTING)

    def _start_cancel(self) -> None:
        self._set_state(JobState.CANCELLING)
        self._host_queue.clear()
        self.window.drop_resends()      # no job line runs after a cancel
        if self._heating_now():
            self._urgent("M108")
        if self.window.number_all:
            # The printer may still be waiting for a resent line: M110 is taken whatever its own
            # number, and makes the cancel sequence the next lines it expects.
            self._host(f"M110 N{self.window.max_sent_n}")
        self._source_done = True
        for line in self.profile.render("cancel"):
            self._host(line)
        self._finish_then = lambda: self._set_state(JobState.CANCELLED, "cancelled; the printer ran "
                                                                         "the profile's cancel G-code")
