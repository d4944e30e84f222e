"""`fourdmesh ports`: list serial ports, marking the ones that look like printers."""

from __future__ import annotations

from serial.tools import list_ports

ORDER = 95

# USB-serial bridges found on printer boards: (vendor id, name). Marlin boards use these
# bridges or the MCU's own CDC ACM; a match means "likely", not "certainly", a printer.
_PRINTER_VIDS = {
    0x1A86: "CH340",
    0x0403: "FTDI",
    0x10C4: "CP210x",
    0x2341: "Arduino",
    0x2A03: "Arduino",
    0x0483: "STM32 CDC",
    0x1D50: "OpenMoko (Klipper/Marlin CDC)",
    0x16D0: "MCS (Duet)",
    0x27B1: "Ultimachine",
}


def likely_printer(port) -> str | None:
    """Why ``port`` (a pyserial ListPortInfo) looks like a printer, or None."""
    if port.vid in _PRINTER_VIDS:
        return _PRINTER_VIDS[port.vid]
    text = f"{port.description} {port.manufacturer or ''} {port.product or ''}".lower()
    for word in ("marlin", "printer", "prusa", "creality", "stacker", "ramps", "reprap"):
        if word in text:
            return word
    if port.device.startswith(("/dev/ttyACM", "/dev/ttyUSB")):
        return "USB serial"
    return None


def register(sub) -> None:
    p = sub.add_parser("ports", help="list serial ports, marking likely printers",
                       description="List serial ports (pyserial list_ports). A '*' marks ports that look "
                                   "like a printer. Use the device with `fourdmesh print --port`, or "
                                   "`--port fake` for the simulated printer.")
    p.add_argument("--all", action="store_true", help="include ports with no USB information")
    p.set_defaults(func=run)


def run(args) -> int:
    ports = sorted(list_ports.comports(include_links=False), key=lambda p: p.device)
    shown = 0
    for port in ports:
        why = likely_printer(port)
        if why is None and not args.all and port.vid is None:
            continue
        mark = "*" if why else " "
        ids = f"{port.vid:04x}:{port.pid:04x}" if port.vid is not None else "-"
        print(f"{mark} {port.device:20s} {ids:10s} {port.description}" + (f"  ({why})" if why else ""))
        shown += 1
    if not shown:
        print("no serial ports found (is the printer plugged in and powered? "
              "try `fourdmesh print FILE --port fake` for the simulated printer)")
    return 0
