"""`fourdmesh print`, `fourdmesh resume`, `fourdmesh send`: stream G-code to a printer.

Thin: arguments -> :func:`prepare_print` / :func:`prepare_resume` (a ready
:class:`~fourdmesh.printer.job.JobManager`, also what a TUI builds on) -> :func:`run_job`
(plain progress or JSON events, Ctrl-C pauses and asks).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import GcodeError, PrinterError, UserError
from ..gcodeparse import check_gcode_file, limits_from_profile, scan_safety
from ..printer import job as jobmod
from ..printer.journal import Journal, load_journal, new_journal
from ..printer.link import Link, ask_last_line, connect
from ..profile import load_profile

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
    s.add_argument("--baud", type=int, help="baud rate (default: the profile's)")
    s.add_argument("--force", action="store_true", help="send even moves outside the build volume")
    s.add_argument("--fake-args", default="", help="options for 'python -m fake_printer' with --port fake")
    s.set_defaults(func=run_send)


def _common_parent():
    import argparse

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", help="device (/dev/ttyUSB0), pyserial URL (socket://host:port) or 'fake' "
                                       "(a simulated printer)")
    common.add_argument("--profile", help="printer profile name or .yaml path (default: stacker_s4)")
    common.add_argument("--baud", type=int, help="baud rate (default: the profile's)")
    common.add_argument("--json", action="store_true", help="print events as JSON lines")
    common.add_argument("--fake-args", default="", help="options for 'python -m fake_printer' with --port fake")
    common.add_argument("--tui", action="store_true", help="full-screen job view (keys: pause, resume, cancel, "
                                                          "emergency stop)")
    return common


# -- building a job (the seam a TUI uses) -------------------------------------------------------


@dataclass
class PreparedJob:
    job: jobmod.JobManager
    link: Link
    journal: Journal
    note: str = ""

    def close(self) -> None:
        self.link.close()


def check_sendable(path, profile, *, force: bool) -> None:
    """Refuse a missing, binary or (unless ``force``) unsafe file before a byte is sent."""
    try:
        check_gcode_file(path, profile)
    except GcodeError as exc:
        if not force or "refusing to send" not in str(exc):
            raise


def _eta_function(path, profile):
    """Remaining time from the estimator's per-line checkpoints, scaled by the pace so far."""
    from ..estimate import estimate_file

    try:
        estimate = estimate_file(path, profile, checkpoint_every=200)
    except Exception:  # an estimate is a nicety; never block a print on it
        return None
    total_s = estimate.time_s
    if total_s <= 0:
        return None
    with open(path, "rb") as fh:  # the end of the file is the last checkpoint
        file_lines = sum(block.count(b"\n") for block in iter(lambda: fh.read(1 << 20), b""))
    return CheckpointEta(sorted(estimate.checkpoints) + [(file_lines, total_s)], total_s)


class CheckpointEta:
    """``(file line index, seconds before it)`` checkpoints -> remaining seconds at a line."""

    def __init__(self, points: list[tuple[int, float]], total_s: float):
        self.keys = [i for i, _ in points]
        self.times = [t for _, t in points]
        self.total_s = total_s

    def done_s(self, line_index: int) -> float:
        import bisect

        k = bisect.bisect_right(self.keys, line_index) - 1
        if k < 0:
            return 0.0
        if k + 1 < len(self.keys):
            i0, i1, t0, t1 = self.keys[k], self.keys[k + 1], self.times[k], self.times[k + 1]
            return t0 + (t1 - t0) * (line_index - i0) / max(1, i1 - i0)
        return self.times[k]

    def __call__(self, line_index: int, elapsed_s: float) -> float:
        done_s = self.done_s(line_index)
        remaining_s = max(0.0, self.total_s - done_s)
        if done_s > 30 and elapsed_s > 30:
            remaining_s *= elapsed_s / done_s  # the printer's real pace (heating, slowdowns)
        return remaining_s


def prepare_print(args) -> PreparedJob:
    """``fourdmesh print`` arguments -> a connected, ready JobManager (not started)."""
    if not args.port:
        raise UserError("print: which printer? give --port (a device, socket://host:port, or 'fake')")
    profile = load_profile(args.profile or "stacker_s4")
    path = Path(args.file)
    check_sendable(path, profile, force=args.force)
    if args.resume:
        journal = load_journal(args.journal or _default_journal(path))
        return prepare_resume(journal, args, profile)
    journal = new_journal(path, path=args.journal, profile=profile.source or profile.name,
                          port=args.port, baud=args.baud or profile.connection.baud)
    total, layers = jobmod.count_job(path)
    link, info = connect(args.port, profile, baud=args.baud, fake_args=args.fake_args)
    journal.write()
    job = jobmod.JobManager(link, info, profile, path, journal=journal, ping_pong=args.ping_pong,
                            lines_total=total, layers_total=layers, eta=_eta_function(path, profile))
    return PreparedJob(job, link, journal)


def _default_journal(path: Path) -> Path:
    from ..printer.journal import default_journal_path, file_sha256

    if not path.is_file():
        raise GcodeError(f"{path}: no such file")
    return default_journal_path(path.resolve(), file_sha256(path))


def prepare_resume(journal: Journal, args, profile=None) -> PreparedJob:
    """A journal -> a JobManager that reheats, re-homes X/Y and continues after the last printed line."""
    if not journal.resumable:
        raise UserError(f"{journal.path}: the job is {journal.state}; nothing to resume")
    profile = profile or load_profile(args.profile or journal.profile or "stacker_s4")
    port = args.port or journal.port
    if not port:
        raise UserError(f"{journal.path}: no port recorded; give --port")
    path = Path(journal.gcode_path)
    total, layers = jobmod.count_job(path)
    link, info = connect(port, profile, baud=args.baud or journal.baud or None,
                         fake_args=getattr(args, "fake_args", ""), restart_numbering=False)
    try:
        last = None if info.reset_seen else ask_last_line(link, profile.connection.ok_timeout_s + 1)
        plan = jobmod.plan_resume(journal, profile, printer_last_line=last, reset_seen=info.reset_seen)
    except BaseException:
        link.close()
        raise
    journal.state, journal.port = "printing", port
    job = jobmod.JobManager(link, info, profile, path, journal=journal, start=plan.start,
                            lines_total=total, layers_total=layers, eta=_eta_function(path, profile))
    return PreparedJob(job, link, journal, plan.note)


# -- running a job in a terminal -----------------------------------------------------------------


class PlainDisplay:
    """One updating line on a terminal; state changes and printer messages on their own lines."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.temps = ""
        self.state = ""
        self._last_len = 0

    def __call__(self, event: jobmod.Event) -> None:
        if isinstance(event, jobmod.Progress):
            if self.tty:
                self._status(self._progress_text(event))
        elif isinstance(event, jobmod.Temperatures):
            self.temps = _temps_text(event)
        elif isinstance(event, jobmod.StateChanged):
            self.state = event.state.value
            if event.state not in (jobmod.JobState.HEATING, jobmod.JobState.PRINTING) or event.message:
                self._line(f"{event.state.value}" + (f": {event.message}" if event.message else ""))
        elif isinstance(event, jobmod.PrinterMessage) and event.level != "info":
            self._line(f"printer {event.level}: {event.text}")

    def _progress_text(self, e: jobmod.Progress) -> str:
        total = f"/{e.lines_total}" if e.lines_total else ""
        layers = f"/{e.layers_total}" if e.layers_total else ""
        eta = f"  ETA {_hms(e.eta_s)}" if e.eta_s is not None else ""
        return (f"{self.state:9s} {e.lines_acked}{total} lines  layer {e.layer}{layers}  "
                f"{100 * e.fraction:5.1f}%  elapsed {_hms(e.elapsed_s)}{eta}  {self.temps}")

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


def _temps_text(e: jobmod.Temperatures) -> str:
    def one(name, actual, target):
        if actual is None:
            return ""
        return f"{name} {actual:.0f}/{target or 0:.0f}C"
    return " ".join(t for t in (one("hotend", e.hotend_c, e.hotend_target_c), one("bed", e.bed_c, e.bed_target_c)) if t)


def _hms(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def json_display(event: jobmod.Event) -> None:
    sys.stdout.write(json.dumps(event.to_dict()) + "\n")
    sys.stdout.flush()


def run_job(prepared: PreparedJob, *, as_json: bool) -> int:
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


def _interrupted(job: jobmod.JobManager) -> None:
    if job.state.final:
        return
    print("\npausing (finishing queued moves, parking)...", file=sys.stderr)
    job.pause()
    while job.state != jobmod.JobState.PAUSED and not job.finished.is_set():
        job.finished.wait(0.1)
    if job.state != jobmod.JobState.PAUSED:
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


def _exit_status(job: jobmod.JobManager) -> int:
    st = job.state
    if st == jobmod.JobState.DONE:
        return 0
    if st == jobmod.JobState.CANCELLED:
        return 130
    journal = f" (journal: {job.journal.path})" if job.journal is not None else ""
    raise PrinterError(f"{job.status.message or st.value}{journal}")


def run_print(args) -> int:
    if args.tui:
        return _run_tui("run_print_tui", args)
    return run_job(prepare_print(args), as_json=args.json)


def run_resume(args) -> int:
    if args.tui:
        return _run_tui("run_resume_tui", args)
    journal = load_journal(args.journal)
    return run_job(prepare_resume(journal, args), as_json=args.json)


def _run_tui(name: str, args) -> int:
    """The seam to the TUI (fourdmesh/cli/tui.py): it builds the same job via prepare_print/prepare_resume."""
    try:
        from . import tui
        runner = getattr(tui, name)
    except (ImportError, AttributeError):
        raise UserError("--tui is not available in this installation; run without it for plain progress") from None
    return runner(args)


# -- send ------------------------------------------------------------------------------------


def run_send(args) -> int:
    profile = load_profile(args.profile)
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
