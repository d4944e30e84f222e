"""`fourdmesh simulate OUTDIR`: the files it writes, what they say, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.cli import main
from fourdmesh.design import DesignOptions, run_design, write_outputs
from fourdmesh.profile import load_profile
from fourdmesh.simulate.frame import FrameModel, solve_frame


@pytest.fixture(scope="module")
def design_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "cyl"
    res = run_design(samples.cylinder_patch(radius_mm=80.0, angle_rad=1.0, length_mm=100.0, n=24),
                     DesignOptions(method="bending", net_spacing_mm=20.0, allow_infeasible=True),
                     load_profile("stacker_s4"))
    write_outputs(res, out)
    return out


def run(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_simulate_writes_its_files_and_they_describe_the_same_model(design_dir, capsys):
    rc, out, err = run(["simulate", str(design_dir), "--json", "--support", "boundary", "--load", "25"], capsys)
    assert rc == 0, err
    summary = json.loads(out)
    assert set(summary["written"]) == {"simulation.json", "predicted.obj", "predicted.png", "load_test.png"}
    data = json.loads((design_dir / "simulation.json").read_text())
    pattern = json.loads((design_dir / "pattern.json").read_text())
    n, m = len(pattern["vertices"]), len(pattern["edges"])
    morph = data["morph"]
    assert len(morph["nodes_mm"]) == n and len(morph["deviation_per_node_mm"]) == n
    assert morph["deviation_mm"]["mean"] == pytest.approx(np.mean(morph["deviation_per_node_mm"]), abs=1e-4)
    assert morph["deviation_mm"]["max"] == pytest.approx(max(morph["deviation_per_node_mm"]), abs=1e-4)
    assert summary["deviation_mm"]["mean"] == pytest.approx(morph["deviation_mm"]["mean"], abs=1e-3)
    # predicted.obj: the vertices in pattern.json order at their predicted places, beams as lines.
    obj = (design_dir / "predicted.obj").read_text().splitlines()
    v = np.array([[float(t) for t in line.split()[1:]] for line in obj if line.startswith("v ")])
    lines = [tuple(int(t) - 1 for t in line.split()[1:]) for line in obj if line.startswith("l ")]
    assert np.allclose(v, morph["nodes_mm"], atol=1e-4)
    assert lines == [tuple(e["vertices"]) for e in pattern["edges"]] and len(lines) == m
    for name in ("predicted.png", "load_test.png"):
        assert (design_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # load_test: a complete model -- rebuilt from the JSON alone, it gives the same displacements.
    lt = data["load_test"]
    assert lt["support"] == "boundary" and sum(ld["force_n"][2] for ld in lt["loads"]) == pytest.approx(-25.0)
    els = lt["elements"]
    fm = FrameModel(nodes=np.array(lt["nodes"]), elements=np.array([e["nodes"] for e in els]),
                    width_mm=np.array([e["width_mm"] for e in els]), height_mm=np.array([e["height_mm"] for e in els]),
                    up=np.array([e["up"] for e in els]), e_mpa=lt["E_mpa"], nu=lt["nu"],
                    supports=np.array(lt["supports"]), load_nodes=np.array([ld["node"] for ld in lt["loads"]]),
                    load_forces_n=np.array([ld["force_n"] for ld in lt["loads"]]))
    again = solve_frame(fm)
    d = np.array(lt["displacements_mm"])
    assert np.abs(again.displacements[:, :3] - d).max() <= 1e-4 * np.abs(d).max() + 1e-7
    assert again.max_stress_mpa == pytest.approx(lt["max_stress_mpa"], rel=1e-3)
    assert lt["safety_factor"] == pytest.approx(lt["strength_mpa"] / lt["max_stress_mpa"], rel=1e-3)
    assert lt["E_mpa"] == 3500.0 and lt["nu"] == 0.36
    # Every element's up is a unit vector across its beam.
    up = np.array([e["up"] for e in els])
    axis = fm.nodes[fm.elements[:, 1]] - fm.nodes[fm.elements[:, 0]]
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    assert np.allclose(np.linalg.norm(up, axis=1), 1.0, atol=1e-5)
    assert np.abs(np.einsum("ij,ij->i", up, axis)).max() < 0.05


def test_simulate_prints_a_summary(design_dir, capsys):
    rc, out, err = run(["simulate", str(design_dir), "--at", "top", "--support", "lowest"], capsys)
    assert rc == 0, err
    assert "deviation:" in out and "% of the" in out
    assert "load test:  10 N at top, lowest held" in out and "safety factor" in out


@pytest.mark.parametrize("argv,message", [
    (["simulate", "{tmp}/nowhere"], "no such folder"),
    (["simulate", "{tmp}/empty"], "no pattern.json"),
    (["simulate", "{tmp}/broken"], "cannot read it as JSON"),
    (["simulate", "{tmp}/notapattern"], "not a fourdmesh pattern"),
    (["simulate", "{tmp}/pieces"], "multi-piece design"),
    (["simulate", "{design}", "--load", "-3"], "--load must be a force"),
    (["simulate", "{design}", "--support", "sides"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, design_dir, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "pattern.json").write_text("{not json")
    (tmp_path / "notapattern").mkdir()
    (tmp_path / "notapattern" / "pattern.json").write_text('{"method": "shrinkage"}')
    (tmp_path / "pieces" / "piece1").mkdir(parents=True)
    (tmp_path / "pieces" / "piece1" / "pattern.json").write_text("{}")
    before = sorted(p.name for p in design_dir.iterdir())
    argv = [a.format(tmp=tmp_path, design=design_dir) for a in argv]
    rc, out, err = run(argv, capsys)
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in design_dir.iterdir()) == before  # nothing half-written
