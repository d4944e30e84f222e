"""`fourdmesh print OUTDIR` (a design in pieces) on the terminal: the rows as they change, the
clear-the-bed question, Ctrl-C, the summary. The farm itself (:class:`fourdmesh.printer.farm.Farm`)
prints nothing; this face, or the farm screen (:mod:`fourdmesh.tui.farm_app`), shows it.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Callable

from ..printer.farm import Bed, Farm, PrinterRow, load_beds


def prompt_clear(stream_in=None, stream_out=None, lock=None) -> Callable[[str, Bed], bool]:
    """Ask on the terminal (one question at a time): Enter goes on, 'q' (or no terminal) stops."""
    import sys

    lock = lock or threading.Lock()

    def ask(port: str, bed: Bed) -> bool:
        with lock:
            out = stream_out or sys.stderr
            out.write(f"[{port}] next: {bed.name} ({', '.join(bed.pieces) or bed.gcode.name}). Clear the bed, "
                      "then press Enter (q: stop this printer) ")
            out.flush()
            answer = (stream_in or sys.stdin).readline()
            return bool(answer) and answer.strip().lower() not in ("q", "quit", "n", "no")

    return ask


def row_text(row: PrinterRow) -> str:
    total = f"/{row.lines_total}" if row.lines_total else ""
    temps = " ".join(t for t in (f"hotend {row.hotend_c:.0f}C" if row.hotend_c is not None else "",
                                 f"bed {row.bed_c:.0f}C" if row.bed_c is not None else "") if t)
    where = f" {row.bed}" if row.bed else ""
    return (f"[{row.port}] {row.state}{where} {row.lines_acked}{total} lines {100 * row.fraction:5.1f}% {temps}"
            + (f" -- {row.message}" if row.message else "")).rstrip()


def run_farm_command(outdir, ports: list[str], *, profile=None, baud=None, fake_args="", force=False,
                     yes: bool = False, as_json: bool = False, journal_dir=None, tui: bool = False) -> int:
    """All of ``fourdmesh print OUTDIR``: every bed printed, the exit status (0: all done)."""
    import sys

    from ..errors import PrinterError

    beds = load_beds(outdir)
    last: dict[str, str] = {}

    def show(port, ev):
        if as_json:
            if isinstance(ev, PrinterRow):
                sys.stdout.write(json.dumps({"event": "printer", **{k: v for k, v in vars(ev).items()}}) + "\n")
            elif hasattr(ev, "to_dict"):
                sys.stdout.write(json.dumps({"port": port, **ev.to_dict()}) + "\n")
            sys.stdout.flush()
        elif isinstance(ev, PrinterRow):
            text = row_text(ev)
            if last.get(port) != text:
                last[port] = text
                print(text, flush=True)

    if tui:
        from ..tui.farm_app import ClearQuestions, run_farm_tui

        farm = Farm(beds, ports, profile=profile, baud=baud, fake_args=fake_args, force=force,
                    ask_clear=(lambda p, b: True) if yes else ClearQuestions(), journal_dir=journal_dir)
    else:
        farm = Farm(beds, ports, profile=profile, baud=baud, fake_args=fake_args, force=force,
                    ask_clear=(lambda p, b: True) if yes else prompt_clear(), on_event=show, journal_dir=journal_dir)
    t0 = time.monotonic()
    try:
        rows = run_farm_tui(farm) if tui else farm.run()
    except KeyboardInterrupt:
        # Every printer's job is cancelled (parked, heaters off, journal kept) before leaving.
        print("\ncancelling every printer's job...", file=sys.stderr)
        farm.stop()
        farm.wait(60)
        done = [b for r in farm.rows for b in r.done]
        print(f"cancelled: {len(done)} of {len(beds)} beds were printed ({', '.join(done) or 'none'})", file=sys.stderr)
        return 130
    done = [b for r in rows for b in r.done]
    failed = [(r.port, r.failed, r.message) for r in rows if r.failed]
    left = farm.remaining
    summary = (f"{len(done)} of {len(beds)} beds printed in {time.monotonic() - t0:.0f} s on {len(ports)} "
               f"printer{'s' if len(ports) > 1 else ''}")
    if not as_json:
        print(summary)
        for r in rows:
            print(f"  [{r.port}] {', '.join(r.done) or 'no bed'}" + (f"; FAILED on {r.failed}" if r.failed else ""))
    if failed or left:
        what = "; ".join(f"{b} on {p}: {m or 'stopped'}" for p, b, m in failed)
        raise PrinterError(f"{summary}; " + (what + "; " if what else "") +
                           (f"not printed: {', '.join(left)}" if left else "resume a failed bed with "
                            "'fourdmesh resume' and its journal"))
    return 0
