"""Settings of the simulated printer (one dataclass; the CLI and the test fixture fill it)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class PrinterConfig:
    # Serial link. baud 0 = bytes reach the firmware as fast as the host writes them.
    baud: int = 0
    # Marlin's RX ring buffer (RX_BUFFER_SIZE). Like the AVR ring buffer, one slot stays empty,
    # so rx_buffer - 1 bytes can wait in it.
    rx_buffer: int = 128
    # Command queue length (BUFSIZE) and planner size (BLOCK_BUFFER_SIZE; rings again, so
    # planner - 1 moves fit, which is why an idle Marlin answers "ok P15 B3").
    bufsize: int = 4
    planner: int = 16
    advanced_ok: bool = False
    # AUTO_REPORT_TEMPERATURES: M155 and Cap:AUTOREPORT_TEMP:1; off, the host must poll M105.
    autoreport_temp: bool = True
    banner_on_connect: bool = True
    # Real seconds between a client opening the port and "start": Marlin is rebooting
    # (DTR reset); bytes sent meanwhile are lost, as with a real bootloader.
    boot_delay_s: float = 0.1

    # Simulated time: real seconds per simulated second (0 = motion takes no time).
    time_scale: float = 0.0
    accel_mm_s2: float = 1000.0
    max_feedrate_mm_s: dict = field(default_factory=lambda: {"x": 300.0, "y": 300.0, "z": 5.0, "e": 25.0})
    steps_per_mm: dict = field(default_factory=lambda: {"x": 80.0, "y": 80.0, "z": 400.0, "e": 93.0})
    homing_feedrate_mm_s: dict = field(default_factory=lambda: {"x": 50.0, "y": 50.0, "z": 4.0})
    # Soft endstops: (x, y, z) sizes in mm; homed axes are clamped to [0, size]. None = no limits.
    build_volume_mm: tuple | None = None
    # PREVENT_COLD_EXTRUSION: E moves below this hotend temperature are skipped (0 = off).
    extrude_min_c: float = 0.0
    # Heating rate in degrees C per REAL second; None = instant when time_scale is 0,
    # else 2 C per simulated second.
    heat_rate_c_per_s: float | None = None
    ambient_c: float = 25.0
    max_hotend_c: float = 275.0
    max_bed_c: float = 125.0

    # Fault injection (deterministic for a given seed and input).
    seed: int = 0
    corrupt_rate: float = 0.0
    drop_ok_rate: float = 0.0
    busy_rate: float = 0.0
    reset_at_line: int | None = None
    disconnect_at_line: int | None = None
    hang_at_line: int | None = None
    corrupt_ok_rate: float = 0.0       # oks garbled on the wire ("oo", "kk", ...)
    resend_rate: float = 0.0           # good lines refused anyway (Error, Resend, ok)
    missing_lineno_rate: float = 0.0   # good lines answered "Error:No Line Number..." only
    broken_resend: bool = False        # a refusal prints its Resend without the ok after it

    # Line checking. lenient: a numbered line without "*" is run (RepRapFirmware can);
    # require: every line needs N and a checksum (an unnumbered one is refused).
    lenient_checksum: bool = False
    require_checksum: bool = False
    # The firmware reads its RX buffer only every this many real ms (0: whenever it can), so a
    # host that sends more than the buffer holds between two reads overruns it.
    slow_rx_ms: float = 0.0
    # What the printer holds when it powers on, as after a host crash without a reset:
    # {"last_line", "x", "y", "z", "e", "hotend_c", "bed_c"} (any may be left out).
    initial_state: dict | None = None

    # Host keepalive (Marlin DEFAULT_KEEPALIVE_INTERVAL) and the M109/M190 report period, real s.
    keepalive_s: float = 2.0
    wait_report_s: float = 1.0

    log_path: str | None = None
    stats_path: str | None = None

    def heat_rate(self) -> float:
        """Heating rate in C per real second (inf = instant)."""
        if self.heat_rate_c_per_s is not None:
            return self.heat_rate_c_per_s if self.heat_rate_c_per_s > 0 else float("inf")
        if self.time_scale <= 0:
            return float("inf")
        return 2.0 / self.time_scale

    def validate(self) -> None:
        checks = [
            (self.baud >= 0, "baud must be >= 0"),
            (self.rx_buffer >= 2, "rx_buffer must be >= 2 bytes"),
            (self.bufsize >= 1, "bufsize must be >= 1"),
            (self.planner >= 2, "planner must be >= 2"),
            (self.time_scale >= 0, "time_scale must be >= 0"),
            (self.accel_mm_s2 > 0, "accel must be > 0"),
            (self.keepalive_s > 0 and self.wait_report_s > 0, "report intervals must be > 0"),
            (self.boot_delay_s >= 0, "boot_delay_s must be >= 0"),
        ]
        checks.append((self.slow_rx_ms >= 0, "slow_rx_ms must be >= 0"))
        checks.append((not (self.lenient_checksum and self.require_checksum),
                       "lenient_checksum and require_checksum exclude each other"))
        for rate_name in ("corrupt_rate", "drop_ok_rate", "busy_rate", "corrupt_ok_rate", "resend_rate",
                          "missing_lineno_rate"):
            rate = getattr(self, rate_name)
            checks.append((0.0 <= rate <= 1.0, f"{rate_name} must be within 0..1"))
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
