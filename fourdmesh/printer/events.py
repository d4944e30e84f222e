"""What a job tells its watchers: its states and events (plain dataclasses, JSON via ``to_dict``).

Events (frozen; ``event.kind`` names them): ``StateChanged`` (state, previous, message, journal),
``Progress`` (lines sent / acked / total, layer / layers_total, fraction, eta_s, eta_printer_s,
file_line), ``Temperatures`` (hotend / bed actual and target), ``PrinterMessage`` (text, level
info|error|action), ``ResendRequested`` (line_no, resent_from, resends), ``OkTimeout`` (waited_s,
timeouts, action). Every event has ``elapsed_s``. ``StateChanged`` to a final state is the last
event of a job.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Callable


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
    eta_s: float | None         # remaining wall-clock seconds (the pace so far, the estimate before)
    file_line: int              # 1-based line of the file last acknowledged
    eta_printer_s: float | None = None  # remaining seconds on the printer's clock (the estimator's;
                                        # a simulated printer's simulated seconds)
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
