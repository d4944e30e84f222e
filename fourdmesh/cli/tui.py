"""`fourdmesh tui`: the job screen (pick a file and a port), and the `--tui` of other verbs.

``fourdmesh print FILE --port PORT --tui``, ``fourdmesh resume JOURNAL --tui`` and
``fourdmesh calibrate record KIND --tui`` call :func:`run_print_tui`, :func:`run_resume_tui` and
:func:`run_record_tui`; the jobs are built by the same function as
``fourdmesh print`` (:func:`fourdmesh.printer.session.open_print`, keyword options, no
argparse), so the screen can do nothing the plain command cannot.
"""

from __future__ import annotations

import sys

from ..errors import PrinterError, UserError
from ._types import baud_rate

ORDER = 50

def register(sub) -> None:
    p = sub.add_parser("tui", help="print with a full-screen job view (choose the file and port there)",
                       description="Open the job screen: progress, layer, ETA, temperatures, printer messages; "
                                   "p pause, r resume, c cancel, e emergency stop, q quit (asks what to do "
                                   "with a running job). Without FILE or --port it asks for them.")
    p.add_argument("file", nargs="?", help="G-code file")
    p.add_argument("--port", help="device (/dev/ttyUSB0), pyserial URL (socket://host:port) or 'fake'")
    p.add_argument("--profile", help="printer profile name or .yaml path (default: stacker_s4)")
    p.add_argument("--baud", type=baud_rate, help="baud rate (default: the profile's)")
    p.add_argument("--force", action="store_true", help="send even if the file leaves the build volume "
                                                        "or exceeds the temperature limits")
    p.add_argument("--journal", help="journal file (default: in the user state folder)")
    p.add_argument("--fake-args", default="", help="options for 'python -m fake_printer' with --port fake")
    p.set_defaults(func=run_tui)


def require_terminal(what: str) -> None:
    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise UserError(f"{what}: the full-screen view needs a terminal; run it without --tui "
                        f"for plain progress")


def open_job_function(options: dict):
    """``(file, port) -> PrintSession``: :func:`open_print` with ``options`` (its keyword arguments)."""
    from ..printer.session import open_print

    options = {k: v for k, v in options.items() if k != "port"}
    return lambda file, port: open_print(file, port=port, **options)


def _options(args) -> dict:
    from .printing import session_options

    return session_options(args)


def available_ports() -> list[tuple[str, str]]:
    from serial.tools import list_ports

    from .ports import likely_printer

    found = [("fake", "the simulated printer (python -m fake_printer)")]
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        why = likely_printer(port)
        found.append((port.device, f"{port.description}" + (f" ({why})" if why else "")))
    return found


def run_tui(args) -> int:
    require_terminal("tui")
    from ..tui.job_app import JobApp

    app = JobApp(open_job_function(_options(args)), file=args.file, port=args.port, ports=available_ports(),
                 setup=True)
    return report_outcome(app.run())


def run_print_tui(args) -> int:
    """`fourdmesh print FILE --port PORT --tui`."""
    return run_job_tui(args.file, _options(args))


def run_job_tui(file: str, options: dict) -> int:
    """The job screen for ``open_print(file, **options)`` (what ``print_command(tui=True)`` runs)."""
    require_terminal("print --tui")
    if not options.get("port"):
        raise UserError("print: which printer? give --port (a device, socket://host:port, or 'fake')")
    from ..tui.job_app import JobApp

    app = JobApp(open_job_function(options), file=str(file), port=options["port"])
    return report_outcome(app.run())


def run_resume_tui(args) -> int:
    """`fourdmesh resume JOURNAL --tui`: the job built by `fourdmesh resume`, on the job screen."""
    require_terminal("resume --tui")
    return report_outcome(resume_app(args).run())


def resume_app(args):
    from ..printer.journal import load_journal
    from ..tui.job_app import JobApp
    from ..printer.session import open_resume

    journal = load_journal(args.journal)
    port = args.port or journal.port
    if not port:
        raise UserError(f"{journal.path}: no port recorded; give --port")

    def open_job(file: str, port: str):
        return open_resume(load_journal(args.journal), port=port, profile=args.profile, baud=args.baud,
                           fake_args=args.fake_args)

    return JobApp(open_job, file=journal.gcode_path, port=port)


def report_outcome(outcome) -> int:
    """Say how the job ended, as `fourdmesh print` does; the same exit statuses."""
    if outcome is None:  # the app could not start (no terminal features)
        raise UserError("the full-screen view could not start; run without --tui")
    journal = f" (journal: {outcome.journal})" if outcome.journal else ""
    if outcome.state == "done":
        print(f"done: {outcome.message or 'all lines printed'}{journal}")
        return 0
    if outcome.left_paused:
        print(f"left the job paused: the head is parked and the hotend kept warm; continue with "
              f"`fourdmesh resume {outcome.journal}`")
        return 130
    if outcome.state == "cancelled":
        print(f"{outcome.message or 'cancelled'}{journal}")  # the job's message says "cancelled; ..."
        return 130
    if outcome.state == "not started":
        if outcome.message:
            raise UserError(outcome.message)
        return 0
    raise PrinterError(f"{outcome.message or outcome.state}{journal}")


# -- calibration -------------------------------------------------------------------------------


def run_record_tui(args) -> int:
    """`fourdmesh calibrate record KIND --tui`: type the measurements into a table."""
    require_terminal("calibrate record --tui")
    from .. import calibration as cal
    from ..profile import load_profile
    from ..tui.calibrate_app import CalibrationApp
    from .calibrate import report_recorded

    profile = load_profile(args.profile)
    target = cal.record_target(profile, args.kind, path=args.calibration, material=args.material)
    typed = dict(item.partition("=")[::2] for item in getattr(args, "values", None) or [])
    typed = {cid.strip().upper(): value for cid, value in typed.items()}  # C1=.. arguments fill the table
    target.refuse_stored(typed)
    saved = CalibrationApp(profile, args.kind, target, path=args.calibration, material=args.material,
                           values=typed).run()
    if not saved:
        print("nothing stored")
        return 0
    report_recorded(profile, args, saved.recorded, saved.count)
    return 0
