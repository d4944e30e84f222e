"""The send window: what may go to the printer now, and what each reply means for what was sent.

Pure bookkeeping -- no threads, no port, no clock of its own (every call takes ``now``) -- so
each rule below is unit-tested by feeding it replies (tests/test_printer_window.py).

- **Every byte counts.** A line goes out only while the bytes of everything unacknowledged
  (lines the printer may not have read yet, and lines it refused whose refusal has not come
  back) plus the line fit the RX buffer, less room kept for one probe: a firmware that reads
  nothing until all of it has arrived still cannot overrun.
- **Numbers.** Every numbered line carries its checksum (:func:`protocol.frame`). The window
  numbers what it is given in order: job lines, and host commands too when ``number_all``
  (a firmware that demands a checksum on every line); otherwise host commands go unnumbered,
  and nothing unnumbered can be taken for a job line.
- **Resends, from the printer's words alone.** ``Resend: n`` (or a line error's ``Last
  Line: n-1``) moves the send pointer to ``n`` -- older than the next line, the next line,
  or one believed acknowledged. Every line in flight after it was not run and will each be
  refused again ("echoes"); those refusals are coalesced by counting them, not by probing.
- **oks.** A plain ``ok`` acknowledges the oldest live line (Marlin answers in order); one
  following a ``Resend`` answers the refusal. ``ok N<n>`` (ADVANCED_OK) acknowledges through
  line ``n``. The answer to an M105 probe (``ok T:``) acknowledges everything sent before it,
  which is how lost or garbled oks are recovered.
- **Stalls** are judged from the observed gaps between oks, not a fixed timeout.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from . import protocol

PROBE_TEXT = "M105"
STALL_FLOOR_S = 0.04        # a lost ok costs about this much, plus the probe's round trip
STALL_GAPS = 8              # ... or this many typical ok gaps, when the printer is slower


@dataclass(eq=False)
class Outgoing:
    """One command for the printer. ``n`` and ``data`` are set by the window when it is sent."""

    kind: str                                # "job", "host" or "probe"
    text: str
    payload: object = None                   # the JobLine of a job line
    on_ok: Callable[[], None] | None = None  # run when a host command is acknowledged
    n: int | None = None
    data: bytes = b""

    @property
    def answers_with_temperatures(self) -> bool:
        return self.text.split(None, 1)[0].upper() == PROBE_TEXT if self.text else False


@dataclass(eq=False, slots=True)
class _Entry:
    item: Outgoing
    nbytes: int
    sent_t: float
    dead: bool = False        # refused (or flushed) by the printer: never runs, no ok of its own


@dataclass
class ResyncState:
    """A resend request being served."""

    line_no: int              # the line the printer asked for
    echoes_left: int          # refusals of lines sent before the resend that may still come
    expect_resend: bool = False   # a line error just announced it; its own Resend may follow


@dataclass
class WindowCounts:
    resends: int = 0          # requests acted on
    echoes: int = 0           # repeated requests coalesced
    probes: int = 0
    acked: int = 0


class WindowError(Exception):
    """The printer asked for something this window cannot give; the message says what."""


@dataclass
class SendWindow:
    rx_limit_bytes: int                      # bytes that may wait in the RX buffer (RX_BUFFER_SIZE - 1)
    max_lines: int = 4                       # live commands in flight (BUFSIZE; 1 = ping-pong)
    history_lines: int = 512                 # numbered lines kept for resends
    number_all: bool = False                 # number host commands too
    max_stall_s: float = 5.0
    next_n: int = 1
    reject_oks: int = 0                      # oks still to come for refusals already seen
    resync: ResyncState | None = None
    counts: WindowCounts = field(default_factory=WindowCounts)

    def __post_init__(self):
        self._after_resend = False       # the last reply was a Resend: its ok should be next
        self._oks_missing = 0            # Resends not followed by their ok
        self.oks_after_resend = True     # False once the firmware shows it prints none
        self._inflight: deque[_Entry] = deque()
        self._history: deque[Outgoing] = deque(maxlen=self.history_lines)
        self._resend: deque[Outgoing] = deque()
        self.max_sent_n = self.next_n - 1
        self.last_reply_t = 0.0
        self._last_ok_t: float | None = None
        self._gap_s = 0.0
        # Running totals over _inflight (kept by _push/_pop/_kill/_zero), so that a wide window
        # costs the same per line as a narrow one: the bytes, and the live non-probe entries.
        self._nbytes = 0
        self._nlive = 0
        self.reserve_bytes = len(self._frame_probe_bytes())

    # -- state --------------------------------------------------------------------------------
    @property
    def inflight_bytes(self) -> int:
        return self._nbytes

    def _push(self, entry: _Entry) -> None:
        self._inflight.append(entry)
        self._nbytes += entry.nbytes
        if not entry.dead and entry.item.kind != "probe":
            self._nlive += 1

    def _pop(self, index: int = 0) -> _Entry:
        entry = self._inflight.popleft() if index == 0 else self._inflight[index]
        if index:
            del self._inflight[index]
        self._nbytes -= entry.nbytes
        if not entry.dead and entry.item.kind != "probe":
            self._nlive -= 1
        return entry

    def _kill(self, entry: _Entry) -> None:
        if not entry.dead and entry.item.kind != "probe":
            self._nlive -= 1
        entry.dead = True

    def _zero(self, entry: _Entry) -> None:
        self._nbytes -= entry.nbytes
        entry.nbytes = 0

    @property
    def idle(self) -> bool:
        """Nothing unacknowledged and nothing to resend."""
        return not self._inflight and not self._resend

    @property
    def resending(self) -> bool:
        return bool(self._resend)

    def live(self) -> list[Outgoing]:
        return [e.item for e in self._inflight if not e.dead]

    def head(self) -> Outgoing | None:
        """The oldest live command that is not a probe (what the printer is working on)."""
        for e in self._inflight:
            if not e.dead and e.item.kind != "probe":
                return e.item
        return None

    def probe_in_flight_since(self) -> float | None:
        for e in reversed(self._inflight):
            if e.item.kind == "probe" and not e.dead:
                return e.sent_t
        return None

    def oldest_kept(self) -> int | None:
        return self._history[0].n if self._history else None

    # -- sending ------------------------------------------------------------------------------
    def _frame_probe_bytes(self) -> bytes:
        return protocol.frame(max(self.next_n, 1) + 99999, PROBE_TEXT) if self.number_all else \
            protocol.plain(PROBE_TEXT)

    def _numbered(self, item: Outgoing) -> bool:
        return item.kind == "job" or self.number_all

    def frame(self, item: Outgoing) -> bytes:
        """The bytes ``item`` would be sent as now (framed with the next number if numbered)."""
        if not self._numbered(item):
            if not item.data:
                item.data = protocol.plain(item.text)
            return item.data
        n = self.next_n
        if item.kind == "host" and item.text.startswith("M110 N"):
            n = int(item.text[6:].split()[0])   # "N<k> M110 N<k>": the printer's count becomes k
        if item.n != n or not item.data:
            item.n, item.data = n, protocol.frame(n, item.text)
        return item.data

    def fits(self, nbytes: int, *, probe: bool = False) -> bool:
        if not probe and self._nlive >= self.max_lines:
            return False
        if self.max_lines == 1 and self._inflight and not probe:
            return False
        room = self.rx_limit_bytes - (0 if probe else self.reserve_bytes)
        return self._nbytes + nbytes <= room

    def offer(self, item: Outgoing, now: float, *, force: bool = False) -> bytes | None:
        """Send ``item`` if it fits: the bytes to write now, or None (offer it again later)."""
        data = self.frame(item)
        if not force and not self.fits(len(data), probe=item.kind == "probe"):
            return None
        self._sent(item, data, now)
        if item.n is not None:
            if item.kind == "host" and item.text.startswith("M110 N"):
                self._history.clear()   # numbers before it mean nothing to the printer any more
            self.next_n = item.n + 1
            self.max_sent_n = item.n
            self._history.append(item)
        if item.kind == "probe":
            self.counts.probes += 1
        return data

    def take_resends(self, now: float, *, force_first: bool = False) -> list[bytes]:
        """Resent lines that fit now, in order (``force_first``: the first one regardless, when
        the oks stalled: what the printer asked for goes out even if refusals were not seen)."""
        out = []
        while self._resend:
            item = self._resend[0]
            if not (force_first and not out) and not self.fits(len(item.data)):
                break
            self._resend.popleft()
            self._sent(item, item.data, now)
            out.append(item.data)
        return out

    def _sent(self, item: Outgoing, data: bytes, now: float) -> None:
        if not self._inflight:
            self._last_ok_t = now       # gaps are measured while something is in flight
        self._push(_Entry(item, len(data), now))

    # -- replies ------------------------------------------------------------------------------
    def ok(self, now: float, *, line_no: int | None = None, temperatures: bool = False) -> list[Outgoing]:
        """An ``ok``: the commands it acknowledges, oldest first (none for a refusal's ok)."""
        self._alive(now, ok=True)
        self._after_resend = False
        if temperatures:
            acked = self._through(lambda e: e.item.answers_with_temperatures and not e.dead)
            if acked is None:
                return []               # the late answer of a probe given up for lost
            self.reject_oks = 0         # everything before the probe has been answered
            self._settle_resync()
            return acked
        if self.reject_oks > 0:
            self.reject_oks -= 1
            return []
        if line_no is not None:
            acked = self._through(lambda e: not e.dead and e.item.n == line_no)
            if acked is not None:
                return acked
        return self._through_first_live()

    def _through_first_live(self) -> list[Outgoing]:
        """A plain ok: the oldest live entry (and the dead ones before it) -- the common case,
        so it is one pass with no predicate."""
        inflight = self._inflight
        for e in inflight:
            if not e.dead:
                break
        else:
            return []
        while True:
            entry = self._pop()
            if not entry.dead:
                break
        self.counts.acked += 1
        if self.resync is not None:
            self._settle_resync()
        return [entry.item]

    def _through(self, pred) -> list[Outgoing] | None:
        """Pop everything up to the first entry matching ``pred`` (FIFO: it all ran before it)."""
        if not any(pred(e) for e in self._inflight):
            return None
        acked = []
        while self._inflight:
            entry = self._pop()
            if not entry.dead:
                acked.append(entry.item)
            if pred(entry):
                break
        self.counts.acked += len(acked)
        self._settle_resync()
        return acked

    def _settle_resync(self) -> None:
        if self.resync is not None:
            self.resync.echoes_left = min(self.resync.echoes_left, sum(e.dead for e in self._inflight))

    def resend(self, line_no: int, now: float, *, from_error: bool = False) -> bool:
        """``Resend: line_no`` (or a line error saying ``Last Line: line_no - 1``).

        True when it was acted on (the pointer moved), False when coalesced as an echo.
        Raises :class:`WindowError` for a line this window never sent or no longer keeps."""
        self._alive(now)
        if self._after_resend:
            # Marlin prints a Resend's ok straight after it: an Error or Resend instead means
            # this firmware prints none (OctoPrint calls it a broken resend).
            self._after_resend = False
            self.reject_oks = max(0, self.reject_oks - 1)
            self._oks_missing += 1
            self.oks_after_resend = self._oks_missing < 2
        rs = self.resync
        if not from_error and self.oks_after_resend:
            self.reject_oks += 1        # Marlin prints "ok" after each Resend
            self._after_resend = True
            if rs is not None and rs.expect_resend and rs.line_no == line_no:
                rs.expect_resend = False
                return False            # the Resend of the error just counted
        if rs is not None and rs.line_no == line_no and rs.echoes_left > 0:
            rs.echoes_left -= 1
            rs.expect_resend = from_error
            self._release_dead()
            self.counts.echoes += 1
            return False
        if line_no < 1 or line_no > self.max_sent_n + 1:
            raise WindowError(f"the printer asked for line {line_no}, but lines 1..{self.max_sent_n} were sent")
        kept = [item for item in self._history if item.n >= line_no]
        if line_no <= self.max_sent_n and (not kept or kept[0].n != line_no):
            raise WindowError(f"the printer asked for line {line_no} again, but only lines "
                              f"{self.oldest_kept()}..{self.max_sent_n} are kept")
        for entry in self._inflight:
            if entry.item.n is not None and entry.item.n >= line_no:
                self._kill(entry)
            elif entry.item.n is not None:
                self._zero(entry)       # the printer has it: read out of the RX buffer, ok to come
        self._release_dead()            # the line whose refusal this is
        self.resync = ResyncState(line_no, sum(e.dead for e in self._inflight), from_error)
        self._resend = deque(kept)
        self.counts.resends += 1
        return True

    def give_up_probes(self) -> None:
        """The probes in flight went unanswered too long: their answers count as lost.

        They stay counted (their bytes may still wait in the printer) but no longer match an
        ``ok T:``, so the answer of the next probe acknowledges through that one."""
        for entry in self._inflight:
            if entry.item.kind == "probe":
                self._kill(entry)

    def drop_resends(self) -> None:
        """Forget the lines still to resend (a cancel): the printer will not get them."""
        self._resend.clear()

    def _release_dead(self) -> None:
        for i, entry in enumerate(self._inflight):
            if entry.dead:
                self._pop(i)
                return

    def busy(self, now: float) -> None:
        """``busy:`` / a temperature report while waiting: alive, not stalled."""
        self._alive(now)
        self._last_ok_t = now

    def _alive(self, now: float, ok: bool = False) -> None:
        self.last_reply_t = now
        if ok:
            if self._last_ok_t is not None and self._inflight:
                gap = now - self._last_ok_t
                self._gap_s = gap if gap > self._gap_s else 0.9 * self._gap_s + 0.1 * gap
            self._last_ok_t = now

    # -- time ---------------------------------------------------------------------------------
    def stall_s(self) -> float:
        return min(self.max_stall_s, max(STALL_FLOOR_S, STALL_GAPS * self._gap_s))

    def stalled(self, now: float) -> bool:
        """Lines in flight and no ok for much longer than oks have been coming."""
        if not self._inflight or self._last_ok_t is None:
            return False
        return now - self._last_ok_t > self.stall_s()

    def stalled_for_s(self, now: float) -> float:
        """Seconds since the stall clock last restarted (an ok, a busy, or the job's restart); 0 before any."""
        return 0.0 if self._last_ok_t is None else now - self._last_ok_t

    def restart_stall_clock(self, now: float) -> None:
        self._last_ok_t = now
