"""The firmware model driven with explicit times: exact figures, no pty, no sleeping."""

from __future__ import annotations

import math

import pytest

from fake_printer import Firmware, PrinterConfig, checksum
from fake_printer.motion import move_time_s
from fake_printer.thermal import Heater
from fake_printer.wire import Wire


def numbered(cmd: str, n: int) -> bytes:
    body = f"N{n} {cmd}"
    return f"{body}*{checksum(body.encode())}\n".encode()


def firmware(**options) -> tuple[Firmware, list]:
    log = []
    fw = Firmware(PrinterConfig(banner_on_connect=False, **options), 0.0, log=log.append)
    return fw, log


def run(fw: Firmware, data: bytes, t: float, until: float | None = None) -> list[str]:
    fw.receive(data, t)
    fw.advance(t if until is None else until)
    return fw.take_output().decode().splitlines()


def test_checksum_is_xor_of_bytes_before_star():
    assert checksum(b"N1 M105") == ord("N") ^ ord("1") ^ ord(" ") ^ ord("M") ^ ord("1") ^ ord("0") ^ ord("5")


def test_move_time_trapezoid_and_triangle():
    assert move_time_s(100, 100, 1000) == pytest.approx(1.1)  # cruise 1.0 s + accel/decel 0.1 s
    assert move_time_s(1, 100, 1000) == pytest.approx(2 * math.sqrt(1 / 1000))  # never reaches 100
    assert move_time_s(0, 100, 1000) == 0


def test_wire_spaces_bytes_at_baud():
    wire = Wire(1000)  # 100 bytes/s
    wire.push(b"0123456789", 0.0)
    assert wire.next_time() == pytest.approx(0.01)
    data, _ = wire.take_until(0.0505, stop_at_eol=False)
    assert data == b"01234"
    wire.push(b"ab\n", 0.0)  # queued behind the first burst
    assert wire.next_eol_time() == pytest.approx(0.13)


def test_baud_delays_execution_until_the_line_has_arrived():
    fw, _ = firmware(baud=9600)
    line = numbered("G1 X10", 1)  # 960 bits per 96 bytes: 1.04 ms per byte
    assert run(fw, line, 0.0, until=(len(line) - 1) * 10 / 9600) == []
    fw.advance(len(line) * 10 / 9600 + 1e-6)
    assert fw.take_output() == b"ok\n"


def test_rx_buffer_holds_rx_buffer_minus_one_bytes_while_blocked():
    fw, _ = firmware(heat_rate_c_per_s=10.0)
    assert run(fw, b"M109 S100\n", 0.0) == []  # 75 C at 10 C/s: blocked for about 7.5 s
    run(fw, b"M117 " + b"x" * 195 + b"\n", 0.1)
    assert fw.stats.rx_overruns == 201 - 127
    lines = run(fw, b"", 0.2, until=20.0)
    # The kept 127 bytes form a line without its end; nothing runs until the next line end.
    assert lines[-1] == "ok" and fw.stats.executed == 1
    assert fw.line.startswith(b"M117 xxx")


def test_line_error_flushes_rx_buffer():
    fw, _ = firmware(heat_rate_c_per_s=10.0)
    run(fw, b"M109 S100\n", 0.0)
    run(fw, numbered("G1 X1", 2) + numbered("G1 X2", 3), 0.1)  # wrong number, waits in RX
    lines = run(fw, b"", 0.2, until=20.0)
    assert lines[-3:] == ["Error:Line Number is not Last Line Number+1, Last Line: 0", "Resend: 1", "ok"]
    assert fw.stats.rx_flushed_on_error > 0 and fw.stats.executed == 1


def test_long_line_is_truncated_like_marlin():
    fw, _ = firmware()
    # MAX_CMD_SIZE 96: the tail with the checksum is skipped, so the line has none.
    lines = run(fw, numbered("M117 " + "y" * 120, 1), 0.0)
    assert lines[0] == "Error:No Checksum with line number, Last Line: 0"


def test_comments_are_not_part_of_the_command():
    fw, log = firmware()
    assert run(fw, b"G1 X5 ; go right\n", 0.0) == ["ok"]
    assert log[0]["cmd"] == "G1 X5" and log[0]["pos"]["x"] == 5.0


def test_emergency_parser_acts_on_numbered_m112():
    fw, _ = firmware(time_scale=1.0, planner=2)
    run(fw, b"G1 X100 F600\nG1 X0\n", 0.0)  # the second move blocks the queue
    assert run(fw, numbered("M112", 3), 0.5) == ["Error:Printer halted. kill() called!"]
    assert run(fw, b"M105\n", 20.0) == []


def test_heater_reaches_window_when_it_says():
    heater = Heater(25.0, 5.0, 260.0)
    heater.set_target(200.0, 0.0)
    done_s = heater.reached_at(0.0, allow_cooling=False)
    assert abs(heater.temp_at(done_s) - 200.0) <= 1.0 + 1e-6
    assert abs(heater.temp_at(done_s - 0.1) - 200.0) > 1.0
    assert 175 / 5.0 < done_s < 175 / 5.0 + 3.0


def test_m109_r_waits_for_cooling_m109_s_does_not():
    fw, _ = firmware(heat_rate_c_per_s=10.0)
    run(fw, b"M104 S200\n", 0.0, until=100.0)
    assert run(fw, b"M109 S150\n", 100.0) == ["ok"]
    run(fw, b"M109 R100\n", 100.1)
    assert fw.block is not None and fw.block.kind == "heat"


def test_planner_underrun_needs_a_gap_between_moves():
    fw, _ = firmware(time_scale=1.0)
    for i, t in enumerate((0.0, 0.05, 5.0)):  # 0.2 s moves: the gap before the third is an underrun
        run(fw, f"G1 X{(i + 1) * 10} F6000\n".encode(), t)
    assert fw.planner.underruns == 1
    run(fw, b"M400\n", 5.1, until=6.0)
    run(fw, b"G1 X0\n", 9.0)  # after a deliberate drain: not an underrun
    assert fw.planner.underruns == 1


def test_faults_are_deterministic_for_a_seed():
    def replies(seed):
        fw, _ = firmware(corrupt_rate=0.5, drop_ok_rate=0.2, busy_rate=0.2, seed=seed)
        return [run(fw, numbered(f"G1 X{n}", n), float(n)) for n in range(1, 30)]

    assert replies(5) == replies(5)
    assert replies(5) != replies(6)


def test_reset_at_line_reboots():
    fw, log = firmware(reset_at_line=2)
    run(fw, numbered("G1 X1", 1), 0.0)
    assert run(fw, numbered("G1 X2", 2), 1.0) == []
    lines = run(fw, b"", 1.0, until=2.0)
    assert lines[0] == "start"
    assert fw.last_n == 0 and fw.motion.logical()["x"] == 0.0 and len(log) == 1


def test_log_times_add_up_motion_at_time_scale_zero():
    fw, log = firmware()
    run(fw, b"G1 X100 F6000\nM105\nG1 X0\nG4 P500\n", 0.0)
    assert [e["t"] for e in log] == pytest.approx([1.1, 1.1, 2.2, 2.7])
    assert [e["pos"]["x"] for e in log] == [100.0, 100.0, 0.0, 0.0]


def test_soft_endstops_clamp_homed_axes_and_extents_record_the_reach():
    fw, log = firmware(build_volume_mm=(200.0, 150.0, 100.0))
    run(fw, b"G1 X-5\n", 0.0)  # not homed yet: Marlin does not clamp
    run(fw, b"G28\nG1 X250 Y-3 Z20\n", 0.1)
    assert log[-1]["pos"] == {"x": 200.0, "y": 0.0, "z": 20.0, "e": 0.0}
    stats = fw.stats_dict()
    assert stats["soft_endstop_clamps"] == 2
    assert stats["extents_mm"] == {"x": [-5.0, 200.0], "y": [0.0, 0.0], "z": [0.0, 20.0]}


def test_cold_extrusion_prevented_keeps_e_position():
    fw, log = firmware(extrude_min_c=170.0)
    assert run(fw, b"G1 X10 E5\n", 0.0) == ["echo: cold extrusion prevented", "ok"]
    assert log[-1]["pos"]["e"] == 5.0 and log[-1]["pos"]["x"] == 10.0
    run(fw, b"M109 S200\n", 0.1)  # instant heating at time scale 0
    assert run(fw, b"G1 X20 E6\n", 0.2) == ["ok"]
    assert fw.stats.cold_extrusions_prevented == 1


def test_temperature_targets_are_capped_and_the_highest_is_reported():
    fw, _ = firmware(max_hotend_c=275.0)
    run(fw, b"M104 S300\nM140 S60\n", 0.0)
    assert fw.hotend.target_c == 260.0  # HEATER_0_MAXTEMP - HOTEND_OVERSHOOT
    stats = fw.stats_dict()
    assert (stats["temp_target_clamps"], stats["max_hotend_target_c"], stats["max_bed_target_c"]) == (1, 260.0, 60.0)


def test_m204_changes_acceleration_until_reset():
    fw, log = firmware()
    run(fw, b"M204 S100\nG1 X100 F6000\n", 0.0)  # 100 mm/s at 100 mm/s^2: 1 s + 1 s
    assert log[-1]["t"] == pytest.approx(2.0)
    fw.reboot(1.0)
    assert fw.motion.accel_mm_s2 == 1000.0


def _random_stream(rnd) -> bytes:
    """Host bytes of every kind the line reader tells apart: numbered and plain lines, comments,
    lines past Marlin's 96 bytes, bad checksums, wrong numbers, CR and CRLF ends, M108/M112/M410,
    blank lines, odd words -- and a line cut in two by the end of the stream."""
    out, n = [], 0
    for _ in range(400):
        kind = rnd.random()
        cmd = rnd.choice(["G1 X1.5 Y-2 E0.03 F2400", "G0 X10 Y10", "G1 X1e2 Y.5", "G1 x3 Y4", "M105",
                          "G4 P1", "M400", "G1 X" + "9" * 120, "M117 hi ;there", "G28", "M108", "M410",
                          "G1 X1.2.3 Y-", "T0", "M114", "G92 E0", "M83", "G1 E1 F100"])
        end = rnd.choice([b"\n", b"\r", b"\r\n", b"\n\n"])
        if kind < 0.6:
            n += 1
            body = f"N{n} {cmd}"
            cs = checksum(body.encode()) ^ (1 if rnd.random() < 0.05 else 0)
            line = f"{body}*{cs}".encode()
            if rnd.random() < 0.03:
                line = f"N{n + 5} {cmd}*0".encode()
        elif kind < 0.9:
            line = cmd.encode()
        else:
            line = (cmd + " ; a comment; with *12 and N3").encode()
        out.append(line + end)
    if rnd.random() < 0.5:
        out.append(b"N1 G1 X")                     # no line end yet
    return b"".join(out)


class _BytewiseFirmware(Firmware):
    """The line reader as it was, a byte at a time (the oracle of the fast path)."""

    def _arrive_run(self, data, t):
        for byte in data:
            self._arrive(byte, t)

    def _pump(self, t):
        while self.state == "running" and self.block is None:
            while self._rx_open and self.rx and len(self.queue) < self.cfg.bufsize and self.state == "running":
                byte = self.rx[0]
                del self.rx[0]
                self._assemble(byte, t)
                if self.block is not None:
                    return
            if not self.queue or self.state != "running":
                return
            self._run_head(t)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("options", [dict(), dict(rx_buffer=64, time_scale=0.001), dict(slow_rx_ms=2, bufsize=2),
                                     dict(lenient_checksum=True, reset_at_line=40), dict(require_checksum=True)])
def test_bytes_taken_a_line_at_a_time_do_what_byte_by_byte_does(seed, options):
    # The reader takes the bytes before a line end together; the firmware must say and do
    # exactly what it did taking them one by one, whatever the bytes and the chunks.
    import random

    rnd = random.Random(seed)
    data = _random_stream(rnd)
    cuts = sorted(rnd.sample(range(1, len(data)), 60))
    chunks = [data[a:b] for a, b in zip([0] + cuts, cuts + [len(data)])]
    results = []
    for cls in (Firmware, _BytewiseFirmware):
        log = []
        fw = cls(PrinterConfig(banner_on_connect=False, **options), 0.0, log=log.append)
        out, t = [], 0.0
        for k, chunk in enumerate(chunks):
            fw.receive(chunk, t)
            fw.advance(t)
            out += fw.take_output().decode().splitlines()
            t += 0.003 * (k % 3)
        fw.advance(t + 100.0)
        out += fw.take_output().decode().splitlines()
        results.append((out, log, fw.stats_dict(), bytes(fw.line), bytes(fw.rx)))
    fast, oracle = results
    assert oracle[2]["lines_received"] > 50 and oracle[1] and oracle[0]   # it read, ran and answered
    assert fast == oracle


def test_plain_words_read_what_the_regular_expression_reads():
    import random

    from fake_printer.commands import _plain_words, parse_words

    rnd = random.Random(7)
    pieces = ["X", "Y", "Z", "E", "F", "S", "x", "1", "-", "+", ".", "5", "0", "e", "*", ";", " ", "  "]
    fast_hits = 0
    for _ in range(20000):
        params = "".join(rnd.choice(pieces) for _ in range(rnd.randint(0, 14)))
        if rnd.random() < 0.5:
            params = " ".join(f"{rnd.choice('XYZEF')}{rnd.uniform(-500, 500):.{rnd.randint(0, 5)}f}"
                              for _ in range(rnd.randint(1, 4)))
        fast = _plain_words(params)
        if fast is not None:
            fast_hits += 1
            assert fast == parse_words(params), params
    assert fast_hits > 9000
