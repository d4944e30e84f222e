"""Print the beds of a design in pieces: in turn on one printer, or on several at once.

``fourdmesh print OUTDIR --port A [--port B ...]``: the beds of OUTDIR/pieces.json are a queue;
each printer (one worker thread, one print session -- job manager, journal -- per bed it takes,
through :func:`fourdmesh.printer.session.open_print`) takes the next bed, prints it, asks for
its bed to be cleared (``ask_clear``; ``--yes`` answers yes), and takes the next. A printer
whose job does not end DONE stops there, alone: its bed is not handed to another printer (its
plate holds a half print, and its journal can resume it), the other printers go on with
the queue.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import UserError
from .events import JobState, Progress, StateChanged, Temperatures


@dataclass(frozen=True)
class Bed:
    name: str
    gcode: Path
    pieces: tuple[str, ...]


@dataclass
class PrinterRow:
    """What the display shows for one printer."""

    port: str
    state: str = "idle"  # idle | waiting (for the bed to be cleared) | a JobState value | finished | stopped
    bed: str = ""
    lines_acked: int = 0
    lines_total: int | None = None
    fraction: float = 0.0
    hotend_c: float | None = None
    bed_c: float | None = None
    message: str = ""
    done: list[str] = field(default_factory=list)  # beds printed to the end
    failed: str = ""  # the bed whose job did not finish
    journal: str = ""


def load_beds(outdir) -> list[Bed]:
    """The beds of a design in pieces, in order; one clear line for a folder that is not one."""
    outdir = Path(outdir)
    index = outdir / "pieces.json"
    if not index.is_file() and (outdir / "pattern.gcode").is_file():  # a one-piece design's OUTDIR
        return [Bed("bed-1", outdir / "pattern.gcode", ())]
    if not index.is_file():
        raise UserError(f"{outdir}: a folder without pieces.json; give a G-code file, or the OUTDIR of a "
                        "design in pieces")
    try:
        data = json.loads(index.read_text(encoding="utf-8"))
        beds = [Bed(b["name"], outdir / b["gcode"], tuple(b.get("pieces", ()))) for b in data["beds"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{index}: not a pieces index fourdmesh wrote ({type(exc).__name__}: {exc}); "
                        "design again") from None
    if not beds:
        raise UserError(f"{index}: lists no beds; design again")
    for b in beds:
        if not b.gcode.is_file():
            raise UserError(f"{b.gcode}: missing G-code of {b.name} (a design with infeasible edges writes none; "
                            "design again, or with --allow-infeasible)")
    return beds


class Farm:
    """Beds over printers. ``run()`` blocks until every printer is finished or stopped."""

    def __init__(self, beds: list[Bed], ports: list[str], *, profile=None, baud=None, fake_args="",
                 force: bool = False, ask_clear: Callable[[str, Bed], bool] | None = None,
                 on_event: Callable[[str, object], None] | None = None, journal_dir=None):
        if not ports:
            raise UserError("print: which printer? give --port (a device, socket://host:port, or 'fake')")
        twice = {p for p in ports if ports.count(p) > 1 and p != "fake"}  # each 'fake' is a printer of its own
        if twice:
            raise UserError(f"print: --port {sorted(twice)[0]} is given twice; give each printer once")
        self.beds = list(beds)
        self.ports = list(ports)
        self.options = dict(profile=profile, baud=baud, fake_args=fake_args, force=force)
        self.ask_clear = ask_clear or (lambda port, bed: True)
        self.on_event = on_event
        self.journal_dir = Path(journal_dir) if journal_dir else None
        self.queue: queue.Queue[Bed] = queue.Queue()
        for b in self.beds:
            self.queue.put(b)
        self.rows = [PrinterRow(p) for p in self.ports]
        self.sessions: dict[int, object] = {}
        self._stop = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> list[PrinterRow]:
        from .session import check_sendable, resolve_profile

        profile = resolve_profile(self.options["profile"])
        self.options["profile"] = profile
        for b in self.beds:  # refuse a bad bed before any printer starts
            check_sendable(b.gcode, profile, force=self.options["force"])
        self.threads = [threading.Thread(target=self._worker, args=(i,), name=f"farm-{i}", daemon=True)
                        for i in range(len(self.ports))]
        for t in self.threads:
            t.start()
        self.wait()
        return self.rows

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until every printer's worker has ended (True) or ``timeout_s`` has passed (False)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for t in getattr(self, "threads", []):
            while t.is_alive():
                if deadline is not None and time.monotonic() > deadline:
                    return False
                t.join(0.2)  # short joins: Ctrl-C reaches the main thread
        return True

    def stop(self) -> None:
        """Cancel every running job and take no further beds."""
        self._stop.set()
        for s in list(self.sessions.values()):
            s.job.cancel()

    @property
    def remaining(self) -> list[str]:
        return [b.name for b in list(self.queue.queue)]

    def _worker(self, i: int) -> None:
        row, port = self.rows[i], self.ports[i]
        first = True
        while not self._stop.is_set():
            try:
                bed = self.queue.get_nowait()
            except queue.Empty:
                break
            if not first:
                self._set(i, state="waiting", bed=bed.name, message="clear the bed")
                if not self._ask(i, port, bed):
                    self.queue.put(bed)  # not printed here: another printer may take it
                    self._set(i, state="stopped", message=f"stopped before {bed.name} (bed not cleared)")
                    return
            first = False
            state = self._print_one(i, bed)
            if state != JobState.DONE:
                self._set(i, state="stopped", failed=bed.name)
                return
            row.done.append(bed.name)
        self._set(i, state="finished" if row.state != "stopped" else "stopped", bed="")

    def _ask(self, i: int, port: str, bed: Bed) -> bool:
        # A display with rows (the TUI) answers per printer; a plain prompt per port.
        ask_row = getattr(self.ask_clear, "for_row", None)
        return ask_row(i, bed) if ask_row is not None else self.ask_clear(port, bed)

    def pause(self, i: int) -> None:
        if i in self.sessions:
            self.sessions[i].job.pause()

    def resume(self, i: int) -> None:
        if i in self.sessions:
            self.sessions[i].job.resume()

    def cancel(self, i: int) -> None:
        if i in self.sessions:
            self.sessions[i].job.cancel()

    @property
    def running(self) -> bool:
        return any(r.state not in ("finished", "stopped") for r in self.rows)

    def _print_one(self, i: int, bed: Bed) -> JobState:
        from .session import open_print

        port = self.ports[i]
        journal = None
        if self.journal_dir is not None:
            self.journal_dir.mkdir(parents=True, exist_ok=True)
            journal = self.journal_dir / f"{bed.name}.{i + 1}.journal.json"
        self._set(i, state=JobState.CONNECTING.value, bed=bed.name, lines_acked=0, lines_total=None,
                  fraction=0.0, message="")
        try:
            session = open_print(bed.gcode, port=port, journal=journal, **self.options)
        except Exception as exc:  # one printer that cannot connect stops only itself
            self._set(i, message=f"{type(exc).__name__}: {exc}")
            return JobState.FAILED
        self.sessions[i] = session
        self._set(i, journal=str(session.journal.path))
        session.job.subscribe(lambda ev: self._event(i, ev))
        try:
            state = session.job.run()
        except Exception as exc:
            self._set(i, message=f"{type(exc).__name__}: {exc}")
            state = JobState.FAILED
        finally:
            self.sessions.pop(i, None)
            session.close()
        return state

    def _event(self, i: int, ev) -> None:
        if isinstance(ev, Progress):
            self._set(i, lines_acked=ev.lines_acked, lines_total=ev.lines_total, fraction=ev.fraction, quiet=True)
        elif isinstance(ev, Temperatures):
            self._set(i, hotend_c=ev.hotend_c, bed_c=ev.bed_c, quiet=True)
        elif isinstance(ev, StateChanged):
            self._set(i, state=ev.state.value, message=ev.message or self.rows[i].message)
        if self.on_event is not None:
            self.on_event(self.ports[i], ev)

    def _set(self, i: int, quiet: bool = False, **changes) -> None:
        with self.lock:
            row = self.rows[i]
            for k, v in changes.items():
                setattr(row, k, v)
        if not quiet and self.on_event is not None:
            self.on_event(self.ports[i], row)
