"""Every design predicts its triggered shape and says how far it lands (issue 11, "run by every design")."""

from __future__ import annotations

import json

import numpy as np

from fourdmesh.cli import main


def _obj_vertices(path):
    return np.array([[float(t) for t in line.split()[1:4]] for line in path.read_text().splitlines()
                     if line.startswith("v ")])


def test_design_writes_the_prediction_and_reports_its_deviation(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["design", "sample:cap", "-o", str(out), "--beam-height", "1.0"]) == 0
    rep = json.loads((out / "report.json").read_text())
    sim = rep["simulation"]
    assert sim["converged"]
    pattern = json.loads((out / "pattern.json").read_text())
    predicted = _obj_vertices(out / "predicted.obj")
    assert predicted.shape == (len(pattern["vertices"]), 3)  # pattern.json's order, one per vertex
    # The report's figures are those of the file: recompute the deviation from predicted.obj.
    target = np.array(pattern["vertices_3d"])
    dev = np.linalg.norm(predicted - target, axis=1)
    assert abs(dev.max() - sim["deviation_mm"]["max"]) < 1e-2
    assert abs(dev.mean() - sim["deviation_mm"]["mean"]) < 1e-2
    diag = float(np.linalg.norm(np.ptp(target, axis=0)))
    assert sim["deviation_pct_of_diagonal"]["max"] < 3.0  # a cap of the default density lands on itself
    assert 100 * dev.max() / diag < 3.0
    text = (out / "report.txt").read_text()
    assert "predicted shape after triggering:" in text and "load test:" in text
    sj = json.loads((out / "simulation.json").read_text())
    assert abs(sj["morph"]["deviation_mm"]["max"] - sim["deviation_mm"]["max"]) < 1e-3


def test_no_simulate_writes_no_prediction_and_says_so(tmp_path):
    out = tmp_path / "out"
    assert main(["design", "sample:cap", "-o", str(out), "--beam-height", "1.0", "--no-simulate"]) == 0
    assert not (out / "simulation.json").exists() and not (out / "predicted.obj").exists()
    assert json.loads((out / "report.json").read_text())["simulation"] is None
    assert "not simulated (--no-simulate)" in (out / "report.txt").read_text()


def test_a_new_design_leaves_no_prediction_of_an_earlier_one(tmp_path):
    out = tmp_path / "out"
    assert main(["design", "sample:cap", "-o", str(out), "--beam-height", "1.0"]) == 0
    (out / "predicted.png").write_bytes(b"an earlier `fourdmesh simulate` drawing")
    assert main(["design", "sample:cap", "-o", str(out), "--beam-height", "1.0", "--no-simulate"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert "simulation.json" not in names and "predicted.obj" not in names and "predicted.png" not in names


def test_a_default_load_test_that_cannot_apply_does_not_cost_the_design(tmp_path, capsys):
    """Review finding: two faces leave every node a support, and the default load test refused the
    whole design (exit 2) though it was valid; now the shape is predicted and the load test is skipped."""
    out = tmp_path / "o"
    assert main(["design", "sample:leaf", "--faces", "2", "-o", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    sim = rep["simulation"]
    assert sim["deviation_mm"]["max"] > 0 and "every node is supported" in sim["load_test"]["skipped"]
    assert (out / "pattern.gcode").stat().st_size > 0 and (out / "predicted.obj").exists()
    assert "load test: not run" in (out / "report.txt").read_text()
