"""The load test's space frame against closed forms and against an independent frame program (PyNite)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.errors import UserError
from fourdmesh.simulate.frame import FrameModel, local_axes, solve_frame
from fourdmesh.simulate.loadcase import boundary_vertices, choose_loads, choose_supports
from fourdmesh.simulate.model import section

E, NU, W, H = 3500.0, 0.36, 7.3, 2.0


def straight_beam(n=10, L=200.0, up=(0.0, 0.0, 1.0)):
    nodes = np.column_stack([np.linspace(0, L, n + 1), np.zeros(n + 1), np.zeros(n + 1)])
    elements = np.column_stack([np.arange(n), np.arange(1, n + 1)])
    return nodes, elements, np.tile(up, (n, 1))


def frame(nodes, elements, up, supports, support_dofs, load_node, force):
    m = len(elements)
    return FrameModel(nodes=nodes, elements=elements, width_mm=np.full(m, W), height_mm=np.full(m, H),
                      up=np.asarray(up, float), e_mpa=E, nu=NU, supports=np.asarray(supports),
                      load_nodes=np.array([load_node]), load_forces_n=np.array([force], float),
                      support_dofs=None if support_dofs is None else np.asarray(support_dofs, bool))


@pytest.mark.parametrize("direction,axis", [((0, 0, -1.0), 2), ((0, -1.0, 0), 1)])
def test_simply_supported_beam_matches_pl3_over_48ei(direction, axis):
    nodes, el, up = straight_beam()
    P, L = 5.0, 200.0
    # Pin (all translations, and the twist) at one end, roller (across the beam) at the other.
    dofs = [[1, 1, 1, 1, 0, 0], [0, 1, 1, 0, 0, 0]]
    res = solve_frame(frame(nodes, el, up, [0, 10], dofs, 5, P * np.array(direction)))
    _, i_n, i_b, _ = section(W, H)
    I = i_n if axis == 2 else i_b
    assert abs(res.displacements[5, axis]) == pytest.approx(P * L**3 / (48 * E * I), rel=0.005)
    # The largest stress is the bending stress of the mid-span moment PL/4.
    S = I / ((H if axis == 2 else W) / 2)
    assert res.max_stress_mpa == pytest.approx(P * L / 4 / S, rel=0.005)
    assert res.max_displacement_node == 5


@pytest.mark.parametrize("direction,axis", [((0, 0, -1.0), 2), ((0, 1.0, 0), 1)])
def test_fixed_fixed_beam_matches_pl3_over_192ei(direction, axis):
    nodes, el, up = straight_beam()
    P, L = 5.0, 200.0
    res = solve_frame(frame(nodes, el, up, [0, 10], None, 5, P * np.array(direction)))
    _, i_n, i_b, _ = section(W, H)
    I = i_n if axis == 2 else i_b
    assert abs(res.displacements[5, axis]) == pytest.approx(P * L**3 / (192 * E * I), rel=0.005)
    S = I / ((H if axis == 2 else W) / 2)
    assert res.max_stress_mpa == pytest.approx(P * L / 8 / S, rel=0.005)  # end and mid-span moments PL/8


def test_axial_bar_stretches_pl_over_ea_and_its_stress_is_p_over_a():
    nodes, el, up = straight_beam(n=4, L=100.0)
    res = solve_frame(frame(nodes, el, up, [0], None, 4, [30.0, 0, 0]))
    assert res.displacements[4, 0] == pytest.approx(30.0 * 100.0 / (E * W * H), rel=1e-9)
    assert res.max_stress_mpa == pytest.approx(30.0 / (W * H), rel=1e-9)


def test_a_frame_held_nowhere_or_loose_is_refused():
    nodes, el, up = straight_beam(n=4)
    with pytest.raises(UserError, match="no supported node"):
        solve_frame(frame(nodes, el, up, [], None, 4, [0, 0, -1.0]))
    # Held only against translation at one node: it spins about that point.
    with pytest.raises(UserError, match="mechanism"):
        solve_frame(frame(nodes, el, up, [0], [[1, 1, 1, 0, 0, 0]], 4, [0, 0, -1.0]))


def random_frame(rng, n=9):
    nodes = rng.uniform(-100, 100, (n, 3))
    edges = {tuple(sorted((i, int(rng.integers(0, i))))) for i in range(1, n)}  # a spanning tree
    while len(edges) < n + 5:
        a, b = rng.choice(n, 2, replace=False)
        edges.add((int(min(a, b)), int(max(a, b))))
    el = np.array(sorted(edges))
    up = rng.normal(size=(len(el), 3))
    return nodes, el, local_axes(nodes[el[:, 0]], nodes[el[:, 1]], up)[:, 2]


def pynite_solution(nodes, el, up, supports, loads):
    """The same frame in PyNite, its member axes turned so that local z is our section's up."""
    Pynite = pytest.importorskip("Pynite")
    m = Pynite.FEModel3D()
    m.add_material("pla", E, E / (2 * (1 + NU)), NU, 1.24e-6)
    A, Iy, Iz, J = section(W, H)
    m.add_section("beam", A, Iy, Iz, J)
    for i, p in enumerate(nodes):
        m.add_node(f"N{i}", *map(float, p))
    for k, (a, b) in enumerate(el):
        name = f"M{k}"
        m.add_member(name, f"N{a}", f"N{b}", "pla", "beam")
        axes = m.members[name].T()[:3, :3]
        x, z0 = axes[0], axes[2]
        angle = math.degrees(math.atan2(np.cross(z0, up[k]) @ x, z0 @ up[k]))
        m.delete_member(name)
        m.add_member(name, f"N{a}", f"N{b}", "pla", "beam", rotation=angle)
        if abs(m.members[name].T()[2, :3] @ up[k]) < 0.999999:  # the other sense of PyNite's rotation
            m.delete_member(name)
            m.add_member(name, f"N{a}", f"N{b}", "pla", "beam", rotation=-angle)
        assert m.members[name].T()[2, :3] @ up[k] == pytest.approx(1.0, abs=1e-6)
    for s in supports:
        m.def_support(f"N{s}", True, True, True, True, True, True)
    for node, f in loads:
        for axis, value in zip("XYZ", f):
            m.add_node_load(f"N{node}", f"F{axis}", float(value))
    m.analyze_linear(check_statics=False)
    return np.array([[m.nodes[f"N{i}"].DX["Combo 1"], m.nodes[f"N{i}"].DY["Combo 1"],
                      m.nodes[f"N{i}"].DZ["Combo 1"], m.nodes[f"N{i}"].RX["Combo 1"],
                      m.nodes[f"N{i}"].RY["Combo 1"], m.nodes[f"N{i}"].RZ["Combo 1"]] for i in range(len(nodes))])


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_random_3d_frames_agree_with_pynite(seed):
    rng = np.random.default_rng(seed)
    nodes, el, up = random_frame(rng)
    supports = [0, 1]
    loads = [(int(k), rng.normal(size=3) * 10) for k in rng.choice(np.arange(2, len(nodes)), 3, replace=False)]
    fm = FrameModel(nodes=nodes, elements=el, width_mm=np.full(len(el), W), height_mm=np.full(len(el), H), up=up,
                    e_mpa=E, nu=NU, supports=np.array(supports), load_nodes=np.array([n for n, _ in loads]),
                    load_forces_n=np.array([f for _, f in loads]))
    ours = solve_frame(fm).displacements
    theirs = pynite_solution(nodes, el, up, supports, loads)
    scale = np.abs(theirs).max(axis=0)
    assert np.abs(ours - theirs).max(axis=0) == pytest.approx(np.zeros(6), abs=1e-6 * scale.max())
    assert np.abs(ours - theirs).max() <= 1e-6 * np.abs(theirs).max()


def grid(n):
    xy = np.array([(i, j) for j in range(n) for i in range(n)], float) * 10.0
    edges = [(j * n + i, j * n + i + 1) for j in range(n) for i in range(n - 1)]
    edges += [(j * n + i, (j + 1) * n + i) for j in range(n - 1) for i in range(n)]
    edges += [(j * n + i, (j + 1) * n + i + 1) for j in range(n - 1) for i in range(n - 1)]  # triangulated
    return xy, np.array(edges)


@pytest.mark.parametrize("n", [3, 5, 8])
def test_boundary_of_a_grid_is_its_outer_ring_and_its_corners_the_four_corners(n):
    xy, edges = grid(n)
    rim = boundary_vertices(xy, edges)
    on_rim = {k for k, (x, y) in enumerate(xy) if x in (0, 10 * (n - 1)) or y in (0, 10 * (n - 1))}
    assert set(rim.tolist()) == on_rim
    pos = np.column_stack([xy, np.zeros(len(xy))])
    corners = choose_supports("corners", xy, edges, pos)
    assert set(corners.tolist()) == {0, n - 1, n * (n - 1), n * n - 1}


def test_lowest_supports_and_load_positions():
    xy, edges = grid(5)
    z = -((xy[:, 0] - 20) ** 2 + (xy[:, 1] - 20) ** 2) / 100  # a dome: the rim is lowest
    pos = np.column_stack([xy, z])
    low = choose_supports("lowest", xy, edges, pos)
    assert set(low.tolist()) == {0, 4, 20, 24}  # the four corners are lowest
    nodes, forces = choose_loads("center", 12.0, pos, low)
    assert nodes.tolist() == [12] and forces.tolist() == [[0, 0, -12.0]]
    nodes, forces = choose_loads("top", 12.0, pos, low)
    assert nodes.tolist() == [12]
    nodes, forces = choose_loads("all", 12.0, pos, low)
    assert len(nodes) == 21 and forces[:, 2].sum() == pytest.approx(-12.0) and 0 not in nodes
    with pytest.raises(UserError, match="--load"):
        choose_loads("center", -1.0, pos, low)
    with pytest.raises(UserError, match="unknown support"):
        choose_supports("edges", xy, edges, pos)
