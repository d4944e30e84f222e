"""`fourdmesh demo`: the built-in job end to end, headless, and the job file it prints."""

from __future__ import annotations

import json

import pytest

from fourdmesh.cli import main
from fourdmesh.demo import demo_job, fake_printer_args, layer_starts
from fourdmesh.errors import UserError
from fourdmesh.printer.journal import read_job_lines
from fourdmesh.profile import load_profile


@pytest.fixture
def profile():
    return load_profile("stacker_s4")


def layered_gcode(path, layers: int = 3):
    out = ["; header", "M104 S215", "G28"]
    for k in range(layers):
        z = 0.1 * (k + 1)
        out += [";LAYER_CHANGE", f";Z:{z:.1f}", ";HEIGHT:0.1", f";LAYER:{k}", f"G1 Z{z:.1f} F600",
                f"G1 X{10 + k} Y10 E{k + 1:.1f} F3000"]
    out += ["M104 S0", "M84"]
    path.write_text("\n".join(out) + "\n")
    return path


def test_the_demo_job_is_whole_layers_then_the_end_gcode(tmp_path, profile):
    src = layered_gcode(tmp_path / "p.gcode")
    assert layer_starts(src.read_text().splitlines()) == [3, 9, 15]
    job = demo_job(src, profile, tmp_path / "job.gcode", layers=2)
    assert (job.layers, job.layers_total, job.commands_left_out) == (2, 3, True)
    lines = job.path.read_text().splitlines()
    assert ";LAYER:1" in lines and ";LAYER:2" not in lines and ";Z:0.3" not in lines
    assert lines[-len(profile.render("end")):] == profile.render("end")
    assert f"G1 E-{profile.process.retract_mm:g} F{profile.process.retract_feed_mm_min:g}" in lines
    whole = demo_job(src, profile, tmp_path / "job2.gcode", layers=None)
    assert whole.path == src and not whole.commands_left_out and not (tmp_path / "job2.gcode").exists()
    assert demo_job(src, profile, tmp_path / "job3.gcode", layers=7).path == src


def test_the_demo_job_refuses_what_it_cannot_cut(tmp_path, profile):
    src = layered_gcode(tmp_path / "p.gcode")
    with pytest.raises(UserError, match="at least one layer"):
        demo_job(src, profile, tmp_path / "j.gcode", layers=0)
    bare = tmp_path / "bare.gcode"
    bare.write_text("G28\nG1 X1 Y1\n")
    with pytest.raises(UserError, match="no ;LAYER: marks"):
        demo_job(bare, profile, tmp_path / "j.gcode")
    with pytest.raises(UserError, match="time-scale"):
        fake_printer_args(-1)


def test_bad_demo_options_are_one_line(capsys, tmp_path):
    assert main(["demo", "--out", str(tmp_path / "o"), "--layers", "some"]) == 2
    assert "--layers 'some'" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "o"), "--time-scale", "-2"]) == 2
    assert not (tmp_path / "o").exists()  # refused before the design started


@pytest.mark.slow
def test_demo_runs_headless_to_completion(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--time-scale", "0", "--no-tui", "--layers", "1"]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    for name, label in (("pattern.gcode", "G-code:"), ("preview.svg", "preview:"), ("report.txt", "report:")):
        assert any(line.startswith(label) and line.endswith(str(out / name)) for line in lines), label
        assert (out / name).stat().st_size > 0
    assert "done" in text and "all edges feasible" in text
    partial = next(line for line in lines if line.startswith("PARTIAL PRINT"))
    layers_total = len(layer_starts((out / "pattern.gcode").read_text().splitlines()))
    assert f"the first 1 of {layers_total} layers" in partial and "--layers all" in partial
    # The simulated printer ran every line of the job exactly once, in order.
    job = out / "demo-print.gcode"
    ran = [json.loads(line) for line in (out / "simulated-printer.log.jsonl").read_text().splitlines()]
    numbered = [e["cmd"] for e in ran if e["n"] is not None]
    assert numbered == [line.text for line in read_job_lines(job)]
    assert json.loads((out / "demo.journal.json").read_text())["state"] == "done"
    # It is the first layer of the full pattern: the job stops where layer 2 begins.
    full = (out / "pattern.gcode").read_text().splitlines()
    assert job.read_text().splitlines()[: layer_starts(full)[1]] == full[: layer_starts(full)[1]]
