"""Durations: one formatter, three forms (report, slicer header, live clock)."""

from fourdmesh import durations


def test_report_form():
    assert durations.hms(0) == "0min 00s"
    assert durations.hms(187.4) == "3min 07s"
    assert durations.hms(5 * 3600 + 32 * 60 + 5) == "5h 32min 05s"
    assert durations.hms(26 * 3600 + 1) == "26h 00min 01s"  # hours run on past a day


def test_slicer_form_is_prusaslicers():
    assert durations.slicer(4) == "4s"
    assert durations.slicer(63) == "1m 3s"
    assert durations.slicer(3600) == "1h 0m 0s"
    assert durations.slicer(86400 + 7322) == "1d 2h 2m 2s"


def test_clock_form():
    assert durations.clock(None) == "--:--:--"
    assert durations.clock(None, unknown="-") == "-"
    assert durations.clock(3725) == "1:02:05"
    assert durations.clock(-3) == "0:00:00"
    assert durations.clock(90000) == "25:00:00"
