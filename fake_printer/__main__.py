"""`python -m fake_printer --pty | --tcp PORT [options]`: serve a simulated Marlin 2 printer.

The first stdout line is the address to open (the pty path, or socket://127.0.0.1:PORT).
SIGTERM / SIGINT stop it cleanly, writing --stats; SIGUSR1 writes --stats at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

from .config import PrinterConfig
from .server import FakePrinter


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fake_printer", description=__doc__.splitlines()[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0 = any free port)")
    p.add_argument("--baud", type=int, default=0, help="emulated byte rate, 10 bits per byte (0 = unlimited)")
    p.add_argument("--time-scale", type=float, default=0.0, help="real s per simulated s (0 = instant, 1 = real time)")
    p.add_argument("--rx-buffer", type=int, default=128, help="RX_BUFFER_SIZE in bytes (one slot stays empty)")
    p.add_argument("--bufsize", type=int, default=4, help="command queue length (BUFSIZE)")
    p.add_argument("--planner", type=int, default=16, help="planner blocks (BLOCK_BUFFER_SIZE; N-1 usable)")
    p.add_argument("--advanced-ok", action="store_true", help="answer ok N<n> P<planner free> B<queue free>")
    p.add_argument("--no-autoreport", action="store_true",
                   help="firmware without AUTO_REPORT_TEMPERATURES: no M155, the host polls M105")
    p.add_argument("--accel", type=float, default=1000.0, help="acceleration for move times, mm/s^2")
    p.add_argument("--heat-rate", type=float, default=None, metavar="C_PER_S",
                   help="heating rate in C per real second (default: instant at time-scale 0)")
    p.add_argument("--build-volume", type=_volume, default=None, metavar="X,Y,Z",
                   help="soft endstops in mm: homed axes are clamped to [0, size] (default: none)")
    p.add_argument("--extrude-min-temp", type=float, default=0.0, metavar="C",
                   help="prevent cold extrusion below this hotend temperature (Marlin: 170; default 0 = off)")
    p.add_argument("--no-banner-on-connect", action="store_true",
                   help="do not reboot and print the banner when a host connects (native-USB board)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault injection")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="fraction of checksummed lines to corrupt")
    p.add_argument("--drop-ok-rate", type=float, default=0.0, help="fraction of oks to lose")
    p.add_argument("--busy-rate", type=float, default=0.0, help="fraction of commands answered with a busy first")
    p.add_argument("--reset-at-line", type=int, default=None, metavar="N", help="reboot when line N arrives")
    p.add_argument("--disconnect-at-line", type=int, default=None, metavar="N", help="drop the link when line N arrives")
    p.add_argument("--hang-at-line", type=int, default=None, metavar="N", help="never answer again once line N arrives")
    p.add_argument("--corrupt-ok-rate", type=float, default=0.0,
                   help="fraction of oks garbled on the wire ('oo', 'kk', ...)")
    p.add_argument("--resend-rate", type=float, default=0.0,
                   help="fraction of good lines refused anyway (Error, Resend, ok)")
    p.add_argument("--missing-lineno-rate", type=float, default=0.0,
                   help="fraction of good lines answered 'Error:No Line Number with checksum' alone "
                        "(no Resend, no ok; OctoPrint's virtual printer)")
    p.add_argument("--broken-resend", action="store_true", help="a refusal prints Resend without the ok after it")
    checks = p.add_mutually_exclusive_group()
    checks.add_argument("--lenient-checksum", action="store_true",
                        help="run a numbered line that has no checksum (as RepRapFirmware can)")
    checks.add_argument("--require-checksum", action="store_true",
                        help="refuse every line without a line number and checksum")
    p.add_argument("--slow-rx", type=float, default=0.0, metavar="MS",
                   help="read the RX buffer only every MS real milliseconds (an overrun then shows)")
    p.add_argument("--initial-state", type=_state, default=None, metavar="JSON",
                   help='power on holding this state: {"last_line": N, "x":.., "y":.., "z":.., "e":.., '
                        '"hotend_c":.., "bed_c":..} (a printer whose host died)')
    p.add_argument("--log", default=None, metavar="FILE", help="one JSON line per executed command")
    p.add_argument("--stats", default=None, metavar="FILE", help="JSON counters, written every second and on exit")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the process that started it dies (a host that was SIGKILLed "
                        "leaves no simulated printer behind)")
    return p


def config_from_args(args) -> PrinterConfig:
    return PrinterConfig(
        baud=args.baud, time_scale=args.time_scale, rx_buffer=args.rx_buffer, bufsize=args.bufsize,
        planner=args.planner, advanced_ok=args.advanced_ok, autoreport_temp=not args.no_autoreport, accel_mm_s2=args.accel,
        heat_rate_c_per_s=args.heat_rate, banner_on_connect=not args.no_banner_on_connect,
        seed=args.seed, corrupt_rate=args.corrupt_rate, drop_ok_rate=args.drop_ok_rate,
        busy_rate=args.busy_rate, reset_at_line=args.reset_at_line,
        disconnect_at_line=args.disconnect_at_line, hang_at_line=args.hang_at_line,
        log_path=args.log, stats_path=args.stats,
        build_volume_mm=args.build_volume, extrude_min_c=args.extrude_min_temp,
        corrupt_ok_rate=args.corrupt_ok_rate, resend_rate=args.resend_rate,
        missing_lineno_rate=args.missing_lineno_rate, broken_resend=args.broken_resend,
        lenient_checksum=args.lenient_checksum, require_checksum=args.require_checksum,
        slow_rx_ms=args.slow_rx, initial_state=args.initial_state,
    )


def _state(text: str) -> dict:
    import json

    try:
        state = json.loads(text)
    except ValueError:
        state = None
    if not isinstance(state, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return state


def _volume(text: str) -> tuple[float, float, float]:
    try:
        sizes = tuple(float(v) for v in text.split(","))
    except ValueError:
        sizes = ()
    if len(sizes) != 3 or min(sizes) <= 0:
        raise argparse.ArgumentTypeError(f"expected three positive sizes X,Y,Z in mm, got {text!r}")
    return sizes


def _watch_parent(printer, interval_s: float = 0.5) -> None:
    """Stop the printer once its parent is gone (we are then re-parented: getppid changes).

    Polling, not PR_SET_PDEATHSIG: that signal follows the *thread* that forked us, and a
    host may start its printer from a worker thread that ends long before the host does.
    """
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval_s)
        printer.request_stop()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        printer = FakePrinter(config_from_args(args))
        address = printer.open_pty() if args.pty else printer.open_tcp(args.tcp)
    except (ValueError, OSError) as exc:
        print(f"fake_printer: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: printer.request_stop())
    signal.signal(signal.SIGINT, lambda *_: printer.request_stop())
    signal.signal(signal.SIGUSR1, lambda *_: printer.request_stats())
    print(address, flush=True)
    if args.exit_with_parent:
        _watch_parent(printer)
    printer.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
