"""Lines longer than the firmware's line buffer: refused before sending, and the boundary is the
one the (simulated) Marlin has -- a line of exactly 95 characters as sent prints, one more would
be cut short and resent for ever."""

from __future__ import annotations

import pytest

from fourdmesh.errors import GcodeError
from fourdmesh.printer import protocol
from fourdmesh.printer.events import JobState
from fourdmesh.printer.job import JobManager
from fourdmesh.printer.handshake import connect
from fourdmesh.printer.linelength import check_line_lengths, first_long_line, framed_chars
from fourdmesh.profile import load_profile

from test_printer_job import file_commands, finish, numbered, write_profile

HEADER = ["G21", "G90", "G28", "G1 X10 Y10 Z1 F3000"]


def message_sent_as(chars: int, line_no: int) -> str:
    """An M117 whose framed form at ``line_no`` is exactly ``chars`` long (the checksum's digits vary)."""
    for pad in range(chars, 0, -1):
        text = "M117 " + "m" * pad
        if framed_chars(line_no, text) == chars:
            return text
    raise AssertionError(chars)


def write_job(path, lines: list[str], newline: str = "\n"):
    path.write_bytes(newline.join(lines + ["G1 X20 Y20", ""]).encode())
    return path


def test_framed_chars_is_the_frame_without_its_newline():
    for n, text in ((1, "G28"), (123456, "G1 X10.5 Y3"), (7, "M117 " + "a" * 80)):
        assert framed_chars(n, text) == len(protocol.frame(n, text).rstrip(b"\n"))


@pytest.mark.parametrize("newline", ["\n", "\r\n", "\r"])
def test_the_first_long_command_is_found_with_its_file_line_and_number(tmp_path, newline):
    lines = HEADER + ["; " + "a long comment is not sent " * 10, "", message_sent_as(96, 5), message_sent_as(120, 6)]
    path = write_job(tmp_path / "job.gcode", lines, newline)
    long = first_long_line(path, 95)
    assert (long.file_line, long.index, long.chars) == (7, 5, 96)
    assert long.text == lines[6]


def test_long_comments_and_a_line_at_the_limit_pass(tmp_path):
    lines = HEADER + ["G1 X1 ; " + "comment " * 30, message_sent_as(95, 5)]
    path = write_job(tmp_path / "job.gcode", lines)
    assert first_long_line(path, 95) is None
    check_line_lengths(path, 95)
    assert first_long_line(path, 94).chars == 95   # a smaller firmware buffer in the profile


def test_the_line_number_counts_toward_the_length(tmp_path):
    """The same command fits as line 5 and not as line 100005: one digit more of N."""
    text = message_sent_as(95, 5)
    assert framed_chars(100005, text) > 95
    path = write_job(tmp_path / "job.gcode", HEADER + [text])
    assert first_long_line(path, 95) is None
    assert first_long_line(path, 95, start_index=100001).index == 100005


def test_a_refusal_is_one_line_naming_the_place_and_the_remedy(tmp_path):
    path = write_job(tmp_path / "job.gcode", HEADER + [message_sent_as(130, 5)])
    with pytest.raises(GcodeError) as err:
        check_line_lengths(path, 95)
    msg = str(err.value)
    assert "\n" not in msg and f"{path}:5:" in msg and "130 characters" in msg and "max_line_chars" in msg


def test_a_long_line_far_into_a_big_file_is_found_across_read_blocks(tmp_path):
    from fourdmesh.printer import linelength

    lines = HEADER + [f"G1 X{10 + i % 100} Y10 ; move {i}" for i in range(30_000)]
    lines.append(message_sent_as(97, len(lines) + 1))
    path = write_job(tmp_path / "job.gcode", lines)
    found, n_ends = linelength._raw_lines_longer_than(path, 80, block_bytes=4096)  # lines straddle blocks
    assert found == [lines[-1]] and n_ends == len(lines) + 2  # the last line's end, the file's end
    assert first_long_line(path, 95).file_line == len(lines)


# -- against the simulated Marlin (MAX_CMD_SIZE 96) over a real pty ------------------------------


@pytest.fixture
def profile(tmp_path):
    return load_profile(write_profile(tmp_path))


def test_a_line_of_exactly_the_limit_prints_whole(fake_printer_factory, tmp_path, profile):
    text = message_sent_as(95, 5)
    path = write_job(tmp_path / "job.gcode", HEADER + [text])
    check_line_lengths(path, profile.connection.max_line_chars)
    printer = fake_printer_factory()
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, path)
    job.start()
    assert finish(job, 30) == JobState.DONE
    assert numbered(printer.log()) == file_commands(path)   # the M117 ran whole, once
    assert printer.stats()["checksum_errors"] == 0


def test_a_job_fails_at_a_too_long_line_instead_of_resending_it_for_ever(fake_printer_factory, tmp_path, profile):
    """The pre-send check bypassed (a job made directly): the manager stops at the line, having
    sent none of it, and says where; the lines before it printed."""
    path = write_job(tmp_path / "job.gcode", HEADER + [message_sent_as(96, 5)])
    printer = fake_printer_factory()
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, path)
    job.start()
    assert finish(job, 30) == JobState.FAILED
    assert f"{path}:5: this line is 96 characters" in job.status.message
    assert numbered(printer.log()) == HEADER
    assert printer.stats()["checksum_errors"] == 0


@pytest.mark.parametrize("golden", ["grid_stacker.gcode.gz", "grid_marlin_hop.gcode.gz"])
def test_the_g_code_fourdmesh_writes_fits_the_line_buffer_with_room(golden, tmp_path):
    """The emitter's golden outputs (tests/test_gcode_golden.py holds them to the emitter): every
    command fits Marlin's buffer even numbered as line 9,999,999."""
    import gzip
    from pathlib import Path

    path = tmp_path / "golden.gcode"
    path.write_bytes(gzip.decompress((Path(__file__).parent / "data_gcode" / golden).read_bytes()))
    assert len(file_commands(path)) > 1000
    assert first_long_line(path, 95, start_index=9_999_999 - len(file_commands(path))) is None


def test_send_measures_a_command_without_its_comment(capsys):
    """The firmware keeps no comment, so a short command with a long comment is sent; a long command is not."""
    from fourdmesh.cli import main

    assert main(["send", "--port", "fake", "M105 ; " + "c" * 120]) == 0
    assert capsys.readouterr().out.startswith("ok T:")
    assert main(["send", "--port", "fake", "M117 " + "m" * 100 + " ; short"]) == 2
    assert "105 characters, longer than the 95" in capsys.readouterr().err
