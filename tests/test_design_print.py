"""`fourdmesh design SURFACE -o OUTDIR --port PORT`: design, then print at once to a real (fake) printer.

The printer is `python -m fake_printer` on a pty (conftest's fake_printer_factory); what it
executed is read from its --log and compared with pattern.gcode; whether the port was ever
opened is read from its counters (connections, rx_bytes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from fourdmesh import cli
from fourdmesh.mesh import samples
from fourdmesh.fabrication.tokens import strip_comment

# A small cap with thin beams: a design of about a second and a G-code of a few thousand lines.
SMALL = ["--beam-height", "0.4", "--edge-length", "30", "--no-simulate"]  # what is printed, not predicted
# The same cap with beams too short for their actuators (joints take a fixed length at each end).
# A cap of 74 degrees needs flat edges up to phi/sin(phi) = 1.35x their length on the surface: more
# than the 1/alpha = 1.28 any layout can shrink back, at any beam length, in one piece (in pieces it
# is feasible: the design would split it, so one piece is asked for).
INFEASIBLE = ["--beam-height", "0.4", "--edge-length", "12", "--no-simulate", "--pieces", "1"]


@pytest.fixture(scope="module")
def cap_stl(tmp_path_factory):
    import trimesh

    cap = samples.spherical_cap(radius_mm=40.0, half_angle_rad=0.6, n=10)
    path = tmp_path_factory.mktemp("surface") / "cap.stl"
    trimesh.Trimesh(cap.vertices, cap.faces, process=False).export(path)
    return path


def fourdmesh(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fourdmesh", *args], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ))


def _without_timings(value):
    """report.json minus the wall-clock figures, which differ between any two runs."""
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if k not in ("stages_s", "time_s")}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def untouched(printer) -> bool:
    stats = printer.stats()
    return stats.get("connections", 0) == 0 and stats.get("rx_bytes", 0) == 0


def test_design_and_print_in_one_command(tmp_path, cap_stl, fake_printer_factory, capsys):
    printer = fake_printer_factory(time_scale=0, baud=0)
    out = tmp_path / "printed"
    r = fourdmesh("design", str(cap_stl), *SMALL, "-o", str(out), "--port", printer.port, "--json")
    assert r.returncode == 0, r.stderr
    # --json: one stream of JSON lines, the design's report first, then the print's events.
    events = [json.loads(line) for line in r.stdout.splitlines()]
    assert events[0]["outputs"]["pattern.gcode"] == str(out / "pattern.gcode") and "report" in events[0]
    assert events[-1]["event"] == "state" and events[-1]["state"] == "done"

    # Every line of pattern.gcode ran once, in order, numbered from 1.
    sent = [strip_comment(line) for line in (out / "pattern.gcode").read_text().splitlines() if strip_comment(line)]
    ran = [entry for entry in printer.log() if entry["n"] is not None]
    assert len(sent) > 1000
    assert [entry["n"] for entry in ran] == list(range(1, len(sent) + 1))
    assert [entry["cmd"] for entry in ran] == sent

    # The design files are those of `design` alone.
    alone = tmp_path / "alone"
    assert cli.main(["design", str(cap_stl), *SMALL, "-o", str(alone)]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in alone.iterdir())
    for name in ("pattern.gcode", "pattern.json", "preview.svg"):
        assert (out / name).read_bytes() == (alone / name).read_bytes(), name
    reports = [_without_timings(json.loads((d / "report.json").read_text())) for d in (out, alone)]
    assert reports[0] == reports[1]


@pytest.fixture(scope="module")
def deep_cap_stl(tmp_path_factory):
    import trimesh

    cap = samples.spherical_cap(radius_mm=40.0, half_angle_rad=1.3, n=16)
    path = tmp_path_factory.mktemp("surface") / "deep_cap.stl"
    trimesh.Trimesh(cap.vertices, cap.faces, process=False).export(path)
    return path


def test_an_infeasible_design_opens_no_port(tmp_path, deep_cap_stl, fake_printer_factory, capsys):
    printer = fake_printer_factory(time_scale=0, baud=0)
    out = tmp_path / "out"
    rc = cli.main(["design", str(deep_cap_stl), *INFEASIBLE, "-o", str(out), "--port", printer.port])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot reach their target" in err and len(err.strip().splitlines()) == 1, err
    assert not (out / "pattern.gcode").exists() and (out / "report.txt").is_file()
    time.sleep(0.3)  # a connection, had there been one, would be counted by now
    assert untouched(printer) and printer.log() == []


@pytest.mark.parametrize("ports, words", [
    (["/dev/no-such-printer"], "no such device; `fourdmesh ports` lists"),
    (["{regular_file}"], "not a serial device"),
    (["socket://printer.local"], "socket://HOST:PORT"),
    (["fake", "fake"], "--port fake is given twice"),
    (["fake", "/dev/no-such-printer"], "--port /dev/no-such-printer: no such device"),
])
def test_a_bad_port_is_refused_at_once_before_the_design(tmp_path, cap_stl, capsys, ports, words):
    regular = tmp_path / "notes.txt"
    regular.write_text("not a printer\n")
    out = tmp_path / "out"
    argv = ["design", str(cap_stl), *SMALL, "-o", str(out)]
    for port in ports:
        argv += ["--port", port.format(regular_file=regular)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1, err
    # Refused before the design: this (feasible) design, had it run, would have written OUTDIR.
    assert not out.exists()


def test_print_options_without_a_port_or_a_terminal_are_refused(tmp_path, cap_stl, capsys):
    assert cli.main(["design", str(cap_stl), *SMALL, "-o", str(tmp_path / "out"), "--baud", "115200"]) == 2
    assert "--baud is for printing; give --port" in capsys.readouterr().err
    # --tui without a terminal: said before the design, not after it.
    assert cli.main(["design", str(cap_stl), *SMALL, "-o", str(tmp_path / "out"), "--port", "fake", "--tui"]) == 2
    assert "design --tui: the full-screen view needs a terminal" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_port_that_fails_to_open_keeps_the_design_and_says_how_to_print_it(tmp_path, cap_stl, capsys):
    """The port passes the check (a well-formed URL) but nothing listens: exit 2 after the design."""
    import socket

    with socket.socket() as s:  # a free local port, closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    out = tmp_path / "out"
    assert cli.main(["design", str(cap_stl), *SMALL, "-o", str(out), "--port", f"socket://127.0.0.1:{free}"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    err = [line for line in lines if line.startswith("fourdmesh: ")]
    assert lines[0].startswith("printing ") and len(err) == 1 and len(lines) == 2, lines
    assert "cannot open the port" in err[0] and f"the design is kept in {out}" in err[0], err
    assert f"fourdmesh print {out / 'pattern.gcode'} --port PORT" in err[0]
    assert (out / "pattern.gcode").is_file() and (out / "report.json").is_file()


def test_several_ports_for_a_one_piece_design_print_nothing(tmp_path, cap_stl, fake_printer_factory, capsys):
    a, b = fake_printer_factory(time_scale=0, baud=0), fake_printer_factory(time_scale=0, baud=0)
    out = tmp_path / "out"
    assert cli.main(["design", str(cap_stl), *SMALL, "-o", str(out), "--port", a.port, "--port", b.port]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "came out in one piece" in err[0] and "fourdmesh print" in err[0], err
    assert (out / "pattern.gcode").is_file()
    assert untouched(a) and untouched(b)


def test_a_design_in_pieces_prints_every_bed_on_the_printers_given(tmp_path, cap_stl, fake_printer_factory):
    printers = [fake_printer_factory(time_scale=0, baud=0) for _ in range(2)]
    out = tmp_path / "pieces"
    argv = ["design", str(cap_stl), *SMALL, "--pieces", "2", "-o", str(out), "--yes"]
    for printer in printers:
        argv += ["--port", printer.port]
    r = fourdmesh(*argv)
    assert r.returncode == 0, r.stderr
    beds = sorted(out.glob("bed-*.gcode"))
    assert beds and (out / "pieces.json").is_file()
    logs = [[e for e in p.log() if e["n"] is not None] for p in printers]
    for bed in beds:
        sent = [strip_comment(line) for line in bed.read_text().splitlines() if strip_comment(line)]
        ran = [log for log in logs if [e["cmd"] for e in log] == sent]
        assert len(ran) == 1, f"{bed.name} not printed exactly once, in order, on one printer"
    assert sum(bool(log) for log in logs) == len(beds)
