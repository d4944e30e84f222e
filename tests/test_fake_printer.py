"""fake_printer over a real pty / TCP socket, driven by pyserial as a host would."""

from __future__ import annotations

import json
import re
import time

import pytest
import serial

from fake_printer import FakePrinter, checksum

TEMP_RE = re.compile(r"T:(-?\d+\.\d+) /(-?\d+\.\d+) B:(-?\d+\.\d+) /(-?\d+\.\d+) @:\d+ B@:\d+")


class Host:
    """A minimal host: numbered lines with checksums, read until `ok`."""

    def __init__(self, url: str, timeout_s: float = 2.0, wait_start: bool = True):
        self.port = serial.serial_for_url(url, 115200, timeout=timeout_s)
        self.banner = self.read_until(lambda line: line.startswith("echo:  M204")) if wait_start else []

    def close(self):
        self.port.close()

    def readline(self) -> str | None:
        raw = self.port.readline()
        return raw.decode("latin-1").rstrip("\n") if raw else None

    def read_until(self, done, timeout_s: float = 5.0) -> list[str]:
        lines, deadline = [], time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.readline()
            if line is None:
                continue
            lines.append(line)
            if done(line):
                return lines
        raise AssertionError(f"timed out; got {lines!r}")

    def write(self, data: bytes):
        self.port.write(data)
        self.port.flush()

    def send(self, cmd: str, n: int | None = None) -> None:
        self.write(numbered(cmd, n) if n is not None else cmd.encode() + b"\n")

    def ask(self, cmd: str, n: int | None = None, timeout_s: float = 5.0) -> list[str]:
        self.send(cmd, n)
        return self.read_until(lambda line: line.startswith("ok"), timeout_s)

    def quiet_for(self, seconds: float) -> list[str]:
        """Everything received in the next `seconds` (for 'no answer' checks)."""
        lines, deadline = [], time.monotonic() + seconds
        old = self.port.timeout
        self.port.timeout = 0.05
        while time.monotonic() < deadline:
            line = self.readline()
            if line is not None:
                lines.append(line)
        self.port.timeout = old
        return lines

    def stream(self, cmds: list[str], first_n: int = 1, ok_timeout_s: float = 1.0) -> dict:
        """Send numbered lines one at a time, honouring Resend; returns what was seen."""
        seen = {"resends": [], "errors": [], "busy": 0, "oks": 0, "timeouts": 0}
        self.port.timeout = min(self.port.timeout, ok_timeout_s / 3)
        i = 0
        while i < len(cmds):
            self.send(cmds[i], first_n + i)
            deadline = time.monotonic() + ok_timeout_s
            resend = None
            while time.monotonic() < deadline:
                line = self.readline()
                if line is None:
                    continue
                if line.startswith("Error:"):
                    seen["errors"].append(line)
                elif line.startswith("Resend:"):
                    resend = int(line.split(":")[1])
                    seen["resends"].append(resend)
                elif "busy:" in line:
                    seen["busy"] += 1
                elif line.startswith("ok"):
                    seen["oks"] += 1
                    break
            else:
                seen["timeouts"] += 1
            i = resend - first_n if resend is not None else i + 1
        return seen


def numbered(cmd: str, n: int) -> bytes:
    body = f"N{n} {cmd}"
    return f"{body}*{checksum(body.encode())}\n".encode()


# CLI option names -> PrinterConfig fields, for printers started in-process.
_CONFIG_NAMES = {"heat_rate": "heat_rate_c_per_s", "build_volume": "build_volume_mm",
                 "accel": "accel_mm_s2", "extrude_min_temp": "extrude_min_c"}


class InProcessPrinter:
    """The same face as the fixture's process (port, stats(), log(), running(), stop()), but a
    thread in this process: a real pty or socket all the same, without a Python start-up per test."""

    def __init__(self, tmp_path, index: int, options: dict):
        options = dict(options)
        tcp = options.pop("tcp", False)
        if options.pop("no_banner_on_connect", False):
            options["banner_on_connect"] = False
        self.log_path = tmp_path / f"in_process_{index}.log.jsonl"
        config = {_CONFIG_NAMES.get(k, k): v for k, v in options.items()}
        self.printer = FakePrinter(log_path=str(self.log_path), **config)
        self.port = self.printer.start_tcp(0) if tcp else self.printer.start_pty()

    def stats(self) -> dict:
        return self.printer.stats

    def log(self) -> list[dict]:
        return [json.loads(line) for line in self.log_path.read_text().splitlines() if line]

    def running(self) -> bool:
        return not self.printer.finished.is_set()

    def stop(self) -> None:
        self.printer.stop()


@pytest.fixture
def host_for(fake_printer_factory, tmp_path):
    """A printer and a connected host; `process=True` runs `python -m fake_printer` instead."""
    hosts, printers = [], []

    def start(wait_start: bool = True, process: bool = False, **options):
        if process:
            printer = fake_printer_factory(**options)
        else:
            printer = InProcessPrinter(tmp_path, len(printers), options)
            printers.append(printer)
        host = Host(printer.port, wait_start=wait_start)
        hosts.append(host)
        return printer, host

    yield start
    for host in hosts:
        host.close()
    for printer in printers:
        printer.stop()


# ---- handshake and identity ------------------------------------------------------------------
@pytest.mark.parametrize("tcp", [False, True], ids=["pty", "tcp"])
def test_banner_on_connect_then_numbered_lines(host_for, tcp):
    printer, host = host_for(tcp=tcp, advanced_ok=True, process=True)
    assert host.banner[0] == "start"
    assert any(line.startswith("echo:Marlin 2.") for line in host.banner)
    assert host.ask("M110 N0", 0)[-1] == "ok N0 P15 B3"
    assert host.ask("G1 X1 Y2 F3000", 1)[-1] == "ok N1 P15 B3"
    assert host.ask("M400")[-1] == "ok P15 B3"  # unnumbered lines carry no N
    assert [e["n"] for e in printer.log()] == [0, 1, None]
    assert printer.stats()["executed"] == 3


def test_m115_reports_firmware_and_capabilities(host_for):
    _printer, host = host_for(advanced_ok=True)
    lines = host.ask("M115", 1)
    assert lines[0].startswith("FIRMWARE_NAME:Marlin 2.")
    caps = dict(line[4:].rsplit(":", 1) for line in lines if line.startswith("Cap:"))
    assert caps["ADVANCED_OK"] == "1"
    assert caps["AUTOREPORT_TEMP"] == "1"
    assert caps["EMERGENCY_PARSER"] == "1"
    assert lines[-1].startswith("ok")


def test_reconnect_reboots_and_forgets_line_number(fake_printer_factory):
    printer = fake_printer_factory()
    host = Host(printer.port)
    host.ask("G1 X5", 1)
    host.close()
    host = Host(printer.port)
    assert host.banner[0] == "start"
    # The reboot forgot line 1, so line 2 is out of sequence.
    assert host.ask("G1 X6", 2)[0] == "Error:Line Number is not Last Line Number+1, Last Line: 0"
    host.close()
    assert printer.stats()["connections"] == 2


def test_no_banner_on_connect_keeps_state(fake_printer_factory):
    printer = fake_printer_factory(no_banner_on_connect=True)
    host = Host(printer.port, wait_start=False)
    assert host.ask("M110 N0")[-1] == "ok"
    assert host.quiet_for(0.1) == []
    host.close()


# ---- line numbers and checksums --------------------------------------------------------------
def test_checksum_error_asks_for_resend_of_that_line(host_for):
    printer, host = host_for()
    host.ask("G1 X1", 1)
    body = b"N2 G1 X2"
    host.write(body + b"*" + str(checksum(body) ^ 0x55).encode() + b"\n")
    reply = host.read_until(lambda line: line == "ok")
    assert reply == ["Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"]
    host.ask("G1 X2", 2)
    assert [(e["n"], e["pos"]["x"]) for e in printer.log()] == [(1, 1.0), (2, 2.0)]
    stats = printer.stats()
    assert (stats["checksum_errors"], stats["resends_requested"]) == (1, 1)


def test_wrong_line_number(host_for):
    _printer, host = host_for()
    host.ask("G1 X1", 1)
    assert host.ask("G1 X3", 3) == [
        "Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok"]


def test_missing_checksum_on_numbered_line(host_for):
    _printer, host = host_for()
    host.ask("G1 X1", 1)
    host.write(b"N2 G1 X2\n")
    assert host.read_until(lambda line: line == "ok") == [
        "Error:No Checksum with line number, Last Line: 1", "Resend: 2", "ok"]


def test_m110_sets_line_number(host_for):
    printer, host = host_for()
    host.ask("M110 N100", 7)  # a numbered M110 is accepted whatever its own number
    assert host.ask("G1 X1", 101) == ["ok"]
    host.ask("M110 N5")  # unnumbered form, executed from the queue
    assert host.ask("G1 X2", 6) == ["ok"]
    assert [e["n"] for e in printer.log()] == [100, 101, None, 6]


def test_duplicate_line_is_dropped_silently(host_for):
    # Marlin 2.1: a resend already in flight arrives twice; the copy gets no answer at all.
    printer, host = host_for()
    host.ask("G1 X1", 1)
    host.send("G1 X1", 1)
    assert host.quiet_for(0.3) == []
    assert host.ask("G1 X2", 2) == ["ok"]
    assert printer.stats()["duplicates_ignored"] == 1
    assert [e["n"] for e in printer.log()] == [1, 2]


def test_unnumbered_and_unknown_commands(host_for):
    _printer, host = host_for()
    assert host.ask("X123") == ['echo:Unknown command: "X123"', "ok"]
    assert host.ask("M117 hello; a comment")[-1] == "ok"
    for cmd in ("M106 S255", "M107", "M84", "M82", "M83", "M204 S800", "M73 P50"):
        assert host.ask(cmd) == ["ok"], cmd


# ---- buffers and timing ----------------------------------------------------------------------
def test_overfilled_rx_buffer_loses_bytes(host_for):
    # 0.2 s moves (0.05 s real) in a 3-move planner: the 4th move blocks the queue, reading
    # stops, and a host that does not wait for its oks overruns the 128-byte RX buffer.
    printer, host = host_for(time_scale=0.25, planner=4)
    lines = [numbered(f"G1 X{10 * (i % 2)} Y{i} F6000", i + 1) for i in range(40)]
    seen = []
    for burst in range(4):  # later bursts land on half-read lines: garbage, then errors
        host.write(b"".join(lines[burst * 10 : burst * 10 + 10]))
        seen += host.quiet_for(0.3)
    seen += host.quiet_for(0.5)
    stats = printer.stats()
    assert stats["rx_overruns"] > 0
    assert stats["checksum_errors"] + stats["line_number_errors"] > 0
    assert any(line.startswith("Error:") for line in seen)
    assert any(line.startswith("Resend:") for line in seen)
    assert stats["rx_bytes"] == sum(map(len, lines))


def test_baud_rate_limits_throughput(host_for):
    # 40 lines x 24 bytes at 38400 baud (3840 B/s) cannot take less than 0.25 s, even ok-paced.
    _printer, host = host_for(baud=38400)
    cmd = "M117 hello world 123456"
    start = time.monotonic()
    for _ in range(40):
        host.ask(cmd)
    elapsed_s = time.monotonic() - start
    assert elapsed_s >= 40 * (len(cmd) + 1) * 10 / 38400


def test_move_takes_trapezoid_time_scaled(host_for):
    # 100 mm at 100 mm/s, 1000 mm/s^2: 1.0 + 0.1 s simulated; at time scale 0.3 -> 0.33 s real.
    printer, host = host_for(time_scale=0.3)
    start = time.monotonic()
    host.write(b"M400\nG1 X100 F6000\nM400\n")  # one burst: all three arrive together
    host.read_until(lambda line: line == "ok")
    host.read_until(lambda line: line == "ok")
    host.read_until(lambda line: line == "ok")
    elapsed_s = time.monotonic() - start
    assert 0.3 <= elapsed_s <= 0.9
    before, move, drained = printer.log()
    # Log times are simulated seconds at which the machine has done the command.
    assert move["t"] - before["t"] == pytest.approx(1.1, abs=1e-6)
    assert drained["t"] >= move["t"]


def test_planner_full_withholds_ok_and_advanced_ok_counts(host_for):
    _printer, host = host_for(time_scale=1.0, planner=4, bufsize=4, advanced_ok=True)
    replies = [host.ask(f"G1 X{10 * (i + 1)} F600", i + 1)[-1] for i in range(3)]
    assert replies == ["ok N1 P2 B3", "ok N2 P1 B3", "ok N3 P0 B3"]
    start = time.monotonic()
    # The 4th move waits for the first 1.01 s move to finish, not for the planner to drain.
    assert host.ask("G1 X40 F600", 4)[-1] == "ok N4 P0 B3"
    assert 0.8 <= time.monotonic() - start <= 1.6


def test_planner_underruns_counted_but_not_after_drain(host_for):
    printer, host = host_for(time_scale=0.2)
    for x in (10, 20, 30):  # 0.2 s moves (0.04 s real) with 0.3 s pauses: the planner runs dry
        host.ask(f"G1 X{x} F3000")
        time.sleep(0.3)
    host.ask("M400")
    time.sleep(0.3)
    host.ask("G1 X0")
    assert printer.stats()["planner_underruns"] == 2


# ---- temperatures, position, halt ------------------------------------------------------------
def test_m105_and_heating_targets(host_for):
    _printer, host = host_for()
    reply = host.ask("M105")
    assert len(reply) == 1 and reply[0].startswith("ok T:")
    assert [float(v) for v in TEMP_RE.search(reply[0]).groups()] == [25.0, 0.0, 25.0, 0.0]
    host.ask("M104 S210")
    host.ask("M140 S60")
    host.ask("M109 S210")
    host.ask("M190 S60")  # instant heating at time scale 0
    temps = [float(v) for v in TEMP_RE.search(host.ask("M105")[0]).groups()]
    assert temps[1::2] == [210.0, 60.0]
    assert abs(temps[0] - 210) <= 1.0 and abs(temps[2] - 60) <= 1.0


def test_m109_blocks_with_busy_and_temperature_reports(host_for):
    printer, host = host_for(heat_rate=45)
    host.ask("M155 S1")
    start = time.monotonic()
    lines = host.ask("M109 S160", timeout_s=10)
    elapsed_s = time.monotonic() - start
    assert 2.5 <= elapsed_s <= 6.0  # 135 C at 45 C/s plus the approach
    assert "echo:busy: processing" in lines
    waits = [line for line in lines if line.endswith(("W:?", "W:0"))]
    assert len(waits) >= 2 and all(line.startswith(" T:") for line in waits)
    autoreports = [line for line in lines if line.startswith(" T:") and " W:" not in line]
    assert autoreports, lines
    assert float(TEMP_RE.search(host.ask("M105")[0]).group(1)) >= 159.0
    host.ask("M155 S0")
    assert printer.stats()["busy_sent"] >= 1


def test_m114_tracks_position(host_for):
    printer, host = host_for()
    for cmd in ("G28", "G1 X10 Y20 Z0.3 F3000", "G91", "G1 X5 E1.5", "G90", "M83", "G1 E2",
                "G92 X0 E0", "G1 X1"):
        host.ask(cmd)
    lines = host.ask("M114")
    assert lines == ["X:1.00 Y:20.00 Z:0.30 E:0.00 Count X:1280 Y:1600 Z:120", "ok"]
    positions = [(e["cmd"], e["pos"]) for e in printer.log()]
    assert positions[3] == ("G1 X5 E1.5", {"x": 15.0, "y": 20.0, "z": 0.3, "e": 1.5})
    assert positions[6] == ("G1 E2", {"x": 15.0, "y": 20.0, "z": 0.3, "e": 3.5})


def test_build_volume_and_extents_in_stats(host_for):
    printer, host = host_for(build_volume=(100, 120, 50))
    host.ask("G28")
    host.ask("G1 X150 Y60 Z0.2")
    assert host.ask("M114")[0].startswith("X:100.00 Y:60.00 Z:0.20")
    stats = printer.stats()
    assert stats["soft_endstop_clamps"] == 1
    assert stats["extents_mm"]["x"] == [0.0, 100.0]


def test_m112_halts_even_with_the_queue_full(host_for):
    printer, host = host_for(time_scale=1.0, planner=2)
    host.ask("G1 X100 F600")  # 10 s move fills the 1-move planner
    host.send("G1 X0")  # blocks: the queue stops reading
    start = time.monotonic()
    host.send("M112")
    assert host.readline() == "Error:Printer halted. kill() called!"
    assert time.monotonic() - start < 0.5
    host.send("M105")
    assert host.quiet_for(0.3) == []
    assert printer.stats()["halted"] is True


# ---- fault injection -------------------------------------------------------------------------
def test_corrupted_lines_are_detected_and_resent(host_for):
    printer, host = host_for(corrupt_rate=0.3, seed=3)
    cmds = [f"G1 X{i} Y{2 * i}" for i in range(1, 31)]
    seen = host.stream(cmds)
    stats = printer.stats()
    assert stats["corrupted_lines"] > 0
    assert stats["checksum_errors"] == stats["corrupted_lines"] == len(seen["resends"])
    log = printer.log()
    assert [e["n"] for e in log] == list(range(1, 31))  # every line ran once, in order
    assert log[-1]["pos"] == {"x": 30.0, "y": 60.0, "z": 0.0, "e": 0.0}


def test_dropped_oks_are_deterministic_for_a_seed(fake_printer_factory):
    def run():
        printer = fake_printer_factory(drop_ok_rate=0.3, seed=11)
        host = Host(printer.port)
        seen = host.stream([f"G1 X{i}" for i in range(1, 17)], ok_timeout_s=0.3)
        host.close()
        return printer.stats(), seen, [e["n"] for e in printer.log()]

    (stats_a, seen_a, log_a), (stats_b, seen_b, log_b) = run(), run()
    assert stats_a["oks_dropped"] > 0
    assert seen_a["timeouts"] == stats_a["oks_dropped"] == stats_b["oks_dropped"] == seen_b["timeouts"]
    assert seen_a["oks"] == 16 - stats_a["oks_dropped"]
    assert log_a == log_b == list(range(1, 17))


def test_random_busy(host_for):
    printer, host = host_for(busy_rate=0.5, seed=2)
    seen = host.stream([f"G1 X{i}" for i in range(1, 21)])
    assert 0 < seen["busy"] == printer.stats()["busy_sent"] < 20


def test_reset_at_line(host_for):
    printer, host = host_for(reset_at_line=3)
    host.ask("G1 X1", 1)
    host.ask("G1 X2", 2)
    host.send("G1 X3", 3)
    banner = host.read_until(lambda line: line.startswith("echo:  M204"))
    assert banner[0] == "start"
    assert host.ask("G1 X3", 3)[0].startswith("Error:Line Number is not Last Line Number+1, Last Line: 0")
    host.ask("M114")
    assert [e["n"] for e in printer.log()] == [1, 2, None]
    assert printer.log()[-1]["pos"]["x"] == 0.0  # the reset forgot the position
    assert printer.stats()["resets"] == 1


def test_disconnect_at_line_pty(host_for):
    printer, host = host_for(disconnect_at_line=3, process=True)
    host.ask("G1 X1", 1)
    host.ask("G1 X2", 2)
    host.send("G1 X3", 3)
    with pytest.raises(serial.SerialException):
        for _ in range(20):
            host.port.read(1)
    printer.proc.wait(5)  # the pty is gone, and so is the printer process
    assert printer.stats()["disconnects"] == 1
    assert [e["n"] for e in printer.log()] == [1, 2]


def test_disconnect_at_line_tcp_accepts_reconnect(host_for):
    printer, host = host_for(tcp=True, disconnect_at_line=2)
    host.ask("G1 X1", 1)
    host.send("G1 X2", 2)
    with pytest.raises(serial.SerialException, match="disconnected"):
        host.port.read(100)  # EOF: the server closed the socket
    host.close()
    again = Host(printer.port)
    assert again.banner[0] == "start"
    assert again.ask("G1 X5", 1) == ["ok"]
    again.close()
    assert printer.stats()["connections"] == 2


def test_hang_at_line(host_for):
    printer, host = host_for(hang_at_line=2)
    host.ask("G1 X1", 1)
    host.send("G1 X2", 2)
    host.send("M105")
    assert host.quiet_for(0.4) == []
    assert printer.running()
    assert printer.stats()["hung"] is True
    assert [e["n"] for e in printer.log()] == [1]


# ---- process behaviour -----------------------------------------------------------------------
def test_sigterm_exits_cleanly_and_writes_stats(fake_printer_factory):
    printer = fake_printer_factory(tcp=True)
    host = Host(printer.port)
    host.ask("G1 X1")
    assert printer.stop() == 0
    stats = printer.stats()
    assert stats["executed"] == 1 and stats["state"] == "running"
    assert printer.log()[0]["cmd"] == "G1 X1"
    host.close()


def test_in_process_api_over_tcp(tmp_path):
    printer = FakePrinter(log_path=str(tmp_path / "log.jsonl"), stats_path=str(tmp_path / "stats.json"))
    url = printer.start_tcp(0)
    try:
        host = Host(url)
        assert host.ask("G1 X7 Y3") == ["ok"]
        assert printer.stats["position"] == {"x": 7.0, "y": 3.0, "z": 0.0, "e": 0.0}
        host.close()
    finally:
        printer.stop()
    assert printer.finished.is_set()
    assert '"cmd": "G1 X7 Y3"' in (tmp_path / "log.jsonl").read_text()


def test_cli_refuses_bad_options():
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "fake_printer", "--pty", "--corrupt-rate", "2"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "corrupt_rate must be within 0..1" in result.stderr and "Traceback" not in result.stderr


# ---- issue 12: firmware stricter or looser than Marlin, a slow reader, garbled oks -----------
def test_lenient_checksum_runs_a_numbered_line_without_one(host_for):
    printer, host = host_for(lenient_checksum=True)
    host.ask("M110 N0", 0)
    assert host.ask("N1 G1 X5 Y5")[-1] == "ok"              # Marlin would refuse it
    assert printer.stats()["lenient_lines"] == 1 and printer.log()[-1]["n"] == 1


def test_require_checksum_refuses_an_unnumbered_line(host_for):
    printer, host = host_for(require_checksum=True)
    answer = host.ask("M105")
    assert answer[0].startswith("Error:Line Number and Checksum required, Last Line: 0")
    assert answer[1:] == ["Resend: 1", "ok"]
    assert host.ask("M105", 1)[-1].startswith("ok T:")     # numbered and checksummed: taken


def test_slow_rx_lets_a_careless_host_overrun_the_buffer(host_for):
    printer, host = host_for(rx_buffer=64, slow_rx_ms=200)
    host.ask("M110 N0", 0)
    host.write(b"".join(numbered(f"G1 X{i} Y{i}", i + 1) for i in range(8)))   # ~150 bytes at once
    host.quiet_for(0.6)
    stats = printer.stats()
    assert stats["rx_overruns"] > 0 and stats["max_rx_used"] == 63


def test_corrupt_ok_rate_garbles_oks_and_broken_resend_drops_the_refusals_ok(host_for):
    printer, host = host_for(corrupt_ok_rate=1.0, broken_resend=True, seed=2)
    replies = host.quiet_for(0.3) + [host.send("M110 N0", 0)] + host.quiet_for(0.3)
    assert not any(line == "ok" for line in replies if line)
    host.send("G1 X1", 5)                                    # out of sequence: refused
    refusal = host.quiet_for(0.3)
    assert refusal[-1] == "Resend: 1" and not any(line and line.startswith(("ok", "oo", "kk")) for line in refusal)
    assert printer.stats()["oks_corrupted"] >= 1


def test_the_log_line_is_what_json_dumps_writes():
    import json
    import random

    from fake_printer.server import _log_line

    rnd = random.Random(5)
    for _ in range(5000):
        entry = {"n": rnd.choice([None, rnd.randint(0, 10 ** 7)]),
                 "cmd": rnd.choice(["G1 X1.5 Y2", 'M117 "quoted" \\ back', "M118 é ünïcode", "", "T0"]),
                 "pos": {a: rnd.choice([round(rnd.uniform(-1e4, 1e4), 5), 0.0, -0.0, 1e-7, 1e22, 123456789.12345])
                         for a in "xyze"},
                 "t": round(rnd.uniform(0, 1e6), 6)}
        assert _log_line(entry) == json.dumps(entry) + "\n"
    odd = {"n": 1, "cmd": "G1", "pos": {"x": float("nan"), "y": 0.0, "z": 0.0, "e": 0.0}, "t": 1}
    assert _log_line(odd) == json.dumps(odd) + "\n"
