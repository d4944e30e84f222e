"""`fourdmesh print`, `fourdmesh resume`, `fourdmesh send`: stream G-code to a printer.

Thin: arguments -> :func:`fourdmesh.printer.session.open_print` / ``open_resume`` (the one
print session, also what the TUI, the demo and ``design --port`` use) -> :func:`run_job`
(plain progress or JSON events, Ctrl-C pauses and asks). :func:`print_command` is all of it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from ..durations import clock
from ..errors import GcodeError, PrinterError, UserError
from ..fabrication.safety import limits_from_profile, scan_safety
from ..printer.events import Event, JobState, PrinterMessage, Progress, StateChanged, Temperatures
from ..printer.handshake import connect
from ..printer.job import JobManager
from ..printer.journal import clean_command, load_journal
from ..printer.link import Link
from ..printer.session import PrintSession, open_print, open_resume
from ..profile import load_profile
from ._types import baud_rate

ORDER = 40


def register(sub) -> None:
    common = _common_parent()
    p = sub.add_parser("print", parents=[common], help="stream a G-code file to a printer",
                       description="Stream a G-code file to a Marlin printer: numbered, checksummed, "
                                   "flow-controlled; Ctrl-C pauses and asks whether to resume or cancel.")
    p.add_argument("file", help="G-code file")
    p.add_argument("--force", action="store_true", help="send even if the file leaves the build volume "
                                                        "or exceeds the temperature limits")
    p.add_argument("--resume", action="store_true", help="continue this file's interrupted job from its journal")
    p.add_argument("--journal", help="journal file (default: in the user state folder)")
    p.add_argument("--ping-pong", action="store_true", help="one line in flight at a time (slow, for comparison)")
    p.add_argument("--yes", action="store_true", help="a design in pieces: do not ask for the bed to be cleared "
                                                      "between beds (for scripts)")
    p.set_defaults(func=run_print)

    r = sub.add_parser("resume", parents=[common], help="continue a job whose host died, from its journal",
                       description="Reconnect, reheat, home X and Y, restore Z (G92) and the modal state "
                                   "from the journal, and continue from the first line not yet printed.")
    r.add_argument("journal", help="journal written by 'fourdmesh print'")
    r.set_defaults(func=run_resume, port=None)

    s = sub.add_parser("send", help="send one-off commands and print the answers",
                       description="Send commands (e.g. \"G28\" \"M105\") one by one, printing the printer's answers.")
    s.add_argument("commands", nargs="+", metavar="COMMAND")
    s.add_argument("--port", required=True, help="device, pyserial URL (socket://host:port) or 'fake'")
    s.add_argument("--profile", default="stacker_s4", help="printer profile name or .yaml path")
    s.add_argument("--baud", type=baud_rate, help="baud rate (default: the profile's)")
    s.add_argument("--force", action="store_true", help="send even moves outside the build volume")
    s.add_argument("--fake-args", default="", help="options for 'python -m fake_printer' with --port fake")
    s.set_defaults(func=run_send)


class _Ports(argparse.Action):
    """--port keeps the last value in args.port and every value in args.ports (printers of a farm)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, "ports", [*(getattr(namespace, "ports", None) or []), values])
        setattr(namespace, self.dest, values)


def _common_parent():
    import argparse

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", action=_Ports, help="device (/dev/ttyUSB0), pyserial URL (socket://host:port) "
                        "or 'fake' (a simulated printer); for a design in pieces, once per printer")
    common.add_argument("--profile", help="printer profile name or .yaml path (default: stacker_s4)")
    common.add_argument("--baud", type=baud_rate, help="baud rate (default: the profile's)")
    common.add_argument("--json", action="store_true", help="print events as JSON lines")
    common.add_argument("--fake-args", default="", help="options for 'python -m fake_printer' with --port fake")
    common.add_argument("--tui", action="store_true", help="full-screen job view (keys: pause, resume, cancel, "
                                                          "emergency stop)")
    return common


# -- the print session (fourdmesh.printer.session) from arguments ------------------------------


def print_command(path, *, port, profile=None, baud=None, fake_args="", journal=None, force=False,
                  ping_pong=False, resume=False, as_json=False, tui=False) -> int:
    """All of `fourdmesh print`: checks, connect, stream with progress; the exit status.

    The entry for other verbs that print (``design --port``): same checks before the first
    byte, same display, Ctrl-C pauses and asks. Raises UserError / PrinterError as ``print``."""
    options = dict(port=port, profile=profile, baud=baud, fake_args=fake_args, journal=journal,
                   force=force, ping_pong=ping_pong, resume=resume)
    if tui:
        from .tui import run_job_tui

        return run_job_tui(str(path), options)
    return run_job(open_print(path, **options), as_json=as_json)


def session_options(args) -> dict:
    """The keyword arguments of :func:`open_print` that `print`-like arguments give."""
    return dict(port=args.port, profile=args.profile, baud=getattr(args, "baud", None),
                fake_args=getattr(args, "fake_args", ""), journal=getattr(args, "journal", None),
                force=getattr(args, "force", False), ping_pong=getattr(args, "ping_pong", False),
                resume=getattr(args, "resume", False))


def prepare_print(args) -> PrintSession:
    """``fourdmesh print`` arguments -> a connected, ready job (not started)."""
    return open_print(args.file, **session_options(args))


PreparedJob = PrintSession  # the old name


# -- running a job in a terminal -----------------------------------------------------------------


class PlainDisplay:
    """One updating line on a terminal; state changes and printer messages on their own lines."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.temps = ""
        self.state = ""
        self._last_len = 0

    def __call__(self, event: Event) -> None:
        if isinstance(event, Progress):
            if self.tty:
                self._status(self._progress_text(event))
        elif isinstance(event, Temperatures):
            self.temps = _temps_text(event)
        elif isinstance(event, StateChanged):
            self.state = event.state.value
            if event.state not in (JobState.HEATING, JobState.PRINTING) or event.message:
                self._line(f"{event.state.value}" + (f": {event.message}" if event.message else ""))
        elif isinstance(event, PrinterMessage) and event.level != "info":
            self._line(f"printer {event.level}: {event.text}")

    def _progress_text(self, e: Progress) -> str:
        total = f"/{e.lines_total}" if e.lines_total else ""
        layers = f"/{e.layers_total}" if e.layers_total else ""
        eta = f"  ETA {clock(e.eta_s)}" if e.eta_s is not None else ""
        if e.eta_printer_s is not None and e.eta_s is not None and abs(e.eta_printer_s - e.eta_s) > 60:
            eta += f" (printer clock {clock(e.eta_printer_s)})"
        return (f"{self.state:9s} {e.lines_acked}{total} lines  layer {e.layer}{layers}  "
                f"{100 * e.fraction:5.1f}%  elapsed {clock(e.elapsed_s)}{eta}  {self.temps}")

    def _status(self, text: str) -> None:
        pad = " " * max(0, self._last_len - len(text))
        self.stream.write("\r" + text + pad)
        self.stream.flush()
        self._last_len = len(text)

    def _line(self, text: str) -> None:
        if self.tty and self._last_len:
            self.stream.write("\r" + " " * self._last_len + "\r")
            self._last_len = 0
        self.stream.write(text + "\n")
        self.stream.flush()


def _temps_text(e: Temperatures) -> str:
    def one(name, actual, target):
        if actual is None:
            return ""
        return f"{name} {actual:.0f}/{target or 0:.0f}C"
    return " ".join(t for t in (one("hotend", e.hotend_c, e.hotend_target_c), one("bed", e.bed_c, e.bed_target_c)) if t)


def json_display(event: Event) -> None:
    sys.stdout.write(json.dumps(event.to_dict()) + "\n")
    sys.stdout.flush()


def run_job(prepared: PrintSession, *, as_json: bool) -> int:
    """Run to the end, rendering events; Ctrl-C pauses and asks resume / cancel."""
    job = prepared.job
    job.subscribe(json_display if as_json else PlainDisplay())
    if not as_json:
        print(f"journal: {prepared.journal.path}", file=sys.stderr)
        if prepared.note:
            print(f"resume: {prepared.note}", file=sys.stderr)
    job.start()
    try:
        while not job.finished.is_set():
            try:
                job.finished.wait(0.2)
            except KeyboardInterrupt:
                _interrupted(job)
    finally:
        if not job.finished.is_set():  # a second Ctrl-C while deciding: never leave it running blind
            job.cancel()
            job.wait(30)
        prepared.close()
    return _exit_status(job)


def _interrupted(job: JobManager) -> None:
    if job.state.final:
        return
    print("\npausing (finishing queued moves, parking)...", file=sys.stderr)
    job.pause()
    while job.state != JobState.PAUSED and not job.finished.is_set():
        job.finished.wait(0.1)
    if job.state != JobState.PAUSED:
        return
    where = job.status.paused_at or {}
    pos = " ".join(f"{k[0].upper()}{v:.2f}" for k, v in where.items() if k != "e_mm")
    while True:
        # The question goes to stderr so that --json output stays JSON.
        sys.stderr.write(f"paused at {pos}. [r]esume or [c]ancel? ")
        sys.stderr.flush()
        answer = sys.stdin.readline()
        answer = answer.strip().lower() if answer else "c"  # no terminal to ask: cancel safely
        if answer in ("r", "resume"):
            job.resume()
            return
        if answer in ("c", "cancel"):
            job.cancel()
            return


def _exit_status(job: JobManager) -> int:
    st = job.state
    if st == JobState.DONE:
        return 0
    if st == JobState.CANCELLED:
        return 130
    journal = f" (journal: {job.journal.path})" if job.journal is not None else ""
    raise PrinterError(f"{job.status.message or st.value}{journal}")


def run_print(args) -> int:
    from pathlib import Path

    if Path(args.file).is_dir():  # the OUTDIR of a design in pieces: every bed, on every --port
        from ._farm import run_farm_command

        return run_farm_command(args.file, getattr(args, "ports", None) or ([args.port] if args.port else []),
                                profile=args.profile, baud=args.baud, fake_args=args.fake_args, force=args.force,
                                yes=args.yes, as_json=args.json, tui=args.tui)
    if args.tui:
        return _run_tui("run_print_tui", args)
    return print_command(args.file, **session_options(args), as_json=args.json)


def run_resume(args) -> int:
    if args.tui:
        return _run_tui("run_resume_tui", args)
    journal = load_journal(args.journal)
    return run_job(open_resume(journal, port=args.port, profile=args.profile, baud=args.baud,
                               fake_args=args.fake_args), as_json=args.json)


def _run_tui(name: str, args) -> int:
    """The seam to the TUI (fourdmesh/cli/tui.py): it builds the same job through open_print / open_resume."""
    try:
        from . import tui
        runner = getattr(tui, name)
    except (ImportError, AttributeError):
        raise UserError("--tui is not available in this installation; run without it for plain progress") from None
    return runner(args)


# -- send ------------------------------------------------------------------------------------


def run_send(args) -> int:
    profile = load_profile(args.profile)
    limit = profile.connection.max_line_chars
    for k, command in enumerate(args.commands, 1):
        kept = len(clean_command(command))  # the firmware keeps no comment
        if kept > limit:
            raise GcodeError(f"command {k}: {kept} characters, longer than the {limit} the firmware "
                             f"reads ({command[:37]}...); it would be cut short: shorten it")
    if not args.force:
        for violation in scan_safety(args.commands, limits_from_profile(profile), max_violations=1):
            raise GcodeError(f"command {violation.line_no}: {violation.problem} ({violation.text}); "
                             f"refusing to send it (use --force if you know better)")
    link, _info = connect(args.port, profile, baud=args.baud, fake_args=args.fake_args)
    try:
        for command in args.commands:
            for text in send_and_collect(link, command, timeout_s=profile.connection.busy_timeout_s):
                print(text)
    finally:
        link.close()
    return 0


def send_and_collect(link: Link, command: str, *, timeout_s: float) -> list[str]:
    """Send one unnumbered command; the lines the printer answers, up to its ``ok``."""
    import queue

    from ..printer import protocol

    lines: queue.Queue = queue.Queue()
    link.set_handlers(lambda text, reply: lines.put((text, reply)), lambda reason: lines.put((None, reason)))
    link.write(protocol.plain(command))
    out = []
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            text, reply = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            raise PrinterError(f"{link.name}: no answer to {command!r} within {timeout_s:g} s") from None
        if text is None:
            raise PrinterError(f"{link.name}: the port closed ({reply})")
        out.append(text)
        if isinstance(reply, protocol.Ok):
            return out
        if isinstance(reply, protocol.Busy):
            deadline = time.monotonic() + timeout_s
