"""The job manager: stream one G-code file to a Marlin printer and keep it safe.

One thread (:meth:`JobManager.run`) owns all job state; the link's reader thread and the
callers of :meth:`pause` / :meth:`resume` / :meth:`cancel` only put messages in its inbox, so
nothing here needs a lock. What happens is told to subscribers as events (dataclasses below,
each with ``kind`` and ``to_dict()``); the job holds no UI code.

Flow control (OctoPrint's counted clear-to-send, made exact):

- Every job line is sent as ``N<i> <cmd>*<cs>`` where ``i`` is its 1-based number among the
  file's commands, so the printer's line number *is* the job position (the journal and
  ``resume`` rely on that). Host commands (temperature polls, pause / resume moves) go
  unnumbered, as Printrun's ``send_now`` does, so they never shift the numbering.
- A line goes out only while the bytes of all unacknowledged lines fit the printer's RX
  buffer (``rx_buffer_bytes - 1``: the AVR ring keeps a slot empty) and fewer than the
  command window are unacknowledged (``command_buffer``; raised by ADVANCED_OK ``B`` reports).
  ``ok N<i>`` (ADVANCED_OK) acknowledges line ``i`` and everything before it exactly; a plain
  ``ok`` acknowledges the oldest line; ``ok T:`` (the answer to an unnumbered ``M105``)
  acknowledges everything sent before that ``M105``, which recovers lost ``ok``\\ s.
- ``Resend: n``: Marlin empties its RX buffer and refuses every later line with another
  ``Resend: n``. We stop sending and send ``N<n> M105`` *without* checksum: its answer
  ``Error:No Checksum with line number, Last Line: k`` comes after the refusals of every line
  sent before it, so the refusals are recognised as echoes of one request, and ``k`` is what the
  printer really has. Then lines ``k+1 ...`` are sent again from a bounded history, once.

Using it (the CLI and the TUI do exactly this)::

    link, info = link.connect(port, profile)            # opens, waits out the DTR reboot, M110, M115
    job = JobManager(link, info, profile, "part.gcode", journal=new_journal("part.gcode"))
    unsubscribe = job.subscribe(callback)               # callback(event) runs on the job thread
    job.start()                                         # or job.run() in your own worker thread
    job.pause(); job.resume(); job.cancel(); job.emergency_stop()   # from any thread
    job.wait()                                          # -> final JobState; job.status: counters

Events (frozen dataclasses; ``event.kind`` names them, ``event.to_dict()`` is their JSON):
``StateChanged`` (state, previous, message, journal), ``Progress`` (lines sent / acked / total,
layer / layers_total, fraction, eta_s, file_line), ``Temperatures`` (hotend / bed actual and
target), ``PrinterMessage`` (text, level info|error|action), ``ResendRequested`` (line_no,
resent_from, resends), ``OkTimeout`` (waited_s, timeouts, action). Every event has
``elapsed_s``. ``StateChanged`` to a final state is the last event of a job.
"""

from __future__ import annotations

import dataclasses
import enum
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from ..errors import PrinterError
from . import protocol
from .journal import AckMark, Journal, JobLine, ModalState, read_job_lines
from .link import Link, PrinterInfo

HISTORY_LINES = 512          # sent lines kept for Resend (Marlin asks for recent ones)
SYNC_EVERY_LINES = 200       # an M105 every so many lines recovers lost oks early
TEMP_POLL_S = 2.0            # M105 period when the firmware cannot autoreport
AUTOREPORT_S = 2             # M155 S<n>
JOURNAL_SYNC_S = 1.0         # journal rewritten at least this often while lines are acked
PROGRESS_EVERY_S = 0.2


# -- public types ------------------------------------------------------------------------------


class JobState(str, enum.Enum):
    """Where a job is. ``DONE``, ``CANCELLED``, ``FAILED`` and ``STOPPED`` are final."""

    CONNECTING = "connecting"
    HEATING = "heating"        # the printer is blocked in M109/M190 of the job (or of a resume)
    PRINTING = "printing"
    PAUSING = "pausing"
    PAUSED = "paused"
    RESUMING = "resuming"
    CANCELLING = "cancelling"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"
    STOPPED = "stopped"        # emergency stop (M112): the printer must be reset

    @property
    def final(self) -> bool:
        return self in (JobState.DONE, JobState.CANCELLED, JobState.FAILED, JobState.STOPPED)


@dataclass(frozen=True)
class Event:
    """Base of all job events. ``elapsed_s``: seconds since the job started."""

    elapsed_s: float

    kind = "event"

    def to_dict(self) -> dict:
        data = {"event": self.kind}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            data[f.name] = value.value if isinstance(value, enum.Enum) else value
        return data


@dataclass(frozen=True)
class StateChanged(Event):
    state: JobState
    previous: JobState | None
    message: str = ""           # for FAILED/STOPPED: what happened and what to do (one line)
    journal: str | None = None  # journal to resume from, when there is one
    kind = "state"


@dataclass(frozen=True)
class Progress(Event):
    lines_sent: int             # job lines sent at least once
    lines_acked: int            # job lines the printer has acknowledged
    lines_total: int | None     # job lines in the file (None until counted)
    layer: int                  # layer of the last acknowledged line (1-based, 0 before the first)
    layers_total: int | None
    fraction: float             # 0..1 by file bytes acknowledged
    eta_s: float | None         # from the estimator's checkpoints when there are some
    file_line: int              # 1-based line of the file last acknowledged
    kind = "progress"


@dataclass(frozen=True)
class Temperatures(Event):
    hotend_c: float | None
    hotend_target_c: float | None
    bed_c: float | None
    bed_target_c: float | None
    kind = "temperatures"


@dataclass(frozen=True)
class PrinterMessage(Event):
    text: str
    level: str                  # "info" (echo:), "error" (Error:), "action" (//action:)
    kind = "message"


@dataclass(frozen=True)
class ResendRequested(Event):
    line_no: int                # the line the printer asked for
    resent_from: int            # the line the host resends from (the printer's Last Line + 1)
    resends: int                # requests acted on in this job so far
    kind = "resend"


@dataclass(frozen=True)
class OkTimeout(Event):
    waited_s: float
    timeouts: int
    action: str                 # what the host did about it
    kind = "timeout"


Subscriber = Callable[[Event], None]
EtaFunction = Callable[[int, float], "float | None"]  # (file line 0-based, elapsed s) -> remaining s


@dataclass
class ResumePoint:
    """Where a job starts: the first job line to send and the modal state before it."""

    index: int = 1
    offset: int = 0
    file_line: int = 1
    modal: ModalState = field(default_factory=ModalState)
    preamble: list[str] = field(default_factory=list)  # unnumbered host lines before the job lines


@dataclass
class JobStatus:
    """A snapshot of the counters (also what ``Progress`` carries), for pollers."""

    state: JobState = JobState.CONNECTING
    lines_sent: int = 0
    lines_acked: int = 0
    lines_total: int | None = None
    layer: int = 0
    resends: int = 0
    timeouts: int = 0
    message: str = ""
    journal: str | None = None
    hotend_c: float | None = None
    bed_c: float | None = None
    paused_at: dict | None = None


# -- internal bookkeeping --------------------------------------------------------------------


@dataclass(eq=False)
class _Sent:
    kind: str                  # "job", "host" (unnumbered host command), "probe" (M105), "query"
    data: bytes
    n: int | None = None       # line number for "job"
    line: JobLine | None = None
    ghost: bool = False        # sent after a line the printer refused: it never runs
    on_ok: Callable[[], None] | None = None
    nbytes: int = 0

    def __post_init__(self):
        self.nbytes = len(self.data)


_HEAT_WAITS = ("M109", "M190")


class JobManager:
    """Stream ``gcode_path`` over an open, greeted :class:`Link` (see :func:`link.connect`).

    Call :meth:`run` in a worker thread (or :meth:`start`); control it from any thread with
    :meth:`pause`, :meth:`resume`, :meth:`cancel`, :meth:`emergency_stop`; watch it with
    :meth:`subscribe`. ``journal`` (optional) is kept current for ``fourdmesh resume``.
    """

    def __init__(self, link: Link, info: PrinterInfo, profile, gcode_path, *,
                 journal: Journal | None = None, start: ResumePoint | None = None,
                 ping_pong: bool = False, lines_total: int | None = None,
                 layers_total: int | None = None, eta: EtaFunction | None = None):
        self.link, self.info, self.profile = link, info, profile
        self.gcode_path = Path(gcode_path)
        self.journal = journal
        self.start_point = start or ResumePoint()
        self.ping_pong = ping_pong
        self.eta = eta
        conn = profile.connection
        self.rx_limit_bytes = conn.rx_buffer_bytes - 1
        self.cmd_window = 1 if ping_pong else conn.command_buffer
        self.status = JobStatus(lines_total=lines_total)
        self.layers_total = layers_total
        self._subscribers: list[Subscriber] = []
        self._inbox: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self.finished = threading.Event()   # set when run() has returned
        self._t0 = time.monotonic()
        self._modal = dataclasses.replace(self.start_point.modal)
        self._state = JobState.CONNECTING

        self._source: Iterator[JobLine] | None = None
        self._peeked: JobLine | None = None
        self._peeked_sent: _Sent | None = None
        self._source_done = False
        self._history: deque[_Sent] = deque(maxlen=HISTORY_LINES)
        self._inflight: deque[_Sent] = deque()
        self._resend_queue: deque[_Sent] = deque()
        self._host_queue: deque[_Sent] = deque()
        self._resync: dict | None = None      # set while a Resend is being sorted out
        self._rejections_pending = 0           # "Resend" seen, its "ok" not yet
        self._max_job_sent = self.start_point.index - 1
        self._acked_line: JobLine | None = None
        self._last_reply_t = time.monotonic()
        self._last_ok_t = time.monotonic()
        self._last_probe_t = 0.0
        self._last_temp_poll_t = 0.0
        self._since_sync = 0
        self._last_journal_t = 0.0
        self._journal_dirty = False
        self._last_progress_t = 0.0
        self._pause: dict | None = None
        self._stopping_message = ""
        self._estop_requested = False          # set by emergency_stop(), from any thread
        self._finish_then: Callable[[], None] | None = None
        self._ack_mark = AckMark(journal.ack_path) if journal is not None else None

    # -- public API ------------------------------------------------------------------------
    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        """Call ``callback(event)`` for every event, on the job thread; returns an unsubscribe.

        Keep it quick (a TUI posts a message, the CLI prints); an exception in it is reported
        on stderr-free ground: it is swallowed so that a broken display never stops a print."""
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
        """Stop feeding, finish queued moves, remember the position, park (profile template)."""
        self._inbox.put(("control", "pause"))

    def resume(self) -> None:
        """Reheat, go back to the saved position, restore modes, continue."""
        self._inbox.put(("control", "resume"))

    def cancel(self) -> None:
        """Stop feeding and run the profile's cancel template (heaters off, park)."""
        self._inbox.put(("control", "cancel"))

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
        self._t0 = time.monotonic()
        self.link.set_handlers(self._on_line, self._on_closed)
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
                self._on_tick()
        except PrinterError as exc:
            self._fail(str(exc))
        finally:
            self._write_journal(force=True)
            if self._ack_mark is not None:
                self._ack_mark.close()
            self.finished.set()
        return self._state

    def _next_message(self):
        try:
            return self._inbox.get(timeout=0.05)
        except queue.Empty:
            return None

    def _on_line(self, text: str, reply: protocol.Reply) -> None:
        self._inbox.put(("line", text, reply))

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
        if kind == "line":
            self._on_reply(message[1], message[2])
        elif kind == "closed":
            self._fail(f"{self.link.name}: the printer disconnected ({message[1]}); "
                       f"check the cable and power, then resume from the journal")
        elif kind == "control":
            self._on_control(message[1])

    # -- sending -----------------------------------------------------------------------------
    def _fill(self) -> None:
        """Send while the window allows: resent lines first, then host commands, then the job.

        What fits goes out in one write: a pty or USB write costs far more than its bytes."""
        out: list[bytes] = []
        try:
            while not self._state.final and self._resync is None:
                item = self._next_to_send()
                if item is None or not self._fits(item):
                    return
                out.append(self._send(item))
        finally:
            if out:
                self.link.write(b"".join(out))

    def _next_to_send(self) -> _Sent | None:
        if self._resend_queue:
            return self._resend_queue[0]
        if self._host_queue:
            return self._host_queue[0]
        if self._state not in (JobState.PRINTING, JobState.HEATING):
            return None
        if self._peeked_sent is None:
            line = self._peek_job_line()
            if line is None:
                self._maybe_finish()
                return None
            # Framed once: a line that does not fit yet is offered again on every reply.
            self._peeked_sent = _Sent("job", protocol.frame(line.index, line.text), line.index, line)
        return self._peeked_sent

    def _peek_job_line(self) -> JobLine | None:
        if self._peeked is None and not self._source_done:
            self._peeked = next(self._source, None)
            self._source_done = self._peeked is None
        return self._peeked

    def _fits(self, item: _Sent) -> bool:
        """Room for ``item`` in the printer's RX buffer and command window?

        Marlin stops reading its RX buffer only while the command at the head of its queue
        blocks, and that command has left the buffer: so the oldest unacknowledged line does
        not count against it, every later one does."""
        live = 0
        in_rx = 0
        head = None
        for s in self._inflight:
            in_rx += s.nbytes
            if not s.ghost:
                live += 1
                if head is None:
                    head = s
        if live >= self.cmd_window:
            return False
        if head is not None:
            in_rx -= head.nbytes
        return in_rx + item.nbytes <= self.rx_limit_bytes

    def _send(self, item: _Sent) -> bytes:
        if self._resend_queue and self._resend_queue[0] is item:
            self._resend_queue.popleft()
            item = dataclasses.replace(item, ghost=False)
        elif self._host_queue and self._host_queue[0] is item:
            self._host_queue.popleft()
        elif item.kind == "job":
            self._peeked = self._peeked_sent = None
            self._max_job_sent = item.n
            self.status.lines_sent = item.n - self.start_point.index + 1
            self._since_sync += 1
            self._history.append(item)
        self._inflight.append(item)
        if item.kind == "job" and self._since_sync >= SYNC_EVERY_LINES and not self.ping_pong:
            self._since_sync = 0
            self._probe(force=True)
        return item.data

    def _host(self, text: str, on_ok: Callable[[], None] | None = None) -> None:
        self._host_queue.append(_Sent("host", protocol.plain(text), on_ok=on_ok))

    def _probe(self, force: bool = False) -> None:
        """An unnumbered M105: its ``ok T:`` acknowledges all sent before it."""
        if not force and any(s.kind == "probe" for s in self._host_queue):
            return
        self._last_probe_t = time.monotonic()
        self._host_queue.append(_Sent("probe", protocol.plain("M105")))

    # -- replies -----------------------------------------------------------------------------
    def _on_reply(self, text: str, reply: protocol.Reply) -> None:
        self._last_reply_t = time.monotonic()
        if isinstance(reply, protocol.Ok):
            self._on_ok(reply)
        elif isinstance(reply, protocol.Resend):
            self._on_resend(reply.line_no)
        elif isinstance(reply, protocol.PrinterErrorReply):
            self._on_error(reply)
        elif isinstance(reply, protocol.TemperatureReport):
            self._emit_temperatures(reply)
        elif isinstance(reply, protocol.Busy):
            self._last_ok_t = time.monotonic()
        elif isinstance(reply, protocol.Position):
            self._on_position(reply)
        elif isinstance(reply, protocol.Start):
            self._fail("the printer restarted (firmware reset) in the middle of the job: it lost its "
                       "queue, position and heaters; check the print and the power supply, then resume "
                       "from the journal")
        elif isinstance(reply, protocol.Echo):
            self._emit(PrinterMessage(self._elapsed(), reply.text, "info"))
        elif isinstance(reply, protocol.Action):
            self._emit(PrinterMessage(self._elapsed(), f"{reply.name} {reply.argument}".strip(), "action"))
            if reply.name in ("pause", "paused") and self._state in (JobState.PRINTING, JobState.HEATING):
                self._start_pause()
            elif reply.name == "cancel" and not self._state.final:
                self._start_cancel()
        elif isinstance(reply, protocol.Wait):
            if self._inflight and self._resync is None:
                self._probe()   # the printer is idle yet we wait for oks: they were lost

    def _on_ok(self, reply: protocol.Ok) -> None:
        self._last_ok_t = time.monotonic()
        if reply.temperatures is not None:
            self._emit_temperatures(reply.temperatures)
        if reply.buffer_free is not None and not self.ping_pong:
            self.cmd_window = max(self.cmd_window, reply.buffer_free)
        if self._rejections_pending > 0:
            # The "ok" Marlin prints after each Resend: it answers a refused line.
            self._rejections_pending -= 1
            self._drop_first(lambda s: s.ghost)
        elif reply.temperatures is not None:
            self._ack_through(lambda s: s.kind == "probe")
        elif reply.line_no is not None:
            if not self._ack_through(lambda s: s.kind == "job" and s.n == reply.line_no and not s.ghost):
                self._ack_oldest()
        else:
            self._ack_oldest()
        self._after_acks()

    def _drop_first(self, pred) -> None:
        for i, item in enumerate(self._inflight):
            if pred(item):
                del self._inflight[i]
                return
        self._ack_oldest()

    def _ack_oldest(self) -> None:
        for i, item in enumerate(self._inflight):
            if not item.ghost:
                del self._inflight[i]
                self._acked(item)
                return

    def _ack_through(self, pred) -> bool:
        """Everything sent up to the first item matching ``pred`` is done (FIFO execution)."""
        if not any(pred(s) for s in self._inflight):
            return False
        while self._inflight:
            item = self._inflight.popleft()
            if not item.ghost:
                self._acked(item)
            if pred(item):
                return True
        return True

    def _acked(self, item: _Sent) -> None:
        if item.kind == "job":
            self._acked_line = item.line
            if self._ack_mark is not None:
                self._ack_mark.mark(item.line)
            self.status.lines_acked = item.n - self.start_point.index + 1
            self._journal_dirty = True
            if self._modal.apply(item.line.text):
                self.status.layer = self._modal.layer
                self._write_journal(force=True)
            self.status.layer = self._modal.layer
        elif item.kind == "host" and item.on_ok is not None:
            item.on_ok()

    def _after_acks(self) -> None:
        if self._state in (JobState.PRINTING, JobState.HEATING):
            head = next((s for s in self._inflight if not s.ghost), None)
            heating = head is not None and head.kind == "job" and head.line.text[:4] in _HEAT_WAITS
            self._set_state(JobState.HEATING if heating else JobState.PRINTING)
        if not self._inflight and not self._host_queue and not self._resend_queue \
                and self._resync is None and self._finish_then is not None:
            then, self._finish_then = self._finish_then, None
            then()
        self._emit_progress()

    # -- resends -----------------------------------------------------------------------------
    def _on_resend(self, line_no: int) -> None:
        self._rejections_pending += 1
        rs = self._resync
        if rs is not None:
            if rs.get("last_line") is not None and not rs.get("done"):
                rs["done"] = True     # the query's own Resend: the last of this request
                self._finish_resync(rs["last_line"] + 1)
            return                    # an echo of the request being handled
        if self._state.final:
            return
        for item in self._inflight:
            if item.kind == "job" and item.n is not None and item.n >= line_no:
                item.ghost = True
        self._start_query(line_no)

    def _start_query(self, line_no: int, attempt: int = 1) -> None:
        # Without a checksum, "N<expected>" is refused with "No Checksum ..., Last Line: k" --
        # a refusal no earlier line can produce, so it marks the end of the echoes.
        if not 0 < line_no <= self._max_job_sent + 1:
            self._fail(f"the printer asked for line {line_no}, but lines 1..{self._max_job_sent} were sent: "
                       f"it is not in step with this job; resume from the journal")
            return
        if attempt > 5:
            self._fail(f"the printer keeps asking for line {line_no} and does not say which line it has; "
                       f"check the cable (noise?) and the baud rate, then resume from the journal")
            return
        query = _Sent("query", f"N{line_no} M105\n".encode(), ghost=True)
        self._resync = {"asked": line_no, "last_line": None, "sent_t": time.monotonic(), "query": query,
                        "attempt": attempt}
        self.link.write(query.data)
        self._inflight.append(query)

    def _on_error(self, reply: protocol.PrinterErrorReply) -> None:
        if reply.is_line_error:
            rs = self._resync
            if rs is not None and "no checksum" in reply.message.lower() and rs["last_line"] is None:
                rs["last_line"] = reply.last_line
                # Everything sent before the query has been read by now: refused lines are gone.
                self._inflight = deque(s for s in self._inflight if not s.ghost or s is rs["query"])
                self._rejections_pending = 0
            return
        self._emit(PrinterMessage(self._elapsed(), reply.message, "error"))
        if reply.halted and not self._state.final:
            if self._estop_requested:
                self._on_control("estop")
                return
            self._fail(f"the printer halted ({reply.message}); it takes no commands until it is reset "
                       f"(M999 or power cycle): fix the cause, then resume from the journal")

    def _finish_resync(self, resend_from: int) -> None:
        rs, self._resync = self._resync, None
        if resend_from <= self._max_job_sent:
            if not self._history or resend_from < self._history[0].n:
                oldest = self._history[0].n if self._history else None
                self._fail(f"the printer asked for line {resend_from} again, but only lines {oldest}.."
                           f"{self._max_job_sent} are kept; the job cannot continue without a gap: "
                           f"resume from the journal")
                return
            for item in self._history:
                if item.n >= resend_from:
                    self._resend_queue.append(dataclasses.replace(item, ghost=False))
            self.status.resends += 1
            self._emit(ResendRequested(self._elapsed(), rs["asked"], resend_from, self.status.resends))
        elif resend_from > self._max_job_sent + 1:
            self._fail(f"the printer says it has line {resend_from - 1}, but only {self._max_job_sent} "
                       f"were sent: it is not in step with this job; resume from the journal")

    # -- timeouts, polling, journal ------------------------------------------------------------
    def _on_tick(self) -> None:
        now = time.monotonic()
        conn = self.profile.connection
        if self._state.final:
            return
        if self._resync is not None and now - self._resync["sent_t"] > conn.ok_timeout_s:
            asked, attempt = self._resync["asked"], self._resync["attempt"]
            self._inflight = deque(s for s in self._inflight if s is not self._resync["query"])
            self._resync = None
            self._timeout(now - self._last_ok_t, "asked the printer again which line it has")
            self._start_query(asked, attempt + 1)
        elif self._inflight and now - max(self._last_ok_t, self._last_probe_t) > conn.ok_timeout_s:
            self._timeout(now - self._last_ok_t, "sent M105 to recover lost oks")
            self._probe(force=True)
            self._fill_probe_now()
        if self._inflight and now - self._last_reply_t > conn.busy_timeout_s:
            self._fail(f"the printer stopped answering for {conn.busy_timeout_s:g} s "
                       f"(connection.busy_timeout_s); check it, then resume from the journal")
            return
        if not self.info.has("AUTOREPORT_TEMP") and now - self._last_temp_poll_t > TEMP_POLL_S:
            self._last_temp_poll_t = now
            self._probe()
        if self._journal_dirty and now - self._last_journal_t > JOURNAL_SYNC_S:
            self._write_journal()
        self._emit_progress()

    def _fill_probe_now(self) -> None:
        # A timeout means the window is believed full of lost oks: the probe goes regardless.
        probe = self._host_queue.pop()
        self.link.write(probe.data)
        self._inflight.append(probe)

    def _timeout(self, waited_s: float, action: str) -> None:
        self.status.timeouts += 1
        self._last_ok_t = time.monotonic()
        self._emit(OkTimeout(self._elapsed(), round(waited_s, 3), self.status.timeouts, action))

    def _write_journal(self, force: bool = False) -> None:
        j = self.journal
        if j is None or (not force and not self._journal_dirty):
            return
        if self._acked_line is not None:
            j.acked_line = self._acked_line.index
            j.acked_offset = self._acked_line.end_offset
            j.acked_file_line = self._acked_line.file_line
        elif j.acked_line == 0:
            sp = self.start_point
            j.acked_line, j.acked_offset, j.acked_file_line = sp.index - 1, sp.offset, sp.file_line - 1
        j.modal = dataclasses.replace(self._modal)
        j.state = self._journal_state()
        j.message = self.status.message
        try:
            j.write()
        except OSError as exc:
            self._emit(PrinterMessage(self._elapsed(), f"cannot write the journal {j.path}: {exc}", "error"))
        self._last_journal_t = time.monotonic()
        self._journal_dirty = False

    def _journal_state(self) -> str:
        if self._state.final:
            return self._state.value
        return "paused" if self._state == JobState.PAUSED else "printing"

    # -- pause / resume / cancel / stop ----------------------------------------------------------
    def _on_control(self, action: str) -> None:
        st = self._state
        if action == "estop":
            self._resend_queue.clear()
            self._host_queue.clear()
            self._set_state(JobState.STOPPED, "emergency stop (M112): the printer halted; reset it "
                                              "(power cycle or M999) before using it again; the journal "
                                              "can resume the job")
        elif action == "pause" and st in (JobState.PRINTING, JobState.HEATING):
            self._start_pause()
        elif action == "resume" and st == JobState.PAUSED:
            self._start_resume()
        elif action == "cancel" and not st.final and st != JobState.CANCELLING:
            self._start_cancel()

    def _start_pause(self) -> None:
        self._set_state(JobState.PAUSING)
        self._pause = {}
        self._probe(force=True)
        # Once every job line sent has run, wait for the moves (M400) and read where we are.
        self._finish_then = self._pause_read_position

    def _pause_read_position(self) -> None:
        self._host("M400")
        self._host("M114", on_ok=self._pause_park)

    def _on_position(self, pos: protocol.Position) -> None:
        if self._pause is not None and "x_mm" not in self._pause:
            self._pause.update(x_mm=pos.x_mm, y_mm=pos.y_mm, z_mm=pos.z_mm, e_mm=pos.e_mm)

    def _pause_park(self) -> None:
        p, prof, m = self._pause, self.profile, self._modal
        exact = dict(x_mm=m.x_mm, y_mm=m.y_mm, z_mm=m.z_mm, e_mm=m.e_mm)
        # M114 prints 2 decimals; the file's own coordinates are exact. Trust the printer only
        # when it disagrees (a G92 or a move the host did not see).
        if "x_mm" not in p or all(abs(p[k] - exact[k]) <= 0.0051 for k in ("x_mm", "y_mm", "z_mm")):
            p.update(exact)
        p["modal"] = dataclasses.replace(self._modal)
        lift = max(0.0, min(prof.pause_z_lift_mm, prof.build_volume.z_mm - p["z_mm"]))
        p["lift_mm"] = lift
        for line in prof.render("pause", z_lift_mm=lift, x_mm=p["x_mm"], y_mm=p["y_mm"], z_mm=p["z_mm"]):
            self._host(line)
        standby = prof.temperatures.standby_c
        if standby is not None and self._modal.hotend_target_c > 0:
            self._host(f"M104 S{standby:g}")
        self.status.paused_at = {k: p[k] for k in ("x_mm", "y_mm", "z_mm", "e_mm")}
        self._finish_then = lambda: self._set_state(JobState.PAUSED)

    def _start_resume(self) -> None:
        self._set_state(JobState.RESUMING)
        p = self._pause
        for line in restore_lines(self.profile, p["modal"], x_mm=p["x_mm"], y_mm=p["y_mm"],
                                  z_mm=p["z_mm"], e_mm=p["e_mm"], home_xy=False):
            self._host(line)
        self._finish_then = self._resumed

    def _resumed(self) -> None:
        self._pause = None
        self.status.paused_at = None
        self._set_state(JobState.PRINTING)

    def _start_cancel(self) -> None:
        self._set_state(JobState.CANCELLING)
        self._resend_queue.clear()
        self._host_queue.clear()
        self._source_done = True
        for line in self.profile.render("cancel"):
            self._host(line)
        self._finish_then = lambda: self._set_state(JobState.CANCELLED, "cancelled; the printer ran "
                                                                         "the profile's cancel G-code")

    def _maybe_finish(self) -> None:
        """The file is sent: wait till every line ran (an M105 flushes lost oks), then done."""
        if self._finish_then is not None or self._state not in (JobState.PRINTING, JobState.HEATING):
            return
        if self._resend_queue or self._resync is not None:
            return
        self._probe(force=True)
        self._finish_then = lambda: self._set_state(JobState.DONE, "all lines printed")

    def _fail(self, message: str) -> None:
        if self._state.final:
            return
        self._resend_queue.clear()
        self._host_queue.clear()
        self._set_state(JobState.FAILED, message)

    # -- events ------------------------------------------------------------------------------
    def _elapsed(self) -> float:
        return round(time.monotonic() - self._t0, 3)

    def _emit(self, event: Event) -> None:
        for callback in list(self._subscribers):
            try:
                callback(event)
            except Exception:  # a broken display must never stop a print
                pass

    def _set_state(self, state: JobState, message: str = "") -> None:
        previous = self._state
        if state == previous and not message:
            return
        self._state = state
        self.status.state = state
        if message:
            self.status.message = message
        journal = str(self.journal.path) if self.journal is not None else None
        self.status.journal = journal
        if state.final or state == JobState.PAUSED:
            self._write_journal(force=True)
            self._emit_progress(force=True)
        self._emit(StateChanged(self._elapsed(), state, previous, message, journal))

    def _emit_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (self._state.final or now - self._last_progress_t < PROGRESS_EVERY_S):
            return
        self._last_progress_t = now
        line = self._acked_line
        size = max(1, self._file_size())
        offset = line.end_offset if line else self.start_point.offset
        file_line = line.file_line if line else self.start_point.file_line - 1
        eta = None
        if self.eta is not None:
            try:
                eta = self.eta(max(0, file_line - 1), now - self._t0)
            except Exception:
                eta = None
        self._emit(Progress(self._elapsed(), self.status.lines_sent, self.status.lines_acked,
                            self.status.lines_total, self.status.layer, self.layers_total,
                            min(1.0, offset / size), eta, file_line))

    def _file_size(self) -> int:
        if not hasattr(self, "_size"):
            self._size = self.gcode_path.stat().st_size
        return self._size

    def _emit_temperatures(self, report: protocol.TemperatureReport) -> None:
        h, b = report.hotend, report.bed
        self.status.hotend_c = h.actual_c if h else None
        self.status.bed_c = b.actual_c if b else None
        self._emit(Temperatures(self._elapsed(), h.actual_c if h else None, h.target_c if h else None,
                                b.actual_c if b else None, b.target_c if b else None))


# -- restoring a position ------------------------------------------------------------------------


def restore_lines(profile, modal: ModalState, *, x_mm: float, y_mm: float, z_mm: float, e_mm: float,
                  home_xy: bool) -> list[str]:
    """Host lines that bring the printer back to a saved point and its modal state.

    From a pause (``home_xy=False``) the head is parked above the part; after a host crash
    (``home_xy=True``) the printer may have rebooted: Z is declared (G92) where the journal
    says the nozzle stopped, the nozzle lifted, X and Y homed. Either way: heat, travel above
    the saved XY, lower to the saved Z, un-retract, restore E, modes, feedrate and fan.
    """
    p = profile.process
    lift_mm = max(0.0, min(profile.pause_z_lift_mm, profile.build_volume.z_mm - z_mm))
    lines: list[str] = []
    if modal.bed_target_c > 0:
        lines.append(f"M140 S{modal.bed_target_c:g}")
    if modal.hotend_target_c > 0:
        lines.append(f"M104 S{modal.hotend_target_c:g}")
    if home_xy:
        lines += ["G90", f"G92 Z{z_mm:.3f}", "G91", f"G1 Z{lift_mm:.3f} F{p.z_feed_mm_min:g}", "G90",
                  "G28 X Y"]
    if modal.bed_target_c > 0:
        lines.append(f"M190 S{modal.bed_target_c:g}")
    if modal.hotend_target_c > 0:
        lines += profile.render("resume", hotend_c=modal.hotend_target_c) or [
            f"M109 S{modal.hotend_target_c:g}"]
    lines += [
        "G90",
        f"G1 X{x_mm:.3f} Y{y_mm:.3f} F{p.travel_feed_mm_min:g}",
        f"G1 Z{z_mm:.3f} F{p.z_feed_mm_min:g}",
    ]
    if p.retract_mm > 0 and modal.hotend_target_c > 0:
        lines += ["M83", f"G1 E{p.retract_mm:g} F{p.retract_feed_mm_min:g}"]
    lines.append(f"G92 E{e_mm:.5f}")
    lines.append("M82" if modal.absolute_e else "M83")
    if not modal.absolute_xyz:
        lines.append("G91")
        if modal.absolute_e:
            lines.append("M82")
    if modal.feed_mm_min:
        lines.append(f"G1 F{modal.feed_mm_min:g}")
    lines.append(f"M106 S{modal.fan_pwm}" if modal.fan_pwm else "M107")
    return lines


def count_job(path) -> tuple[int, int]:
    """(commands, layers) of a G-code file, read once in constant memory."""
    modal = ModalState()
    count = 0
    for line in read_job_lines(path):
        count += 1
        modal.apply(line.text)
    return count, modal.layer


@dataclass
class ResumePlan:
    """Where a resumed job starts and why (``note`` is shown to the user)."""

    start: ResumePoint
    note: str


def plan_resume(journal: Journal, profile, *, printer_last_line: int | None, reset_seen: bool) -> ResumePlan:
    """Pick the first line to print after a host crash, and the lines that get the printer there.

    A printer that kept its numbering (no reboot on connect) knows the last line it took --
    lines the dead host sent after its last journal write included -- and that is the truth.
    A printer that rebooted forgot: the journal's last acknowledged line is then the best
    there is, and the lines that were in flight may run twice (``note`` says so).
    """
    acked = journal.latest_acked_line
    if not reset_seen and printer_last_line is not None and printer_last_line >= acked:
        last, note = printer_last_line, f"the printer reports line {printer_last_line} as its last"
    else:
        last = acked
        window = profile.connection.command_buffer
        note = (f"the printer restarted and forgot its last line; continuing after line {acked}, the "
                f"last one it acknowledged (up to {window} lines sent after it may print twice)")
    modal = dataclasses.replace(journal.modal)
    # Replay from the journal's own point (its offset and modal state), up to the last line.
    index, offset, file_line = journal.acked_line + 1, journal.acked_offset, journal.acked_file_line + 1
    for line in read_job_lines(journal.gcode_path, start_index=index, start_offset=offset,
                               start_file_line=file_line):
        if line.index > last:
            break
        modal.apply(line.text)
        index, offset, file_line = line.index + 1, line.end_offset, line.file_line + 1
    if index <= last:
        raise PrinterError(f"{journal.path}: the printer says it has line {last}, but the file has only "
                           f"{index - 1} commands; this journal is not the job the printer ran")
    preamble = restore_lines(profile, modal, x_mm=modal.x_mm, y_mm=modal.y_mm, z_mm=modal.z_mm,
                             e_mm=modal.e_mm, home_xy=True)
    return ResumePlan(ResumePoint(index, offset, file_line, modal, preamble), note)
