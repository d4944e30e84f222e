"""Streaming benchmarks (``pytest -m bench tests/bench/test_bench_stream.py -s``).

- throughput at an emulated 250000 baud with instant moves, as a fraction of the link's byte
  limit, next to ping-pong (one line in flight) measured in the same run;
- issue 12's fault matrix with 10,000-line jobs (tests/test_printer_faults.py runs it with fewer
  lines by default): every line once, in order; lost / garbled oks within 1.5 x clean + 3 s;
- the ETA on the demo's simulated printer (its default time scale: bound by the serial
  exchange) within 20 % of the real remaining time after the first 10 %;
- planner starvation: 5,000 short moves in real time -- the planner never runs dry;
- memory: peak RSS streaming 2,000,000 lines vs 20,000 lines, each in its own process.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_printer_eta import demo_like_job, eta_errors, report  # noqa: E402
from test_printer_faults import FAULTS, run_case  # noqa: E402
from test_printer_job import file_commands, numbered, write_gcode, write_profile  # noqa: E402

from fourdmesh.printer.events import JobState  # noqa: E402
from fourdmesh.printer.job import JobManager  # noqa: E402
from fourdmesh.printer.handshake import connect  # noqa: E402
from fourdmesh.profile import load_profile  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
BAUD = 250000


def _stream(printer, profile, gcode, *, ping_pong: bool) -> dict:
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, gcode, ping_pong=ping_pong)
    start_bytes = link.bytes_written
    t0 = time.perf_counter()
    state = job.run()
    elapsed_s = time.perf_counter() - t0
    sent = link.bytes_written - start_bytes
    link.close()
    assert state == JobState.DONE
    limit_s = sent * 10 / BAUD  # 10 bits a byte on the wire
    lines = len(file_commands(gcode))
    return {"lines": lines, "bytes": sent, "elapsed_s": elapsed_s, "lines_per_s": lines / elapsed_s,
            "link_limit_lines_per_s": lines / limit_s, "fraction_of_link": limit_s / elapsed_s}


@pytest.mark.bench
def test_bench_stream_throughput_vs_ping_pong(fake_printer_factory, tmp_path):
    profile = load_profile(write_profile(tmp_path, ok_timeout_s=2))
    windowed_gcode = write_gcode(tmp_path / "window.gcode", 8000)
    pingpong_gcode = write_gcode(tmp_path / "pingpong.gcode", 2000)
    p1 = fake_printer_factory(baud=BAUD)
    windowed = _stream(p1, profile, windowed_gcode, ping_pong=False)
    p2 = fake_printer_factory(baud=BAUD)
    pingpong = _stream(p2, profile, pingpong_gcode, ping_pong=True)
    for name, r in (("window", windowed), ("ping-pong", pingpong)):
        print(f"\nthroughput {name:9s}: {r['lines']} lines {r['bytes']} bytes in {r['elapsed_s']:.2f} s = "
              f"{r['lines_per_s']:.0f} lines/s; link limit {r['link_limit_lines_per_s']:.0f} lines/s; "
              f"fraction of link {r['fraction_of_link']:.3f}")
    speedup = windowed["lines_per_s"] / pingpong["lines_per_s"]
    print(f"window / ping-pong speed-up: {speedup:.2f}x (same link, same run)")
    assert p1.stats()["rx_overruns"] == 0 and p2.stats()["rx_overruns"] == 0
    assert numbered(p1.log()) == file_commands(windowed_gcode)
    assert windowed["fraction_of_link"] >= 0.95, "goal: >= 0.95 of the link's byte limit"
    # Issue 12's 1.5 x assumed a slow ping-pong; once a ping-pong host reaches more than 0.95 / 1.5 of the
    # link (0.70 since the per-line work fell), 1.5 x would be beyond the link itself.
    assert speedup >= 1.5 or pingpong["fraction_of_link"] * 1.5 > 0.95, "goal: >= 1.5 x a ping-pong host"


@pytest.mark.bench
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("fault", list(FAULTS))
def test_bench_fault_matrix_ten_thousand_lines(fault, fake_printer_factory, tmp_path):
    run_case(fault, fake_printer_factory, tmp_path, 10_000, _CLEAN)


_CLEAN: dict = {}


@pytest.mark.bench
@pytest.mark.timeout(900)
def test_bench_demo_eta_at_the_demos_time_scale(tmp_path):
    from fourdmesh import demo

    # About a minute of printing, as the demo's (2-3 min); the last 5 s are under the screen's
    # one-second resolution.
    gcode = demo_like_job(tmp_path / "demo.gcode", layers=120, per_layer=600)
    seen, checked, took = eta_errors(tmp_path, gcode, demo.DEFAULT_TIME_SCALE, min_left_s=5.0)
    worst = report(f"the demo's simulated printer (time scale {demo.DEFAULT_TIME_SCALE:g}, link-bound)",
                   checked, took)
    assert worst <= 0.20


def _short_moves(path: Path, moves: int, seed: int = 3) -> Path:
    rnd = random.Random(seed)
    x, y = 100.0, 100.0
    out = ["G28", "G90", "M83", "G1 Z0.2 F600", "G1 X100 Y100 F5000"]
    for _ in range(moves):
        length_mm = rnd.uniform(1.0, 2.0)
        angle = rnd.uniform(0, 6.283)
        import math

        x = min(200.0, max(20.0, x + length_mm * math.cos(angle)))
        y = min(200.0, max(20.0, y + length_mm * math.sin(angle)))
        out.append(f"G1 X{x:.3f} Y{y:.3f} E0.05 F5000")
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.mark.bench
@pytest.mark.timeout(900)
def test_bench_stream_no_planner_starvation(fake_printer_factory, tmp_path):
    profile = load_profile(write_profile(tmp_path, ok_timeout_s=5))
    gcode = _short_moves(tmp_path / "short.gcode", 5000)
    # accel high enough that 1-2 mm at 5000 mm/min take ~L/v: about 90 s for the job
    printer = fake_printer_factory(baud=BAUD, time_scale=1, accel=100000)
    link, info = connect(printer.port, profile)
    job = JobManager(link, info, profile, gcode)
    t0 = time.perf_counter()
    assert job.run() == JobState.DONE
    elapsed_s = time.perf_counter() - t0
    link.close()
    stats = printer.stats()
    print(f"\nstarvation: 5000 moves in {elapsed_s:.1f} s (simulated {stats['sim_time_s']:.1f} s), "
          f"planner underruns {stats['planner_underruns']}, rx overruns {stats['rx_overruns']}, "
          f"max rx used {stats['max_rx_used']} B")
    assert numbered(printer.log()) == file_commands(gcode)
    assert stats["planner_underruns"] == 0 and stats["rx_overruns"] == 0


_RSS_SCRIPT = textwrap.dedent("""
    import json, resource, sys
    from fourdmesh.printer.events import JobState
    from fourdmesh.printer.job import JobManager
    from fourdmesh.printer.resume import count_job
    from fourdmesh.printer.journal import new_journal
    from fourdmesh.printer.handshake import connect
    from fourdmesh.profile import load_profile
    gcode, profile_path, journal = sys.argv[1:4]
    profile = load_profile(profile_path)
    total, layers = count_job(gcode)
    link, info = connect("fake", profile, fake_args=["--baud", "0", "--rx-buffer", "4096", "--bufsize", "64"])
    job = JobManager(link, info, profile, gcode, journal=new_journal(gcode, path=journal),
                     lines_total=total, layers_total=layers)
    state = job.run()
    link.close()
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec() from the forking parent.
    hwm_kb = int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1])
    print(json.dumps({"state": state.value, "lines": total, "acked": job.status.lines_acked,
                      "maxrss_kb": hwm_kb,
                      "cpu_s": resource.getrusage(resource.RUSAGE_SELF).ru_utime,
                      "fake_cpu_s": resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime}))
""")


def _peak_rss(tmp_path: Path, gcode: Path, profile: Path) -> dict:
    script = tmp_path / "rss_job.py"
    script.write_text(_RSS_SCRIPT)
    out = subprocess.run([sys.executable, str(script), str(gcode), str(profile), str(gcode) + ".journal"],
                         capture_output=True, text=True, cwd=REPO, timeout=7200)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.bench
@pytest.mark.timeout(5400)
def test_bench_stream_memory_is_constant(tmp_path):
    # Big buffers on both ends only make it faster: memory must not depend on the file's length.
    profile = write_profile(tmp_path, ok_timeout_s=2, rx_buffer_bytes=4096, command_buffer=64)
    small = write_gcode(tmp_path / "small.gcode", 20_000, moves_per_layer=5000)
    big = write_gcode(tmp_path / "big.gcode", 2_000_000, moves_per_layer=5000)
    t0 = time.perf_counter()
    r_small = _peak_rss(tmp_path, small, profile)
    r_big = _peak_rss(tmp_path, big, profile)
    ratio = r_big["maxrss_kb"] / r_small["maxrss_kb"]
    print(f"\nmemory: {r_small['lines']} lines peak RSS {r_small['maxrss_kb'] / 1024:.1f} MiB; "
          f"{r_big['lines']} lines ({big.stat().st_size / 1e6:.0f} MB) peak RSS {r_big['maxrss_kb'] / 1024:.1f} MiB; "
          f"ratio {ratio:.3f} ({time.perf_counter() - t0:.0f} s)")
    assert r_small["state"] == r_big["state"] == "done"
    assert r_big["acked"] == r_big["lines"]
    assert ratio <= 1.1


# -- the whole demo ------------------------------------------------------------------------------


def _plain_loop_s(gcode: Path) -> tuple[int, int, float]:
    """The least a host does per line, in this process: read it, clean it, frame it."""
    from fourdmesh.printer import protocol
    from fourdmesh.printer.journal import read_job_lines

    t0 = time.perf_counter()
    lines = nbytes = 0
    for line in read_job_lines(gcode):
        nbytes += len(protocol.frame(line.index, line.text))
        lines += 1
    return lines, nbytes, time.perf_counter() - t0


def _raw_pty_s(nbytes: int) -> float:
    """``nbytes`` through a raw pty, written in 4 KiB writes and read by another thread."""
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    got = [0]

    def read() -> None:
        while got[0] < nbytes:
            got[0] += len(os.read(slave, 65536))

    reader = threading.Thread(target=read)
    block = b"G1 X123.456 Y78.901 E0.01234*77\n" * 128
    t0 = time.perf_counter()
    reader.start()
    left = nbytes
    while left > 0:
        left -= os.write(master, block[:min(left, len(block))])
    reader.join()
    took = time.perf_counter() - t0
    os.close(master)
    os.close(slave)
    return took


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def demo_eta_errors(events: list[dict], min_left_s: float = 5.0) -> list[tuple[float, float, float]]:
    """(fraction, ETA shown, real remaining) of the progress events after the first 10 %."""
    progress = [e for e in events if e.get("event") == "progress"]
    end = progress[-1]["elapsed_s"]
    return [(e["fraction"], e["eta_s"], end - e["elapsed_s"]) for e in progress
            if e["fraction"] >= 0.10 and end - e["elapsed_s"] >= min_left_s and e["eta_s"] is not None]


@pytest.mark.bench
@pytest.mark.timeout(1800)
def test_bench_the_whole_demo(tmp_path):
    """`fourdmesh demo` as a user runs it (a new process, the whole pattern, start to end); its
    wall time against a plain loop over the same lines and a raw pty in the same run; and the
    ETA its job screen shows against the real remaining time."""
    from fourdmesh import demo

    import resource

    load_before = _load()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "fourdmesh", "demo", "--no-tui", "--json", "--out",
                          str(tmp_path / "demo")], capture_output=True, text=True, cwd=tmp_path, timeout=1700)
    wall_s = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    load_after = _load()
    assert run.returncode == 0, run.stderr[-2000:]
    events = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    out = tmp_path / "demo"
    gcode = out / "pattern.gcode"
    # Every line once, in order, on the simulated printer.
    from fourdmesh.printer.journal import read_job_lines

    ran = [json.loads(line) for line in (out / "simulated-printer.log.jsonl").read_text().splitlines()]
    assert [e["cmd"] for e in ran if e["n"] is not None] == [line.text for line in read_job_lines(gcode)]
    states = [e["state"] for e in events if e.get("event") == "state"]
    assert states[-1] == "done"
    printing_s = next(e for e in reversed(events) if e.get("event") == "progress")["elapsed_s"]
    lines, nbytes, loop_s = _plain_loop_s(gcode)
    pty_s = _raw_pty_s(nbytes)
    print(f"\nthe whole demo: {wall_s:.1f} s from start to end (print {printing_s:.1f} s of it; "
          f"{lines} lines, {nbytes / 1e6:.1f} MB framed; time scale {demo.DEFAULT_TIME_SCALE:g}); "
          f"CPU {cpu_s:.0f} s (design, host and simulated printer); "
          f"load average {load_before} before, {load_after} after")
    print(f"  reference, same run: a plain read+clean+frame loop over the same lines {loop_s:.2f} s "
          f"({1e6 * loop_s / lines:.1f} us/line) -> the print is {printing_s / loop_s:.1f}x it; "
          f"those bytes through a raw pty {pty_s:.2f} s -> {printing_s / pty_s:.0f}x")
    checked = demo_eta_errors(events)
    assert len(checked) >= 50
    errors = [(abs(eta - real) / real, f, eta, real) for f, eta, real in checked]
    worst = max(errors)
    print(f"  ETA after the first 10 %: {len(checked)} samples; worst error {100 * worst[0]:.1f} % "
          f"(at {100 * worst[1]:.0f} %: shown {worst[2]:.1f} s, real {worst[3]:.1f} s); "
          f"median {100 * sorted(errors)[len(errors) // 2][0]:.1f} %")
    for i in range(0, len(checked), max(1, len(checked) // 8)):
        f, eta, real = checked[i]
        print(f"    at {100 * f:4.0f} %: ETA {eta:6.1f} s, real {real:6.1f} s")
    if os.environ.get("FOURDMESH_BENCH_EVENTS"):   # keep the events, to study the ETA offline
        Path(os.environ["FOURDMESH_BENCH_EVENTS"]).write_text(json.dumps(events))
    assert wall_s <= 90.0, "issue 14: the whole demo in 90 s"
    assert worst[0] <= 0.20, "issue 16: the ETA within 20 % after the first 10 %"
