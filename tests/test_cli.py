"""The command line: help for every verb, one-line errors, exit codes."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from fourdmesh import cli
from fourdmesh.cli import profiles as profiles_verb


def _verbs() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fourdmesh", *args], capture_output=True, text=True, timeout=60)


def test_core_verbs_present():
    assert {"profiles", "ports"} <= set(_verbs())


@pytest.mark.parametrize("verb", sorted(_verbs()))
def test_every_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main([verb, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: fourdmesh {verb}")
    # Nested verbs (e.g. `calibrate record`) have help too.
    parser = _verbs()[verb]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name in action.choices:
                with pytest.raises(SystemExit) as nested:
                    cli.main([verb, name, "--help"])
                assert nested.value.code == 0


def test_top_level_help_lists_every_verb():
    r = _run("--help")
    assert r.returncode == 0
    for verb in _verbs():
        assert verb in r.stdout


def test_unknown_verb_is_one_line_exit_2():
    r = _run("frobnicate")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "frobnicate" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_option_is_one_line_exit_2():
    r = _run("profiles", "--no-such-flag")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--no-such-flag" in r.stderr


def test_no_verb_prints_help_exit_2(capsys):
    assert cli.main([]) == 2
    assert "usage: fourdmesh" in capsys.readouterr().out


def test_internal_error_exit_1_traceback_only_with_debug(monkeypatch, capsys):
    def boom(args):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(profiles_verb, "run", boom)
    assert cli.main(["profiles"]) == 1
    err = capsys.readouterr().err
    assert "internal error: RuntimeError: disk on fire" in err and "Traceback" not in err
    assert cli.main(["--debug", "profiles"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_user_error_exit_2(capsys):
    assert cli.main(["profiles", "show", "no_such_profile"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fourdmesh: unknown profile 'no_such_profile'; known: generic_marlin, stacker_s4")
    assert err.count("\n") == 1


def test_ports_lists_without_error():
    r = _run("ports", "--all")
    assert r.returncode == 0
    assert r.stdout.strip()


# What the start-up path must not import: each costs 0.1-1 s, and only some verbs need them.
HEAVY = ("numpy", "scipy", "trimesh", "textual", "pymeshlab", "pydantic", "yaml", "matplotlib", "gmsh", "rhino3dm")


def _imported_modules(*args: str) -> set[str]:
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "fourdmesh", *args],
                       capture_output=True, text=True, timeout=60)
    names = set()
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and line.count("|") == 2:
            names.add(line.rsplit("|", 1)[1].strip())
    assert "fourdmesh.cli" in names, r.stderr[-500:]  # the probe really saw the imports
    return names


@pytest.mark.parametrize("args", [("--help",), ("ports", "--all"), ("frobnicate",), ()],
                         ids=["help", "ports", "unknown-verb", "no-verb"])
def test_start_up_imports_no_heavy_package(args):
    names = _imported_modules(*args)
    heavy = sorted(m for m in names if m.split(".")[0] in HEAVY)
    assert not heavy, f"`fourdmesh {' '.join(args)}` imports {heavy[:8]}"


def test_lazy_parser_words_help_and_verbs_as_the_full_parser():
    full = cli.build_parser()
    lazy = cli.lazy_parser(["--help"])
    assert lazy.format_help() == full.format_help()
    for verb, sub in _verbs().items():
        lazy_verb = cli.lazy_parser([verb])
        action = next(a for a in lazy_verb._actions if isinstance(a, argparse._SubParsersAction))
        assert action.choices[verb].format_help() == sub.format_help()


def test_verb_index_reads_each_module_without_importing_it():
    index = cli.verb_index()
    listed = [v for entry in index for v, _ in entry.verbs]
    assert listed == list(_verbs())  # same verbs, same order as registration
    assert all(entry.readable for entry in index)  # no module falls back to an import


def test_verb_index_falls_back_to_importing_an_unreadable_module(tmp_path):
    weird = tmp_path / "weird.py"
    weird.write_text("ORDER = 5\nNAMES = ['x']\n\ndef register(sub):\n    for n in NAMES:\n        sub.add_parser(n)\n")
    assert cli._read_verb_module("weird", weird).readable is False
    plain = tmp_path / "plain.py"
    plain.write_text("ORDER = 7\n\ndef register(sub):\n    p = sub.add_parser('b', help='bee')\n"
                     "    if True:\n        sub.add_parser('a', help='ay ' 'cont')\n")
    entry = cli._read_verb_module("plain", plain)
    assert entry.readable and entry.order == 7 and entry.verbs == [("b", "bee"), ("a", "ay cont")]
    helper = tmp_path / "helper.py"
    helper.write_text("def other():\n    pass\n")
    assert cli._read_verb_module("helper", helper) is None


def _main(argv, capsys):
    """In-process, as the bad-input sweep runs the CLI (a subprocess costs its imports each time)."""
    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_a_given_length_beyond_a_given_bound_is_refused_unless_allowed(tmp_path, capsys):
    """--edge-length and --max-deviation that conflict: one line, exit 2, no G-code; --allow-infeasible prints."""
    import json

    base = ["design", "sample:saddle", "--edge-length", "40", "--max-deviation", "0.1%", "--no-simulate"]
    rc, _, err = _main([*base, "-o", str(tmp_path / "a")], capsys)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "beyond --max-deviation" in err
    assert not (tmp_path / "a" / "pattern.gcode").exists()
    fid = json.loads((tmp_path / "a" / "report.json").read_text())["fidelity"]
    assert fid["max_mm"] > fid["bound_mm"]  # the report says by how much
    rc, out, err = _main([*base, "--allow-infeasible", "-o", str(tmp_path / "b")], capsys)
    assert rc == 0, err
    assert "BEYOND --max-deviation" in out
    assert (tmp_path / "b" / "pattern.gcode").stat().st_size > 0


def test_a_design_in_pieces_beyond_a_given_bound_is_refused_too(tmp_path, capsys):
    out = tmp_path / "p"
    rc, _, err = _main(["design", "sample:saddle", "--pieces", "2", "--edge-length", "40", "--max-deviation", "0.1%",
                        "--no-simulate", "-o", str(out)], capsys)
    assert rc == 2 and "beyond --max-deviation" in err, err
    assert len(err.strip().splitlines()) == 1
    assert (out / "pieces.json").exists() and not list(out.rglob("*.gcode"))
