"""Toolpaths on hand-built patterns: raster directions, spacing, overlap, layers, order.

The pattern builders here are shared with tests/test_gcode.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.errors import UserError
from fourdmesh.pattern.model import Block, BlockKind, FlatMesh, Pattern
from fourdmesh.profile import load_profile
from fourdmesh.fabrication.toolpath import plan_toolpaths

W = 7.3  # beam width, mm
H = 4.0  # beam height, mm
LAYER = 0.2


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def rect(x0, x1, width=W, angle=0.0, origin=(0.0, 0.0)):
    """CCW rectangle from x0 to x1 along a beam axis at ``angle`` through ``origin``."""
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]]) * width / 2
    o = np.asarray(origin, dtype=float)
    a, b = o + x0 * u, o + x1 * u
    return np.array([a - n, b - n, b + n, a + n])


def make_pattern(blocks, n_layers=int(round(H / LAYER))):
    flat = FlatMesh("shrinkage", np.zeros((2, 2)), np.array([[0, 1]]), np.ones(1), np.zeros(1))
    one = np.zeros(1)
    return Pattern(flat=flat, blocks=blocks, beam_width_mm=W, beam_height_mm=n_layers * LAYER,
                   layer_height_mm=LAYER, n_layers=n_layers, actuator_length_mm=one, required_mm=one,
                   available_mm=one, feasible=np.ones(1, dtype=bool))


def beam_blocks(angle=0.0, origin=(0.0, 0.0), ends=(0.0, 10.0, 50.0, 60.0), layers=(0, 20), edge=0):
    """passive | actuator | passive along one beam: perpendicular, parallel, perpendicular rasters."""
    a, b, c, d = ends
    return [
        Block(BlockKind.PASSIVE, rect(a, b, angle=angle, origin=origin), layers, angle + math.pi / 2, 1.0, edge),
        Block(BlockKind.ACTUATOR, rect(b, c, angle=angle, origin=origin), layers, angle, 1.0, edge),
        Block(BlockKind.PASSIVE, rect(c, d, angle=angle, origin=origin), layers, angle + math.pi / 2, 1.0, edge),
    ]


def beam_pattern(angle=0.0):
    return make_pattern(beam_blocks(angle))


def segments(paths, kind=None):
    """(k, 2, 2) straight pieces of the extrusion paths (optionally of one kind)."""
    out = []
    for p in paths:
        if p.extrude and (kind is None or p.kind is kind):
            out.extend(np.stack([p.points[:-1], p.points[1:]], axis=1))
    return np.array(out)


def long_lines(paths, kind, min_mm=2.0):
    seg = segments(paths, kind)
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    return seg[length >= min_mm]


def directions_deg(seg):
    d = seg[:, 1] - seg[:, 0]
    return np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180


# -- directions, spacing -----------------------------------------------------------

@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 90.0, 137.0])
def test_actuator_lines_run_along_the_beam_and_passive_lines_across(profile, angle_deg):
    angle = math.radians(angle_deg)
    tp = plan_toolpaths(beam_pattern(angle), profile)
    paths = tp.layers[3].paths
    act = directions_deg(long_lines(paths, BlockKind.ACTUATOR))
    pas = directions_deg(long_lines(paths, BlockKind.PASSIVE))
    assert len(act) >= 6 and len(pas) >= 6
    along, across = angle_deg % 180, (angle_deg + 90) % 180
    circ = lambda a, b: np.minimum(np.abs(a - b), 180 - np.abs(a - b))  # noqa: E731
    assert circ(act, along).max() < 1e-6
    assert circ(pas, across).max() < 1e-6


def test_solid_spacing_is_one_line_width_edge_to_edge(profile):
    w = profile.process.line_width_mm
    tp = plan_toolpaths(beam_pattern(), profile)
    lines = long_lines(tp.layers[0].paths, BlockKind.ACTUATOR)
    ys = np.unique(np.round(lines[:, 0, 1], 6))
    gaps = np.diff(ys)
    assert np.ptp(gaps) < 1e-5  # even
    assert 0.9 * w <= gaps[0] <= 1.1 * w
    # The outer lines sit half a line inside the beam's sides: the bead ends on the outline.
    assert ys[0] == pytest.approx(-W / 2 + w / 2, abs=1e-3)
    assert ys[-1] == pytest.approx(W / 2 - w / 2, abs=1e-3)
    # Passive ends: first line half a line in from the beam's end.
    pas = long_lines(tp.layers[0].paths, BlockKind.PASSIVE)
    assert pas[:, :, 0].min() == pytest.approx(w / 2, abs=1e-3)
    assert pas[:, :, 0].max() == pytest.approx(60 - w / 2, abs=1e-3)


def test_adjacent_blocks_overlap_by_the_profiles_overlap(profile):
    w, o = profile.process.line_width_mm, profile.process.block_overlap_mm
    tp = plan_toolpaths(beam_pattern(), profile)
    paths = tp.layers[0].paths
    act = long_lines(paths, BlockKind.ACTUATOR)
    pas = long_lines(paths, BlockKind.PASSIVE)
    left_pas = pas[pas[:, 0, 0] < 30]
    right_pas = pas[pas[:, 0, 0] > 30]
    # Bead edges: a line's material reaches half a width beyond its centre / end point.
    act_lo, act_hi = act[:, :, 0].min() - w / 2, act[:, :, 0].max() + w / 2
    pas_left_hi = left_pas[:, :, 0].max() + w / 2
    pas_right_lo = right_pas[:, :, 0].min() - w / 2
    assert pas_left_hi - act_lo == pytest.approx(o, abs=1e-3)
    assert act_hi - pas_right_lo == pytest.approx(o, abs=1e-3)
    # ...and the interface sits in the middle of the overlap.
    assert (pas_left_hi + act_lo) / 2 == pytest.approx(10.0, abs=1e-3)


def test_no_overlap_setting_makes_blocks_just_touch(profile):
    prof = profile.model_copy(update={"process": profile.process.model_copy(update={"block_overlap_mm": 0.0})})
    w = prof.process.line_width_mm
    tp = plan_toolpaths(beam_pattern(), prof)
    act = long_lines(tp.layers[0].paths, BlockKind.ACTUATOR)
    assert act[:, :, 0].min() == pytest.approx(10 + w / 2, abs=1e-3)


def test_porous_joint_is_half_density_and_turns_every_layer(profile):
    w = profile.process.line_width_mm
    square = np.array([[0, 0], [20, 0], [20, 20], [0, 20]], dtype=float)
    pat = make_pattern([Block(BlockKind.JOINT, square, (0, 4), math.pi / 4, 0.5, -1, 0)], n_layers=4)
    tp = plan_toolpaths(pat, profile)
    dirs = [directions_deg(long_lines(tp.layers[k].paths, BlockKind.JOINT, min_mm=4)) for k in range(4)]
    assert np.allclose(dirs[0], 45) and np.allclose(dirs[2], 45)
    assert np.allclose(dirs[1], 135) and np.allclose(dirs[3], 135)
    # Spacing between neighbouring parallel lines: two line widths (one line, one gap).
    lines = long_lines(tp.layers[0].paths, BlockKind.JOINT, min_mm=4)
    normal = np.array([-1, 1]) / math.sqrt(2)
    offsets = np.unique(np.round(lines[:, 0] @ normal, 6))
    gaps = np.diff(offsets)
    assert np.ptp(gaps) < 1e-5
    assert 1.8 * w <= gaps[0] <= 2.2 * w
    # Half the ink of a solid fill of the same square (within the edge effects).
    solid = make_pattern([Block(BlockKind.PASSIVE, square, (0, 1), math.pi / 4, 1.0)], n_layers=1)
    ink = lambda t: sum(np.linalg.norm(np.diff(p.points, axis=0), axis=1).sum()  # noqa: E731
                        for p in t.layers[0].paths if p.extrude)
    assert ink(tp) / ink(plan_toolpaths(solid, profile)) == pytest.approx(0.5, abs=0.06)


def test_porous_beam_block_is_rastered_across_at_half_density(profile):
    w = profile.process.line_width_mm
    pat = make_pattern([Block(BlockKind.POROUS, rect(0, 40), (0, 2), math.pi / 2, 0.5, 0)], n_layers=2)
    tp = plan_toolpaths(pat, profile)
    lines = long_lines(tp.layers[0].paths, BlockKind.POROUS)
    assert np.allclose(directions_deg(lines), 90)
    xs = np.unique(np.round(lines[:, 0, 0], 6))
    assert np.diff(xs).mean() == pytest.approx(2 * w, rel=0.1)


# -- serpentine, layers ---------------------------------------------------------------

def test_each_block_is_one_serpentine_stroke(profile):
    w = profile.process.line_width_mm
    tp = plan_toolpaths(beam_pattern(), profile)
    layer = tp.layers[0]
    prints = [p for p in layer.paths if p.extrude]
    assert len(prints) == 3  # one continuous extrusion per (convex) block
    act = next(p for p in prints if p.kind is BlockKind.ACTUATOR).points
    d = np.diff(act, axis=0)
    rows, links = d[0::2], d[1::2]
    assert np.all(np.sign(rows[:-1, 0]) == -np.sign(rows[1:, 0]))  # alternating direction
    assert np.all(np.linalg.norm(links, axis=1) <= 1.2 * w)  # short links between rows
    # An even number of rows leaves the actuator on the side it entered: one travel back
    # across it is the only long one.
    hops = sorted(np.linalg.norm(p.points[-1] - p.points[0]) for p in layer.paths if not p.extrude)
    assert len(hops) == 2 and hops[0] < w and hops[1] < 40 + w


def test_layers_stack_to_the_beam_height(profile):
    pat = beam_pattern()
    tp = plan_toolpaths(pat, profile)
    assert len(tp.layers) == pat.n_layers == 20
    np.testing.assert_allclose([l.z_mm for l in tp.layers], LAYER * np.arange(1, 21))
    assert tp.layers[-1].z_mm == pytest.approx(H)
    for layer in tp.layers:
        assert {p.kind for p in layer.paths if p.extrude} == {BlockKind.PASSIVE, BlockKind.ACTUATOR}
        assert layer.height_mm == LAYER


def test_consecutive_layers_start_where_the_previous_ended(profile):
    tp = plan_toolpaths(beam_pattern(), profile)
    for below, above in zip(tp.layers[:-1], tp.layers[1:]):
        end = [p for p in below.paths if p.extrude][-1].points[-1]
        start = [p for p in above.paths if p.extrude][0].points[0]
        assert np.linalg.norm(end - start) < 1e-9


def test_blocks_print_only_on_their_own_layers(profile):
    # A bending actuator: the actuator on the bottom 12 layers, a constraint above it.
    act_rect = rect(10, 50)
    blocks = beam_blocks()[:1] + beam_blocks()[2:] + [
        Block(BlockKind.ACTUATOR, act_rect, (0, 12), 0.0, 1.0, 0),
        Block(BlockKind.CONSTRAINT, act_rect, (12, 20), math.pi / 2, 1.0, 0),
    ]
    tp = plan_toolpaths(make_pattern(blocks), profile)
    kinds = [{p.kind for p in l.paths if p.extrude} for l in tp.layers]
    assert all(BlockKind.ACTUATOR in k and BlockKind.CONSTRAINT not in k for k in kinds[:12])
    assert all(BlockKind.CONSTRAINT in k and BlockKind.ACTUATOR not in k for k in kinds[12:])
    con = long_lines(tp.layers[15].paths, BlockKind.CONSTRAINT)
    assert np.allclose(directions_deg(con), 90)


def test_block_narrower_than_a_line_still_prints_one_line(profile):
    w = profile.process.line_width_mm
    sliver = rect(0, 30, width=0.6 * w)
    tp = plan_toolpaths(make_pattern([Block(BlockKind.PASSIVE, sliver, (0, 1), 0.0, 1.0)], n_layers=1), profile)
    prints = [p for p in tp.layers[0].paths if p.extrude]
    assert len(prints) == 1
    assert np.allclose(prints[0].points[:, 1], 0.0, atol=1e-6)
    assert np.ptp(prints[0].points[:, 0]) == pytest.approx(30, abs=1e-3)


def test_concave_block_keeps_lines_inside(profile):
    w = profile.process.line_width_mm
    ell = np.array([[0, 0], [30, 0], [30, 10], [10, 10], [10, 30], [0, 30]], dtype=float)
    tp = plan_toolpaths(make_pattern([Block(BlockKind.PASSIVE, ell, (0, 1), 0.0, 1.0)], n_layers=1), profile)
    from shapely.geometry import LineString, Polygon

    inner = Polygon(ell).buffer(-w / 2 + 1e-3)
    for p in tp.layers[0].paths:
        if p.extrude:
            assert inner.covers(LineString(p.points))


def test_block_order_keeps_travel_short(profile):
    # 30 x 30 small separate squares listed in a scrambled order.
    rng = np.random.default_rng(3)
    cells = [(i, j) for i in range(30) for j in range(30)]
    rng.shuffle(cells)
    blocks = [Block(BlockKind.PASSIVE, rect(0, 5, width=5, origin=(12.0 * i, 12.0 * j + 2.5)), (0, 1), 0.0, 1.0)
              for i, j in cells]
    tp = plan_toolpaths(make_pattern(blocks, n_layers=1), profile)
    travel = sum(np.linalg.norm(p.points[-1] - p.points[0]) for p in tp.layers[0].paths if not p.extrude)
    listed = sum(np.linalg.norm(blocks[k + 1].outline[0] - blocks[k].outline[0]) for k in range(len(blocks) - 1))
    assert travel < 0.15 * listed
    # Close to the 7 mm gap between neighbouring squares for most hops.
    assert travel / (len(blocks) - 1) < 12.0


def test_inconsistent_patterns_are_refused(profile):
    bad = make_pattern(beam_blocks(layers=(0, 25)))
    with pytest.raises(UserError, match="layers 0..25 outside"):
        plan_toolpaths(bad, profile)
    nan = make_pattern([Block(BlockKind.PASSIVE, np.full((4, 2), np.nan), (0, 20), 0.0)])
    with pytest.raises(UserError, match="no valid outline"):
        plan_toolpaths(nan, profile)


def test_actuated_mesh_beads_stay_inside_the_pattern_and_every_block_prints(profile):
    """A small triangulated fan through actuate_shrinkage: joints, short and long beams."""
    from shapely.geometry import LineString, Polygon
    from shapely.ops import unary_union

    from fourdmesh.pattern import actuate

    ang = np.radians([0, 70, 150, 215, 290])
    verts = np.vstack([[0.0, 0.0], 60 * np.c_[np.cos(ang), np.sin(ang)]])
    edges = [(0, i) for i in range(1, 6)] + [(i, i % 5 + 1) for i in range(1, 6)]
    flat = FlatMesh("shrinkage", verts, np.array(edges), np.zeros(len(edges)), np.zeros(len(edges)))
    flat.target_length_mm = flat.flat_length_mm * 0.96
    pat = actuate.actuate_shrinkage(flat, alpha=0.8, layer_height_mm=0.2, beam_width_mm=W,
                                    beam_height_mm=1.0, profile=profile)
    assert any(b.kind is BlockKind.JOINT for b in pat.blocks)
    tp = plan_toolpaths(pat, profile)
    w = profile.process.line_width_mm
    outline = unary_union([Polygon(b.outline).buffer(1e-3) for b in pat.blocks])
    inside = outline.buffer(-w / 2 + 2e-3)
    for layer in tp.layers:
        for p in layer.paths:
            if p.extrude:
                assert inside.covers(LineString(p.points)) if len(p.points) > 1 else True
    # Every block with room for a line gets one: ink near each block's centre.
    pts = np.vstack([p.points for p in tp.layers[0].paths if p.extrude])
    for b in pat.blocks:
        poly = Polygon(b.outline)
        if poly.minimum_rotated_rectangle.length > 4 * w:
            assert shapely_any_within(pts, poly), b.kind


def shapely_any_within(pts, poly):
    import shapely

    return bool(shapely.contains_xy(poly, pts[:, 0], pts[:, 1]).any())


def _quad(draw_values):
    cx, cy, length, width, angle, skew = draw_values
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    # A trapezoid: the far end narrower or wider by ``skew``.
    return np.array([c - length / 2 * u - width / 2 * n, c + length / 2 * u - (width / 2 + skew) * n,
                     c + length / 2 * u + (width / 2 + skew) * n, c - length / 2 * u + width / 2 * n])


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(3, 40), st.floats(3, 12),
                        st.floats(0, math.pi), st.floats(-1, 1)),
       raster=st.floats(0, math.pi), solid=st.booleans(), across=st.booleans())
def test_any_quad_is_filled_inside_its_outline_without_gaps(profile, values, raster, solid, across):
    """Sparse fills at any angle; solid ones along or across the block, as the pattern uses them
    (at other angles a solid fill loses the grazing rows at tilted corners)."""
    from shapely.geometry import LineString, MultiLineString, Point, Polygon

    w = profile.process.line_width_mm
    outline = _quad(values)
    if solid:
        raster = values[4] + (math.pi / 2 if across else 0.0)
    density = 1.0 if solid else 0.5
    pat = make_pattern([Block(BlockKind.PASSIVE, outline, (0, 1), raster, density)], n_layers=1)
    paths = [p.points for p in plan_toolpaths(pat, profile).layers[0].paths if p.extrude]
    poly = Polygon(outline)
    inset = poly.buffer(-w / 2)
    assert paths
    ink = MultiLineString([LineString(p) for p in paths if len(p) > 1])
    assert poly.buffer(-w / 2 + 1e-3).covers(ink)  # every bead inside the block
    if inset.is_empty or inset.area < 1.0:
        return
    # No gaps: every point of the inset is near a line -- within half a spacing plus the
    # slack of spreading rows evenly and of dropped corner tips for a solid fill; within a
    # spacing for a sparse one, whose centred rows leave the corners of a tilted block bare.
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = inset.bounds
    probes = [Point(p) for p in rng.uniform([x0, y0], [x1, y1], (300, 2)) if inset.contains(Point(p))]
    spacing = w / density
    worst = max(ink.distance(p) for p in probes) if probes else 0.0
    assert worst <= (0.75 if solid else 1.0) * spacing + 0.1


def _random_rings(rng):
    """A random polygon with holes as rings: a blob (buffered random points) minus a few discs."""
    import shapely

    pts = rng.uniform(-15, 15, (int(rng.integers(2, 6)), 2))
    blob = shapely.buffer(shapely.multipoints(pts), float(rng.uniform(3, 9)), quad_segs=int(rng.integers(1, 5)))
    holes = shapely.buffer(shapely.multipoints(rng.uniform(-12, 12, (int(rng.integers(0, 3)), 2))), 1.5)
    poly = blob.difference(holes) if not holes.is_empty else blob
    polys = getattr(poly, "geoms", [poly])
    rings = [np.asarray(r.coords)[:-1] for p in polys for r in (p.exterior, *p.interiors)]
    return rings, poly


def test_batched_scanline_matches_one_job_at_a_time_and_a_shapely_clip():
    """The batch pads jobs with edges and rows that never cross: each job's segments must be exactly
    what it gets alone, and its rows must cover what shapely's clip of the same row lines covers."""
    import shapely

    from fourdmesh.fabrication.scanline import scan_segments

    rng = np.random.default_rng(7)
    jobs, polys = [], []
    for _ in range(40):
        rings, poly = _random_rings(rng)
        a = float(rng.uniform(0, math.pi))
        frame = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
        jobs.append((rings, frame, float(rng.choice([0.4, 0.8, 1.7])), bool(rng.integers(0, 2))))
        polys.append(poly)
    together = scan_segments(jobs, 0.05)
    for job, poly, segs in zip(jobs, polys, together):
        alone = scan_segments([job], 0.05)[0]
        assert np.array_equal(segs, alone)
        rings, frame, spacing, solid = job
        in_frame = shapely.affinity.affine_transform(poly, [*frame[0], *frame[1], 0, 0])
        ys = np.unique(segs[:, 0, 1])
        lo, hi = in_frame.bounds[1], in_frame.bounds[3]
        assert len(ys) and ys.min() >= lo and ys.max() <= hi
        if not solid:  # sparse rows sit exactly a spacing apart (a row may be empty between two parts)
            steps = np.diff(ys) / spacing
            assert np.allclose(steps, np.round(steps), atol=1e-6) and steps.min() > 0.5
        x0, x1 = in_frame.bounds[0] - 1, in_frame.bounds[2] + 1
        for y in ys:
            row = segs[segs[:, 0, 1] == y]
            mine = float(np.abs(row[:, 1, 0] - row[:, 0, 0]).sum())
            clip = in_frame.intersection(shapely.LineString([(x0, y), (x1, y)]))
            pieces = [g.length for g in getattr(clip, "geoms", [clip]) if g.length >= 0.05]
            assert mine == pytest.approx(sum(pieces), abs=1e-6)
        # Serpentine: consecutive rows run in opposite directions.
        dirs = [np.sign(segs[segs[:, 0, 1] == y][0, 1, 0] - segs[segs[:, 0, 1] == y][0, 0, 0]) for y in ys]
        assert all(a != b for a, b in zip(dirs, dirs[1:]))


def test_batched_ring_orientation_and_convexity_match_one_ring_at_a_time():
    """_ccw_rings / _convex_rings (rings of a size together) against _ccw / _is_convex, on random
    convex and star-shaped rings of 3-9 corners, either way round, some closed, some slivers."""
    from fourdmesh.fabrication.toolpath import _ccw, _ccw_rings, _convex_rings, _is_convex

    rng = np.random.default_rng(11)
    rings = []
    for _ in range(400):
        n = int(rng.integers(3, 10))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = rng.uniform(0.2, 1.0, n) if rng.random() < 0.5 else np.ones(n)
        ring = np.column_stack([np.cos(ang), np.sin(ang)]) * radius[:, None] * rng.uniform(1, 50)
        ring = ring + rng.uniform(-200, 200, 2)
        if rng.random() < 0.3:
            ring[:, 1] = ring[0, 1] + (ring[:, 1] - ring[0, 1]) * 1e-13  # a sliver: area near round-off
        if rng.random() < 0.5:
            ring = ring[::-1]
        if rng.random() < 0.3:
            ring = np.vstack([ring, ring[:1]])
        rings.append(ring)
    batched = _ccw_rings(rings)
    for ring, got in zip(rings, batched):
        np.testing.assert_array_equal(got, _ccw(ring))
    one = np.array([_is_convex(r) for r in batched])
    np.testing.assert_array_equal(_convex_rings(batched), one)
    assert 0 < one.sum() < len(one)  # both kinds were tried
