"""`fourdmesh print / resume / send` end to end: refusals before a byte is sent, JSON events,
and a host killed with SIGKILL mid-job that `fourdmesh resume` finishes without a gap or a repeat."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fourdmesh.cli import main
from fourdmesh.printer.journal import load_journal
from test_printer_job import file_commands, numbered, write_gcode, write_profile

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FOURDMESH_STATE_DIR", str(tmp_path / "state"))


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("fourdmesh:")]
    assert len(errors) == 1, err
    return errors[0]


# -- refusals: one line, exit 2, nothing sent ------------------------------------------------------


@pytest.mark.parametrize(
    "content, expected",
    [
        (None, "no such file"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00", "looks binary"),
        (b"G28\nG1 X10 Y10\nG1 X400 Y10 E1\n", "leaves the build volume"),
        (b"G28\nM104 S400\n", "above the profile's limit"),
        (b"", "no commands to send"),
        (b"; only comments\n\n   ; and blanks\n(a paren comment)\n", "no commands to send"),
    ],
)
def test_bad_files_are_refused_before_a_byte_is_sent(fake_printer_factory, tmp_path, capsys, content, expected):
    printer = fake_printer_factory()
    path = tmp_path / "job.gcode"
    if content is not None:
        path.write_bytes(content)
    code = main(["print", str(path), "--port", printer.port, "--profile", str(write_profile(tmp_path))])
    assert code == 2
    assert expected in one_line_error(capsys)
    assert printer.stats()["rx_bytes"] == 0


def test_force_sends_an_unsafe_file(fake_printer_factory, tmp_path, capsys):
    printer = fake_printer_factory()
    path = tmp_path / "job.gcode"
    path.write_text("G28\nG1 X230 Y10 F3000\n")
    profile = write_profile(tmp_path, reset_on_open=True)
    assert main(["print", str(path), "--port", printer.port, "--profile", str(profile), "--force"]) == 0
    assert numbered(printer.log()) == ["G28", "G1 X230 Y10 F3000"]


def test_nonexistent_port(tmp_path, capsys):
    path = write_gcode(tmp_path / "job.gcode", 10)
    assert main(["print", str(path), "--port", "/dev/ttyDOESNOTEXIST", "--profile", str(write_profile(tmp_path))]) == 2
    assert "no such port" in one_line_error(capsys)


def test_an_os_error_on_the_port_is_named_in_words(tmp_path, capsys):
    path = write_gcode(tmp_path / "job.gcode", 10)
    assert main(["print", str(path), "--port", "/dev/null", "--profile", str(write_profile(tmp_path))]) == 2
    err = one_line_error(capsys)
    assert "/dev/null: cannot open the port: inappropriate ioctl for device; it is not a serial port" in err
    assert "(25" not in err and "Errno" not in err


def test_a_port_that_is_not_a_printer(tmp_path, capsys):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)  # accepts the connection, never says a word
    try:
        path = write_gcode(tmp_path / "job.gcode", 10)
        profile = write_profile(tmp_path, connect_timeout_s=1, reset_on_open=False)
        port = f"socket://127.0.0.1:{server.getsockname()[1]}"
        assert main(["print", str(path), "--port", port, "--profile", str(profile)]) == 2
        assert "no answer from a printer" in one_line_error(capsys)
    finally:
        server.close()


def test_send_prints_answers_and_refuses_unsafe_moves(fake_printer_factory, tmp_path, capsys):
    printer = fake_printer_factory()
    profile = str(write_profile(tmp_path))
    assert main(["send", "--port", printer.port, "--profile", profile, "G28", "G1 X12.5 Y3", "M114"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "X:12.50 Y:3.00 Z:0.00 E:0.00 Count X:1000 Y:240 Z:0" in out and out.count("ok") == 3
    assert main(["send", "--port", printer.port, "--profile", profile, "G1 Z900"]) == 2
    assert "leaves the build volume" in one_line_error(capsys)


# -- printing --------------------------------------------------------------------------------------


def test_print_json_events_to_a_fake_started_for_the_purpose(tmp_path, capsys):
    path = write_gcode(tmp_path / "job.gcode", 300)
    profile = str(write_profile(tmp_path))
    assert main(["print", str(path), "--port", "fake", "--fake-args", "--baud 0", "--profile", profile,
                 "--json"]) == 0
    events = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    kinds = {e["event"] for e in events}
    assert {"state", "progress", "temperatures"} <= kinds
    assert events[-1] == {**events[-1], "event": "state", "state": "done"}
    last = [e for e in events if e["event"] == "progress"][-1]
    assert last["lines_acked"] == last["lines_total"] == len(file_commands(path))
    assert last["layers_total"] == 2 and last["fraction"] == 1.0
    journal = load_journal(events[-1]["journal"])
    assert journal.state == "done" and journal.acked_line == len(file_commands(path))


def _fourdmesh(*args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "fourdmesh", *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)


def test_host_killed_mid_job_then_resume_prints_every_line_once(fake_printer_factory, tmp_path):
    path = write_gcode(tmp_path / "job.gcode", 4000)
    # A board that does not reboot when the port opens (native USB): it remembers its line number.
    profile = str(write_profile(tmp_path, reset_on_open=False))
    printer = fake_printer_factory(no_banner_on_connect=True)
    journal = tmp_path / "job.journal.json"
    host = _fourdmesh("print", str(path), "--port", printer.port, "--profile", profile, "--journal", str(journal),
                      "--json")
    acked = 0
    deadline = time.monotonic() + 60
    while acked < 1500 and time.monotonic() < deadline:  # wait till it is well into the job
        event = json.loads(host.stdout.readline())
        acked = event.get("lines_acked", acked)
    host.send_signal(signal.SIGKILL)
    host.wait()
    host.stdout.close()
    host.stderr.close()
    ran_before = len(numbered(printer.log()))
    assert 1500 <= ran_before < len(file_commands(path))
    assert load_journal(journal).acked_line <= ran_before

    resume = _fourdmesh("resume", str(journal), "--json")
    out, err = resume.communicate(timeout=120)
    assert resume.returncode == 0, err
    log = printer.log()
    assert numbered(log) == file_commands(path)          # nothing skipped, nothing repeated
    assert [e["n"] for e in log if e["n"] is not None] == list(range(1, len(file_commands(path)) + 1))
    host_cmds = [e["cmd"] for e in log if e["n"] is None]
    assert "G28 X Y" in host_cmds and any(c.startswith("G92 Z") for c in host_cmds)
    # Back at the crash point before the first resumed line.
    first_resumed = next(i for i, e in enumerate(log) if e["n"] == ran_before + 1)
    before_crash = next(e for e in log if e["n"] == ran_before)
    for axis in "xyz":
        assert log[first_resumed - 1]["pos"][axis] == pytest.approx(before_crash["pos"][axis], abs=1e-6)
    assert load_journal(journal).state == "done"
    assert printer.stats()["rx_overruns"] == 0


@pytest.mark.parametrize("answer, code", [("r\n", 0), ("c\n", 130)])
def test_ctrl_c_pauses_and_asks(fake_printer_factory, tmp_path, answer, code):
    path = write_gcode(tmp_path / "job.gcode", 4000)
    printer = fake_printer_factory()
    host = _fourdmesh("print", str(path), "--port", printer.port, "--profile", str(write_profile(tmp_path)),
                      "--json")
    acked = 0
    while acked < 800:
        acked = json.loads(host.stdout.readline()).get("lines_acked", acked)
    host.send_signal(signal.SIGINT)
    states = []
    while "paused" not in states:
        states.append(json.loads(host.stdout.readline()).get("state"))
    assert "pausing" in states
    out, err = host.communicate(answer, timeout=60)
    assert host.returncode == code, err
    assert "[r]esume or [c]ancel?" in err
    ran = numbered(printer.log())
    commands = file_commands(path)
    if code == 0:
        assert ran == commands
    else:
        assert ran == commands[:len(ran)] and len(ran) < len(commands)
        assert [e["cmd"] for e in printer.log()][-1] == "M84"  # the cancel template ran to its end


def test_printer_halted_mid_job(fake_printer_factory, tmp_path, capsys):
    path = tmp_path / "job.gcode"
    path.write_text("G28\nG1 X10 Y10 F3000\nM112\nG1 X20 Y20\n")
    printer = fake_printer_factory()
    profile = str(write_profile(tmp_path))
    assert main(["print", str(path), "--port", printer.port, "--profile", profile]) == 2
    err = one_line_error(capsys)
    assert "printer halted" in err and "M999" in err and "journal" in err


def test_checkpoint_eta_interpolates_and_follows_the_real_pace():
    from fourdmesh.printer.eta import CheckpointEta

    eta = CheckpointEta([(0, 0.0), (100, 50.0), (200, 150.0), (300, 200.0)], 200.0)
    assert eta(0, 0) == 200.0
    assert eta(150, 10) == pytest.approx(100.0)      # half way through the slow stretch
    assert eta(300, 10) == 0.0
    assert eta(200, 300) == pytest.approx(100.0)     # printing twice as slow as estimated


def test_host_killed_on_a_printer_that_reboots_on_connect_repeats_at_most_the_window(fake_printer_factory, tmp_path):
    # The usual USB-serial board: opening the port resets it, so it forgets its line number.
    path = write_gcode(tmp_path / "job.gcode", 3000)
    profile = write_profile(tmp_path)
    printer = fake_printer_factory()
    journal = tmp_path / "job.journal.json"
    host = _fourdmesh("print", str(path), "--port", printer.port, "--profile", str(profile), "--journal",
                      str(journal), "--json")
    acked = 0
    while acked < 1000:
        acked = json.loads(host.stdout.readline()).get("lines_acked", acked)
    host.send_signal(signal.SIGKILL)
    host.wait()
    host.stdout.close()
    host.stderr.close()
    time.sleep(0.3)  # what was in the pipe runs
    ran_before = len(numbered(printer.log()))
    # The journal lags (synced each second) -- or, killed just after a sync with nothing in
    # flight, stands at what ran; never ahead of it.
    assert load_journal(journal).acked_line <= ran_before

    resume = _fourdmesh("resume", str(journal), "--json")
    out, err = resume.communicate(timeout=120)
    assert resume.returncode == 0, err
    commands = file_commands(path)
    ran = numbered(printer.log())
    repeated = len(ran) - len(commands)
    assert 0 <= repeated <= load_profile_window(profile)     # never a gap; at most the lines in flight twice
    assert ran == commands[:ran_before] + commands[ran_before - repeated:]


def load_profile_window(profile_path) -> int:
    from fourdmesh.profile import load_profile

    return load_profile(profile_path).connection.command_buffer


def test_print_resume_continues_after_a_firmware_reset(fake_printer_factory, tmp_path, capsys):
    path = write_gcode(tmp_path / "job.gcode", 1500)
    profile = str(write_profile(tmp_path))
    printer = fake_printer_factory(reset_at_line=600)
    assert main(["print", str(path), "--port", printer.port, "--profile", profile]) == 2
    err = one_line_error(capsys)
    assert "restarted (firmware reset)" in err and "journal" in err
    assert main(["print", str(path), "--port", printer.port, "--profile", profile, "--resume"]) == 0
    assert numbered(printer.log()) == file_commands(path)
    assert main(["print", str(path), "--port", printer.port, "--profile", profile, "--resume"]) == 2
    assert "nothing to resume" in one_line_error(capsys)


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_a_killed_host_leaves_no_simulated_printer_behind(tmp_path):
    path = write_gcode(tmp_path / "job.gcode", 4000)
    host = _fourdmesh("print", str(path), "--port", "fake", "--fake-args", "--baud 0 --time-scale 0.05",
                      "--profile", str(write_profile(tmp_path)), "--json")
    json.loads(host.stdout.readline())  # connected: the simulated printer is running
    printers = _children(host.pid)
    assert printers, "the host started no simulated printer"
    host.send_signal(signal.SIGKILL)
    host.wait()
    host.stdout.close()
    host.stderr.close()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in printers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in printers)


def test_a_fake_job_resumes_onto_a_simulated_printer_holding_the_journals_state(tmp_path, capsys):
    path = write_gcode(tmp_path / "job.gcode", 800)
    profile = str(write_profile(tmp_path))
    journal = tmp_path / "job.journal.json"
    first_log, second_log = tmp_path / "first.jsonl", tmp_path / "second.jsonl"
    assert main(["print", str(path), "--port", "fake", "--profile", profile, "--journal", str(journal),
                 "--fake-args", f"--baud 0 --disconnect-at-line 500 --log {first_log}"]) == 2
    assert "disconnected" in one_line_error(capsys)
    saved = load_journal(journal)
    last = saved.latest_acked_line
    assert saved.port == "fake" and 300 < saved.acked_line <= last < 500
    assert main(["resume", str(journal), "--fake-args", f"--baud 0 --log {second_log}"]) == 0
    err = capsys.readouterr().err
    assert f"the printer reports line {last} as its last" in err
    second = [json.loads(line) for line in second_log.read_text().splitlines()]
    # The new simulated printer started where the old one stopped, hot: no wait, same place.
    m = saved.modal
    assert second[0]["pos"]["z"] == pytest.approx(m.z_mm)
    assert second[0]["t"] == pytest.approx(0.0, abs=0.5)
    first = [json.loads(line) for line in first_log.read_text().splitlines()]
    ran = numbered(first)[:last] + numbered(second)
    assert ran == file_commands(path)
    assert load_journal(journal).state == "done"
