"""Issue 12's fault matrix: a job on fake_printer (a real pty) under each fault a printer or its
link can throw at the host, and all of them at once. Asserted from the printer's own --log:
every job line ran once, in order; the RX buffer never overran; with lost or garbled oks the
job takes at most 1.5 x the clean time + 3 s.

The default run streams 1,200 short lines per case on an unthrottled link (a second or two
each); tests/bench/test_bench_stream.py runs the same cases with 10,000 lines, and the
throughput figures at 250000 baud."""

from __future__ import annotations

import random
import time
from pathlib import Path

import pytest

from fourdmesh.printer.handshake import connect
from fourdmesh.printer.events import JobState
from fourdmesh.printer.job import JobManager
from fourdmesh.profile import load_profile
from test_printer_job import file_commands, write_profile

LINES = 1_200
HOST_COMMANDS = ("M105", "M155", "M110", "M115")

FAULTS = {
    "resends 1%": dict(resend_rate=0.01),
    "corrupted host lines 1%": dict(corrupt_rate=0.01),
    "broken resend (no ok after Resend)": dict(resend_rate=0.01, broken_resend=True),
    "missing line number (error alone)": dict(missing_lineno_rate=0.005),
    "lost oks 1%": dict(drop_ok_rate=0.01),
    "corrupted replies 1%": dict(corrupt_ok_rate=0.01),
    "lenient checksum firmware": dict(lenient_checksum=True, corrupt_rate=0.005),
    "strict checksum firmware": dict(require_checksum=True, corrupt_rate=0.005),
    "64-byte RX buffer, slow reader": dict(rx_buffer=64, slow_rx=2),
    "all together": dict(resend_rate=0.01, corrupt_rate=0.01, broken_resend=True, missing_lineno_rate=0.005,
                         drop_ok_rate=0.01, corrupt_ok_rate=0.01, require_checksum=True, rx_buffer=64,
                         slow_rx=2, busy_rate=0.01),
}
TIMED = ("lost oks 1%", "corrupted replies 1%")
# The slow cases get fewer lines in the default run (a 64-byte buffer holds one line at a time).
DEFAULT_LINES = {"64-byte RX buffer, slow reader": 500, "all together": 600}


def short_job(path: Path, lines: int, seed: int = 12) -> Path:
    """Short moves (about 30 bytes framed): many lines in flight, each case quick."""
    rnd = random.Random(seed)
    out = ["G28", "G90", "M83", "G1 Z0.3 F600"]
    out += [f"G1 X{rnd.uniform(10, 200):.1f} Y{rnd.uniform(10, 200):.1f} E0.02" for _ in range(lines - len(out))]
    path.write_text("\n".join(out) + "\n")
    return path


def job_lines_run(log: list[dict]) -> list[str]:
    """The job's commands the printer ran (numbered lines that are not the host's own)."""
    return [e["cmd"] for e in log if e["n"] is not None and not e["cmd"].startswith(HOST_COMMANDS)]


def stream(printer, profile, gcode) -> tuple[JobManager, float]:
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, gcode)
    t0 = time.perf_counter()
    state = job.run()
    took = time.perf_counter() - t0
    link.close()
    assert state == JobState.DONE, job.status.message
    return job, took


@pytest.fixture(scope="module")
def clean_time():
    """The same job on a clean link, measured once in this run (the machine is noisy)."""
    return {}


def run_case(fault: str, factory, tmp_path: Path, lines: int, clean_time: dict) -> dict:
    """Stream ``lines`` under ``fault``; assert every line ran once, in order; the figures."""
    options = FAULTS[fault]
    profile = load_profile(write_profile(tmp_path, ok_timeout_s=2, rx_buffer_bytes=options.get("rx_buffer", 128)))
    gcode = short_job(tmp_path / f"job{lines}.gcode", lines)
    if fault in TIMED and lines not in clean_time:
        _, clean_time[lines] = stream(factory(), profile, gcode)
    printer = factory(seed=5, **options)
    job, took = stream(printer, profile, gcode)
    stats = printer.stats()
    assert job_lines_run(printer.log()) == file_commands(gcode)
    assert stats["rx_overruns"] == 0
    injected = {k: stats[k] for k in ("forced_resends", "corrupted_lines", "missing_lineno_errors",
                                      "oks_dropped", "oks_corrupted", "lenient_lines", "unnumbered_refused")
                if stats[k]}
    print(f"\n{fault}: {lines} lines in {took:.2f} s; injected {injected}; "
          f"resends acted on {job.status.resends}, echoes coalesced {job.window.counts.echoes}, "
          f"probes {job.window.counts.probes}, stalls {job.status.timeouts}; max rx used {stats['max_rx_used']} B")
    if "require_checksum" in options:
        host = [e for e in printer.log() if e["cmd"].startswith(HOST_COMMANDS)]
        assert host and all(e["n"] is not None for e in host)   # every host line numbered too
    if fault in TIMED:
        clean = clean_time[lines]
        print(f"  clean {clean:.2f} s; limit 1.5 x clean + 3 s = {1.5 * clean + 3:.2f} s; "
              f"ratio {took / clean:.2f}")
        assert took <= 1.5 * clean + 3
    return {"took_s": took, "stats": stats, "job": job}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_job_survives(fault, fake_printer_factory, tmp_path, clean_time):
    run_case(fault, fake_printer_factory, tmp_path, DEFAULT_LINES.get(fault, LINES), clean_time)
