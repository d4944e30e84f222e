"""The job screen driven by Textual's Pilot against real jobs on fake_printer (over its pty)."""

from __future__ import annotations

import argparse
import asyncio
import functools
import time

import pytest

from fourdmesh.printer.session import open_print
from fourdmesh.printer.events import JobState
from fourdmesh.printer.journal import read_job_lines
from fourdmesh.profile import load_profile
from fourdmesh.tui.dialogs import ConfirmScreen, LeaveScreen
from fourdmesh.tui.job_app import JobApp, clock, temperature_text

PROFILE = "stacker_s4"
SIZE = (110, 36)


def write_job(path, *, layers: int = 4, lines_per_layer: int = 300):
    """Zig-zag extrusions across 40 mm, one layer every 0.2 mm; heaters set but not waited for."""
    out = ["M140 S60", "M104 S215", "G28", "G90", "M82", "G92 E0"]
    e = 0.0
    for layer in range(layers):
        out += [f";LAYER:{layer}", f"G1 Z{0.2 * (layer + 1):.2f} F600"]
        for i in range(lines_per_layer):
            y = 50 + (i % 100)
            e += 1.0
            out.append(f"G1 X{140 if i % 2 == 0 else 100} Y{y} E{e:.3f} F3000")
    out += ["M104 S0", "M140 S0"]
    path.write_text("\n".join(out) + "\n")
    return path


def job_commands(path) -> list[str]:
    return [line.text for line in read_job_lines(path)]


def pilot_test(scenario):
    """Run an async Pilot scenario as a plain test (no asyncio plugin needed)."""
    @functools.wraps(scenario)
    def test(*args, **kwargs):
        asyncio.run(scenario(*args, **kwargs))
    return test


def make_app(tmp_path, gcode, port) -> JobApp:
    journal = str(tmp_path / "job.journal.json")
    return JobApp(lambda file, p: open_print(file, port=p, profile=PROFILE, journal=journal), file=str(gcode), port=port)


async def until(pilot, condition, timeout_s: float = 20.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or condition}; state {pilot.app.screen_stack} {getattr(pilot.app, 'message', '')!r}")
        await pilot.pause(0.05)


def text_of(app, selector: str) -> str:
    return str(app.query_one(selector).content)


def test_formatting_helpers():
    assert clock(3725.4) == "1:02:05" and clock(None) == "--:--:--"
    assert temperature_text("hotend", 214.96, 215) == "hotend   215.0 / 215 °C"
    assert "off" in temperature_text("bed", 24.0, 0)


def test_temperature_history_is_on_a_fixed_scale():
    from fourdmesh.tui.plot import spark_rows

    # Holding at the target is a full bar (an auto-scaled strip of equal values would be empty).
    assert spark_rows([215.0] * 300, low=0, high=215, width=10) == ["█" * 10, "█" * 10]
    # Sensor noise around the target does not swing the strip: every column is (nearly) full.
    noisy = spark_rows([214.8, 215.2] * 20, low=0, high=215.2, width=8)
    assert noisy == ["█" * 8, "█" * 8]
    # Heating from room temperature rises left to right; a short history sits at the right.
    top, bottom = spark_rows([20, 110, 215], low=0, high=215, width=5)
    assert (top, bottom) == ("    █", "  ▁██")  # 20 C is 1/16 of the scale, 110 C half of it


@pilot_test
async def test_after_a_resize_the_newest_printer_lines_stay_in_sight(tmp_path):
    from textual.widgets import RichLog

    app = make_app(tmp_path, tmp_path / "missing.gcode", "/dev/does-not-exist")
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.message, what="the open to fail")
        log = app.query_one("#log", RichLog)
        for i in range(40):
            app._log(f"line {i}")
        await pilot.pause()
        assert log.scroll_y == log.max_scroll_y > 0
        await pilot.resize_terminal(70, 24)
        await pilot.pause()
        assert log.max_scroll_y > 0 and log.scroll_y == log.max_scroll_y  # line 39 is the bottom row


@pilot_test
async def test_progress_pause_resume_cancel(fake_printer_factory, tmp_path):
    profile = load_profile(PROFILE)
    gcode = write_job(tmp_path / "job.gcode")
    printer = fake_printer_factory(time_scale=0.02)
    app = make_app(tmp_path, gcode, printer.port)
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.last_progress and app.last_progress.lines_acked > 20, what="printing")
        first = app.last_progress.lines_acked
        await until(pilot, lambda: app.last_progress.lines_acked > first + 20, what="progress")
        shown = text_of(app, "#lines")
        assert f"of {len(job_commands(gcode)):,}".replace(",", " ") in shown
        assert "PRINTING" in text_of(app, "#state")
        assert "layer   1 of 4" in text_of(app, "#layer") or "layer   2 of 4" in text_of(app, "#layer")

        await pilot.press("p")
        await until(pilot, lambda: app.job_state == JobState.PAUSED, what="paused")
        assert "PAUSED" in text_of(app, "#state")
        paused_at = app.prepared.job.status.paused_at
        assert f"paused at X{paused_at['x_mm']:.2f} Y{paused_at['y_mm']:.2f}" in text_of(app, "#banner")
        log = printer.log()
        last_job = max(i for i, e in enumerate(log) if e["n"] is not None)
        host = log[last_job + 1:]
        park = [e for e in host if e["pos"]["x"] == profile.park_x_mm and e["pos"]["y"] == profile.park_y_mm]
        assert park, "the fake printer's log shows no park move after the pause"
        assert park[0]["pos"]["z"] == pytest.approx(paused_at["z_mm"] + profile.pause_z_lift_mm, abs=1e-3)

        # A terminal resize while paused: the app keeps running and keeps the state on screen.
        await pilot.resize_terminal(60, 20)
        await pilot.pause(0.2)
        assert app.is_running and "PAUSED" in text_of(app, "#state")
        await pilot.resize_terminal(*SIZE)

        acked_at_pause = app.last_progress.lines_acked
        await pilot.press("r")
        await until(pilot, lambda: app.job_state == JobState.PRINTING and app.last_progress.lines_acked
                    > acked_at_pause + 10, what="printing again")
        log = printer.log()
        resumed = next(i for i, e in enumerate(log) if e["n"] is not None and i > last_job)
        assert log[resumed]["n"] == log[last_job]["n"] + 1  # continues with the next line, none skipped
        before_next = log[resumed - 1]["pos"]
        for axis in ("x", "y", "z"):
            assert before_next[axis] == pytest.approx(paused_at[f"{axis}_mm"], abs=1e-3), axis

        await pilot.press("c")
        await until(pilot, lambda: isinstance(app.screen, ConfirmScreen), what="the confirmation")
        await pilot.press("y")
        await until(pilot, lambda: app.job_state == JobState.CANCELLED, what="cancelled")
        assert "CANCELLED" in text_of(app, "#state")
        await pilot.press("q")
    assert app.return_value.state == "cancelled"
    ran = [e["cmd"] for e in printer.log() if e["n"] is not None]
    assert ran == job_commands(gcode)[:len(ran)] and len(ran) < len(job_commands(gcode))
    # The screen's temperature polls (M105) may fall between the cancel's commands; they change nothing.
    tail = [e["cmd"] for e in printer.log() if e["cmd"] != "M105"][-len(profile.render("cancel")):]
    assert tail == profile.render("cancel")


@pilot_test
async def test_resends_and_lost_oks_are_counted_on_screen(fake_printer_factory, tmp_path):
    gcode = write_job(tmp_path / "job.gcode", layers=2, lines_per_layer=200)
    printer = fake_printer_factory(corrupt_rate=0.03, drop_ok_rate=0.01, seed=3)
    app = make_app(tmp_path, gcode, printer.port)
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.job_state == JobState.DONE, timeout_s=40, what="the job to finish")
        counts = text_of(app, "#link-counts")
        assert app.resends > 0 and f"resends {app.resends}" in counts
        assert f"timeouts {app.timeouts}" in counts
        logged = [str(line.text) for line in app.query_one("#log").lines]
        assert any("resend: printer asked for line" in line for line in logged)
        await pilot.press("q")
    assert [e["cmd"] for e in printer.log() if e["n"] is not None] == job_commands(gcode)


@pilot_test
async def test_quit_while_printing_pauses_first(fake_printer_factory, tmp_path):
    gcode = write_job(tmp_path / "job.gcode")
    printer = fake_printer_factory(time_scale=0.02)
    app = make_app(tmp_path, gcode, printer.port)
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.last_progress and app.last_progress.lines_acked > 20, what="printing")
        await pilot.press("q")
        await until(pilot, lambda: isinstance(app.screen, LeaveScreen), what="the quit question")
        await pilot.press("escape")  # stay: nothing changes
        await pilot.pause(0.3)
        assert app.is_running and app.job_state == JobState.PRINTING
        await pilot.press("q")
        await until(pilot, lambda: isinstance(app.screen, LeaveScreen), what="the quit question")
        await pilot.press("p")
        await until(pilot, lambda: not app.is_running, what="the app to exit once paused")
    outcome = app.return_value
    assert outcome.state == "paused" and outcome.left_paused
    assert outcome.journal == str(tmp_path / "job.journal.json")
    assert '"state": "paused"' in (tmp_path / "job.journal.json").read_text()
    assert printer.log()[-1]["cmd"].startswith("G1 X")  # the last thing it did was the park move


@pytest.mark.parametrize("fault", ["reset_at_line", "disconnect_at_line"])
@pilot_test
async def test_a_printer_that_resets_or_vanishes_shows_the_failure_and_the_journal(
        fake_printer_factory, tmp_path, fault):
    gcode = write_job(tmp_path / "job.gcode", layers=2)
    printer = fake_printer_factory(**{fault: 150})
    app = make_app(tmp_path, gcode, printer.port)
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.job_state == JobState.FAILED, what="the failure")
        banner = text_of(app, "#banner")
        assert "FAILED" in text_of(app, "#state")
        word = "reset" if fault == "reset_at_line" else "disconnected"
        assert word in banner.lower(), banner
        assert f"fourdmesh resume {tmp_path / 'job.journal.json'}" in banner
        await pilot.press("p")  # nothing to pause any more: the app says so and stays up
        await pilot.pause(0.1)
        assert app.is_running
        await pilot.press("q")
    assert app.return_value.state == "failed"
    assert app.return_value.journal == str(tmp_path / "job.journal.json")


@pilot_test
async def test_emergency_stop_asks_then_halts_the_printer(fake_printer_factory, tmp_path):
    gcode = write_job(tmp_path / "job.gcode")
    printer = fake_printer_factory(time_scale=0.02)
    app = make_app(tmp_path, gcode, printer.port)
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.last_progress and app.last_progress.lines_acked > 20, what="printing")
        await pilot.press("e")
        await until(pilot, lambda: isinstance(app.screen, ConfirmScreen), what="the confirmation")
        await pilot.press("n")
        await pilot.pause(0.3)
        assert app.job_state == JobState.PRINTING and not printer.stats()["halted"]
        await pilot.press("e")
        await until(pilot, lambda: isinstance(app.screen, ConfirmScreen), what="the confirmation")
        await pilot.press("y")
        await until(pilot, lambda: app.job_state.final, what="a final state")
        assert app.job_state == JobState.STOPPED  # not FAILED: the halt is the stop we asked for
        banner = text_of(app, "#banner")
        assert "M112" in banner or "halted" in banner, banner
        await pilot.press("q")
    assert printer.stats()["halted"] is True
    assert len([e for e in printer.log() if e["n"] is not None]) < len(job_commands(gcode))


@pilot_test
async def test_setup_screen_asks_again_after_a_bad_port_then_prints(fake_printer_factory, tmp_path):
    from fourdmesh.tui.setup import SetupScreen

    gcode = write_job(tmp_path / "job.gcode", layers=1, lines_per_layer=40)
    printer = fake_printer_factory()
    journal = str(tmp_path / "job.journal.json")
    app = JobApp(lambda file, p: open_print(file, port=p, profile=PROFILE, journal=journal),
                 ports=[("fake", "simulated")])
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: isinstance(app.screen, SetupScreen), what="the setup screen")
        app.screen.query_one("#file").value = str(tmp_path / "missing.gcode")
        await pilot.press("ctrl+s")
        await pilot.pause()
        assert "no such file" in str(app.screen.query_one("#setup-error").content)
        app.screen.query_one("#file").value = str(gcode)
        app.screen.query_one("#port").value = str(tmp_path / "no-such-tty")
        await pilot.press("ctrl+s")
        await until(pilot, lambda: isinstance(app.screen, SetupScreen) and "no such port" in str(
            app.screen.query_one("#setup-error").content), what="the setup screen again, with the error")
        app.screen.query_one("#port").value = printer.port
        await pilot.press("ctrl+s")
        await until(pilot, lambda: app.job_state == JobState.DONE, what="the job to finish")
        await pilot.press("q")
    assert app.return_value.state == "done"
    assert [e["cmd"] for e in printer.log() if e["n"] is not None] == job_commands(gcode)


@pilot_test
async def test_a_port_that_does_not_exist_is_shown_not_raised(tmp_path):
    gcode = write_job(tmp_path / "job.gcode", layers=1, lines_per_layer=5)
    app = make_app(tmp_path, gcode, str(tmp_path / "no-such-tty"))
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.message, what="the error")
        assert "no such port" in text_of(app, "#banner")
        await pilot.press("q")
    assert app.return_value.state == "not started" and "no such port" in app.return_value.message


def test_without_a_terminal_the_verb_says_so(capsys, tmp_path):
    from fourdmesh.cli import main

    assert main(["tui", str(write_job(tmp_path / "j.gcode", layers=1)), "--port", "fake"]) == 2
    assert "needs a terminal" in capsys.readouterr().err


def test_outcomes_map_to_the_print_exit_statuses(capsys):
    from fourdmesh.cli.tui import report_outcome
    from fourdmesh.errors import PrinterError, UserError
    from fourdmesh.tui.job_app import JobOutcome

    assert report_outcome(JobOutcome("done", "all lines printed", "/j")) == 0
    assert report_outcome(JobOutcome("cancelled", "cancelled", "/j")) == 130
    assert report_outcome(JobOutcome("paused", "", "/j.json", left_paused=True)) == 130
    assert "fourdmesh resume /j.json" in capsys.readouterr().out
    assert report_outcome(JobOutcome("not started")) == 0
    with pytest.raises(UserError, match="no such port"):
        report_outcome(JobOutcome("not started", "x: no such port"))
    with pytest.raises(PrinterError, match=r"disconnected \(journal: /j\)"):
        report_outcome(JobOutcome("failed", "the printer disconnected", "/j"))


@pilot_test
async def test_resume_on_the_job_screen_continues_after_the_journal(fake_printer_factory, tmp_path):
    from fourdmesh.cli import main
    from fourdmesh.cli.tui import resume_app

    gcode = write_job(tmp_path / "job.gcode", layers=2, lines_per_layer=150)
    journal = tmp_path / "job.journal.json"
    first = fake_printer_factory(disconnect_at_line=120)
    assert main(["print", str(gcode), "--port", first.port, "--journal", str(journal)]) == 2
    done_before = [e["cmd"] for e in first.log() if e["n"] is not None]
    second = fake_printer_factory()
    app = resume_app(argparse.Namespace(journal=str(journal), port=second.port, profile=None, baud=None,
                                        json=False, fake_args=""))
    async with app.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: app.job_state == JobState.DONE, timeout_s=40, what="the resumed job to finish")
        await pilot.press("q")
    assert app.return_value.state == "done"
    after = [e["cmd"] for e in second.log() if e["n"] is not None]
    commands = job_commands(gcode)
    # Together the two printers ran the file; the resume repeats at most the lines that were in flight.
    assert after == commands[len(commands) - len(after):]
    assert len(done_before) + len(after) >= len(commands)
    assert len(done_before) + len(after) - len(commands) <= 16
