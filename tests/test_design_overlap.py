"""run_design with its independent stages forked beside the others gives the design it gives in turn."""

from __future__ import annotations

import copy
import json

import pytest

from fourdmesh.design import DesignOptions, run_design
from fourdmesh.mesh import samples
from fourdmesh.outputs import pattern_json, simulation_files
from fourdmesh.overlap import can_fork
from fourdmesh.profile import load_profile


def _without_times(text: str) -> dict:
    data = json.loads(text)
    data.pop("time_s", None)
    data.get("morph", {}).pop("time_s", None)
    return data


@pytest.mark.skipif(not can_fork(), reason="forking is off here")
def test_forked_and_serial_designs_are_the_same(monkeypatch):
    profile = load_profile("stacker_s4")
    options = DesignOptions(method="shrinkage", allow_infeasible=True)
    surface = samples.spherical_cap(60.0, 0.7, 10)  # small: the G-code of a 60 mm cap
    from fourdmesh.overlap import Background

    answers, result = [], Background.result

    def counted(self):
        try:
            return result(self)
        finally:
            answers.append(self.answered)

    with monkeypatch.context() as m:
        m.setattr(Background, "result", counted)
        forked = run_design(surface, options, profile)
    # The children answered: a broken child would be replaced by the call here, unseen by the comparison.
    assert answers and all(answers), answers
    monkeypatch.setenv("FOURDMESH_NO_FORK", "1")
    serial = run_design(surface, options, profile)
    assert forked.gcode == serial.gcode
    assert pattern_json(forked) == pattern_json(serial)
    assert forked.stage_info["fidelity"] == serial.stage_info["fidelity"]
    assert forked.simulation.summary() | {"time_s": 0} == serial.simulation.summary() | {"time_s": 0}
    a, b = simulation_files(forked), simulation_files(serial)
    assert a["predicted.obj"] == b["predicted.obj"]
    assert _without_times(a["simulation.json"]) == _without_times(b["simulation.json"])

    # The files made beside the other stages are those of that simulation, and only of it: a caller
    # that replaces the simulation gets the files of the new one, not the stale texts.
    assert serial.simulation_texts[0] is serial.simulation and simulation_files(serial) == serial.simulation_texts[1]
    serial.simulation = copy.deepcopy(serial.simulation)
    serial.simulation.predicted_mm = serial.simulation.predicted_mm + 1.0
    assert simulation_files(serial)["predicted.obj"] != b["predicted.obj"]
