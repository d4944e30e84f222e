"""Benchmark: the morph prediction and the load test from 250 to 4,000 beams.

Run: python3 -m pytest -m bench -s tests/bench/test_bench_simulate.py

Shrinkage patterns of spherical caps (conformal flattening + actuators, 30 mm beams, every
edge feasible) of about 250, 500, 1,000, 2,000 and 4,000 beams. For each: the morph (ramp,
buckling check, Newton to equilibrium), the load test (linear frame, corners held, 10 N at the
centre), and as the reference measured in the same run, one scipy ``spsolve`` of a 2D grid
Laplacian with as many unknowns as the morph's Newton systems (the cost of one sparse solve of
that size on this machine, now). The goal (issue 11): the 1,000-beam morph within 5 s and its
load test within 1 s on this machine; the ratios say what that is in sparse solves.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from fourdmesh.mesh import samples
from fourdmesh.pattern.actuate import actuate_shrinkage
from fourdmesh.flatten.shrinkage import flatten_shrinkage
from fourdmesh.profile import load_profile
from fourdmesh.simulate.inputs import from_pattern
from fourdmesh.simulate.model import Material
from fourdmesh.simulate.run import simulate_input

RINGS = {250: 5, 500: 7, 1000: 10, 2000: 15, 4000: 21}  # rings of the sample disk for about that many beams


def cap_pattern(rings: int, profile):
    # 52 mm of sphere radius per ring keeps the beams about 30 mm long at every size.
    surface = samples.spherical_cap(radius_mm=52.0 * rings, half_angle_rad=0.5, n=rings)
    flat = flatten_shrinkage(surface)
    return actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.1, beam_width_mm=7.3, beam_height_mm=2.0,
                             profile=profile)


def laplacian_solve_s(n_unknowns: int, repeat: int = 5) -> float:
    k = max(2, int(round(np.sqrt(n_unknowns))))
    d = sp.diags([-np.ones(k - 1), 2 * np.ones(k), -np.ones(k - 1)], [-1, 0, 1])
    lap = (sp.kron(sp.identity(k), d) + sp.kron(d, sp.identity(k))).tocsc()
    b = np.ones(k * k)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        spsolve(lap, b)
        best = min(best, time.perf_counter() - t0)
    return best


@pytest.mark.bench
@pytest.mark.timeout(1200)  # the 4,000-beam case takes minutes on a loaded machine
def test_bench_morph_and_load_test_growth():
    profile = load_profile("stacker_s4")
    simulate_input(from_pattern(cap_pattern(3, profile)), Material())  # warm-up: imports, first calls
    rows = []
    for target, rings in RINGS.items():
        pat = from_pattern(cap_pattern(rings, profile))
        dof = 6 * (len(pat.vertices) + 1 * len(pat.edges)) - 6  # two elements per beam: one inner node
        before = laplacian_solve_s(dof)
        res = simulate_input(pat, Material(), support="corners", load_n=10.0, at="center")
        dof = 6 * len(res.model_nodes_mm) - 6
        # The machine is shared: the reference is the best of solves just before and just after.
        ref = min(before, laplacian_solve_s(dof))
        rows.append((len(pat.edges), len(res.model_elements), dof, res.timings["morph"], res.morph.newton_iterations,
                     res.timings["load_test"], ref, res.fit.mean_pct, res.fit.max_pct, res.morph.converged))
    print("\nbeams  elements    DOF   morph_s  Newton  load_s   ref_s  morph/ref  load/ref  dev_mean%  dev_max%")
    for b, m, dof, tm, its, tl, ref, dm, dx, conv in rows:
        print(f"{b:5d}  {m:8d}  {dof:6d}  {tm:7.2f}  {its:6d}  {tl:6.2f}  {ref:6.3f}  {tm / ref:9.0f}  {tl / ref:8.1f}"
              f"  {dm:9.3f}  {dx:8.3f}{'' if conv else '  NOT CONVERGED'}")
    base = rows[0]
    print("growth from the smallest: " + ", ".join(
        f"{r[0]} beams x{r[0] / base[0]:.1f}: morph x{r[3] / base[3]:.1f}, load x{r[5] / base[5]:.1f}, "
        f"ref x{r[6] / base[6]:.1f}" for r in rows[1:]))
    k1000 = min(rows, key=lambda r: abs(r[0] - 1000))
    print(f"1,000-beam case ({k1000[0]} beams): morph {k1000[3]:.2f} s (goal 5 s), load test {k1000[5]:.2f} s "
          f"(goal 1 s); {k1000[3] / k1000[6]:.0f} and {k1000[5] / k1000[6]:.1f} reference solves")
    assert all(r[-1] for r in rows)
    assert all(r[7] <= 1.0 and r[8] <= 3.0 for r in rows)  # these caps are predicted within the goals
    # The morph costs a bounded number of sparse solves of its size, at any size (no blow-up):
    # each Newton iteration is one factorisation plus the element work.
    assert max(r[3] / r[6] for r in rows) <= 400
    assert max(r[5] / r[6] for r in rows) <= 40


@pytest.mark.bench
def test_bench_lampshade_forms_rounder_unless_its_curvature_is_encoded():
    """The lampshade (not in the default tests): pure shrinkage encodes its metric, and the net
    settles on the least-bent shape of it -- a rounder dome of about the same Gaussian curvature.
    Given the target's bends and twists as well, the same net forms the target."""
    from fourdmesh.design import DesignOptions, run_design
    from fourdmesh.simulate.encode import with_target_curvature
    from fourdmesh.simulate.fit import best_fit
    from fourdmesh.simulate.model import build_model
    from fourdmesh.simulate.morph import solve_morph

    profile = load_profile("stacker_s4")
    d = run_design(samples.lampshade(), DesignOptions(allow_infeasible=True, simulate=False), profile)
    pat = from_pattern(d.pattern)
    n = len(pat.vertices)

    def principal(p):
        x, y, z = (p - p.mean(axis=0)).T
        a, b, c = np.linalg.lstsq(np.column_stack([x * x, y * y, x * y, x, y, np.ones_like(x)]), z, rcond=None)[0][:3]
        return 2 * np.linalg.eigvalsh([[a, c / 2], [c / 2, b]])

    rows = {}
    for bend, twist in ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)):
        res = solve_morph(with_target_curvature(build_model(pat), pat, bend_share=bend, twist_share=twist))
        fit = best_fit(res.x[:n], pat.vertices_3d)
        rows[(bend, twist)] = (fit.mean_pct, fit.max_pct, principal(fit.fitted), res.converged)
    tk = principal(pat.vertices_3d)
    print(f"\nlampshade, {len(pat.edges)} beams; target principal curvatures {tk.round(5)} /mm, "
          f"sqrt(K) {np.sqrt(tk.prod()):.5f}")
    for (bend, twist), (mean, mx, k, conv) in rows.items():
        print(f"  bends x{bend:.0f}, twists x{twist:.0f}: {mean:.2f} / {mx:.2f} % of the diagonal, "
              f"principal {k.round(5)}{'' if conv else ' NOT CONVERGED'}")
    pure, full = rows[(0.0, 0.0)], rows[(1.0, 1.0)]
    assert pure[3] and full[3]
    assert pure[0] > 2.0 and abs(pure[2][1] / pure[2][0]) > 0.6 > abs(tk[1] / tk[0])  # rounder than the target
    assert full[0] <= 1.0 and full[1] <= 3.0
