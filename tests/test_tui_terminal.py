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
        assert read_until(master, b"DONE", seen, 60), seen[-2000:]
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
