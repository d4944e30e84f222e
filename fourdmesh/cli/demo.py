"""`fourdmesh demo`: design the built-in leaf lampshade and print it on a simulated printer."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ._types import non_negative_float


ORDER = 10


def register(sub) -> None:
    from ..demo import DEFAULT_LAYERS, DEFAULT_TIME_SCALE, DEMO_DIR

    p = sub.add_parser("demo", help="try it: design the built-in leaf lampshade and print it on a simulated printer",
                       description="The whole job on built-in defaults: the leaf lampshade sample -> shrinkage "
                                   "design (G-code, preview.svg, report) -> streamed to a simulated printer "
                                   "(python -m fake_printer) in the job screen on a terminal, with plain "
                                   "progress otherwise. Nothing to plug in.")
    p.add_argument("--out", default=DEMO_DIR, metavar="DIR", help=f"output folder (default ./{DEMO_DIR})")
    p.add_argument("--time-scale", type=non_negative_float("--time-scale"), default=DEFAULT_TIME_SCALE, metavar="F",
                   help=f"simulated printer: real seconds per simulated second (default {DEFAULT_TIME_SCALE:g}; "
                        f"0 = instant, 1 = real time)")
    p.add_argument("--layers", type=_layers, default=DEFAULT_LAYERS, metavar="N|all",
                   help="print only the first N layers (a quick look, a few seconds a layer) or all of "
                        "them (the default: a minute or two)")
    p.add_argument("--no-tui", action="store_true", help="plain progress lines even on a terminal")
    p.add_argument("--json", action="store_true", help="the print's events as JSON lines (as `print --json`), "
                                                       "with no job screen")
    p.set_defaults(func=run)


def _layers(text: str) -> int | None:
    from ..errors import UserError

    if text.strip().lower() == "all":
        return None
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise UserError(f"--layers {text!r}: give a number of layers (1 or more) or 'all'")
    return value


def run(args) -> int:
    from .. import demo
    from ..profile import load_profile
    from .design import ProgressBar, print_summary

    profile = load_profile(demo.DEMO_PROFILE)
    outdir = Path(args.out)
    demo.fake_printer_args(args.time_scale)  # refuses a bad --time-scale before the long design
    print(f"fourdmesh demo: designing the built-in leaf lampshade (shrinkage method) for the {profile.name} "
          f"into {outdir}/ ...", flush=True)
    bar = ProgressBar()
    try:
        design = demo.design_demo(outdir, profile, progress=bar)
    finally:
        bar.close()
    print_summary(design.report, {})
    job = demo.demo_job(design.outputs["pattern.gcode"], profile, outdir / "demo-print.gcode", layers=args.layers)
    what = (f"the first {job.layers} of {job.layers_total} layers ({job.path})" if job.commands_left_out
            else f"all {job.layers_total} layers")
    print(f"printing {what} on a simulated printer (time scale {args.time_scale:g}) ...", flush=True)
    status, took_s = _print(args, job.path, outdir, profile)
    if job.commands_left_out:
        pattern = design.outputs["pattern.gcode"]
        print(partial_print_note(job, took_s, _line_count(job.path), _line_count(pattern), pattern))
    out = design.outputs
    print(f"G-code:  {out['pattern.gcode']}")
    print(f"preview: {out['preview.svg']}")
    print(f"report:  {out['report.txt']}")
    print("next: trigger the print in hot water (see the report), or try `fourdmesh design YOUR_SURFACE.stl`")
    return status


def partial_print_note(job, took_s: float, job_lines: int, all_lines: int, pattern_path) -> str:
    """Say plainly that only the first layers went to the printer, and how to print them all."""
    # The simulated printer is bound by the serial exchange, so the time goes with the line count.
    all_s = took_s * all_lines / max(job_lines, 1)
    return (f"PARTIAL PRINT: the simulated printer printed the first {job.layers} of {job.layers_total} layers "
            f"only ({job_lines} of {all_lines} lines, {took_s:.0f} s). Print all of them with "
            f"`fourdmesh demo --layers all` (about {max(all_s / 60, 1):.0f} min here), or the whole "
            f"pattern on your printer with `fourdmesh print {pattern_path} --port PORT`.")


def _line_count(path) -> int:
    with open(path, "rb") as fh:
        return sum(1 for _ in fh)


def _full_screen_terminal() -> bool:
    return sys.stdin.isatty() and sys.stdout.isatty() and os.environ.get("TERM", "dumb") != "dumb"


def _print(args, job_path: Path, outdir: Path, profile) -> tuple[int, float]:
    """Print the job (job screen on a terminal); the exit status and the job's own elapsed seconds."""
    from .. import demo
    from ..printer.session import open_print
    from .printing import run_job
    from .tui import report_outcome

    options = dict(profile=demo.demo_profile(profile), journal=str(outdir / "demo.journal.json"),
                   fake_args=demo.fake_printer_args(args.time_scale,
                                                    log_path=outdir / "simulated-printer.log.jsonl"))
    elapsed = {"s": 0.0}  # from the job's events: not the time the finished screen stays open

    def open_job(file: str, port: str):
        session = open_print(file, port=port, **options)
        session.job.subscribe(lambda event: elapsed.__setitem__("s", event.elapsed_s))
        return session

    if getattr(args, "json", False):
        return run_job(open_job(str(job_path), "fake"), as_json=True), elapsed["s"]
    if not args.no_tui and _full_screen_terminal():
        from ..tui.job_app import JobApp

        app = JobApp(open_job, file=str(job_path), port="fake")
        return report_outcome(app.run()), elapsed["s"]
    return run_job(open_job(str(job_path), "fake"), as_json=False), elapsed["s"]
