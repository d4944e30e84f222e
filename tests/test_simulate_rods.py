"""The rod model against closed forms: arcs, cantilevers, the elastica; and its exact derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.simulate.model import (Material, PatternInput, Segment, build_chain_model, build_model,
                                      section)
from fourdmesh.simulate.morph import solve_morph
from fourdmesh.simulate.rods import ElementData, energy, gradient_hessian, rotvec_to_matrix

W, H = 7.3, 2.0


def circle_fit(p2: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle through 2D points: centre and radius."""
    A = np.column_stack([2 * p2, np.ones(len(p2))])
    sol = np.linalg.lstsq(A, (p2**2).sum(axis=1), rcond=None)[0]
    return sol[:2], float(np.sqrt(sol[2] + sol[:2] @ sol[:2]))


def random_elements(rng, m=5, n=6):
    conn = np.array([rng.choice(n, 2, replace=False) for _ in range(m)])
    el = ElementData(conn, rng.normal(size=(m, 2, 3)), rng.normal(size=(m, 2, 3)), *rng.uniform(1, 3, (4, m)))
    return el, rng.normal(size=(n, 3)) * 10, rotvec_to_matrix(rng.normal(size=(n, 3))), rng.normal(size=(m, 6)) * 0.3


def test_gradient_and_hessian_are_the_exact_derivatives_of_the_energy():
    rng = np.random.default_rng(7)
    el, x, R, rest = random_elements(rng)
    rest[:, 0] += 8.0
    _, g, Hs = gradient_hessian(el, x, R, rest)
    h = 1e-4
    for k in range(2):  # two elements suffice: every element is computed by the same vectorised code
        def f(v):
            xx, RR = x.copy(), R.copy()
            for end in range(2):
                node = el.conn[k, end]
                xx[node] += v[6 * end:6 * end + 3]
                RR[node] = rotvec_to_matrix(v[None, 6 * end + 3:6 * end + 6])[0] @ R[node]
            return energy(el, xx, RR, rest)[k]
        eye = np.eye(12) * h
        g_fd = np.array([(f(eye[a]) - f(-eye[a])) / (2 * h) for a in range(12)])
        H_fd = np.array([[(f(eye[a] + eye[b]) - f(eye[a] - eye[b]) - f(eye[b] - eye[a]) + f(-eye[a] - eye[b]))
                          / (4 * h * h) for b in range(12)] for a in range(12)])
        assert np.abs(g_fd - g[k]).max() <= 1e-6 * np.abs(g[k]).max()
        assert np.abs(H_fd - Hs[k]).max() <= 1e-5 * np.abs(Hs[k]).max()
        assert np.allclose(Hs[k], Hs[k].T, atol=1e-12 * np.abs(Hs[k]).max())


def test_energy_is_unchanged_by_a_rigid_motion():
    rng = np.random.default_rng(3)
    el, x, R, rest = random_elements(rng)
    Q = rotvec_to_matrix(np.array([[0.7, -1.9, 2.4]]))[0]
    moved = energy(el, x @ Q.T + [3.0, -8.0, 1.0], np.einsum("ab,nbc->nac", Q, R), rest)
    assert np.allclose(moved, energy(el, x, R, rest), rtol=1e-12, atol=1e-12)


def one_beam_pattern(length, theta, sign):
    """A straight beam that is a bending actuator over its whole length."""
    return PatternInput(method="bending", vertices=np.array([[0.0, 0.0], [length, 0.0]]), edges=np.array([[0, 1]]),
                        segments=[[Segment("actuator", 0.0, length, 1.0, sign)]], beam_width_mm=W, beam_height_mm=4.0,
                        theta_rad_per_mm=theta)


@pytest.mark.parametrize("theta,length,sign", [(0.01, 100.0, 1), (0.01, 100.0, -1), (0.022, 150.0, 1),
                                               (0.005, 60.0, -1)])
def test_bending_actuator_beam_forms_an_arc_of_radius_one_over_theta(theta, length, sign):
    model = build_model(one_beam_pattern(length, theta, sign))
    res = solve_morph(model)
    assert res.converged
    # The beam stays in the xz plane; its nodes lie on a circle of radius 1/theta.
    assert np.abs(res.x[:, 1]).max() < 1e-9 * length
    centre, radius = circle_fit(res.x[:, [0, 2]])
    assert radius == pytest.approx(1.0 / theta, rel=0.005)
    # Constraint on top: convex seen from above -- the centre of curvature lies below the beam.
    assert np.sign(centre[1] - res.x[res.clamped_node, 2]) == -sign
    # The arc keeps its printed length.
    arc = np.sum(np.linalg.norm(np.diff(res.x[np.argsort(model.node_frac + (model.node_edge < 0) *
                                                          (np.arange(len(res.x)) == 1))], axis=0), axis=1))
    assert arc == pytest.approx(length, rel=0.01)


def chain(length=100.0, n=20, direction=(1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    pts = np.outer(np.linspace(0.0, length, n + 1), d)
    return build_chain_model(pts, W, H, up=up), d


@pytest.mark.parametrize("plane", ["height", "width"])
def test_cantilever_tip_deflection_is_pl3_over_3ei(plane):
    model, d = chain()
    _, i_n, i_b, _ = section(W, H)
    EI = model.material.e_mpa * (i_n if plane == "height" else i_b)
    L = 100.0
    P = 1e-4 * EI / L**2  # small: the linear regime
    f = np.zeros((len(model.nodes), 3))
    direction = np.array([0.0, 0.0, -1.0]) if plane == "height" else np.array([0.0, 1.0, 0.0])
    f[-1] = P * direction
    res = solve_morph(model, node_force_n=f, clamped=[0])
    tip = res.x[-1] - model.nodes[-1]
    assert tip @ direction == pytest.approx(P * L**3 / (3 * EI), rel=0.005)


def test_cantilever_in_any_orientation_deflects_the_same():
    rng = np.random.default_rng(11)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    up = np.cross(d, rng.normal(size=3))
    up /= np.linalg.norm(up)
    model, _ = chain(direction=d, up=up)
    _, i_n, _, _ = section(W, H)
    EI = model.material.e_mpa * i_n
    P = 1e-4 * EI / 100.0**2
    f = np.zeros((len(model.nodes), 3))
    f[-1] = -P * up
    res = solve_morph(model, node_force_n=f, clamped=[0])
    assert (res.x[-1] - model.nodes[-1]) @ -up == pytest.approx(P * 100.0**3 / (3 * EI), rel=0.005)


def test_cantilever_at_pl2_over_ei_one_matches_the_elastica():
    # Large deflection of a tip-loaded cantilever (Bisshopp & Drucker 1945): at PL^2/EI = 1 the
    # tip moves down 0.3017 L and in by 0.0564 L.
    model, _ = chain(n=24)
    _, i_n, _, _ = section(W, H)
    EI = model.material.e_mpa * i_n
    L = 100.0
    f = np.zeros((len(model.nodes), 3))
    f[-1, 2] = -EI / L**2
    res = solve_morph(model, node_force_n=f, clamped=[0], steps=4)
    assert res.converged
    tip = res.x[-1]
    assert -tip[2] / L == pytest.approx(0.3017, rel=0.01)
    assert (L - tip[0]) / L == pytest.approx(0.0564, rel=0.01)


def test_a_shrinking_chain_takes_its_rest_length_and_stays_straight():
    pts = np.outer(np.linspace(0, 80, 9), [1.0, 0.0, 0.0])
    model = build_chain_model(pts, W, H, shrink_to=0.78)
    res = solve_morph(model, clamped=[4])
    assert res.converged
    assert res.x[-1, 0] - res.x[0, 0] == pytest.approx(0.78 * 80.0, rel=1e-9)
    assert np.abs(res.x[:, 1:]).max() < 1e-9


def test_material_defaults_are_the_papers_pla():
    m = Material()
    assert (m.e_mpa, m.nu, m.strength_mpa) == (3500.0, 0.36, 50.0)
    assert m.g_mpa == pytest.approx(3500.0 / 2.72)
    _, i_n, i_b, j = section(7.3, 2.0)
    assert i_n == pytest.approx(7.3 * 8 / 12) and i_b == pytest.approx(2 * 7.3**3 / 12)
    # Thin rectangle torsion constant tends to w h^3 / 3 (Roark): within its small correction.
    assert j == pytest.approx(7.3 * 8 / 3 * (1 - 0.63 * 2 / 7.3), rel=0.02)
    assert math.isclose(section(2.0, 7.3)[3], j)


def test_small_loads_on_a_random_3d_rod_network_match_the_linear_space_frame():
    """In the linear regime the morph model is the load test's frame (itself checked against PyNite)."""
    from fourdmesh.simulate.frame import FrameModel, local_axes, solve_frame
    from fourdmesh.simulate.model import _assemble

    rng = np.random.default_rng(5)
    n = 8
    nodes = rng.uniform(-60, 60, (n, 3))
    edges = {tuple(sorted((i, int(rng.integers(0, i))))) for i in range(1, n)}
    while len(edges) < n + 4:
        a, b = rng.choice(n, 2, replace=False)
        edges.add((int(min(a, b)), int(max(a, b))))
    conn = np.array(sorted(edges))
    m = len(conn)
    up = local_axes(nodes[conn[:, 0]], nodes[conn[:, 1]], rng.normal(size=(m, 3)))[:, 2]
    arc = np.linalg.norm(nodes[conn[:, 1]] - nodes[conn[:, 0]], axis=1)
    model = _assemble(nodes, conn, arc, arc, np.zeros(m), -np.ones(m, int), np.full(m, W), np.full(m, H),
                      np.ones(m), up, n, Material())
    force = np.zeros((n, 3))
    force[[3, 5, 7]] = rng.normal(size=(3, 3)) * 1e-3  # small: linear
    res = solve_morph(model, node_force_n=force, clamped=[0, 1], steps=1)
    fm = FrameModel(nodes=nodes, elements=conn, width_mm=np.full(m, W), height_mm=np.full(m, H), up=up,
                    e_mpa=3500.0, nu=0.36, supports=np.array([0, 1]), load_nodes=np.arange(n), load_forces_n=force)
    lin = solve_frame(fm).displacements[:, :3]
    got = res.x - nodes
    assert np.abs(got - lin).max() <= 1e-3 * np.abs(lin).max()


def test_a_net_in_two_parts_holds_each_part_and_each_shrinks():
    pat = PatternInput(method="shrinkage", vertices=np.array([[0, 0], [50, 0], [0, 30], [50, 30.0]]),
                       edges=np.array([[0, 1], [2, 3]]),
                       segments=[[Segment("passive", 0, 20), Segment("actuator", 20, 30), Segment("passive", 30, 50)]] * 2,
                       beam_width_mm=W, beam_height_mm=H, alpha=0.78)
    res = solve_morph(build_model(pat))
    assert res.converged
    for a, b in ((0, 1), (2, 3)):
        assert np.linalg.norm(res.x[b] - res.x[a]) == pytest.approx(50 - 0.22 * 10, rel=1e-9)


def test_derivatives_are_exact_for_stepped_elements_too():
    """A stepped element's end stiffness is a general symmetric 2x2 (K11 != K22): same exactness."""
    rng = np.random.default_rng(11)
    el, x, R, rest = random_elements(rng)
    m = len(el.conn)
    for k in (el.k_bend_n, el.k_bend_b):
        k[:] = np.column_stack([rng.uniform(2, 6, m), rng.uniform(0.5, 1.5, m), rng.uniform(2, 6, m)])
    rest[:, 0] += 8.0
    _, g, Hs = gradient_hessian(el, x, R, rest)
    h = 1e-4
    eye = np.eye(12) * h
    for k in range(2):
        def f(v):
            xx, RR = x.copy(), R.copy()
            for end in range(2):
                node = el.conn[k, end]
                xx[node] += v[6 * end:6 * end + 3]
                RR[node] = rotvec_to_matrix(v[None, 6 * end + 3:6 * end + 6])[0] @ R[node]
            return energy(el, xx, RR, rest)[k]
        g_fd = np.array([(f(eye[a]) - f(-eye[a])) / (2 * h) for a in range(12)])
        H_fd = np.array([[(f(eye[a] + eye[b]) - f(eye[a] - eye[b]) - f(eye[b] - eye[a]) + f(-eye[a] - eye[b]))
                          / (4 * h * h) for b in range(12)] for a in range(12)])
        assert np.abs(g_fd - g[k]).max() <= 1e-6 * np.abs(g[k]).max()
        assert np.abs(H_fd - Hs[k]).max() <= 1e-5 * np.abs(Hs[k]).max()


@pytest.mark.parametrize("rho,zone", [(0.5, 1.8), (0.25, 6.0), (0.5, 15.0)])
def test_a_cantilever_with_a_soft_root_zone_in_one_element_deflects_as_the_stepped_beam(rho, zone):
    """A porous joint zone at the clamped end, merged into one element with the passive beam:
    tip deflection P/E int (L - s)^2 / I(s) ds of the stepped beam, out of plane and in plane,
    within 0.5 % (the smeared mean compliance is off by more); the element's axial and twist stiffnesses
    are the zones' compliances in series."""
    L, P = 30.0, 1e-3
    pat = PatternInput(method="shrinkage", vertices=np.array([[0.0, 0.0], [L, 0.0]]), edges=np.array([[0, 1]]),
                       segments=[[Segment("joint", 0.0, zone, rho), Segment("passive", zone, L)]],
                       beam_width_mm=W, beam_height_mm=H, alpha=0.78)
    model = build_model(pat)
    assert len(model.arc_mm) == 1 or zone >= 6.0  # a short zone shares its element
    _, i_n, i_b, j = section(W, H)
    E, G = Material().e_mpa, Material().g_mpa
    moment = ((L**3 - (L - zone) ** 3) / rho + (L - zone) ** 3) / 3.0  # int (L - s)^2 / rho(s) ds
    smeared = L**3 / 3.0 / (L / (zone / rho + L - zone))
    for axis, inertia in ((2, i_n), (1, i_b)):
        force = np.zeros((len(model.nodes), 3))
        force[1, axis] = P
        res = solve_morph(model, node_force_n=force, clamped=[0], steps=1)
        want = P * moment / (E * inertia)
        assert res.x[1, axis] == pytest.approx(want, rel=5e-3)
        if zone < 6.0:
            assert abs(P * smeared / (E * inertia) / want - 1) > 0.01  # what the old smearing gave
    if len(model.arc_mm) == 1:  # axial and twist compliances of the zones in series
        assert model.el.k_twist[0] == pytest.approx(G * j / (zone / rho + L - zone), rel=1e-12)
        assert model.el.k_axial[0] == pytest.approx(E * W * H / (zone / rho + L - zone), rel=1e-12)


def test_stepped_elements_of_a_net_match_pynite_with_every_zone_a_member():
    """Independent check: a flat net whose beams have porous joint zones at both ends, each beam
    one stepped element here, against PyNite with each zone its own member (E, G scaled by rho),
    under small out-of-plane and in-plane loads."""
    Pynite = pytest.importorskip("Pynite")
    from fourdmesh.simulate.frame import local_axes

    rho, zone = 0.5, 1.8
    v = np.array([[0.0, 0.0], [40.0, 0.0], [15.0, 32.0], [55.0, 30.0]])
    e = np.array([[0, 1], [1, 2], [2, 0], [1, 3], [2, 3]])
    lengths = np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
    segs = [[Segment("joint", 0.0, zone, rho), Segment("passive", zone, L - zone), Segment("joint", L - zone, L, rho)]
            for L in lengths]
    pat = PatternInput(method="shrinkage", vertices=v, edges=e, segments=segs, beam_width_mm=W, beam_height_mm=H,
                       alpha=0.78)
    model = build_model(pat)
    assert len(model.arc_mm) == len(e)  # one stepped element per beam
    force = np.zeros((len(v), 3))
    force[3] = (2e-4, -1e-4, 3e-4)
    force[2] = (0.0, 1e-4, -2e-4)
    res = solve_morph(model, node_force_n=force, clamped=[0], steps=1)
    got = res.x - model.nodes

    mat = Material()
    fe = Pynite.FEModel3D()
    fe.add_material("solid", mat.e_mpa, mat.g_mpa, mat.nu, 1.24e-6)
    fe.add_material("porous", rho * mat.e_mpa, rho * mat.g_mpa, mat.nu, 1.24e-6)
    fe.add_section("beam", *section(W, H))
    p3 = np.column_stack([v, np.zeros(len(v))])
    for i, p in enumerate(p3):
        fe.add_node(f"N{i}", *map(float, p))
    for k, (a, b) in enumerate(e):
        u = (p3[b] - p3[a]) / lengths[k]
        cuts = [f"N{a}", f"E{k}a", f"E{k}b", f"N{b}"]
        fe.add_node(cuts[1], *map(float, p3[a] + zone * u))
        fe.add_node(cuts[2], *map(float, p3[b] - zone * u))
        for s, (n0, n1) in enumerate(zip(cuts, cuts[1:])):
            name = f"M{k}{s}"
            fe.add_member(name, n0, n1, "solid" if s == 1 else "porous", "beam")
            axes = fe.members[name].T()[:3, :3]
            up = local_axes(p3[a][None], p3[b][None], np.array([[0.0, 0.0, 1.0]]))[0, 2]
            angle = math.degrees(math.atan2(np.cross(axes[2], up) @ axes[0], axes[2] @ up))
            for sense in (1, -1):
                fe.delete_member(name)
                fe.add_member(name, n0, n1, "solid" if s == 1 else "porous", "beam", rotation=sense * angle)
                if fe.members[name].T()[2, :3] @ up > 0.999999:
                    break
            assert fe.members[name].T()[2, :3] @ up == pytest.approx(1.0, abs=1e-6)
    fe.def_support("N0", True, True, True, True, True, True)
    for i, f in enumerate(force):
        for axis, value in zip("XYZ", f):
            if value:
                fe.add_node_load(f"N{i}", f"F{axis}", float(value))
    fe.analyze_linear(check_statics=False)
    theirs = np.array([[fe.nodes[f"N{i}"].DX["Combo 1"], fe.nodes[f"N{i}"].DY["Combo 1"],
                        fe.nodes[f"N{i}"].DZ["Combo 1"]] for i in range(len(v))])
    assert np.abs(got - theirs).max() <= 2e-3 * np.abs(theirs).max()
