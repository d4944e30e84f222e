"""The job manager against fake_printer over a real pty: every job line runs exactly once, in
order, whatever the link does; pause / resume / cancel / emergency stop / faults."""

from __future__ import annotations

import random
import threading
from pathlib import Path

import pytest

from fourdmesh.printer import job as jobmod
from fourdmesh.printer.events import Event, JobState
from fourdmesh.printer.job import JobManager
from fourdmesh.printer.resume import plan_resume
from fourdmesh.printer.journal import load_journal, new_journal, read_job_lines
from fourdmesh.printer.handshake import connect
from fourdmesh.profile import load_profile

# -- helpers shared by the printer tests (imported by test_printer_cli.py) ----------------------


def write_profile(folder: Path, **connection) -> Path:
    conn = {"baud": 250000, "ok_timeout_s": 0.25, "busy_timeout_s": 3, "connect_timeout_s": 3,
            "reset_on_open": True}
    conn.update(connection)
    body = ", ".join(f"{k}: {str(v).lower() if isinstance(v, bool) else v}" for k, v in conn.items())
    path = folder / "test_printer.yaml"
    path.write_text(f"name: Test printer\ninherits: generic_marlin\nconnection: {{{body}}}\n")
    return path


def write_gcode(path: Path, lines: int, *, seed: int = 1, moves_per_layer: int = 250) -> Path:
    """A plausible print: header, layers of extruding moves inside 10..210 mm, comments, blanks.

    Written line by line: the benchmarks make files of millions of lines."""
    rnd = random.Random(seed)
    z = 0.2
    with open(path, "w") as fh:
        fh.write("; test job\nG28\nG90\nM83\nG92 E0\nM104 S200\nM140 S60\nM190 S60\nM109 S200\nM106 S255\n\n")
        for count in range(lines):
            if count % moves_per_layer == 0:
                fh.write(f";LAYER:{count // moves_per_layer}\nG1 Z{z:.3f} F600\n")
                z += 0.2
            fh.write(f"G1 X{rnd.uniform(10, 210):.3f} Y{rnd.uniform(10, 210):.3f} "
                     f"E{rnd.uniform(0.01, 0.5):.4f} F{rnd.choice((1800, 3000))} ; move {count}\n")
        fh.write("M104 S0\n")
    return path


def file_commands(path) -> list[str]:
    return [line.text for line in read_job_lines(path)]


def numbered(log: list[dict]) -> list[str]:
    """The job lines the printer ran (numbered ones), in order."""
    return [entry["cmd"] for entry in log if entry["n"] is not None]


class Recorder:
    def __init__(self):
        self.events: list[Event] = []

    def __call__(self, event):
        self.events.append(event)

    def of(self, kind):
        return [e for e in self.events if e.kind == kind]

    def states(self):
        return [e.state for e in self.of("state")]


def start_job(printer, profile, gcode, **kw) -> tuple[JobManager, Recorder]:
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, gcode, **kw)
    rec = Recorder()
    job.subscribe(rec)
    return job, rec


def finish(job: JobManager, timeout_s: float = 60) -> JobState:
    state = job.wait(timeout_s)
    job.link.close()
    assert state.final, f"job did not finish: {job.status}"
    return state


@pytest.fixture
def profile(tmp_path):
    return load_profile(write_profile(tmp_path))


# -- streaming -----------------------------------------------------------------------------------


def test_ten_thousand_lines_over_a_bad_link_run_exactly_once_in_order(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 10_000)
    printer = fake_printer_factory(corrupt_rate=0.01, drop_ok_rate=0.005, busy_rate=0.02, seed=7)
    job, rec = start_job(printer, profile, gcode)
    job.start()
    assert finish(job, 120) == JobState.DONE
    stats = printer.stats()
    assert numbered(printer.log()) == file_commands(gcode)
    assert stats["rx_overruns"] == 0
    assert stats["corrupted_lines"] > 50 and stats["oks_dropped"] > 20 and stats["busy_sent"] > 50
    assert stats["duplicates_ignored"] == 0          # never sent a line twice for one request
    assert job.status.resends == stats["checksum_errors"]
    assert len(rec.of("resend")) == job.status.resends
    # The job thread takes each read's replies as one batch: here dozens of reads held oks of
    # earlier lines and then a Resend (`ok ok Error Resend: n ok`), and none lost or repeated a line.
    assert stats["writes_with_oks_then_resend"] >= 10 and stats["writes_of_several_replies"] > 1000
    assert rec.of("temperatures"), "temperatures reported"
    assert rec.of("progress")[-1].lines_acked == len(file_commands(gcode))


def test_advanced_ok_acknowledges_exactly(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 3000, seed=2)
    printer = fake_printer_factory(advanced_ok=True, corrupt_rate=0.01, drop_ok_rate=0.01, seed=3)
    job, rec = start_job(printer, profile, gcode)
    job.start()
    assert finish(job) == JobState.DONE
    assert numbered(printer.log()) == file_commands(gcode)
    stats = printer.stats()
    assert stats["rx_overruns"] == 0 and stats["duplicates_ignored"] == 0


def test_ping_pong_keeps_one_line_in_flight(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 400)
    printer = fake_printer_factory(corrupt_rate=0.02, seed=5)
    job, _ = start_job(printer, profile, gcode, ping_pong=True)
    job.start()
    assert finish(job) == JobState.DONE
    assert numbered(printer.log()) == file_commands(gcode)
    assert printer.stats()["max_rx_used"] <= max(len(c) for c in file_commands(gcode)) + 20


def test_small_rx_buffer_is_never_overrun_while_the_printer_blocks(fake_printer_factory, tmp_path):
    # Real-time moves keep the planner full, so lines pile up in the RX buffer.
    profile = load_profile(write_profile(tmp_path, rx_buffer_bytes=64, ok_timeout_s=2))
    gcode = write_gcode(tmp_path / "job.gcode", 100)
    printer = fake_printer_factory(rx_buffer=64, time_scale=0.01, baud=250000, heat_rate=0)
    job, _ = start_job(printer, profile, gcode)
    job.start()
    assert finish(job) == JobState.DONE
    stats = printer.stats()
    assert stats["rx_overruns"] == 0 and stats["max_rx_used"] > 20
    assert numbered(printer.log()) == file_commands(gcode)


# -- pause / resume / cancel / emergency stop --------------------------------------------------


def _when(rec_job: JobManager, predicate, action):
    fired = threading.Event()

    def watch(event):
        if not fired.is_set() and predicate(event):
            fired.set()
            action()

    rec_job.subscribe(watch)
    return fired


def test_pause_parks_and_resume_returns_to_the_exact_position(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 3000, seed=4)
    printer = fake_printer_factory()
    job, rec = start_job(printer, profile, gcode)
    _when(job, lambda e: e.kind == "progress" and e.lines_acked > 1200, job.pause)
    _when(job, lambda e: e.kind == "state" and e.state == JobState.PAUSED, job.resume)
    job.start()
    assert finish(job) == JobState.DONE
    assert JobState.PAUSING in rec.states() and JobState.RESUMING in rec.states()
    log = printer.log()
    assert numbered(log) == file_commands(gcode)
    # The host commands between two job lines are the pause and resume sequences.
    idx = [i for i, e in enumerate(log) if e["n"] is not None]
    gap = max(range(1, len(idx)), key=lambda k: idx[k] - idx[k - 1])
    before, after = log[idx[gap - 1]], log[idx[gap]]
    host = log[idx[gap - 1] + 1: idx[gap]]
    cmds = [e["cmd"] for e in host]
    assert "M400" in cmds and "M114" in cmds
    park = [e for e in host if e["cmd"].startswith("G1 X0 Y0")]
    assert park and park[0]["pos"]["z"] == pytest.approx(before["pos"]["z"] + profile.pause_z_lift_mm)
    # Right before the next job line the nozzle is back where it was, with E restored.
    last_host = host[-1]["pos"]
    for axis in ("x", "y", "z", "e"):
        assert last_host[axis] == pytest.approx(before["pos"][axis], abs=1e-6), axis
    assert after["pos"]["x"] != before["pos"]["x"]  # and the job went on from there
    assert job.status.paused_at is None


def test_cancel_runs_the_cancel_template(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 3000)
    printer = fake_printer_factory()
    job, rec = start_job(printer, profile, gcode)
    _when(job, lambda e: e.kind == "progress" and e.lines_acked > 500, job.cancel)
    job.start()
    assert finish(job) == JobState.CANCELLED
    log = printer.log()
    ran = numbered(log)
    assert 500 < len(ran) < 3000 and ran == file_commands(gcode)[:len(ran)]
    tail = [e["cmd"] for e in log[-len(profile.render("cancel")):]]
    assert tail == profile.render("cancel")
    assert printer.stats()["temps"]["hotend_target_c"] == 0


def test_emergency_stop_halts_at_once(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 3000)
    printer = fake_printer_factory(time_scale=0.02, heat_rate=0)
    job, rec = start_job(printer, profile, gcode)
    _when(job, lambda e: e.kind == "progress" and e.lines_acked > 50, job.emergency_stop)
    job.start()
    assert finish(job) == JobState.STOPPED
    stats = printer.stats()
    assert stats["halted"] is True
    assert len(numbered(printer.log())) < 3000
    assert "M112" in rec.of("state")[-1].message


# -- faults ------------------------------------------------------------------------------------


def test_firmware_reset_mid_job_fails_clearly_and_the_journal_resumes(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 3000)
    printer = fake_printer_factory(reset_at_line=1500)
    journal = new_journal(gcode, path=tmp_path / "job.journal.json", profile=str(profile.source))
    job, rec = start_job(printer, profile, gcode, journal=journal)
    job.start()
    assert finish(job) == JobState.FAILED
    assert "restarted" in job.status.message and "resume" in job.status.message
    saved = load_journal(tmp_path / "job.journal.json")
    assert saved.state == "failed" and saved.resumable
    assert saved.acked_line == 1499          # everything before the lost line ran
    assert saved.modal.hotend_target_c == 200 and saved.modal.layer >= 6

    # Resume on the same (rebooted) printer: the rest of the job, from line 1500.
    link, info = connect(printer.port, profile, restart_numbering=False)
    plan = plan_resume(saved, profile, printer_last_line=None, reset_seen=info.reset_seen)
    assert plan.start.index == 1500
    resumed = JobManager(link, info, profile, gcode, journal=saved, start=plan.start)
    resumed.start()
    assert finish(resumed) == JobState.DONE
    assert numbered(printer.log()) == file_commands(gcode)
    host = [e["cmd"] for e in printer.log() if e["n"] is None]
    assert "G28 X Y" in host and any(c.startswith("G92 Z") for c in host)


def test_disconnect_mid_job_fails_with_a_remedy(fake_printer_factory, tmp_path, profile):
    gcode = write_gcode(tmp_path / "job.gcode", 2000)
    printer = fake_printer_factory(disconnect_at_line=700)
    job, rec = start_job(printer, profile, gcode, journal=new_journal(gcode, path=tmp_path / "j.json"))
    job.start()
    assert finish(job) == JobState.FAILED
    assert "disconnected" in job.status.message
    # The journal holds the last line whose ok the host read. The printer acks a line as it runs
    # it, and line 700 cuts the link: the ok of the last line it ran may be lost with the link, so
    # the journal may stand a line or so behind what ran (a resume repeats it), never ahead of it.
    ran = [e["n"] for e in printer.log() if e["n"] is not None]
    acked = load_journal(tmp_path / "j.json").acked_line
    assert ran == list(range(1, ran[-1] + 1)) and 700 - profile.connection.command_buffer <= ran[-1] <= 699
    assert ran[-1] - profile.connection.command_buffer <= acked <= ran[-1]


def test_hung_printer_fails_after_busy_timeout(fake_printer_factory, tmp_path):
    profile = load_profile(write_profile(tmp_path, busy_timeout_s=1.5))
    gcode = write_gcode(tmp_path / "job.gcode", 1000)
    printer = fake_printer_factory(hang_at_line=300)
    job, rec = start_job(printer, profile, gcode)
    job.start()
    assert finish(job) == JobState.FAILED
    assert "stopped answering" in job.status.message
    assert rec.of("timeout")


def test_resend_for_a_line_no_longer_kept_is_a_clear_error(fake_printer_factory, tmp_path, profile, monkeypatch):
    monkeypatch.setattr(jobmod, "HISTORY_LINES", 1)
    gcode = write_gcode(tmp_path / "job.gcode", 2000)
    printer = fake_printer_factory(corrupt_rate=0.05, seed=11)
    job, rec = start_job(printer, profile, gcode)
    job.start()
    assert finish(job) == JobState.FAILED
    assert "only lines" in job.status.message and "are kept" in job.status.message


def test_event_stream_ends_with_the_final_state_and_serialises(fake_printer_factory, tmp_path, profile):
    import json

    gcode = write_gcode(tmp_path / "job.gcode", 600)
    printer = fake_printer_factory(advanced_ok=True)
    job, rec = start_job(printer, profile, gcode, lines_total=len(file_commands(gcode)))
    job.start()
    assert finish(job) == JobState.DONE
    assert rec.events[-1].kind == "state" and rec.events[-1].state == JobState.DONE
    assert rec.states()[0] == JobState.PRINTING
    for event in rec.events:
        data = json.loads(json.dumps(event.to_dict()))
        assert data["event"] == event.kind and data["elapsed_s"] >= 0
    last = rec.of("progress")[-1]
    assert last.lines_acked == last.lines_total == len(file_commands(gcode)) and last.fraction == 1.0
    temps = rec.of("temperatures")
    assert any(t.hotend_target_c == 200 and t.hotend_c == 200 for t in temps)
    assert temps[-1].hotend_target_c == 0 and temps[-1].bed_target_c == 60  # the file ends with M104 S0


def test_firmware_without_autoreport_gets_m105_polls(fake_printer_factory, tmp_path, profile, monkeypatch):
    # A short poll period keeps the test quick; the mechanism is the one a real job uses.
    monkeypatch.setattr(jobmod, "TEMP_POLL_S", 0.3)
    gcode = write_gcode(tmp_path / "job.gcode", 400)  # about 4 s of moves at this time scale
    printer = fake_printer_factory(no_autoreport=True, time_scale=0.005, heat_rate=0)
    job, rec = start_job(printer, profile, gcode)
    assert job.info.capabilities["AUTOREPORT_TEMP"] is False  # read from M115's Cap: lines
    job.start()
    assert finish(job) == JobState.DONE
    log = printer.log()
    assert numbered(log) == file_commands(gcode)
    host = [e["cmd"] for e in log if e["n"] is None]
    assert not any(c.startswith("M155") for c in host)  # never asked a firmware that lacks it
    assert host.count("M105") >= 3
    temps = rec.of("temperatures")
    assert len(temps) >= 3 and all(t.hotend_c is not None for t in temps)
    assert printer.stats()["unknown_commands"] == 0


def test_pause_during_a_heating_wait_takes_effect_at_once(fake_printer_factory, tmp_path, profile):
    import time

    gcode = write_gcode(tmp_path / "job.gcode", 300)   # waits for the bed (M190) then the hotend
    printer = fake_printer_factory(heat_rate=80)        # about 3 s of heating in all
    job, rec = start_job(printer, profile, gcode)
    asked = {}

    def pause_once_heating(event):
        if event.kind == "state" and event.state == JobState.HEATING and not asked:
            asked["t"] = time.monotonic()
            job.pause()
        if event.kind == "state" and event.state == JobState.PAUSED and "paused" not in asked:
            asked["paused"] = time.monotonic()
            job.resume()

    job.subscribe(pause_once_heating)
    job.start()
    assert finish(job) == JobState.DONE
    assert asked["paused"] - asked["t"] < 1.5, "the pause waited for the heater"
    log = printer.log()
    assert numbered(log) == file_commands(gcode)
    host = [e["cmd"] for e in log if e["n"] is None]
    assert "M108" in host                                   # ended the wait
    assert host.index("M108") < host.index("M400")
    # The resume heated again before going on: the file's M109 target was waited for.
    assert any(c.startswith("M109 S200") for c in host[host.index("M400"):])
    assert printer.stats()["temps"]["hotend_target_c"] == 0   # the file ends with M104 S0
