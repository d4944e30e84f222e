"""`fourdmesh tui` in a real (pseudo-)terminal: the full-screen path the unit tests cannot reach."""

from __future__ import annotations

import fcntl
import os
import select
import struct
import subprocess
import sys
import termios
import time

import pytest
from test_tui_job import job_commands, write_job


def read_until(fd: int, needle: bytes, seen: bytearray, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while needle not in seen:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        ready, _, _ = select.select([fd], [], [], min(left, 0.2))
        if ready:
            try:
                seen += os.read(fd, 65536)
            except OSError:  # the child closed the terminal
                return needle in seen
    return True


@pytest.mark.parametrize("verb", [["tui", "{file}", "--port", "{port}"],
                                  ["print", "{file}", "--port", "{port}", "--tui"]], ids=["tui", "print --tui"])
def test_the_job_screen_runs_a_job_full_screen_and_reports_on_exit(fake_printer_factory, tmp_path, verb):
    gcode = write_job(tmp_path / "job.gcode", layers=1, lines_per_layer=60)
    printer = fake_printer_factory()
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))
    env = dict(os.environ, TERM="xterm-256color", FOURDMESH_STATE_DIR=str(tmp_path / "state"))
    argv = [a.format(file=gcode, port=printer.port) for a in verb]
    proc = subprocess.Popen([sys.executable, "-m", "fourdmesh", *argv],
                            stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    seen = bytearray()
    try:
        # Finished when the printer has run every line (the screen's bytes are repainted by differences).
        expected = job_commands(gcode)
        deadline = time.monotonic() + 60
        while [e["cmd"] for e in printer.log() if e["n"] is not None] != expected:
            assert time.monotonic() < deadline and proc.poll() is None, seen[-2000:]
            read_until(master, b"\x00never", seen, 0.2)  # keep draining the terminal
        read_until(master, b"DONE", seen, 5)
        os.write(master, b"q")
        read_until(master, b"done: all lines printed", seen, 20)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    assert b"done: all lines printed" in seen
    assert [e["cmd"] for e in printer.log() if e["n"] is not None] == job_commands(gcode)


def test_calibrate_record_tui_stores_what_was_typed(tmp_path):
    from fourdmesh import calibration as cal

    cal_path = tmp_path / "cal.yaml"
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 140, 0, 0))
    env = dict(os.environ, TERM="xterm-256color", FOURDMESH_DATA_DIR=str(tmp_path / "data"))
    proc = subprocess.Popen([sys.executable, "-m", "fourdmesh", "calibrate", "record", "shrinkage", "--tui",
                             "--calibration", str(cal_path)],
                            stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    seen = bytearray()
    try:
        assert read_until(master, b"fitted curve", seen, 30), seen[-2000:]
        time.sleep(0.5)
        # (The screen is repainted by differences, so its bytes are not searched for the verdicts:
        # what was stored, and the lines printed after the screen closed, are the outcome.)
        for keys in (b"46.8\t", b"47.2\t"):
            os.write(master, keys)
            time.sleep(0.5)
        os.write(master, b"\x13")  # ctrl+s
        assert read_until(master, b"shrinkage method now uses", seen, 20), seen[-2000:]
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    stored = cal.load_calibration(cal_path).sessions[-1].measurements
    assert {cid: m.final_length_mm for cid, m in stored.items()} == {"C1": 46.8, "C2": 47.2}
    assert b"2 measurements stored as session 1 of " + str(cal_path).encode() in seen
