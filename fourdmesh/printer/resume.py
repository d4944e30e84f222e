"""Where a job starts, and the host lines that bring a printer back to a saved point.

:func:`plan_resume` picks the first line to print after a host crash; :func:`restore_lines`
is shared by a pause's resume and a crash's resume.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..errors import PrinterError
from ..fabrication.tokens import fmt_num
from .journal import Journal, ModalState, read_job_lines


@dataclass
class ResumePoint:
    """Where a job starts: the first job line to send and the modal state before it."""

    index: int = 1
    offset: int = 0
    file_line: int = 1
    modal: ModalState = field(default_factory=ModalState)
    preamble: list[str] = field(default_factory=list)  # host lines before the job lines


# -- restoring a position ------------------------------------------------------------------------


def restore_lines(profile, modal: ModalState, *, x_mm: float, y_mm: float, z_mm: float, e_mm: float,
                  home_xy: bool) -> list[str]:
    """Host lines that bring the printer back to a saved point and its modal state.

    From a pause (``home_xy=False``) the head is parked above the part; after a host crash
    (``home_xy=True``) the printer may have rebooted: Z is declared (G92) where the journal
    says the nozzle stopped, the nozzle lifted, X and Y homed. Either way: heat, travel above
    the saved XY, lower to the saved Z, un-retract, restore E, modes, feedrate and fan.
    """
    p = profile.process
    lift_mm = max(0.0, min(profile.pause_z_lift_mm, profile.build_volume.z_mm - z_mm))
    lines: list[str] = []
    if modal.bed_target_c > 0:
        lines.append(f"M140 S{fmt_num(modal.bed_target_c)}")
    if modal.hotend_target_c > 0:
        lines.append(f"M104 S{fmt_num(modal.hotend_target_c)}")
    if home_xy:
        lines += ["G90", f"G92 Z{z_mm:.3f}", "G91", f"G1 Z{lift_mm:.3f} F{fmt_num(p.z_feed_mm_min)}", "G90",
                  "G28 X Y"]
    if modal.bed_target_c > 0:
        lines.append(f"M190 S{fmt_num(modal.bed_target_c)}")
    if modal.hotend_target_c > 0:
        lines += profile.render("resume", hotend_c=modal.hotend_target_c) or [
            f"M109 S{fmt_num(modal.hotend_target_c)}"]
    lines += [
        "G90",
        f"G1 X{x_mm:.3f} Y{y_mm:.3f} F{fmt_num(p.travel_feed_mm_min)}",
        f"G1 Z{z_mm:.3f} F{fmt_num(p.z_feed_mm_min)}",
    ]
    if p.retract_mm > 0 and modal.hotend_target_c > 0:
        lines += ["M83", f"G1 E{fmt_num(p.retract_mm)} F{fmt_num(p.retract_feed_mm_min)}"]
    lines.append(f"G92 E{e_mm:.5f}")
    lines.append("M82" if modal.absolute_e else "M83")
    if not modal.absolute_xyz:
        lines.append("G91")
        if modal.absolute_e:
            lines.append("M82")
    if modal.feed_mm_min:
        lines.append(f"G1 F{fmt_num(modal.feed_mm_min)}")
    lines.append(f"M106 S{modal.fan_pwm}" if modal.fan_pwm else "M107")
    return lines


def count_job(path) -> tuple[int, int]:
    """(commands, layers) of a G-code file, read once in constant memory."""
    modal = ModalState()
    count = 0
    for line in read_job_lines(path):
        count += 1
        modal.apply(line.text)
    return count, modal.layer


@dataclass
class ResumePlan:
    """Where a resumed job starts and why (``note`` is shown to the user)."""

    start: ResumePoint
    note: str


def plan_resume(journal: Journal, profile, *, printer_last_line: int | None, reset_seen: bool) -> ResumePlan:
    """Pick the first line to print after a host crash, and the lines that get the printer there.

    A printer that kept its numbering (no reboot on connect) knows the last line it took --
    lines the dead host sent after its last journal write included -- and that is the truth.
    A printer that rebooted forgot: the journal's last acknowledged line is then the best
    there is, and the lines that were in flight may run twice (``note`` says so).
    """
    acked = journal.latest_acked_line
    if not reset_seen and printer_last_line is not None and printer_last_line >= acked:
        last, note = printer_last_line, f"the printer reports line {printer_last_line} as its last"
    else:
        last = acked
        window = profile.connection.command_buffer
        note = (f"the printer restarted and forgot its last line; continuing after line {acked}, the "
                f"last one it acknowledged (the lines in flight after it may print twice: {window}, the "
                "profile's command buffer, or as many as the printer said it had room for)")
    modal = dataclasses.replace(journal.modal)
    # Replay from the journal's own point (its offset and modal state), up to the last line.
    index, offset, file_line = journal.acked_line + 1, journal.acked_offset, journal.acked_file_line + 1
    for line in read_job_lines(journal.gcode_path, start_index=index, start_offset=offset,
                               start_file_line=file_line):
        if line.index > last:
            break
        modal.apply(line.text)
        index, offset, file_line = line.index + 1, line.end_offset, line.file_line + 1
    if index <= last:
        raise PrinterError(f"{journal.path}: the printer says it has line {last}, but the file has only "
                           f"{index - 1} commands; this journal is not the job the printer ran")
    preamble = restore_lines(profile, modal, x_mm=modal.x_mm, y_mm=modal.y_mm, z_mm=modal.z_mm,
                             e_mm=modal.e_mm, home_xy=True)
    return ResumePlan(ResumePoint(index, offset, file_line, modal, preamble), note)
