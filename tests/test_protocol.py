"""Marlin line protocol: framing and reply parsing (unit tests + a hypothesis fuzz)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fourdmesh.printer import protocol as p


def test_checksum_is_xor_of_bytes():
    assert p.checksum("N1 G28") == 0x4E ^ 0x31 ^ 0x20 ^ 0x47 ^ 0x32 ^ 0x38
    assert p.checksum(b"") == 0


def test_frame_matches_marlin_example():
    # RepRap wiki example: "N3 T0*57"
    assert p.frame(3, "T0") == b"N3 T0*57\n"
    framed = p.frame(123, "G1 X10 Y20 E0.5").decode()
    body, cs = framed.strip().split("*")
    assert body == "N123 G1 X10 Y20 E0.5" and int(cs) == p.checksum(body)


@pytest.mark.parametrize("bad", ["G1\nG1", "G1*12", "G1\r"])
def test_frame_refuses_multiline_or_star(bad):
    with pytest.raises(ValueError):
        p.frame(1, bad)


def test_plain_line():
    assert p.plain("M112") == b"M112\n"


@pytest.mark.parametrize(
    "line, expected",
    [
        ("ok", p.Ok()),
        ("ok\r\n", p.Ok()),
        ("ok N12 P15 B3", p.Ok(12, 15, 3)),
        ("ok P15 B3", p.Ok(None, 15, 3)),
        ("Resend: 13", p.Resend(13)),
        ("Resend:13", p.Resend(13)),
        ("rs N13", p.Resend(13)),
        ("rs 13", p.Resend(13)),
        ("wait", p.Wait()),
        ("start", p.Start()),
        ("echo:busy: processing", p.Busy("processing")),
        ("busy: paused for user", p.Busy("paused for user")),
        ("echo:Unknown command: \"X\"", p.Echo('Unknown command: "X"')),
        ("Cap:AUTOREPORT_TEMP:1", p.Capability("AUTOREPORT_TEMP", True)),
        ("Cap:EEPROM:0", p.Capability("EEPROM", False)),
        ("//action:pause", p.Action("pause")),
        ("//action:notification Hello there", p.Action("notification", "Hello there")),
        ("X:10.00 Y:20.50 Z:0.20 E:1.25 Count X:800 Y:1640 Z:80", p.Position(10.0, 20.5, 0.2, 1.25)),
        ("garbage \x00\xff", p.Unknown("garbage \x00\xff")),
    ],
)
def test_parse_reply(line, expected):
    assert p.parse_reply(line) == expected


def test_ok_with_temperatures():
    reply = p.parse_reply("ok T:210.3 /215.0 B:59.8 /60.0 @:127 B@:64")
    assert isinstance(reply, p.Ok)
    assert reply.temperatures.hotend == p.Temperature("T", 210.3, 215.0)
    assert reply.temperatures.bed == p.Temperature("B", 59.8, 60.0)
    assert len(reply.temperatures.readings) == 2


def test_autoreport_and_multi_extruder_temperatures():
    reply = p.parse_reply(" T:21.0 /0.0 B:20.5 /0.0 T0:21.0 /0.0 T1:22.0 /0.0 @:0 B@:0 @0:0 @1:0")
    assert isinstance(reply, p.TemperatureReport)
    assert reply.get("T1") == p.Temperature("T1", 22.0, 0.0)
    assert reply.hotend.actual_c == 21.0


def test_errors():
    halt = p.parse_reply("Error:Printer halted. kill() called!")
    assert isinstance(halt, p.PrinterErrorReply) and halt.halted and not halt.is_line_error
    runaway = p.parse_reply("Error:Thermal Runaway, system stopped! Heater_ID: 0")
    assert runaway.halted
    cs = p.parse_reply("Error:checksum mismatch, Last Line: 12")
    assert cs == p.PrinterErrorReply("checksum mismatch, Last Line: 12", False, 12) and cs.is_line_error
    ln = p.parse_reply("Error:Line Number is not Last Line Number+1, Last Line: 41")
    assert ln.last_line == 41 and not ln.halted
    assert p.parse_reply("!! heater failure").halted is False


def test_firmware_name():
    reply = p.parse_reply(
        "FIRMWARE_NAME:Marlin 2.1.2.1 (Feb 1 2024) SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin "
        "PROTOCOL_VERSION:1.0 MACHINE_TYPE:Stacker S4 EXTRUDER_COUNT:1 UUID:cede2a2f-41a2"
    )
    assert isinstance(reply, p.FirmwareInfo)
    assert reply.name == "Marlin 2.1.2.1 (Feb 1 2024)"
    assert reply.fields["MACHINE_TYPE"] == "Stacker S4"
    assert reply.fields["EXTRUDER_COUNT"] == "1"


def test_bytes_input():
    assert p.parse_reply(b"ok N5 P1 B0\n") == p.Ok(5, 1, 0)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(), st.binary().map(lambda b: b.decode("latin-1"))))
def test_fuzz_parser_never_raises(line):
    reply = p.parse_reply(line)
    assert isinstance(reply, p.Reply.__args__)


_fragments = st.sampled_from(
    ["ok", " ", "N", "P", "B", "T:", "B:", "/", "@:", "Resend:", "rs", "Error:", "echo:", "busy:",
     "X:", "Y:", "Z:", "E:", "Count", "Cap:", ":", "1", "-", ".", "e5", "210.0", "FIRMWARE_NAME:",
     "Last Line:", "//action:", "\x00", "\xff", "9" * 30]
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_fragments, max_size=12).map("".join))
def test_fuzz_protocol_shaped_lines(line):
    reply = p.parse_reply(line)
    assert isinstance(reply, p.Reply.__args__)
    if isinstance(reply, p.Ok) and reply.temperatures:
        assert all(isinstance(r.actual_c, float) for r in reply.temperatures.readings)


@given(st.integers(0, 10**9), st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126,
                                                            blacklist_characters="*"), max_size=60))
def test_frame_roundtrip_checksum(n, cmd):
    line = p.frame(n, cmd).decode().rstrip("\n")
    body, _, cs = line.rpartition("*")
    assert body == f"N{n} {cmd}" and int(cs) == p.checksum(body)
