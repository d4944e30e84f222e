"""Marlin's serial line protocol: framing what the host sends, typing what the printer says.

Knows bytes and replies, nothing of jobs or ports. The host frames a job line as
``N<n> <command>*<checksum>`` where the checksum is the XOR of every byte before ``*``
(Marlin ``GCodeQueue::get_serial_commands``); the printer answers each line it takes with
``ok`` and asks for a line again with ``Resend: <n>``.

:func:`parse_reply` turns any line the printer prints into one of the reply dataclasses
below and never raises: a line it does not know becomes :class:`Unknown`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

# -- host -> printer ---------------------------------------------------------------


def checksum(payload: str | bytes) -> int:
    """XOR of the bytes of ``payload`` (Marlin / RepRap line checksum)."""
    data = payload.encode("ascii", "replace") if isinstance(payload, str) else payload
    value = 0
    for byte in data:
        value ^= byte
    return value


def frame(line_no: int, command: str) -> bytes:
    """``N<line_no> <command>*<checksum>\\n`` as bytes, ready to write."""
    if line_no < 0:
        raise ValueError(f"line number must be >= 0, got {line_no}")
    if "\n" in command or "\r" in command or "*" in command:
        raise ValueError(f"a command is one line without '*': {command!r}")
    body = f"N{line_no} {command}"
    return f"{body}*{checksum(body)}\n".encode("ascii", "replace")


def plain(command: str) -> bytes:
    """An unnumbered line (Marlin runs it without line-number checks), e.g. ``M105``, ``M112``."""
    if "\n" in command or "\r" in command:
        raise ValueError(f"a command is one line: {command!r}")
    return f"{command}\n".encode("ascii", "replace")


# -- printer -> host: reply types ---------------------------------------------------------


@dataclass(frozen=True)
class Temperature:
    """One heater: ``sensor`` is ``T``, ``T0``, ``B``, ``C`` (chamber), ...; target may be absent."""

    sensor: str
    actual_c: float
    target_c: float | None = None


@dataclass(frozen=True)
class TemperatureReport:
    """``T:210.0 /210.0 B:60.0 /60.0 @:127`` (an ``M105`` answer or an ``M155`` autoreport)."""

    readings: tuple[Temperature, ...]

    def get(self, sensor: str) -> Temperature | None:
        for reading in self.readings:
            if reading.sensor == sensor:
                return reading
        return None

    @property
    def hotend(self) -> Temperature | None:
        return self.get("T") or self.get("T0")

    @property
    def bed(self) -> Temperature | None:
        return self.get("B")


@dataclass(frozen=True)
class Ok:
    """``ok``, optionally ``ok N<line> P<planner free> B<buffer free>`` (ADVANCED_OK) and/or
    ``ok T:...`` (the answer to ``M105``)."""

    line_no: int | None = None
    planner_free: int | None = None
    buffer_free: int | None = None
    temperatures: TemperatureReport | None = None


@dataclass(frozen=True)
class Resend:
    """``Resend: 12`` / ``rs N12``: the printer wants line ``line_no`` and everything after."""

    line_no: int


@dataclass(frozen=True)
class PrinterErrorReply:
    """``Error:...``. ``halted`` when the firmware stopped (kill(), thermal runaway, MINTEMP):
    it will take no more commands until reset. ``last_line`` from ``..., Last Line: 12``."""

    message: str
    halted: bool = False
    last_line: int | None = None

    @property
    def is_line_error(self) -> bool:
        """A checksum / line-number complaint; a ``Resend`` follows, nothing else to do."""
        return self.last_line is not None


@dataclass(frozen=True)
class Busy:
    """``echo:busy: processing`` / ``busy: paused for user``: alive, still working."""

    reason: str


@dataclass(frozen=True)
class Wait:
    """``wait``: idle and waiting for commands (Marlin without NO_TIMEOUTS)."""


@dataclass(frozen=True)
class Start:
    """``start``: the firmware (re)booted; its queue, position and heaters are gone."""


@dataclass(frozen=True)
class Echo:
    """``echo:...``: a message the firmware prints for the user."""

    text: str


@dataclass(frozen=True)
class Position:
    """``X:10.00 Y:20.00 Z:0.20 E:1.00 Count X:800 Y:1600 Z:80`` (``M114``), logical mm."""

    x_mm: float
    y_mm: float
    z_mm: float
    e_mm: float


@dataclass(frozen=True)
class Capability:
    """``Cap:AUTOREPORT_TEMP:1`` (from ``M115``)."""

    name: str
    enabled: bool


@dataclass(frozen=True)
class FirmwareInfo:
    """``FIRMWARE_NAME:Marlin 2.1.2 SOURCE_CODE_URL:... PROTOCOL_VERSION:1.0 ...`` (``M115``)."""

    name: str
    fields: dict[str, str] = field(default_factory=dict, compare=False, hash=False)


@dataclass(frozen=True)
class Action:
    """``//action:pause`` and friends: the firmware asks the host to do something."""

    name: str
    argument: str = ""


@dataclass(frozen=True)
class Unknown:
    """Anything else (a banner line, noise on the line); kept for the log."""

    text: str


Reply = (
    Ok | Resend | PrinterErrorReply | Busy | Wait | Start | Echo | Position | Capability
    | FirmwareInfo | Action | TemperatureReport | Unknown
)

# -- printer -> host: parsing -------------------------------------------------------------

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_TEMP = re.compile(rf"\b([TBC]\d*|P|R|A):\s*({_NUM})(?:\s*/\s*({_NUM}))?")
_POS = re.compile(rf"\b([XYZE]):\s*({_NUM})")
_ADV = re.compile(r"\b([NPB])(\d+)\b")
_RESEND = re.compile(r"^(?:resend|rs)\s*:?\s*N?\s*:?\s*(\d+)", re.IGNORECASE)
_LAST_LINE = re.compile(r"Last Line\s*:?\s*(\d+)", re.IGNORECASE)
_FW_KEYS = re.compile(r"\b([A-Z][A-Z_]+):")
_HALT_WORDS = ("halted", "kill() called", "system stopped", "thermal runaway", "mintemp", "maxtemp",
               "heating failed", "stopped")


def parse_temperatures(text: str) -> TemperatureReport | None:
    """The heater readings in ``text`` (``@:`` power figures are ignored); None when there are none."""
    readings = []
    for sensor, actual, target in _TEMP.findall(text.replace("@:", "_:")):
        if sensor in ("P", "R", "A"):  # probe / redundant / ambient sensors: not heaters we drive
            continue
        try:
            readings.append(Temperature(sensor, float(actual), float(target) if target else None))
        except ValueError:
            continue
    return TemperatureReport(tuple(readings)) if readings else None


def _parse_ok(rest: str) -> Ok:
    temps = parse_temperatures(rest) if ":" in rest else None
    numbers = {}
    if temps is None:
        for letter, value in _ADV.findall(rest):
            numbers.setdefault(letter, int(value))
    return Ok(numbers.get("N"), numbers.get("P"), numbers.get("B"), temps)


def _parse_error(body: str) -> PrinterErrorReply:
    body = body.strip()
    low = body.lower()
    last = _LAST_LINE.search(body)
    halted = any(word in low for word in _HALT_WORDS) and last is None
    return PrinterErrorReply(body, halted, int(last.group(1)) if last else None)


def _parse_position(text: str) -> Position | None:
    head = text.split("Count", 1)[0]
    values = {}
    for axis, value in _POS.findall(head):
        values.setdefault(axis, float(value))
    if {"X", "Y", "Z"} <= values.keys():
        return Position(values["X"], values["Y"], values["Z"], values.get("E", 0.0))
    return None


def _parse_firmware(text: str) -> FirmwareInfo:
    fields: dict[str, str] = {}
    keys = list(_FW_KEYS.finditer(text))
    for i, match in enumerate(keys):
        end = keys[i + 1].start() if i + 1 < len(keys) else len(text)
        fields[match.group(1)] = text[match.end():end].strip()
    return FirmwareInfo(fields.get("FIRMWARE_NAME", ""), fields)


def _parse_echo(body: str) -> Reply:
    stripped = body.strip()
    if stripped.lower().startswith("busy:"):
        return Busy(stripped[5:].strip())
    return Echo(stripped)


_PLAIN_OK = Ok()


def parse_reply(raw: str | bytes) -> Reply:
    """Type one line from the printer. Never raises; unknown text becomes :class:`Unknown`."""
    if raw == "ok":
        return _PLAIN_OK  # most of what a printer says: no parsing, no new object
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).decode("ascii", "replace")
    text = raw.strip().strip("\0").strip()
    low = text.lower()
    if low == "ok" or low.startswith("ok "):
        return _parse_ok(text[2:])
    if low.startswith("ok") and text[2:3] in ("T", "N", "P", "B", ":", "\t"):  # "okT:..." (old Marlin)
        return _parse_ok(text[2:])
    match = _RESEND.match(text)
    if match:
        return Resend(int(match.group(1)))
    if low.startswith("error:") or low.startswith("!!"):
        return _parse_error(text[6:] if low.startswith("error:") else text[2:])
    if low.startswith("echo:"):
        return _parse_echo(text[5:])
    if low.startswith("busy:"):
        return Busy(text[5:].strip())
    if low == "wait":
        return Wait()
    if low == "start":
        return Start()
    if low.startswith("//action:"):
        name, _, arg = text[9:].strip().partition(" ")
        return Action(name, arg.strip())
    if text.startswith("Cap:"):
        name, _, value = text[4:].rpartition(":")
        if name:
            return Capability(name.strip(), value.strip() == "1")
        return Unknown(text)
    if text.startswith("FIRMWARE_NAME:"):
        return _parse_firmware(text)
    if _TEMP.match(text) and text[:1] in ("T", "B", "C"):
        temps = parse_temperatures(text)
        if temps is not None:
            return temps
    if text[:2] == "X:":
        position = _parse_position(text)
        if position is not None:
            return position
    return Unknown(text)
