"""The job screen: one print's progress, temperatures, printer messages and controls.

Nothing here decides anything about the print. A thread worker opens the job (``open_job``:
:func:`fourdmesh.printer.session.open_print`, the print session ``fourdmesh print`` uses) and
lets the :class:`JobManager` run in its own thread; every event it emits is posted to the app as a :class:`JobEvent` message and
rendered on the UI thread. Keys call the manager's public methods (``pause``, ``resume``,
``cancel``, ``emergency_stop``), after a confirmation for the ones that end a print.

Leaving never abandons the printer silently: with a job running, ``q`` asks whether to pause
it (park, keep temperatures, journal resumable) or cancel it, and the app exits only once the
manager reports that state.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Callable, Protocol

from rich.text import Text
from textual import events, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.widget import Widget
from textual.widgets import Footer, Header, ProgressBar, RichLog, Static

from ..durations import clock
from ..errors import UserError
from ..printer.events import (Event, JobState, OkTimeout, PrinterMessage, Progress, ResendRequested, StateChanged,
                              Temperatures)
from ..printer.job import JobManager
from .dialogs import ConfirmScreen, LeaveScreen
from .plot import spark_rows

TEMP_HISTORY = 150          # samples kept for the sparklines (5 min at a 2 s autoreport)
LOG_LINES = 2000
RUNNING = (JobState.HEATING, JobState.PRINTING, JobState.PAUSING, JobState.RESUMING, JobState.CANCELLING)


class PreparedJob(Protocol):
    """What ``open_job`` returns (:class:`fourdmesh.printer.session.PrintSession`)."""

    job: JobManager
    journal: object
    note: str

    def close(self) -> None: ...


OpenJob = Callable[[str, str], PreparedJob]   # (G-code file, port) -> a connected job, not started


@dataclass
class JobOutcome:
    """How the app ended, for the command to report and turn into an exit status."""

    state: str                  # a JobState value, or "not started"
    message: str = ""
    journal: str | None = None
    left_paused: bool = False   # the user chose to leave the job paused


class JobEvent(Message):
    """A job manager event, posted from the job thread."""

    def __init__(self, event: Event):
        super().__init__()
        self.event = event


class JobOpened(Message):
    def __init__(self, prepared: PreparedJob):
        super().__init__()
        self.prepared = prepared


class JobOpenFailed(Message):
    def __init__(self, message: str):
        super().__init__()
        self.message = message


def times_text(elapsed_s: float, eta_s: float | None, eta_printer_s: float | None, *,
               simulated: bool = False) -> str:
    """Elapsed and remaining on the wall clock, and the printer's own clock when it differs.

    A simulated printer runs its clock faster than the wall's: both are shown, labelled."""
    text = f"elapsed {clock(elapsed_s)}   remaining {clock(eta_s) if eta_s is not None else '--'}"
    if eta_printer_s is not None and (simulated or eta_s is None or abs(eta_printer_s - eta_s) > 60):
        text += f"   ({'simulated' if simulated else 'printer'} clock {clock(eta_printer_s)})"
    return text


def temperature_text(name: str, actual: float | None, target: float | None) -> str:
    if actual is None:
        return f"{name:<7}  --"
    aim = f" / {target:.0f} °C" if target else " °C (off)"
    return f"{name:<7} {actual:6.1f}{aim}"


def _count(n: int | None) -> str:
    return "?" if n is None else f"{n:,}".replace(",", " ")


class PrinterLog(RichLog):
    """The printer's messages; the newest stay in sight when the terminal shrinks."""

    def on_resize(self, event: events.Resize) -> None:
        # (RichLog's own Resize handler runs as well: Textual calls each class's handler.)
        if self.auto_scroll:
            self.scroll_end(animate=False, immediate=True)


class TemperatureHistory(Widget):
    """The recent readings of one heater, as bars from 0 C up to the highest of target and readings."""

    def __init__(self, *, id: str):
        super().__init__(id=id)
        self.readings: list[float] = []
        self.target_c = 0.0

    def show(self, readings: list[float], target_c: float | None) -> None:
        self.readings, self.target_c = readings, target_c or 0.0
        self.refresh()

    def render(self) -> str:
        high = max([self.target_c, *self.readings, 1.0])
        return "\n".join(spark_rows(self.readings, low=0.0, high=high, width=self.size.width,
                                     height=max(self.size.height, 1)))


class JobApp(App[JobOutcome]):
    """``open_job(file, port)`` runs in a thread worker; ``file``/``port`` missing -> a setup screen."""

    CSS_PATH = "job.tcss"
    TITLE = "fourdmesh"
    BINDINGS = [
        Binding("p", "pause", "Pause"),
        Binding("r", "resume", "Resume"),
        Binding("c", "cancel_job", "Cancel"),
        Binding("e", "emergency_stop", "Emergency stop"),
        Binding("q", "leave", "Quit"),
        Binding("ctrl+q", "leave", "Quit", show=False, priority=True),
        Binding("ctrl+c", "leave", "Quit", show=False, priority=True),
    ]

    def __init__(self, open_job: OpenJob, *, file: str | None = None, port: str | None = None,
                 ports: list[tuple[str, str]] | None = None, setup: bool = False):
        super().__init__()
        self._open_job = open_job
        self.file, self.port = file, port
        self.ports = ports or []
        self._setup = setup or not (file and port)  # a failed connection asks again
        self._connecting = False
        self.prepared: PreparedJob | None = None
        self.job_state: JobState | None = None
        self.last_progress: Progress | None = None
        self.message = ""
        self.journal: str | None = None
        self.resends = self.timeouts = 0
        self.simulated = port == "fake"   # its clock runs faster than the wall's
        self._hotend: deque[float] = deque(maxlen=TEMP_HISTORY)
        self._bed: deque[float] = deque(maxlen=TEMP_HISTORY)
        self._leaving = threading.Event()   # tells the worker to let go of the link
        self._leave_choice: str | None = None
        self._left_paused = False

    # -- layout ------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal(id="top"):
            yield Static("not started", id="state", classes="state-connecting")
            yield Static("", id="where")
        yield Static("", id="banner")
        with Horizontal(id="middle"):
            with Vertical(id="progress-box", classes="box"):
                yield ProgressBar(total=None, show_eta=False, id="bar")
                yield Static("", id="lines")
                yield Static("", id="layer")
                yield Static("", id="times")
                yield Static("", id="link-counts")
            with Vertical(id="temps-box", classes="box"):
                yield Static(temperature_text("hotend", None, None), id="hotend")
                yield TemperatureHistory(id="hotend-spark")
                yield Static(temperature_text("bed", None, None), id="bed")
                yield TemperatureHistory(id="bed-spark")
        yield PrinterLog(id="log", max_lines=LOG_LINES, wrap=True, markup=False, min_width=20)
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#progress-box").border_title = "progress"
        self.query_one("#temps-box").border_title = "temperatures"
        self.query_one("#log", RichLog).border_title = "printer"
        self._render_progress()
        if self.file and self.port:
            self._start(self.file, self.port)
        else:
            self._ask_setup("")

    def _ask_setup(self, error: str) -> None:
        from .setup import SetupScreen

        def chosen(answer: tuple[str, str] | None) -> None:
            if answer is None:
                self.exit(self._outcome())
            else:
                self._start(*answer)

        self.push_screen(SetupScreen(self.file, self.port, self.ports, error=error), chosen)

    # -- the worker ----------------------------------------------------------------------------
    def _start(self, file: str, port: str) -> None:
        self.file, self.port = file, port
        self.simulated = port == "fake"
        self.sub_title = f"{file} on {port}"
        self.query_one("#where", Static).update(f"{file}  ->  {port}")
        self._set_state_label(JobState.CONNECTING)
        self._log(f"connecting to {port} ...", "dim")
        self.message = ""
        self._connecting = True
        self._run_job(file, port)

    @work(thread=True, exclusive=True, group="job", exit_on_error=False)
    def _run_job(self, file: str, port: str) -> None:
        try:
            prepared = self._open_job(file, port)
        except UserError as exc:
            self.post_message(JobOpenFailed(str(exc)))
            return
        except Exception as exc:  # an internal failure: shown, never a traceback over the screen
            self.post_message(JobOpenFailed(f"internal error: {type(exc).__name__}: {exc}"))
            return
        if self._leaving.is_set():  # the user quit while we were connecting
            prepared.close()
            return
        prepared.job.subscribe(lambda event: self.post_message(JobEvent(event)))
        self.post_message(JobOpened(prepared))
        thread = prepared.job.start()
        try:
            while thread.is_alive() and not self._leaving.is_set():
                thread.join(0.2)
        finally:
            prepared.close()
        if not self._leaving.is_set() and not prepared.job.state.final:
            # The job thread died without a final state (an internal error): say so, never hang.
            self.post_message(JobOpenFailed(f"internal error: the job stopped while {prepared.job.state.value}; "
                                            f"resume from the journal {getattr(prepared.journal, 'path', '')}"))

    def on_job_opened(self, message: JobOpened) -> None:
        self.prepared = message.prepared
        self._connecting = False
        journal = getattr(message.prepared.journal, "path", None)
        self.journal = str(journal) if journal is not None else None
        firmware = getattr(getattr(message.prepared.job, "info", None), "firmware_name", "").split(" (")[0]
        if firmware:
            self.query_one("#where", Static).update(f"{self.file}  ->  {self.port}  ({firmware})")
        self._log(f"connected{' to ' + firmware if firmware else ''}; journal {self.journal}", "dim")
        if message.prepared.note:
            self._log(f"resume: {message.prepared.note}", "dim")

    def on_job_open_failed(self, message: JobOpenFailed) -> None:
        self.message = message.message
        self._connecting = False
        self._log(message.message, "bold red")
        if self._leave_choice is not None:
            self.exit(self._outcome())
        elif self._setup and self.prepared is None:
            self._ask_setup(message.message)  # started from the setup screen: let the user correct it
        else:
            self._set_state_label(None, "not started" if self.prepared is None else "failed")
            self._show_banner(message.message, error=True)

    # -- events --------------------------------------------------------------------------------
    def on_job_event(self, message: JobEvent) -> None:
        event = message.event
        if isinstance(event, Progress):
            self.last_progress = event
            self._render_progress()
        elif isinstance(event, Temperatures):
            self._render_temperatures(event)
        elif isinstance(event, StateChanged):
            self._on_state(event)
        elif isinstance(event, PrinterMessage):
            style = {"error": "bold red", "action": "yellow"}.get(event.level, "")
            self._log(f"{event.elapsed_s:8.1f}s  {event.text}", style)
        elif isinstance(event, ResendRequested):
            self.resends = event.resends
            self._log(f"{event.elapsed_s:8.1f}s  resend: printer asked for line {event.line_no}, "
                      f"resending from {event.resent_from}", "magenta")
            self._render_progress()
        elif isinstance(event, OkTimeout):
            self.timeouts = event.timeouts
            self._log(f"{event.elapsed_s:8.1f}s  no ok for {event.waited_s:.1f} s: {event.action}", "yellow")
            self._render_progress()

    def _on_state(self, event: StateChanged) -> None:
        self.job_state = event.state
        if event.journal:
            self.journal = event.journal
        if event.message:
            self.message = event.message
        self._set_state_label(event.state)
        style = "bold red" if event.state in (JobState.FAILED, JobState.STOPPED) else "bold cyan"
        self._log(f"{event.elapsed_s:8.1f}s  {event.state.value}" + (f": {event.message}" if event.message else ""),
                  style)
        if event.state in (JobState.FAILED, JobState.STOPPED):
            hint = f"  Resume later with: fourdmesh resume {self.journal}" if self.journal else ""
            self._show_banner(f"{event.message}{hint}", error=True)
        elif event.state.final:
            said = event.message if event.message.startswith(event.state.value) else \
                f"{event.state.value}: {event.message}"
            self._show_banner(f"{said}  (q quits)", error=False)
        elif event.state == JobState.PAUSED and self.prepared is not None:
            where = self.prepared.job.status.paused_at or {}
            pos = " ".join(f"{k[0].upper()}{v:.2f}" for k, v in where.items() if k != "e_mm")
            self._show_banner(f"paused at {pos}; the head is parked. r resumes, c cancels", error=False)
        else:
            self._show_banner("", error=False)
        self._continue_leaving()

    # -- rendering -----------------------------------------------------------------------------
    def _set_state_label(self, state: JobState | None, text: str | None = None) -> None:
        label = self.query_one("#state", Static)
        label.set_classes(f"state-{state.value if state else 'none'}")
        label.update((text or (state.value if state else "")).upper())

    def _render_progress(self) -> None:
        e = self.last_progress
        bar = self.query_one("#bar", ProgressBar)
        sent = acked = layer = 0
        total = layers = eta = eta_printer = None
        elapsed = 0.0
        if e is not None:
            sent, acked, total, layer, layers = e.lines_sent, e.lines_acked, e.lines_total, e.layer, e.layers_total
            eta, elapsed, eta_printer = e.eta_s, e.elapsed_s, e.eta_printer_s
            if total:
                bar.update(total=total, progress=acked)
            else:
                bar.update(total=1.0, progress=e.fraction)
        self.query_one("#lines", Static).update(
            f"lines   sent {_count(sent)}   acknowledged {_count(acked)}   of {_count(total)}")
        self.query_one("#layer", Static).update(f"layer   {layer} of {layers if layers else '?'}")
        self.query_one("#times", Static).update(times_text(elapsed, eta, eta_printer, simulated=self.simulated))
        self.query_one("#link-counts", Static).update(f"link    resends {self.resends}   timeouts {self.timeouts}")

    def _render_temperatures(self, e: Temperatures) -> None:
        for name, actual, target, history in (("hotend", e.hotend_c, e.hotend_target_c, self._hotend),
                                              ("bed", e.bed_c, e.bed_target_c, self._bed)):
            if actual is not None:
                history.append(actual)
            self.query_one(f"#{name}", Static).update(temperature_text(name, actual, target))
            self.query_one(f"#{name}-spark", TemperatureHistory).show(list(history), target)

    def _show_banner(self, text: str, *, error: bool) -> None:
        banner = self.query_one("#banner", Static)
        banner.set_classes("error" if error else ("note" if text else ""))
        banner.update(text)

    def _log(self, text: str, style: str = "") -> None:
        self.query_one("#log", RichLog).write(Text(text, style=style))

    # -- keys ----------------------------------------------------------------------------------
    def _job(self) -> JobManager | None:
        if self.prepared is None:
            self.notify("no job yet (still connecting)", severity="warning")
            return None
        return self.prepared.job

    def action_pause(self) -> None:
        job = self._job()
        if job is None:
            return
        if self.job_state not in (JobState.PRINTING, JobState.HEATING):
            self.notify(f"cannot pause: the job is {self._state_name()}", severity="warning")
            return
        self._log("pause requested: finishing queued moves, then parking", "cyan")
        job.pause()

    def action_resume(self) -> None:
        job = self._job()
        if job is None:
            return
        if self.job_state != JobState.PAUSED:
            self.notify(f"cannot resume: the job is {self._state_name()}", severity="warning")
            return
        self._log("resume requested: reheating and returning to the saved position", "cyan")
        job.resume()

    def action_cancel_job(self) -> None:
        def cancel(job) -> None:
            self._log("cancel requested: the profile's cancel G-code runs (heaters off, park)", "cyan")
            job.cancel()

        self._confirm_then("cancel", ConfirmScreen("Cancel this print? The printer stops, turns its heaters "
                                                   "off and parks; the job cannot be resumed where it stopped.",
                                                   yes="Cancel the print", no="Keep printing", danger=True), cancel)

    def action_emergency_stop(self) -> None:
        def stop(job) -> None:
            self._log("EMERGENCY STOP: M112 sent", "bold red")
            # The write goes out at once on the link, ahead of the job's queue; off the UI thread.
            self.run_worker(job.emergency_stop, thread=True, group="estop", exit_on_error=False)

        self._confirm_then("stop", ConfirmScreen("EMERGENCY STOP? M112 halts the printer at once; it must then "
                                                 "be reset (power cycle or M999) before it prints again.",
                                                 yes="STOP NOW", no="Back", danger=True), stop)

    def _confirm_then(self, what: str, question: ConfirmScreen, act) -> None:
        """Ask ``question`` about the running job and, on yes, ``act(job)``; nothing once it is over."""
        job = self._job()
        if job is None or self._refuse_if_final(what):
            return
        self.push_screen(question, lambda yes: act(job) if yes else None)

    def _refuse_if_final(self, what: str) -> bool:
        if self.job_state is not None and self.job_state.final:
            self.notify(f"nothing to {what}: the job is {self.job_state.value}", severity="warning")
            return True
        return False

    def _state_name(self) -> str:
        return self.job_state.value if self.job_state else "not started"

    # -- leaving -------------------------------------------------------------------------------
    def action_leave(self) -> None:
        if self._leave_choice is not None:
            self.notify(f"waiting for the printer to {'pause' if self._leave_choice == 'pause' else 'cancel'}; "
                        f"e is the emergency stop", severity="warning")
            return
        state = self.job_state
        if self._connecting:
            # Still connecting: nothing has been sent yet, so leaving is safe.
            self._leave_choice = "connecting"
            self._leaving.set()
            self.exit(self._outcome())
            return
        if self.prepared is None or state is None or state.final:
            self._leaving.set()
            self.exit(self._outcome())
            return

        def chosen(choice: str | None) -> None:
            if choice in ("pause", "cancel"):
                self._leave_choice = choice
                if choice == "cancel":
                    self._log("quitting: cancelling the job first", "cyan")
                    self.prepared.job.cancel()
                else:
                    self._log("quitting: pausing the job first", "cyan")
                self._continue_leaving()

        self.push_screen(LeaveScreen(paused=state == JobState.PAUSED, journal=self.journal), chosen)

    def _continue_leaving(self) -> None:
        """Called after each state change while leaving: exit once the printer is safe."""
        choice, state = self._leave_choice, self.job_state
        if choice not in ("pause", "cancel") or state is None:
            return
        if state.final or (choice == "pause" and state == JobState.PAUSED):
            self._left_paused = state == JobState.PAUSED
            self._leaving.set()
            self.exit(self._outcome())
        elif choice == "pause" and state in (JobState.PRINTING, JobState.HEATING):
            self.prepared.job.pause()  # (again after a resume that was under way)

    def _outcome(self) -> JobOutcome:
        state = self.job_state.value if self.job_state else "not started"
        return JobOutcome(state, self.message, self.journal, self._left_paused)
