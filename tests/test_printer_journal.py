"""Journal and modal state: what a resume restores must be what the printer had."""

from __future__ import annotations

import json

import pytest

from fourdmesh.errors import UserError
from fourdmesh.printer.resume import plan_resume, restore_lines
from fourdmesh.printer.journal import ModalState, clean_command, load_journal, new_journal, read_job_lines
from fourdmesh.profile import load_profile


def test_modal_state_follows_modes_offsets_and_layers():
    m = ModalState()
    for line in ["G28", "G90", "M82", "M104 S215", "M140 S60", "M106 S128", "G1 Z0.2 F600",
                 "G1 X10 Y10 E1.5 F1800", "G91", "G1 X5 Y-2", "M83", "G1 X1 E0.5", "G90", "G92 E0",
                 "G1 Z0.4", "G1 X20 Y20 E0.25", "M107"]:
        m.apply(line)
    assert (m.x_mm, m.y_mm, m.z_mm, m.e_mm) == (20, 20, 0.4, 0.25)
    assert m.absolute_xyz and m.absolute_e  # G90 makes E absolute again, as in Marlin
    assert m.feed_mm_min == 1800 and m.hotend_target_c == 215 and m.bed_target_c == 60 and m.fan_pwm == 0
    assert m.layer == 2 and m.layer_z_mm == 0.4


def test_z_hop_is_not_a_layer():
    m = ModalState()
    for line in ["G1 Z0.2", "G1 X1 Y1 E1", "G1 Z1.2", "G1 X5 Y5", "G1 Z0.2", "G1 X6 Y6 E2"]:
        m.apply(line)
    assert m.layer == 1


@pytest.mark.parametrize("raw, sent", [("G1 X1 ; move", "G1 X1"), ("N12 G1 X1*97", "G1 X1"),
                                       ("(comment) M104 S200", "M104 S200"), ("  ;only", ""), ("", "")])
def test_clean_command(raw, sent):
    assert clean_command(raw) == sent


def test_read_job_lines_resumes_at_a_byte_offset(tmp_path):
    path = tmp_path / "a.gcode"
    path.write_bytes(b"; head\nG28\n\nG1 X1 ; c\r\nG1 X2\nG1 X3\n")
    lines = list(read_job_lines(path))
    assert [(l.index, l.text, l.file_line) for l in lines] == [
        (1, "G28", 2), (2, "G1 X1", 4), (3, "G1 X2", 5), (4, "G1 X3", 6)]
    again = list(read_job_lines(path, start_index=3, start_offset=lines[1].end_offset, start_file_line=5))
    assert again == lines[2:]


def test_journal_roundtrip_and_refusals(tmp_path):
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\nG1 X1 Y1 E1\n")
    journal = new_journal(gcode, path=tmp_path / "j.json", port="/dev/ttyUSB0", baud=250000)
    journal.acked_line, journal.acked_offset, journal.modal.x_mm = 1, 4, 12.5
    journal.write()
    again = load_journal(tmp_path / "j.json")
    assert again.acked_line == 1 and again.modal.x_mm == 12.5 and again.port == "/dev/ttyUSB0"
    assert json.loads((tmp_path / "j.json").read_text())["format"] == "fourdmesh-journal/1"
    gcode.write_text("G28\nG1 X2 Y1 E1\n")
    with pytest.raises(UserError, match="changed since the job started"):
        load_journal(tmp_path / "j.json")
    with pytest.raises(UserError, match="no such journal"):
        load_journal(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UserError, match="not a readable"):
        load_journal(tmp_path / "bad.json")


def test_plan_resume_prefers_the_printers_last_line(tmp_path):
    profile = load_profile("generic_marlin")
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\nG90\nM83\nM104 S200\nG1 Z0.3 F600\n" + "".join(f"G1 X{i} Y5 E0.1\n" for i in range(1, 30)))
    journal = new_journal(gcode, path=tmp_path / "j.json")
    lines = list(read_job_lines(gcode))
    for line in lines[:8]:
        journal.modal.apply(line.text)
    journal.acked_line, journal.acked_offset, journal.acked_file_line = 8, lines[7].end_offset, 8
    plan = plan_resume(journal, profile, printer_last_line=12, reset_seen=False)
    assert plan.start.index == 13 and plan.start.offset == lines[11].end_offset
    assert plan.start.modal.x_mm == 7 and plan.start.modal.z_mm == 0.3
    assert "G28 X Y" in plan.start.preamble and "G92 Z0.300" in plan.start.preamble
    assert plan.start.preamble.index("G92 Z0.300") < plan.start.preamble.index("G28 X Y")
    rebooted = plan_resume(journal, profile, printer_last_line=0, reset_seen=True)
    assert rebooted.start.index == 9 and "restarted" in rebooted.note
    with pytest.raises(UserError, match="not the job"):
        plan_resume(journal, profile, printer_last_line=500, reset_seen=False)


def test_restore_lines_stay_inside_the_build_volume():
    profile = load_profile("generic_marlin")
    m = ModalState(hotend_target_c=210, bed_target_c=60, absolute_e=False, feed_mm_min=1800, fan_pwm=255)
    top = profile.build_volume.z_mm - 2
    lines = restore_lines(profile, m, x_mm=50, y_mm=60, z_mm=top, e_mm=3.2, home_xy=True)
    assert f"G1 Z2.000 F{profile.process.z_feed_mm_min:g}" in lines  # lift clamped to the 2 mm left
    assert lines.index("G1 X50.000 Y60.000 F9000") < lines.index(f"G1 Z{top:.3f} F600")
    assert "M109 S210" in lines and "M190 S60" in lines and lines[-1] == "M106 S255" and "M83" in lines


def test_plan_resume_after_a_reboot_uses_the_ack_mark_newer_than_the_journal(tmp_path):
    from fourdmesh.printer.journal import AckMark

    profile = load_profile("generic_marlin")
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\nG90\nM83\nM104 S200\nG1 Z0.3 F600\n" + "".join(f"G1 X{i} Y5 E0.1\n" for i in range(1, 30)))
    lines = list(read_job_lines(gcode))
    journal = new_journal(gcode, path=tmp_path / "j.json")
    for line in lines[:8]:
        journal.modal.apply(line.text)
    journal.acked_line, journal.acked_offset, journal.acked_file_line = 8, lines[7].end_offset, 8
    journal.write()
    mark = AckMark(journal.ack_path)
    mark.mark(lines[11])   # acknowledged after the last journal write, then the host died
    mark.close()
    plan = plan_resume(load_journal(journal.path), profile, printer_last_line=0, reset_seen=True)
    assert plan.start.index == 13 and plan.start.offset == lines[11].end_offset
    assert plan.start.modal.x_mm == 7
    journal.ack_path.write_bytes(b"12 999 12 deadbeef\n")   # a torn record is ignored
    assert plan_resume(load_journal(journal.path), profile, printer_last_line=0, reset_seen=True).start.index == 9


def test_the_plain_move_reader_reads_what_parse_line_reads(monkeypatch):
    # The job follows every acknowledged line; its plain-move reader must be the one tokeniser's
    # reading of those lines, and must leave everything else to it.
    import random

    from fourdmesh.fabrication.tokens import parse_line
    from fourdmesh.printer.journal import _plain_move_words

    rnd = random.Random(11)
    pieces = ["G1 ", "G0 ", "G01 ", "X", "Y", "Z", "E", "F", "S", "x", "1", "-", "+", ".", "5", "e", "nan", " ", ";"]
    plain = 0
    for _ in range(20000):
        if rnd.random() < 0.5:
            text = rnd.choice(["G1 ", "G0 "]) + " ".join(
                f"{rnd.choice('XYZEF')}{rnd.uniform(-500, 500):.{rnd.randint(0, 5)}f}" for _ in range(rnd.randint(1, 5)))
        else:
            text = rnd.choice(["G1 ", "G0 ", "M104 "]) + "".join(rnd.choice(pieces) for _ in range(rnd.randint(0, 10)))
        words = _plain_move_words(text)
        if words is None:
            continue
        plain += 1
        cmd = parse_line(text)
        assert cmd is not None and cmd.code == text[:2] and cmd.params == words, text
    assert plain > 9000
    # A job's modal state is the same through either reader.
    fast, slow = ModalState(), ModalState()
    lines = ["G28", "G90", "M83", "G1 Z0.2 F600"] + [
        f"G1 X{rnd.uniform(0, 300):.3f} Y{rnd.uniform(0, 300):.3f} E{rnd.uniform(0, 1):.4f}" for _ in range(300)] + [
        "G91", "G1 Z0.2", "G90", "G20", "G1 X1 Y1 E0.01", "G21", "G1 X5 Y5 E0.2 F1200"]
    for text in lines:
        fast.apply(text)
    from fourdmesh.printer import journal

    monkeypatch.setattr(journal, "_plain_move_words", lambda text: None)   # parse_line alone
    for text in lines:
        slow.apply(text)
    assert fast.to_dict() == slow.to_dict() and fast.layer == 1


def test_bare_cr_line_ends_are_lines_and_resume_mid_file(tmp_path):
    """Review finding: a classic-Mac file was one line to the job (a traceback in `print`) but five to the scan."""
    from fourdmesh.printer.journal import read_job_lines

    path = tmp_path / "cr.gcode"
    path.write_bytes(b"G21\rG90\r; comment\rG28\rG1 X10 Y10 F3000\rG1 X20 Y10\r")
    lines = list(read_job_lines(path))
    assert [j.text for j in lines] == ["G21", "G90", "G28", "G1 X10 Y10 F3000", "G1 X20 Y10"]
    assert [j.file_line for j in lines] == [1, 2, 4, 5, 6]
    data = path.read_bytes()
    assert all(data[j.end_offset - 1:j.end_offset] == b"\r" for j in lines)  # each ends just after its CR
    again = list(read_job_lines(path, start_index=4, start_offset=lines[2].end_offset, start_file_line=5))
    assert [(j.index, j.text) for j in again] == [(4, "G1 X10 Y10 F3000"), (5, "G1 X20 Y10")]
    crlf = tmp_path / "crlf.gcode"
    crlf.write_bytes(b"G21\r\nG90\r\n")
    assert [j.text for j in read_job_lines(crlf)] == ["G21", "G90"]
