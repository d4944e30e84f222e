"""Bad input over every verb: one line on stderr starting `fourdmesh`, exit 2, nothing half-written.

A data-driven sweep (QA, issue 15 wave): each case is a command line over a corpus of broken files
made here (missing, folders, binary, empty, NaN, absurd numbers, unwritable outputs, G-code outside
the machine, broken profiles and calibrations). Every case runs in-process through
``fourdmesh.cli.main`` and must be refused before any slow stage runs, so the sweep stays fast.
Known bugs in modules still being edited elsewhere are ``xfail(strict=True)``: fixing one turns its
case red until the mark is removed.
"""

from __future__ import annotations

import os
import re

import pytest

from fourdmesh import cli

GOOD_SURFACE = "sample:cap"
ONE_LINE = re.compile(r"^fourdmesh(?: [a-z]+)*: \S")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    rnd = bytes(range(256)) * 12  # binary, deterministic
    files = {
        "empty.stl": b"", "garbage.stl": rnd, "garbage.obj": rnd, "text.stl": b"hello world\n",
        "nan.obj": b"v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n",
        "inf.obj": b"v 0 0 0\nv 1 0 inf\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n",
        "tiny.obj": b"v 0 0 0\nv 1e-9 0 0\nv 0 1e-9 0\nv 1e-9 1e-9 1e-10\nf 1 2 3\nf 2 4 3\n",
        "huge.obj": b"v 0 0 0\nv 1e30 0 0\nv 0 1e30 0\nv 1e30 1e30 1e29\nf 1 2 3\nf 2 4 3\n",
        "collinear.obj": b"v 0 0 0\nv 10 0 0\nv 20 0 0\nv 0 10 0\nf 1 2 3\nf 1 2 4\n",
        "badindex.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
        "noext": b"v 0 0 0\n", "mesh.xyz": b"0 0 0\n", "a_file": b"x",
        "empty.gcode": b"", "binary.gcode": rnd, "utf16.gcode": "G28\nG1 X10\n".encode("utf-16"),
        "huge_xy.gcode": b"G21\nG90\nG28\nG1 X1000000000 Y10 F3000\n",
        # Marlin reads no exponent: E starts a word, so this is X9000 with E-2 (the host read X90 once)
        "exponent.gcode": b"G21\nG90\nG28\nG1 X9000E-2 Y10 F3000\n",
        "hot.gcode": b"M104 S999\nG28\nG1 X10 Y10\n", "hotbed.gcode": b"M140 S500\nG28\n",
        "m109hot.gcode": b"M109 R400\nG28\n",
        "g20.gcode": b"G20\nG90\nG28\nG1 X30 Y1 F100\n",  # 762 mm: issue 13's inch job
        "nan.gcode": b"G21\nG90\nG28\nG1 Xnan Y10 F3000\n", "inf.gcode": b"G21\nG90\nG28\nG1 Xinf Y10 F3000\n",
        "relative.gcode": b"G21\nG28\nG91\n" + b"G1 X100\n" * 10, "zhuge.gcode": b"G21\nG90\nG28\nG1 Z10000\n",
        "g92.gcode": b"G21\nG90\nG28\nG92 X-600\nG1 X10\n",
        # Marlin reads 95 characters of a line: this one would be asked for again for ever
        "longline.gcode": b"G21\nG90\nG28\nM117 " + b"too long a message " * 6 + b"\nG1 X10\n", "ok.gcode": b"G21\nG90\nM104 S200\nG28\nG1 X10 Y10 F3000\n",
        "empty.yaml": b"", "garbage.yaml": rnd[:300], "bad.yaml": b"name: [unclosed\n", "list.yaml": b"- a\n- b\n",
        "wrongkeys.yaml": b"foo: 1\nbar: 2\n",
        "short_lines.yaml": b"name: t\ninherits: generic_marlin\nconnection: {max_line_chars: 5}\n",
        "journal_garbage.json": rnd[:400], "journal_empty.json": b"", "journal_list.json": b"[1,2,3]",
        "journal_nokeys.json": b'{"format": 1}',
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    (d / "dir.stl").mkdir()
    for name, text in (("pattern_garbage", "{not json"), ("pattern_empty", ""), ("pattern_nokeys", '{"format": 1}')):
        (d / name).mkdir()
        (d / name / "pattern.json").write_text(text)
    (d / "no_pattern").mkdir()
    return d


def _design(*flags):
    return ["design", GOOD_SURFACE, *flags, "-o", "{out}"]


# (id, argv with {d} = corpus folder and {out} = an output path that must not appear, what the line says)
CASES = [
    # design: the surface file
    ("design-missing", ["design", "{d}/missing.stl", "-o", "{out}"], "no such file"),
    ("design-folder", ["design", "{d}/dir.stl", "-o", "{out}"], "is a folder"),
    ("design-empty", ["design", "{d}/empty.stl", "-o", "{out}"], "empty"),
    ("design-binary", ["design", "{d}/garbage.stl", "-o", "{out}"], "no triangle mesh"),
    ("design-binary-obj", ["design", "{d}/garbage.obj", "-o", "{out}"], "no triangle mesh"),
    ("design-text", ["design", "{d}/text.stl", "-o", "{out}"], "no triangle mesh"),
    ("design-nan", ["design", "{d}/nan.obj", "-o", "{out}"], "NaN or infinite"),
    ("design-inf", ["design", "{d}/inf.obj", "-o", "{out}"], "NaN or infinite"),
    ("design-degenerate", ["design", "{d}/collinear.obj", "-o", "{out}"], "degenerate"),
    # a size that says the file's units are not the ones it was read in (1e30 mm ran 93 s into the pieces search)
    ("design-nanometre-sized", ["design", "{d}/tiny.obj", "-o", "{out}"], "too small for a printed part"),
    ("design-astronomical", ["design", "{d}/huge.obj", "-o", "{out}"], "too large for a printed part"),
    ("design-bad-index", ["design", "{d}/badindex.obj", "-o", "{out}"], "OBJ"),
    ("design-no-extension", ["design", "{d}/noext", "-o", "{out}"], "unsupported format"),
    ("design-xyz", ["design", "{d}/mesh.xyz", "-o", "{out}"], "unsupported format"),
    ("design-unknown-sample", ["design", "sample:nope", "-o", "{out}"], "unknown sample"),
    # design: absurd numbers
    *[(f"design-edge-length-{v}", _design(f"--edge-length={v}"), "edge-length") for v in ("-5", "0", "nan", "inf", "abc")],
    *[(f"design-faces-{v}", _design(f"--faces={v}"), "faces") for v in ("0", "-5", "1", "1e12")],
    *[(f"design-net-spacing-{v}", _design("--method", "bending", f"--net-spacing={v}"), "net-spacing")
      for v in ("-1", "0", "nan", "inf")],
    *[(f"design-beam-width-{v}", _design(f"--beam-width={v}"), "beam-width") for v in ("-1", "0", "nan", "inf")],
    *[(f"design-beam-height-{v}", _design(f"--beam-height={v}"), "beam-height") for v in ("-1", "0", "inf", "1e6")],
    *[(f"design-max-deviation-{v}", _design(f"--max-deviation={v}"), "max-deviation")
      for v in ("-1", "0", "nan", "inf", "abc", "-5%", "nan%", "%", "0%")],
    *[(f"design-pieces-{v}", _design(f"--pieces={v}"), "pieces") for v in ("0", "-1", "x")],
    *[(f"design-max-piece-{v}", _design(f"--max-piece={v}"), "max-piece") for v in ("0x0", "-100x200", "axb", "100", "nanxnan")],
    ("design-units", _design("--units=furlong"), "units"),
    ("design-baud-without-port", _design("--baud=-1"), "baud"),
    ("design-port-missing", _design("--port", "/dev/fourdmesh-no-such-tty"), "no such device"),
    # design: profile and calibration files
    ("design-profile-unknown", _design("--profile", "nope"), "unknown profile"),
    ("design-profile-binary", _design("--profile", "{d}/garbage.yaml"), "not a text file"),
    ("design-profile-empty", _design("--profile", "{d}/empty.yaml"), "empty"),
    ("design-profile-syntax", _design("--profile", "{d}/bad.yaml"), "YAML syntax error"),
    ("design-profile-folder", _design("--profile", "{d}/dir.stl"), "is a folder, not a profile"),
    ("design-calibration-missing", _design("--calibration", "{d}/missing.yaml"), "no such calibration"),
    ("design-calibration-binary", _design("--calibration", "{d}/garbage.yaml"), "not a text file"),
    ("design-calibration-list", _design("--calibration", "{d}/list.yaml"), "mapping"),
    ("design-calibration-keys", _design("--calibration", "{d}/wrongkeys.yaml"), "unknown field"),
    ("design-calibration-folder", _design("--calibration", "{d}/dir.stl"), "cannot read"),
    # design: where the outputs go
    ("design-outdir-is-a-file", ["design", GOOD_SURFACE, "-o", "{d}/a_file"], "not a folder"),
    # estimate
    ("estimate-missing", ["estimate", "{d}/missing.gcode"], "no such file"),
    ("estimate-folder", ["estimate", "{d}/dir.stl"], "folder"),
    ("estimate-empty", ["estimate", "{d}/empty.gcode"], "no G-code"),
    ("estimate-binary", ["estimate", "{d}/binary.gcode"], "binary"),
    ("estimate-utf16", ["estimate", "{d}/utf16.gcode"], "binary"),
    ("estimate-nan", ["estimate", "{d}/nan.gcode"], "invalid number"),
    ("estimate-inf", ["estimate", "{d}/inf.gcode"], "invalid number"),
    ("estimate-profile", ["estimate", "{d}/ok.gcode", "--profile", "{d}/garbage.yaml"], "not a text file"),
    # print: refused before the port is opened
    ("print-missing", ["print", "{d}/missing.gcode", "--port", "fake"], "no such file"),
    ("print-folder", ["print", "{d}/dir.stl", "--port", "fake"], "folder"),
    ("print-empty", ["print", "{d}/empty.gcode", "--port", "fake"], "nothing was sent"),
    ("print-binary", ["print", "{d}/binary.gcode", "--port", "fake"], "binary"),
    ("print-huge-x", ["print", "{d}/huge_xy.gcode", "--port", "fake"], "leaves the build volume"),
    ("print-exponent", ["print", "{d}/exponent.gcode", "--port", "fake"], "leaves the build volume"),
    ("print-hotend", ["print", "{d}/hot.gcode", "--port", "fake"], "above the profile's limit"),
    ("print-bed", ["print", "{d}/hotbed.gcode", "--port", "fake"], "above the profile's limit"),
    ("print-m109-r", ["print", "{d}/m109hot.gcode", "--port", "fake"], "above the profile's limit"),
    ("print-g20-inches", ["print", "{d}/g20.gcode", "--port", "fake"], "X762"),
    ("print-nan", ["print", "{d}/nan.gcode", "--port", "fake"], "no valid number"),
    ("print-relative", ["print", "{d}/relative.gcode", "--port", "fake"], "leaves the build volume"),
    ("print-z", ["print", "{d}/zhuge.gcode", "--port", "fake"], "leaves the build volume"),
    ("print-g92", ["print", "{d}/g92.gcode", "--port", "fake"], "leaves the build volume"),
    ("print-long-line", ["print", "{d}/longline.gcode", "--port", "fake"], "longline.gcode:4: this line is 124 characters"),
    ("send-long-line", ["send", "M117 " + "x" * 100, "--port", "fake"], "longer than the 95"),
    ("print-no-such-port", ["print", "{d}/ok.gcode", "--port", "/dev/fourdmesh-no-such-tty"], "no such port"),
    ("print-profile", ["print", "{d}/ok.gcode", "--port", "fake", "--profile", "{d}/bad.yaml"], "YAML"),
    ("print-profile-line-buffer", ["print", "{d}/ok.gcode", "--port", "fake", "--profile", "{d}/short_lines.yaml"],
     "connection.max_line_chars': input should be greater than or equal to 20"),
    # resume, send
    *[(f"resume-{n}", ["resume", f"{{d}}/{n}", "--port", "fake"], "journal")
      for n in ("missing.json", "journal_garbage.json", "journal_empty.json", "journal_list.json",
                "journal_nokeys.json", "dir.stl")],
    ("send-no-such-port", ["send", "--port", "/dev/fourdmesh-no-such-tty", "M105"], "no such port"),
    ("send-hotend", ["send", "--port", "fake", "M104 S999"], "above the profile's limit"),
    ("send-far", ["send", "--port", "fake", "G1 X99999"], "leaves the build volume"),
    ("send-baud-text", ["send", "--port", "fake", "--baud", "x", "M105"], "baud"),
    # profiles
    ("profiles-unknown", ["profiles", "show", "nope"], "unknown profile"),
    ("profiles-binary", ["profiles", "show", "{d}/garbage.yaml"], "not a text file"),
    ("profiles-list", ["profiles", "show", "{d}/list.yaml"], "mapping"),
    # calibrate
    *[(f"calibrate-layer-heights-{v}", ["calibrate", "shrinkage", f"--layer-heights={v}", "-o", "{out}"], "")
      for v in ("a,b", "-0.1", "0", "nan", "", "100", "inf", "0.1,,0.2", "0.1,")],
    *[(f"calibrate-copies-{v}", ["calibrate", "shrinkage", f"--copies={v}", "-o", "{out}"], "copies")
      for v in ("0", "-1", "x", "100000")],
    *[(f"calibrate-length-{v}", ["calibrate", "shrinkage", f"--length={v}", "-o", "{out}"], "")
      for v in ("0", "-5", "nan", "1e6", "inf")],
    *[(f"calibrate-height-{v}", ["calibrate", "shrinkage", f"--height={v}", "-o", "{out}"], "") for v in ("0", "nan", "1e6")],
    *[(f"calibrate-actuator-layers-{v}", ["calibrate", "bending", f"--actuator-layers={v}", "-o", "{out}"], "")
      for v in ("0", "-2", "a", "2.5", "", "2,,4")],
    ("calibrate-out-under-a-file", ["calibrate", "shrinkage", "-o", "{d}/a_file/c.gcode"], "is a file, not a folder"),
    ("calibrate-out-is-a-folder", ["calibrate", "shrinkage", "-o", "{d}/dir.stl"], "cannot write"),
    ("calibrate-plot-under-a-file", ["calibrate", "show", "--plot", "{d}/a_file/p.png"], "is a file, not a folder"),
    *[(f"calibrate-{verb}-calibration-{n}", [*args, "--calibration", f"{{d}}/{n}"], "")
      for n in ("garbage.yaml", "empty.yaml", "list.yaml", "wrongkeys.yaml", "bad.yaml", "dir.stl")
      for verb, args in (("show", ["calibrate", "show"]), ("record", ["calibrate", "record", "shrinkage", "C1=50"]),
                         ("coupons", ["calibrate", "shrinkage", "-o", "{out}"]))],
    # simulate
    *[(f"simulate-{n}", ["simulate", f"{{d}}/{n}"], "") for n in
      ("missing_dir", "no_pattern", "pattern_garbage", "pattern_empty", "pattern_nokeys", "a_file")],
    # demo
    ("demo-time-scale-negative", ["demo", "--no-tui", "--time-scale=-1", "--out", "{out}"], "time-scale"),
    ("demo-time-scale-nan", ["demo", "--no-tui", "--time-scale=nan", "--out", "{out}"], "time-scale"),
    ("demo-layers-text", ["demo", "--no-tui", "--layers=x", "--out", "{out}"], "layers"),
    ("demo-layers-zero", ["demo", "--no-tui", "--layers=0", "--out", "{out}"], "layers"),
    ("demo-layers-negative", ["demo", "--no-tui", "--layers=-1", "--out", "{out}"], "layers"),
    ("demo-time-scale-inf", ["demo", "--no-tui", "--time-scale", "inf", "--out", "{out}"], "time-scale"),
    ("print-baud-negative", ["print", "{d}/ok.gcode", "--port", "fake", "--baud", "-9600"], "baud"),
    ("print-baud-zero", ["print", "{d}/ok.gcode", "--port", "fake", "--baud", "0"], "baud"),
    ("print-baud-text", ["print", "{d}/ok.gcode", "--port", "fake", "--baud", "fast"], "baud"),
    ("print-journal-under-a-file", ["print", "{d}/ok.gcode", "--port", "fake", "--journal", "{d}/a_file/j.json"],
     "a_file/j.json: cannot write it"),
]

# Known bugs in files owned elsewhere this wave (see the QA report): strict, so a fix shows up.
KNOWN: dict = {}  # bugs found in files owned elsewhere; empty once they are fixed (see the QA report)


def _run(argv, corpus, out, capsys):
    argv = [a.format(d=corpus, out=out) for a in argv]
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own usage errors (a number that is not one, a bad choice)
        rc = exc.code
    return rc, capsys.readouterr().err


def _check(rc, err, expect, out):
    lines = err.splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and ONE_LINE.match(lines[0]), err
    assert "Traceback" not in err and "internal error" not in err
    if expect:
        assert expect.lower() in err.lower(), err
    assert not os.path.exists(out) or (os.path.isdir(out) and not os.listdir(out)), os.listdir(out)


@pytest.fixture(autouse=True)
def private_folders(tmp_path, monkeypatch):
    for env, sub in (("FOURDMESH_DATA_DIR", "data"), ("FOURDMESH_CONFIG_DIR", "config"), ("FOURDMESH_STATE_DIR", "state")):
        monkeypatch.setenv(env, str(tmp_path / sub))
    monkeypatch.delenv("FOURDMESH_CALIBRATION", raising=False)


@pytest.mark.parametrize("argv, expect", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(argv, expect, corpus, tmp_path, capsys):
    out = str(tmp_path / "out")
    rc, err = _run(argv, corpus, out, capsys)
    _check(rc, err, expect, out)


@pytest.mark.parametrize("argv, expect, why", list(KNOWN.values()), ids=list(KNOWN))
def test_known_bad_input_bugs_elsewhere(argv, expect, why, corpus, tmp_path, capsys):
    out = str(tmp_path / "out")
    try:
        rc, err = _run(argv, corpus, out, capsys)
        _check(rc, err, expect, out)
    except AssertionError:
        pytest.xfail(why)
    pytest.fail(f"fixed? remove it from KNOWN: {why}")
