"""Actuator segmentation on hand-built flat meshes: lengths, block order, joints, feasibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.pattern import actuate
from fourdmesh import defaults
from fourdmesh.pattern.model import BlockKind, FlatMesh
from fourdmesh.profile import load_profile

W = 7.3


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def flat_mesh(vertices, edges, target, bend=None, method="shrinkage"):
    edges = np.asarray(edges, dtype=np.int64)
    return FlatMesh(method=method, vertices=np.asarray(vertices, dtype=float), edges=edges,
                    target_length_mm=np.asarray(target, dtype=float),
                    bend_angle_rad=np.zeros(len(edges)) if bend is None else np.asarray(bend, dtype=float))


def star(n_arms, length_mm, targets):
    """A centre vertex 0 with n arms of the given length at equal angles."""
    ang = np.arange(n_arms) * 2 * math.pi / n_arms
    verts = np.vstack([[0.0, 0.0], length_mm * np.c_[np.cos(ang), np.sin(ang)]])
    edges = [(0, i + 1) for i in range(n_arms)]
    return flat_mesh(verts, edges, targets)


def axial_span(block, p0, u):
    t = (block.outline - p0) @ u
    return float(t.min()), float(t.max())


def signed_area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def room(flat, profile):
    return actuate.beam_room(flat, W, profile)[1]


def area(poly):
    from shapely.geometry import Polygon

    return Polygon(poly).area


def mitred_lost_mm(gap_left_rad, gap_right_rad, core_mm, half=W / 2, n=200001):
    """Mean length a beam end loses to a mitre, integrated across the beam (independent of
    fourdmesh.pattern.joints): at offset y the end is at max(core, |y| / tan(gap / 2)) on that side."""
    y = np.linspace(0.0, half, n)
    lost = 0.0
    for gap in (gap_left_rad, gap_right_rad):
        x = np.full(n, core_mm) if gap >= math.pi else np.maximum(core_mm, y / math.tan(gap / 2))
        lost += np.trapezoid(x, y)
    return lost / (2 * half)


def shrink(flat, profile, alpha=0.8, layer=0.2):
    return actuate.actuate_shrinkage(flat, alpha=alpha, layer_height_mm=layer, beam_width_mm=W,
                                     beam_height_mm=4.0, profile=profile)


def test_actuator_length_is_the_papers_formula_and_shrinks_to_target(profile):
    flat = star(4, 100.0, [95.0, 97.0, 100.0, 90.0])
    alpha = 0.78
    pat = shrink(flat, profile, alpha=alpha)
    l0 = flat.flat_length_mm
    expected = (l0 - flat.target_length_mm) / (1 - alpha)
    np.testing.assert_allclose(pat.actuator_length_mm, expected, rtol=1e-12)
    np.testing.assert_allclose(l0 - (1 - alpha) * pat.actuator_length_mm, flat.target_length_mm, rtol=1e-12)
    # The printed actuator block is exactly that long.
    for e in range(4):
        acts = [b for b in pat.blocks if b.edge == e and b.kind is BlockKind.ACTUATOR]
        if expected[e] == 0:
            assert acts == []
            continue
        (blk,) = acts
        p0 = flat.vertices[0]
        u = flat.vertices[e + 1] / 100.0
        lo, hi = axial_span(blk, p0, u)
        assert hi - lo == pytest.approx(expected[e], rel=1e-9)


def test_blocks_run_passive_actuator_passive_centred_in_the_free_span(profile):
    flat = star(3, 80.0, [76.0, 78.0, 75.0])
    pat = shrink(flat, profile)
    geo, free = actuate.beam_room(flat, W, profile)
    p_end = actuate.passive_end_mm(profile)
    assert p_end == pytest.approx(profile.process.passive_end_mm)
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    for e in range(3):
        p0, u = flat.vertices[0], flat.vertices[e + 1] / 80.0
        beam = [b for b in pat.blocks if b.edge == e]
        assert [b.kind for b in beam] == [BlockKind.PASSIVE, BlockKind.ACTUATOR, BlockKind.PASSIVE]
        spans = [axial_span(b, p0, u) for b in beam]
        # Contiguous along the beam, no gaps or overlaps, and together the whole mitred beam.
        assert spans[0][1] == pytest.approx(spans[1][0])
        assert spans[1][1] == pytest.approx(spans[2][0])
        assert spans[2][1] == pytest.approx(80.0)  # the free end runs to its vertex
        merged = unary_union([Polygon(b.outline).buffer(1e-7) for b in beam])
        assert merged.area == pytest.approx(geo.area_mm2[e], rel=1e-5)
        # Equal passive ends, each at least the profile's passive end (times the width).
        assert area(beam[0].outline) == pytest.approx(area(beam[2].outline), rel=1e-6)
        assert area(beam[0].outline) >= p_end * W - 1e-9
        # The actuator's mean line length is the paper's l.
        assert area(beam[1].outline) / W == pytest.approx(pat.actuator_length_mm[e], rel=1e-6)
        for b in beam:
            assert signed_area(b.outline) > 0  # CCW
            assert b.layers == (0, 20)
        ang = math.atan2(u[1], u[0])
        assert beam[1].raster_angle_rad == pytest.approx(ang)  # actuator: along the axis
        assert math.cos(beam[0].raster_angle_rad - ang) == pytest.approx(0.0, abs=1e-12)  # passive: across
    # The room is the mean length less two passive ends; the 120-degree mitres are analytic.
    lost = mitred_lost_mm(2 * math.pi / 3, 2 * math.pi / 3, geo.core_mm)
    np.testing.assert_allclose(free, 80.0 - lost - 2 * p_end, rtol=1e-6)


def test_mitred_ends_follow_the_angle_between_beams(profile):
    # Three beams at 0, 40 and 200 degrees, free far ends: each beam end is cut on its own side
    # of the bisectors, the joint core at two line widths.
    ang = np.radians([0.0, 40.0, 200.0])
    gaps_left = np.radians([40.0, 160.0, 160.0])
    gaps_right = np.radians([160.0, 40.0, 160.0])
    verts = np.vstack([[0, 0], 50 * np.c_[np.cos(ang), np.sin(ang)]])
    flat = flat_mesh(verts, [(0, 1), (0, 2), (0, 3)], [50, 50, 50])
    geo, free = actuate.beam_room(flat, W, profile)
    assert geo.core_mm == pytest.approx(2 * profile.process.line_width_mm)
    lost = [mitred_lost_mm(gl, gr, geo.core_mm) for gl, gr in zip(gaps_left, gaps_right)]
    np.testing.assert_allclose(geo.mean_length_mm, 50.0 - np.array(lost), rtol=1e-6)
    # Much less than the square end a rectangle needs against its 40-degree neighbour.
    assert lost[0] < 0.6 * (W / 2) / math.tan(math.radians(20))
    pat = shrink(flat, profile)
    from shapely.geometry import Polygon

    (joint,) = [b for b in pat.blocks if b.kind is BlockKind.JOINT]
    polys = [Polygon(b.outline) for b in pat.blocks]
    assert all(p.is_valid and p.area > 0 for p in polys)
    assert polys[-1].contains(Polygon(joint.outline).centroid)
    overlap = sum(a.intersection(b).area for i, a in enumerate(polys) for b in polys[i + 1:])
    assert overlap < 1e-6  # no area printed twice


def test_joints_only_where_more_than_two_beams_meet(profile):
    # A path 0-1-2 (valence 1, 2, 1) plus a T at vertex 3 (valence 3).
    verts = [[0, 0], [60, 0], [60, 60], [200, 0], [260, 0], [140, 0], [200, 60]]
    edges = [(0, 1), (1, 2), (3, 4), (3, 5), (3, 6)]
    flat = flat_mesh(verts, edges, [58.0] * 5)
    pat = shrink(flat, profile)
    joints = [b for b in pat.blocks if b.kind is BlockKind.JOINT]
    assert [j.vertex for j in joints] == [3]
    (j,) = joints
    assert j.density == profile.process.joint_density
    assert signed_area(j.outline) > 0
    # The T's beams meet at 90 degrees: mitred at 45 degrees down to the joint's core; free
    # ends run to their vertex; the right-angle bend at vertex 1 is a plain mitre (no core).
    geo, _ = actuate.beam_room(flat, W, profile)
    core = geo.core_mm
    half_square = mitred_lost_mm(math.pi / 2, math.pi, core)  # a T arm next to the straight pair
    np.testing.assert_allclose(geo.mean_length_mm[[2, 3]], 60.0 - half_square, rtol=1e-6)
    np.testing.assert_allclose(geo.mean_length_mm[4], 60.0 - mitred_lost_mm(math.pi / 2, math.pi / 2, core),
                               rtol=1e-6)
    np.testing.assert_allclose(geo.mean_length_mm[[0, 1]], 60.0 - mitred_lost_mm(math.pi / 2, math.pi, 0.0),
                               rtol=1e-6)
    from shapely.geometry import Point, Polygon
    from shapely.ops import unary_union

    assert Polygon(j.outline).contains(Point(200, 0))
    # The bend at vertex 1 (valence 2) is a solid passive corner, not a joint.
    (corner,) = [b for b in pat.blocks if b.vertex == 1]
    assert corner.kind is BlockKind.PASSIVE and corner.density == 1.0 and signed_area(corner.outline) > 0
    # No area is printed twice, and the bend is closed: beams and corner make one piece.
    polys = [Polygon(b.outline) for b in pat.blocks if b.edge in (0, 1) or b.vertex == 1]
    overlap = sum(a.intersection(b).area for i, a in enumerate(polys) for b in polys[i + 1:])
    assert overlap < 1e-6
    merged = unary_union([p.buffer(1e-6) for p in polys])
    assert merged.geom_type == "Polygon" and merged.contains(Point(60, 0))


def test_infeasible_edge_reports_required_and_available_shrink(profile):
    alpha = 0.8
    flat = star(4, 40.0, [39.0, 39.0, 39.0, 30.0])  # the last edge must lose 10 mm of 40
    pat = shrink(flat, profile, alpha=alpha)
    free = room(flat, profile)
    np.testing.assert_allclose(pat.required_mm, 40.0 - flat.target_length_mm)
    np.testing.assert_allclose(pat.available_mm, (1 - alpha) * free)
    assert list(pat.infeasible_edges) == [3]
    assert pat.required_mm[3] == pytest.approx(10.0)
    assert pat.available_mm[3] < 10.0
    # Best effort: the printed actuator fills what is free between the passive ends.
    (blk,) = [b for b in pat.blocks if b.edge == 3 and b.kind is BlockKind.ACTUATOR]
    assert area(blk.outline) / W == pytest.approx(free[3], rel=1e-6)
    assert pat.actuator_length_mm[3] == pytest.approx(10.0 / (1 - alpha))  # what it would need


def test_layers_cover_the_beam_height(profile):
    flat = star(3, 80.0, [78.0] * 3)
    pat = actuate.actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.1, beam_width_mm=W,
                                    beam_height_mm=4.0, profile=profile)
    assert pat.n_layers == 40
    assert all(b.layers == (0, 40) for b in pat.blocks)


def test_alpha_outside_unit_interval_is_refused(profile):
    from fourdmesh.errors import UserError

    with pytest.raises(UserError, match="alpha"):
        shrink(star(3, 80.0, [78.0] * 3), profile, alpha=1.0)


# -- bending -------------------------------------------------------------------------

CURVE = [(2, math.radians(0.20)), (4, math.radians(0.45)), (6, math.radians(0.75)),
         (8, math.radians(1.00)), (10, 0.022)]


def bend(flat, profile, curve=CURVE):
    return actuate.actuate_bending(flat, curve=curve, layer_height_mm=0.2, beam_width_mm=W,
                                   beam_height_mm=4.0, profile=profile)


def bent_star(bends, length_mm=100.0):
    flat = star(len(bends), length_mm, [length_mm] * len(bends))
    flat.bend_angle_rad = np.asarray(bends, dtype=float)
    flat.method = "bending"
    return flat


def test_convex_bend_puts_the_constraint_on_top_concave_at_the_bottom(profile):
    flat = bent_star([0.3, -0.3, 0.0, 0.1])
    pat = bend(flat, profile)
    k, n = pat.params["actuator_layers"], pat.n_layers
    assert n == 20 and 0 < k < n

    def kinds(e):
        return {b.kind: b for b in pat.blocks if b.edge == e}

    convex, concave = kinds(0), kinds(1)
    assert convex[BlockKind.ACTUATOR].layers == (0, k)
    assert convex[BlockKind.CONSTRAINT].layers == (k, n)
    assert concave[BlockKind.ACTUATOR].layers == (n - k, n)
    assert concave[BlockKind.CONSTRAINT].layers == (0, n - k)
    for blocks in (convex, concave):
        np.testing.assert_allclose(blocks[BlockKind.ACTUATOR].outline, blocks[BlockKind.CONSTRAINT].outline)
        assert blocks[BlockKind.PASSIVE].layers == (0, n)
    # No bend: one porous beam, no actuator.
    straight = [b for b in pat.blocks if b.edge == 2]
    assert [b.kind for b in straight] == [BlockKind.POROUS]
    assert straight[0].density == profile.process.joint_density
    theta = pat.params["theta_rad_per_mm"]
    np.testing.assert_allclose(pat.actuator_length_mm, np.abs(flat.bend_angle_rad) / theta)
    assert pat.actuator_length_mm[2] == 0.0


def test_layer_count_is_the_smallest_that_covers_the_largest_bend(profile):
    flat = bent_star([0.3, 0.2, -0.1])
    free = room(flat, profile)
    need = float(np.max(np.abs(flat.bend_angle_rad) / free))
    expected = min(k for k, t in CURVE if t >= need)
    pat = bend(flat, profile)
    assert pat.params["actuator_layers"] == expected
    assert all(pat.feasible)
    # One count for the whole mesh: a smaller bend does not get fewer layers.
    acts = [b for b in pat.blocks if b.kind is BlockKind.ACTUATOR]
    assert {b.layers[1] - b.layers[0] for b in acts} == {expected}
    # A larger bend moves to a stronger count.
    stronger = bend(bent_star([0.6, 0.2, -0.1]), profile)
    assert stronger.params["actuator_layers"] > expected


def test_bends_beyond_the_curvature_limit_or_the_free_length_are_flagged(profile):
    # 100 mm arcs: 2.5 rad is 0.025/mm, beyond the paper's 0.022/mm.
    flat = bent_star([2.5, 0.5, 0.3])
    pat = bend(flat, profile)
    assert 0 in pat.params["too_curved_edges"]
    assert not pat.feasible[0]
    assert pat.required_mm[0] == pytest.approx(2.5)
    assert pat.available_mm[0] < 2.5
    assert pat.feasible[1] and pat.feasible[2]
    assert 2.5 / 100 > defaults.MAX_BENDING_CURVATURE_PER_MM


def test_no_calibration_point_leaves_a_constraint_layer(profile):
    from fourdmesh.errors import UserError

    with pytest.raises(UserError, match="constraint layer"):
        actuate.actuate_bending(bent_star([0.3, 0.2, 0.1]), curve=[(20, 0.02)], layer_height_mm=0.2,
                                beam_width_mm=W, beam_height_mm=4.0, profile=profile)


def test_nearly_parallel_beams_keep_their_joint_local_and_are_infeasible(profile):
    ang = np.radians([0.0, 3.0, 120.0, 240.0])
    verts = np.vstack([[0, 0], 40 * np.c_[np.cos(ang), np.sin(ang)]])
    flat = flat_mesh(verts, [(0, 1), (0, 2), (0, 3), (0, 4)], [35.0, 35.0, 39.0, 39.0])
    geo, _ = actuate.beam_room(flat, W, profile)
    # Each of the pair keeps its side of a 1.5-degree bisector: a sliver, little room.
    assert (geo.mean_length_mm[:2] < 0.6 * 40.0).all()
    pat = shrink(flat, profile)
    assert set(pat.infeasible_edges) == {0, 1}
    (joint,) = [b for b in pat.blocks if b.kind is BlockKind.JOINT]
    assert np.linalg.norm(joint.outline, axis=1).max() < 40.0


def test_a_stub_too_short_for_an_actuator_leaves_a_small_bend_to_its_joints(profile):
    # A T whose third arm is a 7.5 mm outline stub: a beam (longer than wide) but no room for
    # an actuator between the joint and its end. A 1-degree bend goes to the joint; a
    # 10-degree one is infeasible.
    # (Mitred ends leave a 7.5 mm arm 3.4 mm of room; passive ends of 3 mm take all of it.)
    verts = [[0, 0], [-60, 0], [60, 0], [0, 7.5]]
    edges = [(0, 1), (0, 2), (0, 3)]
    long_ends = profile.model_copy(update={"process": profile.process.model_copy(update={"passive_end_mm": 3.0})})
    flat = flat_mesh(verts, edges, [60, 60, 7.5], bend=np.radians([8.0, 8.0, 1.0]), method="bending")
    pat = bend(flat, profile)
    assert BlockKind.ACTUATOR in [b.kind for b in pat.blocks if b.edge == 2] and pat.feasible[2]
    for bend_deg, porous in ((1.0, True), (10.0, False)):
        flat = flat_mesh(verts, edges, [60, 60, 7.5], bend=np.radians([8.0, 8.0, bend_deg]), method="bending")
        pat = bend(flat, long_ends)
        stub = [b.kind for b in pat.blocks if b.edge == 2]
        if porous:
            assert stub == [BlockKind.POROUS] and pat.feasible[2]
            assert pat.params["absorbed_edges"] == [2]
        else:
            assert not pat.feasible[2] and pat.available_mm[2] == 0.0
            assert pat.params["absorbed_edges"] == []


def test_an_edge_shorter_than_the_beam_width_is_no_beam(profile):
    # The same T with a 3 mm stub: it prints nothing, and the vertex is a straight beam (no joint).
    verts = [[0, 0], [-60, 0], [60, 0], [0, 3]]
    flat = flat_mesh(verts, [(0, 1), (0, 2), (0, 3)], [59, 59, 3])
    pat = shrink(flat, profile)
    assert [b for b in pat.blocks if b.edge == 2 or b.vertex == 0] == []
    geo, _ = actuate.beam_room(flat, W, profile)
    np.testing.assert_allclose(geo.mean_length_mm[:2], 60.0)  # two beams in line: nothing to clear
    assert pat.feasible[:2].all()


def test_a_stretch_beyond_what_any_actuator_can_shrink_is_named(profile):
    flat = star(3, 100.0, [99.0, 99.0, 70.0])  # 100 / 70 = 1.43 > 1 / 0.78
    pat = shrink(flat, profile, alpha=0.78)
    assert 2 in pat.infeasible_edges
    assert any("1/alpha = 1.282" in n and "bending" in n for n in pat.notes)
    assert not any("1/alpha" in n for n in shrink(star(3, 100.0, [95.0] * 3), profile, alpha=0.78).notes)


@pytest.mark.parametrize("method", ["shrinkage", "bending"])
def test_a_stub_narrower_than_the_beam_is_never_infeasible(method, profile):
    # The T's 3 mm arm is no beam (it prints nothing), so its 10-degree bend or its 1 mm of
    # shrink cannot fall short: it is listed as a stub, not as an infeasible edge.
    verts = [[0, 0], [-60, 0], [60, 0], [0, 3]]
    edges = [(0, 1), (0, 2), (0, 3)]
    if method == "bending":
        flat = flat_mesh(verts, edges, [60, 60, 3], bend=np.radians([8.0, 8.0, 10.0]), method="bending")
        pat = bend(flat, profile)
    else:
        flat = flat_mesh(verts, edges, [59, 59, 2])
        pat = shrink(flat, profile)
    assert [b for b in pat.blocks if b.edge == 2] == []
    assert pat.feasible[2] and pat.params["stub_edges"] == [2]
    assert pat.actuator_length_mm[2] == 0.0
    assert any("shorter than the beam width" in n for n in pat.notes)


def test_the_curvature_limit_is_the_profiles(profile):
    # 0.5 rad over 100 mm is 0.005/mm: within the paper's 0.022/mm, beyond a stiffer material's 0.004.
    flat = bent_star([0.5, 0.3, 0.2])
    assert 0 not in bend(flat, profile).params["too_curved_edges"]
    stiff = profile.model_copy(update={"material": profile.material.model_copy(
        update={"max_bending_curvature_per_mm": 0.004})})
    pat = bend(flat, stiff)
    assert 0 in pat.params["too_curved_edges"] and not pat.feasible[0]
    assert pat.feasible[2]  # 0.2 rad over 100 mm: 0.002/mm, still within


def test_every_mitred_block_is_rastered_once(profile):
    # The toolpath stage rasters the mitred beams and the small joints: every block of some
    # size gets lines on its first layer, and each line lies in one block only.
    import shapely
    from shapely.geometry import Polygon

    from fourdmesh.fabrication.toolpath import plan_toolpaths

    ang = np.radians([0.0, 55.0, 130.0, 200.0, 290.0])
    verts = np.vstack([[0, 0], 45 * np.c_[np.cos(ang), np.sin(ang)]])
    edges = [(0, i + 1) for i in range(5)] + [(i + 1, (i + 1) % 5 + 1) for i in range(5)]
    l1 = 0.9 * np.linalg.norm(verts[[a for a, _ in edges]] - verts[[b for _, b in edges]], axis=1)
    pat = shrink(flat_mesh(verts, edges, l1), profile)
    tp = plan_toolpaths(pat, profile)
    polys = [Polygon(b.outline) for b in pat.blocks]
    tree = shapely.STRtree(polys)
    hits = np.zeros(len(polys), dtype=int)
    for path in tp.layers[0].paths:
        if not path.extrude:
            continue
        for a, c in zip(path.points[:-1], path.points[1:]):
            mid = shapely.Point((a + c) / 2)
            inside = [i for i in tree.query(mid) if polys[i].buffer(1e-6).contains(mid)]
            assert len(inside) <= 2  # on an interface at most its two blocks
            hits[inside[:1]] += 1
    w = profile.process.line_width_mm
    big = np.array([p.area > 4 * w * w for p in polys])
    assert (hits[big] > 0).all()
    assert any(b.kind is BlockKind.JOINT for b in pat.blocks)
