"""`fourdmesh design SURFACE -o OUTDIR --port PORT`: design, then print at once.

The order, and why:

1. Before the design: the port is checked *without opening it* -- a device path must exist,
   be a character device and be readable and writable by this user; a ``socket://`` URL
   must name a host and a port. A mistyped device or a missing ``dialout`` membership is
   then an error at once, not after a design of a minute. The port is not opened here:
   opening a USB-serial Marlin board toggles DTR and resets it (Arduino-style boards), so a
   trial open would reset the printer once for the check and again for the print, and a link
   held open through the design would sit idle while the board waits.
2. The design runs and its files are written exactly as by `design` alone.
3. Only a design whose G-code was written is sent: an infeasible design (without
   ``--allow-infeasible``) is refused before this step and opens no port.
4. The G-code goes through the same print session `fourdmesh print` uses
   (:func:`fourdmesh.cli.printing.print_command`: same checks before the first byte, journal,
   progress, Ctrl-C pauses and asks). A design in pieces goes to `fourdmesh print OUTDIR`'s farm:
   every bed, on every ``--port``. A port that fails to open then is exit 2 with the design kept
   in OUTDIR, and the message says how to print it later.
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

from ..errors import PrinterError, UserError
from ._types import baud_rate


def add_arguments(p) -> None:
    p.add_argument("--port", action="append", metavar="PORT",
                   help="print the design as soon as it is written, as `fourdmesh print` does: a device "
                        "(/dev/ttyUSB0), socket://host:port, or 'fake' (a simulated printer); a design in "
                        "pieces: once per printer")
    p.add_argument("--baud", type=baud_rate, help="with --port: baud rate (default: the profile's)")
    p.add_argument("--fake-args", default="", help="with --port fake: options for 'python -m fake_printer'")
    p.add_argument("--tui", action="store_true", help="with --port: the full-screen job view")
    p.add_argument("--yes", action="store_true", help="with --port and a design in pieces: do not ask for the "
                                                      "bed to be cleared between beds")


def check_port_option(args) -> list[str]:
    """The ports to print on (checked, not opened; empty: no printing); UserError at once when unusable."""
    ports = list(getattr(args, "port", None) or [])
    for flag in ("baud", "tui", "yes"):
        if getattr(args, flag, None) and not ports:
            raise UserError(f"design: --{flag} is for printing; give --port too (or leave --{flag} out)")
    if len(ports) > 1 and getattr(args, "pieces", None) == 1:
        raise UserError(f"design: {len(ports)} --port options for a design in one piece (--pieces 1); give one "
                        f"--port, or more --pieces")
    if len(set(ports)) < len(ports):
        raise UserError(f"design: --port {next(p for p in ports if ports.count(p) > 1)} is given twice; one "
                        f"--port per printer")
    if getattr(args, "tui", False):
        from .tui import require_terminal  # the job screen's own check, before a design it would follow

        require_terminal("design --tui")
    for port in ports:
        check_port_address(port)
    return ports


def check_port_address(port: str) -> None:
    """Refuse a port that cannot be opened, without opening it (opening resets most boards)."""
    if port == "fake":
        return
    if "://" in port:
        scheme, _, rest = port.partition("://")
        if scheme == "socket":
            host, _, number = rest.partition("?")[0].rpartition(":")
            if not host or not number.isdigit() or not 0 < int(number) < 65536:
                raise UserError(f"--port {port}: write a network printer as socket://HOST:PORT, "
                                f"e.g. socket://192.168.1.20:8888")
        return  # other pyserial URLs (rfc2217://, loop://) are pyserial's to judge
    path = Path(port)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise PrinterError(f"--port {port}: no such device; `fourdmesh ports` lists the serial ports present "
                           f"(or use --port fake for the simulated printer); nothing designed") from None
    except OSError as exc:
        raise PrinterError(f"--port {port}: cannot look at it ({exc.strerror}); nothing designed") from None
    if not stat.S_ISCHR(mode):
        raise PrinterError(f"--port {port}: not a serial device (a printer is a device such as /dev/ttyUSB0 or "
                           f"/dev/ttyACM0; see `fourdmesh ports`); nothing designed")
    if not os.access(path, os.R_OK | os.W_OK):
        raise PrinterError(f"--port {port}: permission denied; add yourself to the port's group (often "
                           f"'dialout') and log in again, or check its permissions; nothing designed")


def print_design(gcode_path: Path, ports: list[str], args, profile) -> int:
    """Send the written one-piece G-code through `fourdmesh print`'s session; its exit status."""
    later = f"print it with `fourdmesh print {gcode_path} --port PORT`"
    if len(ports) > 1:
        raise UserError(f"design: the design came out in one piece, and one piece is printed on one printer, "
                        f"not {len(ports)}; the design is kept in {gcode_path.parent}; {later}")
    if not args.json:
        print(f"printing {gcode_path} on {ports[0]}", file=sys.stderr)
    from .printing import print_command

    try:
        return print_command(gcode_path, port=ports[0], profile=profile, baud=args.baud, fake_args=args.fake_args,
                             as_json=args.json, tui=args.tui)
    except UserError as exc:
        # Still one line; the design is kept, and the user can print it later.
        raise type(exc)(f"{exc} (the design is kept in {gcode_path.parent}; {later})") from None


def print_pieces(outdir, ports: list[str], args, profile) -> int:
    """A design in pieces: every bed, on every port, as `fourdmesh print OUTDIR` does."""
    if args.tui:
        raise UserError(f"design: --tui shows one job; a design in pieces is printed with plain progress "
                        f"(leave out --tui); the design is kept in {outdir}")
    if not args.json:
        print(f"printing the beds of {outdir} on {', '.join(ports)}", file=sys.stderr)
    from ._farm import run_farm_command

    try:
        return run_farm_command(outdir, ports, profile=profile, baud=args.baud, fake_args=args.fake_args,
                                yes=args.yes, as_json=args.json)
    except UserError as exc:
        raise type(exc)(f"{exc} (the design is kept in {outdir}; print it with `fourdmesh print {outdir} "
                        f"--port PORT`)") from None
