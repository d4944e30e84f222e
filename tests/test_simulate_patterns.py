"""Morph predictions of designed patterns: caps form spheres, cylinders their radius, saddles saddles.

Designs come from ``run_design`` on the built-in sample surfaces (small parts, as in
test_design.py). Each case prints its figures (``pytest -s``) for the record.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.profile import load_profile
from fourdmesh.simulate.fit import best_fit
from fourdmesh.simulate.inputs import from_pattern
from fourdmesh.simulate.model import Material, build_model
from fourdmesh.simulate.run import simulate_input, simulate_pattern


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


CASES = {
    "cap": (lambda: samples.spherical_cap(radius_mm=80.0, half_angle_rad=0.6, n=24),
            {"edge_length_mm": 30.0, "beam_height_mm": 2.0}),
    "wide cap": (lambda: samples.spherical_cap(radius_mm=150.0, half_angle_rad=0.5, n=24),
                 {"edge_length_mm": 30.0, "beam_height_mm": 2.0}),
    "saddle": (lambda: samples.saddle(size_mm=90.0, height_mm=8.0, n=24),
               {"edge_length_mm": 30.0, "beam_height_mm": 2.0}),
    "plane": (lambda: samples.plane(size_mm=100.0, n=10), {"edge_length_mm": 30.0, "beam_height_mm": 2.0}),
    "bending cylinder": (lambda: samples.cylinder_patch(radius_mm=80.0, angle_rad=1.0, length_mm=100.0, n=24),
                         {"method": "bending", "net_spacing_mm": 20.0}),
    "bending saddle": (lambda: samples.saddle(size_mm=100.0, height_mm=12.0, n=40),
                       {"method": "bending", "net_spacing_mm": 25.0}),
    "bending plane": (lambda: samples.plane(size_mm=120.0, n=20), {"method": "bending", "net_spacing_mm": 30.0}),
}
_DESIGNS: dict = {}
_SIMS: dict = {}


def design(name, profile):
    if name not in _DESIGNS:
        make, opts = CASES[name]
        _DESIGNS[name] = run_design(make(), DesignOptions(allow_infeasible=True, **opts), profile)
    return _DESIGNS[name]


def simulated(name, profile):
    if name not in _SIMS:
        _SIMS[name] = simulate_pattern(design(name, profile).pattern, profile)
        r = _SIMS[name]
        print(f"\n{name}: {len(r.edges)} beams, deviation mean {r.fit.mean_pct:.3f} % max {r.fit.max_pct:.3f} % "
              f"of the diagonal ({r.fit.mean_mm:.2f} / {r.fit.max_mm:.2f} mm), branch {r.morph.branch}, "
              f"{r.morph.newton_iterations} Newton iterations, {r.morph.time_s:.2f} s")
    return _SIMS[name]


def sphere_fit(p):
    A = np.column_stack([2 * p, np.ones(len(p))])
    sol = np.linalg.lstsq(A, (p**2).sum(axis=1), rcond=None)[0]
    c = sol[:3]
    R = float(np.sqrt(sol[3] + c @ c))
    return c, R, float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - R) ** 2)))


def quadratic(p):
    """z = a x^2 + b y^2 + c xy + ...: the coefficients a, b, c."""
    x, y, z = p.T
    A = np.column_stack([x * x, y * y, x * y, x, y, np.ones_like(x)])
    return np.linalg.lstsq(A, z, rcond=None)[0][:3]


@pytest.mark.parametrize("name", ["plane", "bending plane"])
def test_a_flat_pattern_with_no_actuation_stays_flat(name, profile):
    res = simulated(name, profile)
    assert res.morph.converged
    assert np.abs(res.morph.x[:, 2]).max() < 1e-9
    assert res.fit.max_mm < 1e-6
    assert res.morph.branch == "flat"  # checked for buckling: stable


@pytest.mark.parametrize("name", ["cap", "wide cap"])
def test_shrinkage_caps_are_predicted_within_one_percent_mean_and_three_max(name, profile):
    res = simulated(name, profile)
    assert res.morph.converged and not res.infeasible_edges
    assert res.fit.mean_pct <= 1.0 and res.fit.max_pct <= 3.0


def test_shrinkage_cap_forms_a_sphere_of_the_target_radius(profile):
    """The net forms a sphere; how close its radius comes depends on how thick the beams are.

    Bending stiffness resists curving, so a thick net settles flatter than the metric its
    shrinkage asks for; with 1 mm beams it reaches the radius within 2 %. The target radius is
    that of the decimated mesh's vertices (decimation moves them slightly off the sphere).
    """
    pat = from_pattern(design("wide cap", profile).pattern)
    _, target_r, _ = sphere_fit(pat.vertices_3d)
    errors = {}
    for h in (2.0, 1.0):
        res = simulate_input(replace(pat, beam_height_mm=h), Material(), load_test=False)
        _, r, off = sphere_fit(res.predicted_mm)
        assert off < 0.005 * r  # on a sphere
        errors[h] = r / target_r - 1
    print(f"\nwide cap radius error by beam height: {errors}")
    assert abs(errors[1.0]) <= 0.02
    assert errors[2.0] > errors[1.0] > -0.02  # flatter the thicker the beams


def test_bending_cylinder_forms_its_radius(profile):
    res = simulated("bending cylinder", profile)
    assert res.morph.converged
    p = res.predicted_mm  # fitted onto the target: the axis is y, through (0, -80)
    r = np.hypot(p[:, 0], p[:, 2] + 80.0)
    assert r.mean() == pytest.approx(80.0, rel=0.02)
    assert r.std() < 0.02 * 80.0
    assert res.fit.mean_pct <= 1.0 and res.fit.max_pct <= 3.0


def test_bending_saddle_forms_with_both_signs_right(profile):
    d = design("bending saddle", profile)
    res = simulated("bending saddle", profile)
    proper = best_fit(res.morph.x[:len(res.predicted_mm)], d.pattern.flat.vertices_3d, allow_mirror=False)
    a, b, _ = quadratic(proper.fitted)
    ta, tb, _ = quadratic(d.pattern.flat.vertices_3d)
    print(f"\nbending saddle: z = {a:.5f} x^2 + {b:.5f} y^2 (target {ta:.5f}, {tb:.5f})")
    # Up along one axis, down along the other, in the target's own frame (no mirror needed).
    assert np.sign(a) == np.sign(ta) and np.sign(b) == np.sign(tb)
    assert not res.fit.mirrored
    # It forms about half the curvature: its joints would have to shear (a Chebyshev net's angles
    # change by up to ~15 degrees), which the rod model's joints resist (see the report).
    assert 0.3 < a / ta < 1.1 and 0.3 < b / tb < 1.1


def test_shrinkage_saddle_is_a_saddle(profile):
    """Opposite principal curvatures, but turned and shallower than the target (~30 deg, ~83 %).

    Not multistability: Newton from the ramp, from the target and from the target turned by any
    angle reaches the same equilibrium. Shrinkage encodes only the edge lengths (the metric,
    which fixes the Gaussian curvature); the 44-beam net's B - 3 = 10 flex modes are then set by
    the bending and twist of its flat-rest beams, which prefer a saddle whose principal
    directions lie along its beams. See the next test: encoding the bends pins it."""
    res = simulated("saddle", profile)
    a, b, c = quadratic(res.predicted_mm)
    k = np.linalg.eigvalsh([[a, c / 2], [c / 2, b]])
    ta, tb, tc = quadratic(res.target_mm)
    tk = np.linalg.eigvalsh([[ta, tc / 2], [tc / 2, tb]])
    turn = np.degrees(0.5 * np.arctan2(c, a - b) - 0.5 * np.arctan2(tc, ta - tb))
    print(f"\nshrinkage saddle: principal {2 * k.round(5)} /mm (target {2 * tk.round(5)}), axes turned {turn:.0f} deg")
    assert k[0] < 0 < k[1] and tk[0] < 0 < tk[1]
    assert res.morph.converged


def test_design_frame_and_json_frame_agree(profile, tmp_path):
    from fourdmesh.design import write_outputs
    from fourdmesh.simulate.run import simulate_design_folder

    d = design("bending cylinder", profile)
    write_outputs(d, tmp_path / "out")
    res, written = simulate_design_folder(tmp_path / "out", write=False)
    mem = simulated("bending cylinder", profile)
    assert written == {}
    assert res.fit.mean_mm == pytest.approx(mem.fit.mean_mm, abs=1e-3)
    assert np.abs(res.predicted_mm - mem.predicted_mm).max() < 1e-2


def test_an_infeasible_edge_enters_with_what_its_actuator_reaches(profile):
    pat = from_pattern(design("cap", profile).pattern)
    # Clip one edge's actuator to half its span, as actuate does when it does not fit.
    spans = [sum(s.s1 - s.s0 for s in segs if s.kind == "actuator") for segs in pat.segments]
    e = int(np.argmax(spans))
    segs = list(pat.segments[e])
    k = next(i for i, s in enumerate(segs) if s.kind == "actuator")
    act = segs[k]
    mid, quarter = (act.s0 + act.s1) / 2, (act.s1 - act.s0) / 4
    segs[k - 1:k + 2] = [replace(segs[k - 1], s1=mid - quarter), replace(act, s0=mid - quarter, s1=mid + quarter),
                         replace(segs[k + 1], s0=mid + quarter)]
    segments = list(pat.segments)
    segments[e] = segs
    model = build_model(replace(pat, segments=segments))
    l0 = float(np.linalg.norm(np.diff(pat.vertices[pat.edges[e]], axis=0)))
    rest = model.rest_len_mm[model.edge == e].sum()
    assert rest == pytest.approx(l0 - (1 - pat.alpha) * 2 * quarter, rel=1e-9)
    l1 = float(np.linalg.norm(np.diff(pat.vertices_3d[pat.edges[e]], axis=0)))
    assert rest > l1 + 0.5 * (1 - pat.alpha) * spans[e] - 1e-6  # short of its target by what is missing


def test_gravity_bends_a_cantilever_rod_by_wl4_over_8ei():
    from fourdmesh.simulate.model import build_chain_model, section
    from fourdmesh.simulate.morph import gravity_forces, solve_morph

    L, n = 150.0, 40
    model = build_chain_model(np.outer(np.linspace(0, L, n + 1), [1.0, 0, 0]), 7.3, 2.0)
    f = gravity_forces(model, bath_density_g_cm3=1.0)
    w = (1.24 - 1.0) * 1e-6 * 9.81 * 7.3 * 2.0  # N per mm of beam, its weight less the water's lift
    assert -f[:, 2].sum() == pytest.approx(w * L)
    res = solve_morph(model, node_force_n=f, clamped=[0])
    EI = 3500.0 * section(7.3, 2.0)[1]
    assert -res.x[-1, 2] == pytest.approx(w * L**4 / (8 * EI), rel=0.01)


def test_gravity_in_plain_water_sags_a_net_and_not_in_matched_sugar_water(profile):
    pat = from_pattern(design("plane", profile).pattern)
    wet = simulate_input(pat, Material(), gravity=True, bath_density_g_cm3=1.0, load_test=False)
    z = wet.morph.x[:, 2]
    assert z.min() < -1e-3 and z.max() <= 1e-9  # held at its centre, the rim droops
    matched = simulate_input(pat, Material(), gravity=True, bath_density_g_cm3=1.24, load_test=False)
    assert np.abs(matched.morph.x[:, 2]).max() < 1e-9


def test_load_test_of_a_designed_cap_is_consistent(profile):
    res = simulated("cap", profile)
    lt = res.load_test
    assert lt.support == "corners" and len(lt.frame.supports) == 4
    assert lt.frame.load_forces_n[:, 2].sum() == pytest.approx(-10.0)
    assert lt.result.max_displacement_mm > 0 and np.isfinite(lt.safety_factor)
    assert lt.safety_factor == pytest.approx(lt.strength_mpa / lt.result.max_stress_mpa)
    assert lt.edge_utilisation.max() == pytest.approx(lt.result.max_stress_mpa / lt.strength_mpa)
    # Supported nodes do not move; twice the load, twice the displacement (linear).
    assert np.abs(lt.result.displacements[lt.frame.supports]).max() == 0.0
    from fourdmesh.simulate.frame import solve_frame

    double = solve_frame(replace(lt.frame, load_forces_n=2 * lt.frame.load_forces_n))
    assert double.max_displacement_mm == pytest.approx(2 * lt.result.max_displacement_mm, rel=1e-9)
    assert double.max_stress_mpa == pytest.approx(2 * lt.result.max_stress_mpa, rel=1e-9)


def test_a_start_on_the_target_is_one_more_candidate_and_the_lowest_energy_wins(profile):
    res = simulate_pattern(design("cap", profile).pattern, profile, load_test=False, from_target=True)
    energies = res.morph.branch_energies_mj
    assert "target" in energies and len(energies) >= 2
    assert res.morph.energy_mj == pytest.approx(min(energies.values()))
    assert res.morph.branch == min(energies, key=energies.get)
    print(f"\ncap branches (mJ): {energies}")


def test_the_shrinkage_saddle_forms_once_its_beams_also_carry_the_target_bends(profile):
    """A finding for the design side: the same net, its beams also given the target's bend along
    them (what constraint layers give a bending actuator), forms the saddle within 1 % / 3 %
    -- half that bend already pins it; with the target's twist too, within 0.5 %. Pure shrinkage
    cannot choose the saddle's orientation."""
    from fourdmesh.simulate.encode import with_target_curvature
    from fourdmesh.simulate.morph import solve_morph

    pat = from_pattern(design("saddle", profile).pattern)
    n = len(pat.vertices)
    for bend, twist, goal in ((0.0, 0.0, None), (0.5, 0.0, (1.0, 3.0)), (1.0, 0.0, (1.0, 3.0)), (1.0, 1.0, (0.5, 1.5))):
        model = with_target_curvature(build_model(pat), pat, bend_share=bend, twist_share=twist)
        res = solve_morph(model)
        fit = best_fit(res.x[:n], pat.vertices_3d)
        print(f"\nshrinkage saddle with {bend:.1f} of the target bends, {twist:.1f} of its twists: "
              f"{fit.mean_pct:.2f} / {fit.max_pct:.2f} %")
        assert res.converged
        if goal is None:
            assert fit.max_pct > 3.0  # shrinkage alone: turned (the test above)
        else:
            assert fit.mean_pct <= goal[0] and fit.max_pct <= goal[1]


def test_the_bending_saddle_forms_if_its_joints_turn_freely_in_plane(profile):
    """A finding for the design side: the bending saddle's flat net must shear at its joints
    (up to ~14 deg) to take the saddle's Chebyshev angles; its printed crossings -- the beams'
    mitred ends fused on the bisectors round a 1.8 mm porous core -- resist that like the
    beams themselves, so it forms ~55 % of the curvature. Made free to turn in plane (joint
    zones of 1/1000 the in-plane stiffness), the same net forms it within 1 % / 3 %."""
    from fourdmesh.simulate.morph import solve_morph

    pat = from_pattern(design("bending saddle", profile).pattern)
    n = len(pat.vertices)
    hinged = replace(pat, segments=[[replace(s, kind="porous") if s.kind == "joint" else s for s in segs]
                                    for segs in pat.segments])  # a joint zone as an element of its own
    model = build_model(hinged)
    joint = model.density < 1
    assert joint.any()
    model.el.k_bend_b[joint] *= 1e-3
    res = solve_morph(model)
    fit = best_fit(res.x[:n], pat.vertices_3d)
    print(f"\nbending saddle, joints free in plane: {fit.mean_pct:.2f} / {fit.max_pct:.2f} %")
    assert res.converged and fit.mean_pct <= 1.0 and fit.max_pct <= 3.0
    assert simulated("bending saddle", profile).fit.mean_pct > 1.5  # as printed


@pytest.mark.parametrize("turn_deg", [0.0, 45.0])
def test_the_turned_shrinkage_saddle_is_the_one_equilibrium_not_a_branch_choice(profile, turn_deg):
    """Newton started on the target itself, and on the target saddle turned by 45 deg in the net,
    ends in the equilibrium the ramp found: the turned saddle is what the net forms, not a
    branch the ramp happened to take."""
    from fourdmesh.simulate.start import state_on_target
    from fourdmesh.simulate.newton import Problem, clamp_nodes, newton

    res = simulated("saddle", profile)
    pat = from_pattern(design("saddle", profile).pattern)
    model = build_model(pat)
    v3 = pat.vertices_3d - pat.vertices_3d.mean(axis=0)
    x, y, z = v3.T
    coef = np.linalg.lstsq(np.column_stack([x * x, y * y, x * y, np.ones_like(x)]), z, rcond=None)[0]
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    u, v = c * x - s * y, s * x + c * y
    start = np.column_stack([x, y, np.column_stack([u * u, v * v, u * v, np.ones_like(u)]) @ coef])
    prob = Problem(model, clamp_nodes(model))
    prob.set_force_scale(model.rest(1.0))
    st, energy, conv, _ = newton(prob, state_on_target(model, start), model.rest(1.0), max_iter=200)
    assert conv
    assert energy == pytest.approx(res.morph.energy_mj, rel=1e-6)
    n = len(pat.vertices)
    same = best_fit(st.x[:n], res.morph.x[:n])
    assert same.max_mm <= 1e-3 * same.diagonal_mm
