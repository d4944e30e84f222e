"""The simulated Marlin 2 firmware: RX buffer, line checking, command queue, event timeline.

Nothing here touches a file descriptor or the clock: the link layer pushes received bytes with
their real time (`receive`), asks when something will next happen (`next_wakeup`), advances the
firmware to a time (`advance`) and sends what it produced (`take_output`). That keeps every
behaviour testable without sleeping and keeps the event loop free of polling.

Marlin facts reproduced (Marlin 2.1 queue.cpp, gcode.cpp, temperature.cpp, emergency_parser.cpp;
the line rules and the emergency parser are in :mod:`fake_printer.lines`):
- lines are read from the RX buffer only between commands and only while the queue has room;
  a blocking command (planner full, M400, G28, M109...) stops reading, so the RX buffer fills
  and bytes that do not fit are lost;
- the line number is checked before the checksum; a line numbered last_N or last_N - 1 is a
  duplicate of a resend already in flight and is dropped without an answer; any line error
  empties the RX buffer and answers `Error:...`, `Resend: last_N + 1`, `ok`;
- M112, M108 and M410 act when their line end arrives, even if the bytes are then lost;
- `busy: processing` every keepalive interval while a command blocks.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass, field

from .commands import CommandsMixin
from .faults import FaultsMixin
from .lines import Command, LinesMixin
from .config import PrinterConfig
from .marlin_text import banner_lines
from .motion import Motion, Planner
from .thermal import Heater
from .wire import Wire

ERR_KILLED = "Printer halted. kill() called!"
BUSY = "echo:busy: processing"


@dataclass
class Block:
    """The command at the head of the queue is waiting; `until(t)` says till when (real s)."""

    kind: str  # "slot", "drain", "heat"
    started: float
    until: object  # callable(t) -> real time
    finish: object  # callable(t), runs when the wait is over
    next_keepalive: float = 0.0
    next_report: float = float("inf")
    heater: Heater | None = None


@dataclass
class Stats:
    connections: int = 0
    rx_bytes: int = 0
    rx_overruns: int = 0
    rx_discarded_booting: int = 0
    rx_flushed_on_error: int = 0
    max_rx_used: int = 0
    lines_received: int = 0
    checksum_errors: int = 0
    line_number_errors: int = 0
    missing_checksum_errors: int = 0
    duplicates_ignored: int = 0
    unnumbered_refused: int = 0
    forced_resends: int = 0
    missing_lineno_errors: int = 0
    oks_corrupted: int = 0
    lenient_lines: int = 0
    resends_requested: int = 0
    executed: int = 0
    moves: int = 0
    planner_underruns: int = 0
    oks_sent: int = 0
    oks_dropped: int = 0
    busy_sent: int = 0
    unknown_commands: int = 0
    cold_extrusions_prevented: int = 0
    temp_target_clamps: int = 0
    max_hotend_target_c: float = 0.0
    max_bed_target_c: float = 0.0
    corrupted_lines: int = 0
    resets: int = 0
    disconnects: int = 0
    # Writes to the host holding several replies (a real USB printer packs them alike), and those
    # in which a Resend follows oks of earlier lines: the host must read them as one batch.
    writes_of_several_replies: int = 0
    writes_with_oks_then_resend: int = 0
    hung: bool = False
    halted: bool = False
    last_line: int = 0
    sim_time_s: float = 0.0
    position: dict = field(default_factory=dict)


class Firmware(LinesMixin, CommandsMixin, FaultsMixin):
    def __init__(self, cfg: PrinterConfig, t0: float, log=None):
        cfg.validate()
        self.cfg = cfg
        self.log = log
        self.stats = Stats()
        self._rng = {k: random.Random(f"{cfg.seed}:{k}")
                     for k in ("corrupt", "ok", "busy", "garble", "resend", "lineno")}
        self._faults_done: set[str] = set()
        self.wire = Wire(cfg.baud)
        self.rx_capacity = cfg.rx_buffer - 1
        self._out: list[str] = []
        self.want_disconnect = False
        self.t0 = t0
        self.planner = Planner(cfg.planner, cfg.time_scale, t0)
        self.motion = Motion(cfg)
        # Targets are capped below MAXTEMP by HOTEND_OVERSHOOT (15) / BED_OVERSHOOT (10).
        self.hotend = Heater(cfg.ambient_c, cfg.heat_rate(), cfg.max_hotend_c - 15)
        self.bed = Heater(cfg.ambient_c, cfg.heat_rate() / 2, cfg.max_bed_c - 10)
        self.state = "running" if not cfg.banner_on_connect else "off"
        self._power_on(t0)

    # ---- lifecycle -------------------------------------------------------------------------
    def _power_on(self, t: float) -> None:
        """Forget everything a reset forgets."""
        self.rx = bytearray()
        self.line = bytearray()
        self._line_overflow = False
        self._in_comment = False
        self._ep_line = bytearray()
        self.queue: deque[Command] = deque()
        self.block: Block | None = None
        self.last_n = 0
        self._rx_open = self.cfg.slow_rx_ms <= 0
        self.next_rx_read = t
        self.autoreport_s = 0.0
        self.next_autoreport = float("inf")
        self.boot_at = float("inf")
        self.planner.clear(t)
        self.motion.reset()
        self.hotend.reset(t)
        self.bed.reset(t)
        if self.cfg.initial_state:
            self._restore(self.cfg.initial_state, t)

    def _restore(self, state: dict, t: float) -> None:
        self.last_n = int(state.get("last_line", 0))
        for axis in ("x", "y", "z", "e"):
            if axis in state:
                self.motion.native[axis] = float(state[axis])
        for key, heater in (("hotend_c", self.hotend), ("bed_c", self.bed)):
            if state.get(key):
                heater.set_target(float(state[key]), t)
                heater._temp0_c = heater.target_c   # it was already hot

    def connect(self, t: float) -> None:
        """A host opened the port: with banner_on_connect the board reboots (DTR reset)."""
        self.stats.connections += 1
        self.want_disconnect = False
        self.wire.clear()
        if self.cfg.banner_on_connect:
            self.reboot(t)
        elif self.state == "off":
            self.state = "running"

    def disconnect(self) -> None:
        self.wire.clear()
        if self.cfg.banner_on_connect and self.state in ("running", "booting"):
            self.state = "off"

    def reboot(self, t: float) -> None:
        self._power_on(t)
        self.state = "booting"
        self.boot_at = t + self.cfg.boot_delay_s

    def _boot_done(self, t: float) -> None:
        self.state = "running"
        self.boot_at = float("inf")
        self._out.extend(banner_lines(self.cfg))
        self._pump(t)

    # ---- link-facing API -------------------------------------------------------------------
    def receive(self, data: bytes, t: float) -> None:
        self.wire.push(data, t)

    def take_output(self) -> bytes:
        if not self._out:
            return b""
        if len(self._out) > 1:
            self.stats.writes_of_several_replies += 1
            first_resend = next((i for i, line in enumerate(self._out) if line.startswith("Resend")), 0)
            if any(line.startswith("ok") for line in self._out[:first_resend]):
                self.stats.writes_with_oks_then_resend += 1
        data = "".join(line + "\n" for line in self._out).encode("latin-1", "replace")
        self._out.clear()
        return data

    def next_wakeup(self, t: float) -> float:
        """Earliest real time at which the firmware may produce output or change state."""
        t_timed, _ = self._next_timed(t)
        return min(t_timed, self.wire.next_eol_time())

    def advance(self, t: float, max_lines: int | None = None) -> None:
        """Run to real time ``t``. ``max_lines``: stop after taking that many line ends (the
        rest waits on the wire with its arrival times, for the next call), so that the link
        can send the answers so far while the host still has lines to come."""
        lines = 0
        while not self.want_disconnect:
            t_timed, handler = self._next_timed(t)
            t_byte = self.wire.next_time()
            if t_byte <= t and t_byte < t_timed:
                if max_lines is not None and lines >= max_lines:
                    break
                data, t_last = self.wire.take_until(min(t, t_timed))
                if not data:
                    break  # rounding at a byte boundary: it is taken on the next call
                self._arrive_run(data, t_last)
                lines += data[-1] in (10, 13)
                continue
            if t_timed <= t:
                handler(t_timed)
                continue
            break
        self.stats.sim_time_s = round(self.planner.sim_now(t), 6)
        self.stats.position = self.motion.logical()
        self.stats.last_line = self.last_n

    def _next_timed(self, t: float):
        """(time, handler) of the next scheduled event, or (inf, None)."""
        if self.state in ("halted", "hung", "off"):
            return float("inf"), None
        if self.state == "booting":
            return self.boot_at, self._boot_done
        # The earliest, the first listed on a tie (this runs twice per line: no lists).
        best_t, best = float("inf"), None
        block = self.block
        if block is not None:
            best_t, best = block.until(t), self._unblock
            if block.next_keepalive < best_t:
                best_t, best = block.next_keepalive, self._keepalive
            if block.next_report < best_t:
                best_t, best = block.next_report, self._wait_report
        if self.autoreport_s > 0 and (best is None or self.next_autoreport < best_t):
            best_t, best = self.next_autoreport, self._autoreport
        if not self._rx_open and self.rx and (best is None or self.next_rx_read < best_t):
            best_t, best = self.next_rx_read, self._rx_tick
        return best_t, best

    # ---- bytes in --------------------------------------------------------------------------
    def _arrive_run(self, data: bytes, t: float) -> None:
        """Bytes that arrived together, with at most one line end, as their last byte.

        What `_arrive` does byte by byte, done for the bytes before the line end at once: none
        of them can end a line, so none changes where the next one goes (straight through,
        into the RX buffer, or lost)."""
        last = data[-1]
        body = data[:-1] if last in (10, 13) else data
        if body and not (self.queue and self.block is None):
            self.stats.rx_bytes += len(body)
            ep = self._ep_line
            if len(ep) < 24:
                ep += body[:24 - len(ep)]
            if self.state == "booting":
                self.stats.rx_discarded_booting += len(body)
            elif self.state != "running":
                pass
            elif self._rx_open and self.block is None and len(self.queue) < self.cfg.bufsize and not self.rx:
                self._assemble_run(body)
            else:
                rx = self.rx
                room = max(0, self.rx_capacity - len(rx))
                rx += body[:room]
                self.stats.rx_overruns += max(0, len(body) - room)
                self.stats.max_rx_used = max(self.stats.max_rx_used, len(rx))
        else:
            for byte in body:
                self._arrive(byte, t)
        if len(body) < len(data):
            self._arrive(last, t)

    def _arrive(self, byte: int, t: float) -> None:
        self.stats.rx_bytes += 1
        if self._emergency(byte, t):
            return
        if self.state == "booting":
            self.stats.rx_discarded_booting += 1
            return
        if self.state != "running":
            return
        if self._rx_open and self.block is None and len(self.queue) < self.cfg.bufsize and not self.rx:
            # The firmware is idle in its main loop: the byte goes straight through.
            self._assemble(byte, t)
            if self.queue:
                self._pump(t)
            return
        if len(self.rx) >= self.rx_capacity:
            self.stats.rx_overruns += 1
            return
        self.rx.append(byte)
        self.stats.max_rx_used = max(self.stats.max_rx_used, len(self.rx))

    def _kill(self) -> None:
        self._out.append("Error:" + ERR_KILLED)
        self.state = "halted"
        self.stats.halted = True
        self.block = None
        self.queue.clear()

    # ---- the main loop ---------------------------------------------------------------------
    def _pump(self, t: float) -> None:
        """Marlin's loop(): read lines while the queue has room, run the head, repeat."""
        while self.state == "running" and self.block is None:
            while self._rx_open and self.rx and len(self.queue) < self.cfg.bufsize and self.state == "running":
                # A line at a time: the bytes before its end only assemble (see _arrive_run).
                rx = self.rx
                ends = [p for p in (rx.find(b"\n"), rx.find(b"\r")) if p >= 0]
                if not ends:
                    self._assemble_run(bytes(rx))
                    rx.clear()
                    break
                end = min(ends)
                body, byte = bytes(rx[:end]), rx[end]
                del rx[:end + 1]
                if body:
                    self._assemble_run(body)
                self._assemble(byte, t)
                if self.block is not None:
                    return
            if not self.queue or self.state != "running":
                return
            self._run_head(t)

    def _run_head(self, t: float) -> None:
        cmd = self.queue[0]
        result = self.execute(cmd, t)
        if isinstance(result, Block):
            result.next_keepalive = t + self.cfg.keepalive_s
            self.block = result
            return
        self._complete(cmd, t, send_ok=result is not False)

    def _complete(self, cmd: Command, t: float, send_ok: bool = True) -> None:
        if self.state != "running":
            return
        self.stats.executed += 1
        if send_ok:
            self._send_ok(cmd, t)
        if self.queue and self.queue[0] is cmd:
            self.queue.popleft()
        if self.log is not None:
            # When the machine will have done everything up to this command: monotonic, and at
            # time scale 0 the running total of simulated motion, dwell and homing time.
            sim_s = round(max(self.planner.sim_now(t), self.planner.tail_s), 6)
            self.log({"n": cmd.n, "cmd": cmd.text, "pos": self.motion.logical(), "t": sim_s})

    def _send_ok(self, cmd: Command, t: float, suffix: str | None = None) -> None:
        if self.cfg.busy_rate > 0 and self._rng["busy"].random() < self.cfg.busy_rate:
            self._out.append(BUSY)
            self.stats.busy_sent += 1
        if self.cfg.drop_ok_rate > 0 and self._rng["ok"].random() < self.cfg.drop_ok_rate:
            self.stats.oks_dropped += 1
            return
        self.stats.oks_sent += 1
        if suffix is not None:
            self._out.append(self._garble("ok" + suffix))  # M105 prints its own ok, without ADVANCED_OK fields
            return
        if not self.cfg.advanced_ok:
            self._out.append(self._garble("ok"))
            return
        n_part = f" N{cmd.n}" if cmd.n is not None else ""
        free_b = self.cfg.bufsize - len(self.queue)
        self._out.append(self._garble(f"ok{n_part} P{self.planner.free(t)} B{free_b}"))

    # ---- timed events ----------------------------------------------------------------------
    def _unblock(self, t: float) -> None:
        block, self.block = self.block, None
        block.finish(t)
        if self.block is None:
            self._pump(t)

    def _rx_tick(self, t: float) -> None:
        """A slow main loop gets round to its RX buffer: everything that waits there is read."""
        self._rx_open = True
        try:
            self._pump(t)
        finally:
            self._rx_open = False
            self.next_rx_read = t + self.cfg.slow_rx_ms / 1000.0

    def _keepalive(self, t: float) -> None:
        self._out.append(BUSY)
        self.stats.busy_sent += 1
        self.block.next_keepalive = t + self.cfg.keepalive_s

    def _wait_report(self, t: float) -> None:
        heater = self.block.heater
        window = "0" if heater is not None and abs(heater.temp_at(t) - heater.target_c) <= 1.0 else "?"
        self._out.append(self.temperature_report(t) + f" W:{window}")
        self.block.next_report = t + self.cfg.wait_report_s

    def _autoreport(self, t: float) -> None:
        self._out.append(self.temperature_report(t))
        self.next_autoreport = t + self.autoreport_s

    def temperature_report(self, t: float) -> str:
        """print_heater_states(): each field starts with a space, as in Marlin."""
        h, b = self.hotend, self.bed
        return (
            f" T:{h.temp_at(t):.2f} /{h.target_c:.2f} B:{b.temp_at(t):.2f} /{b.target_c:.2f}"
            f" @:{h.power(t)} B@:{b.power(t)}"
        )

    def stats_dict(self) -> dict:
        data = dict(self.stats.__dict__)
        data["state"] = self.state
        data["planner_underruns"] = self.planner.underruns
        data["planner_starved_s"] = round(self.planner.starved_s, 6)
        data["extents_mm"] = self.motion.extents_mm()
        data["soft_endstop_clamps"] = self.motion.soft_endstop_clamps
        data["temps"] = {
            "hotend_target_c": self.hotend.target_c,
            "bed_target_c": self.bed.target_c,
        }
        return data

