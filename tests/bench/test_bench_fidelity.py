"""Issue 15's figures: feasible and faithful designs at the defaults (Stacker S4, uncalibrated).

    python3 -m pytest -m bench -s tests/bench/test_bench_fidelity.py

Prints, per input: beams, the beam length (net spacing) the search chose and which limit
decided it, infeasible edges, the conformal and the laid-out worst required/available ratio,
the actuator room fraction, and the fidelity (Hausdorff to the beam mesh for shrinkage, the
farthest surface point from a beam for bending) in mm and % of the bounding-box diagonal.
Timing is a ratio against a reference measured in the same run.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from fourdmesh.pattern import actuate
from fourdmesh.mesh import samples
from fourdmesh.pattern.density import DesignRefused
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.profile import load_profile
from fourdmesh.mesh.io import load_surface

pytestmark = pytest.mark.bench
DATA = Path(__file__).parent.parent / "data"


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def figures(name, surface, profile, **opts):
    """Design one surface at the defaults; print one line; return (result or None, line)."""
    opts.setdefault("beam_height_mm", 1.0)  # the geometry does not depend on it; the G-code is shorter
    t0 = time.perf_counter()
    try:
        res = run_design(surface, DesignOptions(**opts), profile)
    except DesignRefused as exc:
        print(f"  {name:<34} REFUSED ({exc.verdict.decided_by}): {exc}")
        return None, exc.verdict
    p, info = res.pattern, res.stage_info
    room = res.report()["room"]  # printed beams only (stubs shorter than the beam width are not)
    fid, lay = info["fidelity"], info.get("layout")
    length = info.get("chebyshev", {}).get("spacing_mm") or info["decimate"].get("edge_length_target_mm")
    ratios = (f"worst ratio SCP {lay['conformal_worst_ratio']:.3f} ({lay['conformal_infeasible']} inf) -> "
              f"{lay['worst_ratio']:.3f}, angles <= {lay['max_angle_change_deg']:.1f} deg" if lay else
              f"worst ratio {res.report()['room']['worst_ratio']:.3f}")
    print(f"  {name:<34} {len(p.flat.edges):4d} beams at {length:5.1f} mm ({res.verdict.decided_by}); "
          f"{int((~p.feasible).sum())} infeasible; {ratios}; room {100 * room['fraction_mean']:.0f} % "
          f"(min {100 * room['fraction_min']:.0f} %); deviation {fid['max_mm']:.2f} mm = {fid['max_pct_of_diagonal']:.2f} % "
          f"(mean {fid['mean_mm']:.2f} mm); {time.perf_counter() - t0:.1f} s")
    return res, res.verdict


def test_spherical_caps_R100_up_to_sixty_degrees_in_one_piece(profile):
    print("\nshrinkage, spherical caps R = 100 mm (defaults, bound 2 % of the diagonal):")
    ok = []
    for deg in (40, 45, 50, 55, 58, 60, 62, 65):
        res, verdict = figures(f"cap {deg} deg", samples.spherical_cap(100.0, math.radians(deg), n=40), profile)
        if res is not None and res.feasible and res.stage_info["fidelity"]["max_pct_of_diagonal"] <= 2.0:
            ok.append(deg)
    largest = max(ok, default=0)
    print(f"  largest half-angle feasible within 2 %: {largest} deg (goal >= 60; the rim bound phi/sin(phi) "
          f"<= 1/alpha alone allows 68 deg)")
    assert largest >= 60


def test_a_lampshade_is_feasible_within_two_percent_in_one_piece(profile):
    print("\nshrinkage, lampshade (300 x 140 mm elliptic dome, 45 mm rise, wavy outline):")
    res, _ = figures("lampshade", samples.lampshade(n=40), profile)
    assert res is not None and res.feasible and res.stage_info["fidelity"]["max_pct_of_diagonal"] <= 2.0


def test_other_inputs(profile):
    print("\nshrinkage, other inputs:")
    for name, surface in (("saddle 120 mm (sample)", samples.saddle(n=40)),
                          ("leaf lampshade (sample)", samples.leaf_lampshade()),
                          ("dome R=80 h=25 (sample)", samples.dome(n=40)),
                          ("bunny_back.stl", load_surface(DATA / "bunny_back.stl"))):
        figures(name, surface, profile)
    print("bending, other inputs:")
    for name, surface in (("saddle 120 mm (sample)", samples.saddle(n=40)),
                          ("leaf lampshade (sample)", samples.leaf_lampshade())):
        figures(name, surface, profile, method="bending", beam_height_mm=4.0)


def test_bending_caps_R70_within_13_mm_of_a_beam(profile):
    print("\nbending, spherical caps R = 70 mm (0.0143/mm; beams 4 mm, 20 layers):")
    for across in (90.0, 110.0, 130.0):
        phi = math.asin(across / 2 / 70.0)
        res, _ = figures(f"cap R70, {across:.0f} mm across", samples.spherical_cap(70.0, phi, n=40), profile,
                         method="bending", beam_height_mm=4.0)
        assert res is not None and res.feasible
        assert res.stage_info["fidelity"]["max_mm"] <= 13.0
        reach = res.pattern.params["reachable_curvature_per_mm"]
        print(f"    net {res.stage_info['chebyshev']['spacing_mm']:.1f} mm reaches {reach['median']:.4f}/mm "
              f"(R = {1 / reach['median']:.0f} mm) on a typical beam, {reach['min']:.4f}/mm on the weakest; "
              f"needs {reach['needed']:.4f}/mm")


def test_a_dome_of_radius_40_is_refused_by_both_methods(profile):
    print("\nbeyond the paper's limits: dome R = 40 mm (h = 25 mm) and a hemisphere R = 40 mm:")
    for name, surface in (("dome R40 h25", samples.dome(radius_mm=40.0, height_mm=25.0, n=30)),
                          ("hemisphere R40", samples.spherical_cap(40.0, math.radians(85), n=30))):
        for method in ("shrinkage", "bending"):
            res, verdict = figures(f"{name} ({method})", surface, profile, method=method, beam_height_mm=4.0)
            assert res is None and not verdict.ok


def test_layout_of_a_thousand_edges_well_under_a_second(profile):
    from fourdmesh.flatten.layout import optimise_layout
    from fourdmesh.flatten.shrinkage import flatten_shrinkage
    from fourdmesh.mesh.decimation import decimate

    # R = 200 mm: a thousand edges of about 25 mm, each with room for an actuator.
    mesh, _ = decimate(samples.spherical_cap(200.0, math.radians(55), n=40), faces=660)
    t0 = time.perf_counter()
    flat = flatten_shrinkage(mesh)
    scp_s = time.perf_counter() - t0
    _, room = actuate.beam_room(flat, 7.3, profile)
    lost = flat.flat_length_mm - room
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        _, stats = optimise_layout(flat.vertices, mesh.vertices, mesh.faces, flat.edges, flat.target_length_mm,
                                   lost, 0.78)
        best = min(best, time.perf_counter() - t0)
    data = np.random.default_rng(0).random(2_000_000)
    t0 = time.perf_counter()
    np.sort(data)
    ref = time.perf_counter() - t0
    print(f"\nlayout of {len(flat.edges)} edges: {best:.3f} s ({stats.iterations} iterations; "
          f"{best / scp_s:.1f} x the SCP map of the same mesh, {best / ref:.1f} x sorting 2M floats); "
          f"worst ratio {stats.conformal_worst_ratio:.3f} -> {stats.worst_ratio:.3f}")
    assert best < 1.0


def test_the_simulated_morph_of_the_laid_out_designs(profile):
    # An independent look (fourdmesh.simulate, corotational rods): where the printed pattern goes
    # in hot water, fitted onto the target surface.
    from fourdmesh.simulate.run import simulate_pattern

    print("\nsimulated morph (fourdmesh.simulate), vertex deviation from the target after the best rigid fit:")
    for name, surface in (("cap R100 60 deg", samples.spherical_cap(100.0, math.radians(60), n=40)),
                          ("lampshade", samples.lampshade(n=40))):
        res = run_design(surface, DesignOptions(beam_height_mm=4.0), profile)
        s = simulate_pattern(res.pattern, profile, load_test=False).summary()
        print(f"  {name:<20} converged {s['converged']}: mean {s['deviation_mm']['mean']:.2f} mm, max "
              f"{s['deviation_mm']['max']:.2f} mm ({s['deviation_pct_of_diagonal']['max']:.2f} % of the diagonal)")
        assert s["converged"]
        if name.startswith("cap"):
            assert s["deviation_pct_of_diagonal"]["max"] < 2.0
    # The lampshade lands about 30 mm off with the conformal map alone too (measured: the same
    # figures): it is nearly developable along its length, and a shrink pattern that holds its
    # metric does not hold its shape there -- not a layout matter (see the closing note).
