"""run_design with its independent stages forked beside the others gives the design it gives in turn."""

from __future__ import annotations

import copy
import json
import os
import sys

import pytest

from fourdmesh.design import DesignOptions, run_design
from fourdmesh.mesh import samples
from fourdmesh.outputs import pattern_json, simulation_files
from fourdmesh.profile import load_profile


def _without_times(text: str) -> dict:
    data = json.loads(text)
    data.pop("time_s", None)
    data.get("morph", {}).pop("time_s", None)
    return data


# The forked design runs in a fresh process: a test worker may have threads alive (a test runner's,
# an earlier test's), and then Background rightly runs every stage in turn -- comparing nothing.
_FORKED = r"""
import pickle, sys
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.mesh import samples
from fourdmesh.outputs import pattern_json, simulation_files
from fourdmesh.overlap import Background
from fourdmesh.profile import load_profile

SURFACES = {"cap": lambda: samples.spherical_cap(60.0, 0.7, 10), "curved cap": lambda: samples.spherical_cap(80.0, 1.05, 14)}

import fourdmesh.design as design

answers, events, result, actuate = [], [], Background.result, design.actuate_with_calibration

def counted(self):
    forked = self.forked
    try:
        return result(self)
    finally:
        answers.append((forked, self.answered))
        events.append(self._fn.__name__)

def actuated(*args, blocks=True, **kw):
    events.append("blocks" if blocks else "figures")
    return actuate(*args, blocks=blocks, **kw)

Background.result = counted
design.actuate_with_calibration = actuated
res = run_design(SURFACES[sys.argv[2]](), DesignOptions(method="shrinkage", allow_infeasible=True),
                 load_profile("stacker_s4"))
with open(sys.argv[1], "wb") as fh:
    pickle.dump({"answers": answers, "events": events, "gcode": res.gcode, "pattern": pattern_json(res),
                 "fidelity": res.stage_info["fidelity"], "summary": res.simulation.summary(),
                 "files": simulation_files(res), "tries": [t.infeasible for t in res.verdict.tries]}, fh)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                    reason="a fresh process does not fork here")
# The cap's first lengths are feasible but stray beyond the bound (finer tries); the curved cap's first is infeasible.
@pytest.mark.parametrize("name, tries", [("cap", 3), ("curved cap", 2)])
def test_forked_and_serial_designs_are_the_same(name, tries, monkeypatch, tmp_path):
    import pickle
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != "FOURDMESH_NO_FORK"}
    subprocess.run([sys.executable, "-c", _FORKED, str(tmp_path / "forked.pickle"), name], env=env, check=True,
                   timeout=240)
    forked = pickle.loads((tmp_path / "forked.pickle").read_bytes())
    # Every stage forked and its child answered: a broken child would be replaced by the call in the
    # parent, unseen by the comparison below.
    assert forked["answers"] and all(f and a for f, a in forked["answers"]), forked["answers"]
    # Each try's figures, and a feasible try's blocks cut before its fidelity is collected (the
    # search keeps it unless it strays beyond the bound), not after the search.
    assert len(forked["tries"]) == tries
    expected = [e for bad in forked["tries"] for e in ("figures", *(() if bad else ("blocks",)), "shrinkage_fidelity")]
    assert forked["events"] == expected + ["_predict"], forked["events"]
    monkeypatch.setenv("FOURDMESH_NO_FORK", "1")
    profile = load_profile("stacker_s4")
    options = DesignOptions(method="shrinkage", allow_infeasible=True)
    serial = run_design({"cap": samples.spherical_cap(60.0, 0.7, 10),
                         "curved cap": samples.spherical_cap(80.0, 1.05, 14)}[name], options, profile)
    assert len(serial.verdict.tries) == tries
    assert forked["gcode"] == serial.gcode
    assert forked["pattern"] == pattern_json(serial)
    assert forked["fidelity"] == serial.stage_info["fidelity"]
    assert forked["summary"] | {"time_s": 0} == serial.simulation.summary() | {"time_s": 0}
    a, b = forked["files"], simulation_files(serial)
    assert a["predicted.obj"] == b["predicted.obj"]
    assert _without_times(a["simulation.json"]) == _without_times(b["simulation.json"])
    if name != "cap":
        return
    # The files made beside the other stages are those of that simulation, and only of it: a caller
    # that replaces the simulation gets the files of the new one, not the stale texts.
    assert serial.simulation_texts[0] is serial.simulation and simulation_files(serial) == serial.simulation_texts[1]
    serial.simulation = copy.deepcopy(serial.simulation)
    serial.simulation.predicted_mm = serial.simulation.predicted_mm + 1.0
    assert simulation_files(serial)["predicted.obj"] != b["predicted.obj"]
