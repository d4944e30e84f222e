"""The job manager: stream one G-code file to a Marlin printer and keep it safe.

One thread (:meth:`JobManager.run`) owns all job state; the link's reader thread and the
callers of :meth:`pause` / :meth:`resume` / :meth:`cancel` only put messages in its inbox, so
nothing here needs a lock. What happens is told to subscribers as events
(:mod:`~fourdmesh.printer.events`); the job holds no UI code.

What may be written when, and what each reply acknowledges, is the pure
:class:`~fourdmesh.printer.window.SendWindow`; this module feeds it the file's lines and the
host's own commands, turns its acknowledgements into progress, journal and modal state, and
sends an M105 probe when the window says the oks stalled (or a reply did not parse). Job line
``i`` (1-based among the file's commands) is printer line ``N<i>`` unless the firmware demands
a checksum on every line; then host commands are numbered too.

Using it (the CLI and the TUI do this through :func:`fourdmesh.printer.session.open_print`)::

    link, info = handshake.connect(port, profile)       # opens, waits out the DTR reboot, M110, M115
    job = JobManager(link, info, profile, "part.gcode", journal=new_journal("part.gcode"))
    unsubscribe = job.subscribe(callback)               # callback(event) runs on the job thread
    job.start()                                         # or job.run() in your own worker thread
    job.pause(); job.resume(); job.cancel(); job.emergency_stop()   # from any thread
    job.wait()                                          # -> final JobState; job.status: counters
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

from ..errors import PrinterError
from . import protocol
from .events import JobState, JobStatus, OkTimeout, PrinterMessage, ResendRequested, Subscriber
from .handshake import PrinterInfo
from .journal import AckMark, Journal, JobLine, read_job_lines
from .link import Link
from .pausing import PauseControl, PauseState
from .reporting import JobReporting
from .resume import ResumePoint
from .window import Outgoing, SendWindow, WindowError

HISTORY_LINES = 512          # sent lines kept for Resend (Marlin asks for recent ones)
SYNC_EVERY_LINES = 40        # an M105 every so many lines: oks lost since come back with its answer
TEMP_POLL_S = 2.0            # M105 period when the firmware cannot autoreport
AUTOREPORT_S = 2             # M155 S<n>
JOURNAL_SYNC_S = 1.0         # journal rewritten at least this often while lines are acked
REPROBE_AFTER_S = 1.0        # a probe unanswered this long (and many stall times) was lost

_HEAT_WAITS = ("M109", "M190")


class JobManager(PauseControl, JobReporting):
    """Stream ``gcode_path`` over an open, greeted :class:`Link` (see :func:`handshake.connect`).

    Call :meth:`run` in a worker thread (or :meth:`start`); control it from any thread with
    :meth:`pause`, :meth:`resume`, :meth:`cancel`, :meth:`emergency_stop`; watch it with
    :meth:`subscribe`. ``journal`` (optional) is kept current for ``fourdmesh resume``.
    ``eta`` may be set (or replaced) while the job runs: the estimate is computed alongside.
    """

    def __init__(self, link: Link, info: PrinterInfo, profile, gcode_path, *,
                 journal: Journal | None = None, start: ResumePoint | None = None,
                 ping_pong: bool = False, lines_total: int | None = None,
                 layers_total: int | None = None, eta=None):
        self.link, self.info, self.profile = link, info, profile
        self.gcode_path = Path(gcode_path)
        self.journal = journal
        self.start_point = start or ResumePoint()
        self.ping_pong = ping_pong
        self.eta = eta
        conn = profile.connection
        number_all = getattr(info, "requires_checksum", False)
        first_n = info.line_no + 1 if number_all else self.start_point.index
        self.window = SendWindow(rx_limit_bytes=conn.rx_buffer_bytes - 1,
                                 max_lines=1 if ping_pong else conn.command_buffer,
                                 history_lines=HISTORY_LINES, number_all=number_all,
                                 max_stall_s=conn.ok_timeout_s, next_n=first_n)
        self._max_line_chars = conn.max_line_chars
        self.status = JobStatus(lines_total=lines_total)
        self.layers_total = layers_total
        self._subscribers: list[Subscriber] = []
        self._inbox: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self.finished = threading.Event()   # set when run() has returned
        self._t0 = time.monotonic()
        self._streaming_s, self._since_state_t = 0.0, self._t0
        self._pace = None   # eta.WallPace, made at the first progress (it needs the file's size)
        self._modal = dataclasses.replace(self.start_point.modal)
        self._state = JobState.CONNECTING

        self._source: Iterator[JobLine] | None = None
        self._peeked: Outgoing | None = None
        self._source_done = False
        self._host_queue: deque[Outgoing] = deque()
        self._want_probe = False
        self._acked_line: JobLine | None = None
        self._last_temp_poll_t = 0.0
        self._since_sync = 0
        self._last_journal_t = 0.0
        self._journal_dirty = False
        self._last_progress_t = 0.0
        self._pause: PauseState | None = None
        self._estop_requested = False          # set by emergency_stop(), from any thread
        self._finish_then: Callable[[], None] | None = None
        self._ack_mark = AckMark(journal.ack_path) if journal is not None else None
        self._ack_mark_due = False
        self._acks_pending = False
        self._startup_done = False

    # -- public API ------------------------------------------------------------------------
    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        """Call ``callback(event)`` for every event, on the job thread; returns an unsubscribe.

        Keep it quick (a TUI posts a message, the CLI prints); an exception in it is
        swallowed so that a broken display never stops a print."""
        self._subscribers.append(callback)
        return lambda: self._subscribers.remove(callback) if callback in self._subscribers else None

    @property
    def state(self) -> JobState:
        return self._state

    def start(self) -> threading.Thread:
        self._thread = threading.Thread(target=self.run, name="fourdmesh-job", daemon=True)
        self._thread.start()
        return self._thread

    def wait(self, timeout_s: float | None = None) -> JobState:
        """Wait for the end of :meth:`start`'s thread (an Event, not ``Thread.join``: a Ctrl-C
        during ``join`` can mark a live thread as stopped, CPython gh-90882)."""
        self.finished.wait(timeout_s)
        return self._state

    def pause(self) -> None:
        """Stop feeding, finish queued moves, remember the position, park (profile template).
        During an M109/M190 wait the wait is ended at once (M108); resume reheats."""
        self._inbox.put(("control", "pause"))

    def resume(self) -> None:
        """Reheat, go back to the saved position, restore modes, continue."""
        self._inbox.put(("control", "resume"))

    def cancel(self) -> None:
        """Stop feeding and run the profile's cancel template (heaters off, park)."""
        self._inbox.put(("control", "cancel"))

    def startup_done(self) -> None:
        """The work done alongside the first lines (counting, the estimate) is over: the ETA's
        pace is measured from here on. Safe from any thread."""
        self._startup_done = True

    def emergency_stop(self) -> None:
        """M112 now, from the calling thread, ahead of anything queued. The printer halts."""
        # Set before the write: the printer's "Printer halted" reply can reach the job thread
        # before the queued control does, and must then read as our stop, not a failure.
        self._estop_requested = True
        try:
            self.link.write(protocol.plain("M112"))
        finally:
            self._inbox.put(("control", "estop"))

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> JobState:
        """Run the job to a final state in the calling thread; returns that state."""
        self._t0 = self._since_state_t = time.monotonic()
        self.window.last_reply_t = self._t0
        self.link.set_handlers(self._on_line, self._on_closed, on_lines=self._on_lines)
        try:
            self._begin()
            while not self._state.final:
                self._fill()
                self._handle(self._next_message())
                while not self._state.final:
                    try:
                        self._handle(self._inbox.get_nowait())
                    except queue.Empty:
                        break
                self._mark_acked()
                self._on_tick()
        except PrinterError as exc:
            self._fail(str(exc))
        finally:
            self._mark_acked()
            self._write_journal(force=True)
            if self._ack_mark is not None:
                self._ack_mark.close()
            self.finished.set()
        return self._state

    def _next_message(self):
        try:
            return self._inbox.get(timeout=0.02)
        except queue.Empty:
            return None

    def _on_line(self, text: str, reply: protocol.Reply) -> None:
        self._inbox.put(("line", text, reply))

    def _on_lines(self, replies: list[tuple[str, protocol.Reply]]) -> None:
        # All the lines of one read in one message: one wake-up of the job thread per read,
        # not per ok.
        self._inbox.put(("lines", replies))

    def _mark_acked(self) -> None:
        """The AckMark, once per batch of replies rather than per ok. No line is sent between
        the oks of one batch and this mark, so the lines that ran past the mark are still at
        most those that were in flight: a resume after a killed host repeats no more."""
        if self._ack_mark_due and self._ack_mark is not None and self._acked_line is not None:
            self._ack_mark.mark(self._acked_line)
        self._ack_mark_due = False

    def _on_closed(self, reason: str) -> None:
        self._inbox.put(("closed", reason))

    def _begin(self) -> None:
        sp = self.start_point
        self._source = read_job_lines(self.gcode_path, start_index=sp.index, start_offset=sp.offset,
                                      start_file_line=sp.file_line)
        if self.info.has("AUTOREPORT_TEMP"):
            self._host(f"M155 S{AUTOREPORT_S}")
        if sp.preamble:
            for text in sp.preamble:
                self._host(text)
            self._host(f"M110 N{sp.index - 1}")
            self._set_state(JobState.RESUMING)
            self._finish_then = lambda: self._set_state(JobState.PRINTING)
        else:
            self._set_state(JobState.PRINTING)
        self._emit_progress(force=True)

    def _handle(self, message) -> None:
        if message is None:
            return
        kind = message[0]
        if kind == "lines":
            # The bookkeeping after oks (state, finishing, progress) once for a run of oks;
            # before any other reply, so that it sees the state as it was after them.
            for text, reply in message[1]:
                if self._state.final:
                    break
                if isinstance(reply, protocol.Ok):
                    self._on_ok(reply, time.monotonic(), batch=True)
                    continue
                if self._acks_pending:
                    self._after_acks()
                self._on_reply(text, reply)
            if self._acks_pending and not self._state.final:
                self._after_acks()
            self._acks_pending = False
        elif kind == "line":
            self._on_reply(message[1], message[2])
        elif kind == "closed":
            self._fail(f"{self.link.name}: the printer disconnected ({message[1]}); "
                       f"check the cable and power, then resume from the journal")
        elif kind == "control":
            self._on_control(message[1])

    # -- sending -----------------------------------------------------------------------------
    def _fill(self) -> None:
        """Send while the window allows: resent lines first, then host commands, then the job."""
        if self._state.final:
            return
        now = time.monotonic()
        win = self.window
        out = win.take_resends(now)
        try:
            if win.resending:
                return
            if self._want_probe:
                data = win.offer(Outgoing("probe", "M105"), now)
                if data is None:
                    return
                self._want_probe = False
                out.append(data)
            while self._host_queue:
                data = win.offer(self._host_queue[0], now)
                if data is None:
                    return
                self._host_queue.popleft()
                out.append(data)
            if self._state not in (JobState.PRINTING, JobState.HEATING):
                return
            while True:
                item = self._peek_job_line()
                if item is None:
                    self._maybe_finish()
                    return
                if len(item.text) > self._max_line_chars - 5 and self._too_long(item):
                    return
                data = win.offer(item, now)
                if data is None:
                    return
                self._peeked = None
                out.append(data)
                line = item.payload
                self.status.lines_sent = line.index - self.start_point.index + 1
                self._since_sync += 1
                if self._since_sync >= SYNC_EVERY_LINES and not self.ping_pong:
                    self._since_sync = 0
                    self._want_probe = True
                    return
        finally:
            # What fits goes out in one write: a pty or USB write costs far more than its bytes.
            data = b"".join(out)
            if data:
                self.link.write(data)

    def _too_long(self, item: Outgoing) -> bool:
        """Fail at a line the firmware would cut short and ask for again for ever (the pre-send
        check refuses most such files; this one also sees the numbers host lines took)."""
        chars = len(self.window.frame(item)) - 1
        if chars <= self._max_line_chars:
            return False
        self._fail(f"{self.gcode_path}:{item.payload.file_line}: this line is {chars} characters as sent, longer "
                   f"than the {self._max_line_chars} the firmware reads (it would be resent for ever): shorten it")
        return True

    def _peek_job_line(self) -> Outgoing | None:
        if self._peeked is None and not self._source_done:
            line = next(self._source, None)
            self._source_done = line is None
            if line is not None:
                self._peeked = Outgoing("job", line.text, line)
        return self._peeked

    def _host(self, text: str, on_ok: Callable[[], None] | None = None) -> None:
        self._host_queue.append(Outgoing("host", text, on_ok=on_ok))

    def _urgent(self, text: str) -> None:
        """A host command that cannot wait for room (M108): written now, counted like any other."""
        data = self.window.offer(Outgoing("host", text), time.monotonic(), force=True)
        self.link.write(data)

    def _probe(self) -> None:
        """An M105 soon: its ``ok T:`` acknowledges all sent before it."""
        if self.window.probe_in_flight_since() is None:
            self._want_probe = True

    def _heating_now(self) -> bool:
        head = self.window.head()
        return head is not None and head.kind == "job" and head.text[:4] in _HEAT_WAITS

    # -- replies -----------------------------------------------------------------------------
    def _on_reply(self, text: str, reply: protocol.Reply) -> None:
        now = time.monotonic()
        if isinstance(reply, protocol.Ok):
            self._on_ok(reply, now)
        elif isinstance(reply, protocol.Resend):
            self._on_resend(reply.line_no, now, from_error=False)
        elif isinstance(reply, protocol.PrinterErrorReply):
            self._on_error(reply, now)
        elif isinstance(reply, protocol.TemperatureReport):
            self.window.busy(now)
            self._emit_temperatures(reply)
        elif isinstance(reply, protocol.Busy):
            self.window.busy(now)
        elif isinstance(reply, protocol.Position):
            self.window.busy(now)
            self._on_position(reply)
        elif isinstance(reply, protocol.Start):
            self._fail("the printer restarted (firmware reset) in the middle of the job: it lost its "
                       "queue, position and heaters; check the print and the power supply, then resume "
                       "from the journal")
        elif isinstance(reply, protocol.Echo):
            self.window.busy(now)
            self._emit(PrinterMessage(self._elapsed(), reply.text, "info"))
        elif isinstance(reply, protocol.Action):
            self._emit(PrinterMessage(self._elapsed(), f"{reply.name} {reply.argument}".strip(), "action"))
            if reply.name in ("pause", "paused") and self._state in (JobState.PRINTING, JobState.HEATING):
                self._start_pause(heating=self._state == JobState.HEATING)
            elif reply.name == "cancel" and not self._state.final:
                self._start_cancel()
        elif isinstance(reply, protocol.Wait):
            if not self.window.idle:
                self._probe()   # the printer is idle yet we wait for oks: they were lost
        elif isinstance(reply, protocol.Unknown):
            # A garbled reply may have been an ok: ask at once rather than wait for a stall.
            self._probe()

    def _on_ok(self, reply: protocol.Ok, now: float, *, batch: bool = False) -> None:
        if reply.temperatures is not None:
            self._emit_temperatures(reply.temperatures)
        if reply.buffer_free is not None and not self.ping_pong:
            self.window.max_lines = max(self.window.max_lines, reply.buffer_free)
        for item in self.window.ok(now, line_no=reply.line_no, temperatures=reply.temperatures is not None):
            self._acked(item)
        if batch:
            self._acks_pending = True
        else:
            self._after_acks()

    def _acked(self, item: Outgoing) -> None:
        if item.kind == "job":
            line = item.payload
            self._acked_line = line
            self._ack_mark_due = True
            self.status.lines_acked = line.index - self.start_point.index + 1
            self._journal_dirty = True
            if self._modal.apply(line.text):
                self.status.layer = self._modal.layer
                self._write_journal(force=True)
            self.status.layer = self._modal.layer
        elif item.kind == "host" and item.on_ok is not None:
            item.on_ok()

    def _after_acks(self) -> None:
        self._acks_pending = False
        if self._state in (JobState.PRINTING, JobState.HEATING):
            self._set_state(JobState.HEATING if self._heating_now() else JobState.PRINTING)
        if self.window.idle and not self._host_queue and not self._want_probe \
                and self._finish_then is not None:
            then, self._finish_then = self._finish_then, None
            then()
        self._emit_progress()

    def _on_resend(self, line_no: int, now: float, *, from_error: bool) -> None:
        if self._state.final:
            return
        try:
            acted = self.window.resend(line_no, now, from_error=from_error)
        except WindowError as exc:
            self._fail(f"{exc}: the printer is not in step with this job; resume from the journal")
            return
        if acted:
            self.status.resends += 1
            self._emit(ResendRequested(self._elapsed(), line_no, line_no, self.status.resends))

    def _on_error(self, reply: protocol.PrinterErrorReply, now: float) -> None:
        if reply.is_line_error:
            # "Last Line: k" is the printer's own word: it wants k + 1, Resend or not.
            self._on_resend(reply.last_line + 1, now, from_error=True)
            return
        self._emit(PrinterMessage(self._elapsed(), reply.message, "error"))
        if reply.halted and not self._state.final:
            if self._estop_requested:
                self._on_control("estop")
                return
            self._fail(f"the printer halted ({reply.message}); it takes no commands until it is reset "
                       f"(M999 or power cycle): fix the cause, then resume from the journal")

    # -- timeouts, polling, journal ------------------------------------------------------------
    def _on_tick(self) -> None:
        now = time.monotonic()
        conn = self.profile.connection
        win = self.window
        if self._state.final:
            return
        if win.stalled(now) and win.resending:
            data = b"".join(win.take_resends(now, force_first=True))
            self.link.write(data)
            self._timeout(win.stalled_for_s(now), "resent the line the printer asked for")
            win.restart_stall_clock(now)
        elif win.stalled(now):
            since = win.probe_in_flight_since()
            lost = since is not None and now - since > max(REPROBE_AFTER_S, 10 * win.stall_s())
            if since is None or lost:
                waited = win.stalled_for_s(now)
                if lost:
                    win.give_up_probes()
                data = win.offer(Outgoing("probe", "M105"), now, force=lost)
                if data is not None:
                    self._want_probe = False
                    self.link.write(data)
                    self._timeout(waited, "sent M105 to recover lost oks")
            win.restart_stall_clock(now)
        if not win.idle and now - win.last_reply_t > conn.busy_timeout_s:
            self._fail(f"the printer stopped answering for {conn.busy_timeout_s:g} s "
                       f"(connection.busy_timeout_s); check it, then resume from the journal")
            return
        if not self.info.has("AUTOREPORT_TEMP") and now - self._last_temp_poll_t > TEMP_POLL_S:
            self._last_temp_poll_t = now
            self._want_probe = True
        if self._journal_dirty and now - self._last_journal_t > JOURNAL_SYNC_S:
            self._write_journal()
        self._emit_progress()

    def _timeout(self, waited_s: float, action: str) -> None:
        self.status.timeouts += 1
        self._emit(OkTimeout(self._elapsed(), round(waited_s, 3), self.status.timeouts, action))

    def _maybe_finish(self) -> None:
        """The file is sent: wait till every line ran (an M105 flushes lost oks), then done."""
        if self._finish_then is not None or self._state not in (JobState.PRINTING, JobState.HEATING):
            return
        if self.window.resending:
            return
        self._probe()
        self._finish_then = lambda: self._set_state(JobState.DONE, "all lines printed")

    def _fail(self, message: str) -> None:
        if self._state.final:
            return
        self.window.drop_resends()
        self._host_queue.clear()
        self._set_state(JobState.FAILED, message)
