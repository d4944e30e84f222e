"""One print session: check the file, connect, stream -- the one path `print`, `resume`, the TUI,
the demo and `design --port` all take (see /work/helpers/SESSION_API.md).

::

    session = open_print("part.gcode", port="/dev/ttyUSB0", profile="stacker_s4")
    session.job.subscribe(print)       # events; session.job.start() / .pause() / .wait()
    ...
    session.close()
    state = run_print("part.gcode", port="fake", on_event=print)   # all of it, to the end

Everything that can refuse a job does so before the port is opened (opening resets most
boards): a missing, binary, unsafe, empty or comments-only file. The line count, layer count
and time estimate of a large file are computed alongside the print, not before it.
"""

from __future__ import annotations

import json
import shlex
import threading
from dataclasses import dataclass
from pathlib import Path

from ..errors import GcodeError, UserError
from .events import JobState
from .handshake import ask_last_line, connect
from .job import JobManager
from .journal import Journal, default_journal_path, file_sha256, load_journal, new_journal, read_job_lines
from .linelength import check_line_lengths
from .link import Link
from .resume import count_job, plan_resume

COUNT_FIRST_BYTES = 4 << 20   # files up to this size are counted before the first byte is sent


@dataclass
class PrintSession:
    """A connected job, not started: ``job.start()`` (or ``job.run()``), then ``close()``."""

    job: JobManager
    link: Link
    journal: Journal
    note: str = ""

    def close(self) -> None:
        self.link.close()


def resolve_profile(profile):
    """A profile name, a .yaml path or an already loaded profile -> the profile."""
    from ..profile import load_profile

    if profile is None or isinstance(profile, (str, Path)):
        return load_profile(profile or "stacker_s4")
    return profile


def check_sendable(path, profile, *, force: bool = False) -> None:
    """Refuse a missing, binary, empty or (unless ``force``) unsafe file before a byte is sent."""
    from ..fabrication.safety import check_gcode_file

    try:
        check_gcode_file(path, profile)
    except GcodeError as exc:
        if not force or "refusing to send" not in str(exc):
            raise
    if next(iter(read_job_lines(path)), None) is None:
        raise UserError(f"{path}: no commands to send (the file is empty or only comments); "
                        f"nothing was sent and the port was not opened")
    check_line_lengths(path, profile.connection.max_line_chars)


def open_print(path, *, port: str, profile=None, baud: int | None = None, fake_args="",
               journal=None, force: bool = False, ping_pong: bool = False,
               resume: bool = False) -> PrintSession:
    """Check ``path``, connect to ``port`` and return the ready job (not started).

    ``journal``: where to keep the journal (default: the user state folder); with ``resume``
    the journal of this file's interrupted job to continue from."""
    if not port:
        raise UserError("print: which printer? give --port (a device, socket://host:port, or 'fake')")
    profile = resolve_profile(profile)
    path = Path(path)
    check_sendable(path, profile, force=force)
    if resume:
        return open_resume(load_journal(journal or _default_journal(path)), port=port, profile=profile,
                           baud=baud, fake_args=fake_args)
    record = new_journal(path, path=journal, profile=profile.source or profile.name, port=port,
                         baud=baud or profile.connection.baud)
    counts = count_job(path) if path.stat().st_size <= COUNT_FIRST_BYTES else (None, None)
    link, info = connect(port, profile, baud=baud, fake_args=fake_args)
    record.write()
    job = JobManager(link, info, profile, path, journal=record, ping_pong=ping_pong,
                     lines_total=counts[0], layers_total=counts[1])
    _alongside(job, path, profile, counted=counts[0] is not None)
    return PrintSession(job, link, record)


def open_resume(journal: Journal, *, port: str | None = None, profile=None, baud: int | None = None,
                fake_args="") -> PrintSession:
    """A journal -> a job that reheats, re-homes X/Y and continues after the last printed line."""
    if not journal.resumable:
        raise UserError(f"{journal.path}: the job is {journal.state}; nothing to resume")
    profile = resolve_profile(profile or journal.profile or None)
    port = port or journal.port
    if not port:
        raise UserError(f"{journal.path}: no port recorded; give --port")
    path = Path(journal.gcode_path)
    reset_on_open = None
    if port == "fake":
        # A new simulated printer: let it hold what the real one would have after a host crash.
        fake_args = _as_list(fake_args) + ["--no-banner-on-connect", "--initial-state", fake_state(journal)]
        reset_on_open = False
    total, layers = count_job(path)
    link, info = connect(port, profile, baud=baud or journal.baud or None, fake_args=fake_args,
                         restart_numbering=False, reset_on_open=reset_on_open)
    try:
        last = None
        if not info.reset_seen and not info.requires_checksum:
            last = ask_last_line(link, profile.connection.ok_timeout_s + 1)
        plan = plan_resume(journal, profile, printer_last_line=last, reset_seen=info.reset_seen)
    except BaseException:
        link.close()
        raise
    journal.state, journal.port = "printing", port
    job = JobManager(link, info, profile, path, journal=journal, start=plan.start,
                     lines_total=total, layers_total=layers)
    _alongside(job, path, profile, counted=True)
    return PrintSession(job, link, journal, plan.note)


def run_print(path, *, port: str, profile=None, baud: int | None = None, fake_args="", journal=None,
              force: bool = False, ping_pong: bool = False, resume: bool = False,
              on_event=None) -> JobState:
    """:func:`open_print`, run to a final state in this thread, close; returns the final state."""
    session = open_print(path, port=port, profile=profile, baud=baud, fake_args=fake_args,
                         journal=journal, force=force, ping_pong=ping_pong, resume=resume)
    try:
        if on_event is not None:
            session.job.subscribe(on_event)
        return session.job.run()
    finally:
        session.close()


def fake_state(journal: Journal) -> str:
    """``--initial-state`` of a simulated printer that kept running when its host died."""
    m = journal.modal
    return json.dumps({"last_line": journal.latest_acked_line, "x": m.x_mm, "y": m.y_mm, "z": m.z_mm,
                       "e": m.e_mm, "hotend_c": m.hotend_target_c, "bed_c": m.bed_target_c})


def _as_list(args) -> list[str]:
    return shlex.split(args) if isinstance(args, str) else list(args or [])


def _default_journal(path: Path) -> Path:
    if not path.is_file():
        raise GcodeError(f"{path}: no such file")
    return default_journal_path(path.resolve(), file_sha256(path))


def _alongside(job: JobManager, path: Path, profile, *, counted: bool) -> None:
    """Count the lines of a big file and estimate the time while the job streams."""

    def work() -> None:
        try:
            if not counted:
                total, layers = count_job(path)
                job.status.lines_total, job.layers_total = total, layers
            job.eta = estimate_eta(path, profile)
        finally:
            job.startup_done()   # this work shared the host with the first lines: pace from here

    threading.Thread(target=work, name="fourdmesh-eta", daemon=True).start()


def estimate_eta(path, profile):
    """Remaining time from the estimator's per-line checkpoints (None if it cannot estimate)."""
    from .eta import CheckpointEta

    try:
        points, total_s = estimate_points(str(path), profile)
    except Exception:  # an estimate is a nicety; never block a print on it
        return None
    return CheckpointEta(points, total_s) if total_s > 0 else None


def estimate_points(path: str, profile) -> tuple[list[tuple[int, float]], float]:
    """``(checkpoints, total seconds)`` of ``path``: the last checkpoint is the file's end."""
    from ..fabrication.estimate import estimate_file

    estimate = estimate_file(path, profile, checkpoint_every=200)
    with open(path, "rb") as fh:
        file_lines = sum(block.count(b"\n") for block in iter(lambda: fh.read(1 << 20), b""))
    return sorted(estimate.checkpoints) + [(file_lines, estimate.time_s)], estimate.time_s
