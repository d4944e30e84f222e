"""Bending-method geometry (fourdmesh.flatten.chebyshev): each stage alone, then end to end."""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.errors import SurfaceError, UserError
from fourdmesh.flatten import chebyshev as ch
from fourdmesh.mesh.surface import Surface


def _plane_query(size_mm=200.0, n=4):
    s = samples.plane(size_mm, n)
    return s, ch.MeshQuery(s.vertices, s.faces)


def _surface_distance(surface: Surface, points: np.ndarray) -> np.ndarray:
    return ch.MeshQuery(surface.vertices, surface.faces).closest(points)[0]


# ---------------------------------------------------------------- small pieces


def test_circle_circle_picks_the_side_away_from_d():
    A, B = np.array([[0.0, 0.0]]), np.array([[6.0, 0.0]])
    D = np.array([[3.0, -4.0]])
    p, ok = ch.circle_circle(A, B, np.array([5.0]), np.array([5.0]), D)
    assert ok[0]
    np.testing.assert_allclose(p[0], [3.0, 4.0], atol=1e-12)
    p, ok = ch.circle_circle(A, B, np.array([5.0]), np.array([5.0]), -D)
    np.testing.assert_allclose(p[0], [3.0, -4.0], atol=1e-12)


def test_circle_circle_reports_circles_that_do_not_meet():
    A, B, D = np.zeros((2, 2)), np.array([[10.0, 0.0], [1.0, 0.0]]), np.array([[5.0, -1.0], [0.5, -1.0]])
    _, ok = ch.circle_circle(A, B, np.array([4.0, 5.0]), np.array([4.0, 1.0]), D)  # apart; one inside
    assert not ok.any()


def test_flat_net_edges_have_their_lengths_for_every_edge():
    rng = np.random.default_rng(3)
    n = 15
    li = rng.uniform(9.0, 11.0, (n - 1, n))
    lj = rng.uniform(9.0, 11.0, (n, n - 1))
    xy, placed = ch.flat_net(li, lj, (7, 7), 0.5 * np.pi)
    assert placed.all()
    got_i = np.linalg.norm(xy[1:] - xy[:-1], axis=-1)
    got_j = np.linalg.norm(xy[:, 1:] - xy[:, :-1], axis=-1)
    assert np.max(np.abs(got_i / li - 1)) < 1e-9
    assert np.max(np.abs(got_j / lj - 1)) < 1e-9


def test_flat_net_equal_lengths_give_the_square_grid():
    n = 9
    xy, placed = ch.flat_net(np.full((n - 1, n), 2.0), np.full((n, n - 1), 2.0), (4, 4))
    i, j = np.meshgrid(np.arange(n) - 4, np.arange(n) - 4, indexing="ij")
    np.testing.assert_allclose(xy, 2.0 * np.stack([i, j], axis=-1), atol=1e-9)


def test_flat_net_marks_unplaceable_nodes_instead_of_failing():
    n = 7
    li = np.full((n - 1, n), 10.0)
    lj = np.full((n, n - 1), 10.0)
    li[4, 5] = 40.0  # edge (4,5)-(5,5): node (5,5) cannot reach both neighbours
    xy, placed = ch.flat_net(li, lj, (3, 3))
    assert not placed[5, 5] and not placed[6, 6]  # and what depends on it
    assert placed[5, 4] and placed[4, 5]
    assert np.isnan(xy[5, 5]).all()


def test_compass_step_on_a_plane_lands_at_spacing_from_both_and_away_from_d():
    _, q = _plane_query()
    A, B, D = np.array([[10.0, 0, 0]]), np.array([[0.0, 10, 0]]), np.zeros((1, 3))
    x, ok = ch.compass_step(q, A, B, D, 10.0, tol_mm=1e-9)
    assert ok[0]
    np.testing.assert_allclose(x[0], [10.0, 10.0, 0.0], atol=1e-9)


def test_compass_step_stops_where_no_intersection_exists():
    _, q = _plane_query(size_mm=40.0)
    A, B, D = np.array([[15.0, -5, 0]]), np.array([[15.0, 5, 0]]), np.array([[5.0, 0, 0]])
    x, ok = ch.compass_step(q, A, B, D, np.sqrt(125.0), tol_mm=1e-9)
    assert not ok[0] and np.isnan(x[0]).all()  # the node would be at (25, 0): off the 40 mm plane
    x, ok = ch.compass_step(q, A, B, np.array([[25.0, 0, 0]]), np.sqrt(125.0), tol_mm=1e-9)
    assert ok[0]  # with the diagonal neighbour on the other side it lands, away from it
    np.testing.assert_allclose(x[0], [5.0, 0, 0], atol=1e-9)
    _, ok = ch.compass_step(q, A, B, D, 4.0, tol_mm=1e-9)  # A and B farther apart than 2 spacings
    assert not ok[0]


def test_seed_curve_on_a_cylinder_follows_the_circumference_and_the_ruling():
    R = 60.0
    s = samples.cylinder_patch(R, 2.0, 100.0, n=40)
    q = ch.MeshQuery(s.vertices, s.faces)
    seeds = ch.seed_curves(q, np.zeros(3), np.array([[1.0, 0, 0], [0, 1.0, 0]]), 5.0, 30, tol_mm=1e-9)
    around, along = seeds[0], seeds[1]
    around = around[np.isfinite(around[:, 0])]
    along = along[np.isfinite(along[:, 0])]
    assert len(around) > 10 and len(along) > 8
    assert np.abs(around[:, 1]).max() < 1e-6  # a geodesic around a cylinder stays in its plane
    assert np.abs(along[:, [0, 2]]).max() < 1e-6  # and one along it stays on the ruling
    steps = np.linalg.norm(np.diff(around, axis=0), axis=1)
    np.testing.assert_allclose(steps, 5.0, rtol=1e-9)


def test_fitted_vertex_frames_on_an_irregular_sphere_mesh():
    R = 100.0
    rng = np.random.default_rng(5)
    s = samples.spherical_cap(R, 0.6, n=16)
    jitter = rng.normal(0, 0.25, s.vertices.shape)  # uneven triangles, still on the sphere
    v = s.vertices + jitter + [0, 0, R]
    v = v / np.linalg.norm(v, axis=1)[:, None] * R - [0, 0, R]
    q_plain = ch.MeshQuery(v, s.faces, fit_normals=False)
    q = ch.MeshQuery(v, s.faces)
    radial = (v + [0, 0, R]) / R
    err = lambda n: np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, radial), -1, 1)))
    assert np.median(err(q.vertex_normals)) < 0.2 * np.median(err(q_plain.vertex_normals))
    assert np.nanmedian(q.vertex_curvature) == pytest.approx(1 / R, rel=0.02)


def test_extend_surface_keeps_the_original_and_continues_a_plane_flat():
    s = samples.plane(100.0, 10)
    ext = ch.extend_surface(s, 30.0)
    V = ext.surface.vertices
    np.testing.assert_array_equal(ext.surface.faces[: len(s.faces)], s.faces)
    np.testing.assert_array_equal(V[: len(s.vertices)], s.vertices)
    assert np.abs(V[:, 2]).max() < 1e-9
    assert V[:, 0].max() == pytest.approx(80.0) and V[:, 1].min() == pytest.approx(-80.0)
    assert len(ext.outline) == 40


def test_extend_surface_continues_a_sphere_on_the_sphere():
    R = 100.0
    s = samples.spherical_cap(R, 0.5, n=24)
    ext = ch.extend_surface(s, 30.0)
    r = np.linalg.norm(ext.surface.vertices + [0, 0, R], axis=1)
    assert np.abs(r - R).max() < 0.05  # the curvature is continued, not the tangent plane
    reach = np.linalg.norm(ext.surface.vertices[:, :2], axis=1).max() - np.linalg.norm(s.vertices[:, :2], axis=1).max()
    assert reach > 20.0


def test_extend_surface_winding_matches_the_original():
    s = samples.saddle(120.0, 20.0, n=20)
    ext = ch.extend_surface(s, 20.0)
    q = ch.MeshQuery(ext.surface.vertices, ext.surface.faces)
    assert (q.face_normals[:, 2] > 0).all()


def test_chebyshev_net_on_a_plane_is_the_square_lattice():
    s = samples.plane(100.0, 10)
    ext = ch.extend_surface(s, 20.0)
    net = ch.chebyshev_net(ext, 10.0, np.zeros(3), (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    P = net.points[net.placed]
    assert np.abs(P[:, 2]).max() < 1e-9
    np.testing.assert_allclose(P[:, :2] / 10.0, np.round(P[:, :2] / 10.0), atol=1e-9)
    assert net.placed.sum() == 15 * 15  # 70 mm each way from the centre: 7 steps, no further
    e = net.edges
    np.testing.assert_allclose(np.linalg.norm(net.nodes[e[:, 1]] - net.nodes[e[:, 0]], axis=1), 10.0, rtol=1e-9)


def test_chebyshev_net_on_a_saddle_has_equal_edges_on_the_surface():
    s = samples.saddle(160.0, 25.0, n=30)
    ext = ch.extend_surface(s, 24.0)
    q = ch.MeshQuery.of(ext)
    c, d1, d2 = ch.net_frame(s, q)
    net = ch.chebyshev_net(ext, 8.0, c, (d1, d2), query=q)
    e = net.edges
    np.testing.assert_allclose(np.linalg.norm(net.nodes[e[:, 1]] - net.nodes[e[:, 0]], axis=1), 8.0, rtol=1e-9)
    assert q.closest(net.points[net.placed])[0].max() < 1e-6 * q.size_mm
    # It covers the original: every original vertex within one cell of a node.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(net.points[net.placed]).query(s.vertices)
    assert d.max() < 8.0


def test_trim_net_keeps_moves_and_deletes_by_the_rules():
    s = samples.plane(100.0, 10)
    ext = ch.extend_surface(s, 36.0)
    net = ch.chebyshev_net(ext, 12.0, np.zeros(3), (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    t = ch.trim_net(net, ext)
    L = np.linalg.norm(t.nodes[t.edges[:, 1]] - t.nodes[t.edges[:, 0]], axis=1)
    moved = t.grid_id[t.edges[:, 1]] < 0
    np.testing.assert_allclose(L[~moved], 12.0, rtol=1e-9)  # equal edges inside
    assert (L[moved] < 12.0).all() and (L[moved] > 0).all()  # shorter at the outline
    np.testing.assert_allclose(L[moved], 50.0 - 48.0)  # nodes at +-48 mm, outline at +-50 mm
    assert np.abs(t.nodes[:, :2]).max() <= 50.0 + 1e-9  # nothing outside survives
    outline_pts = t.nodes[t.on_outline]
    assert np.isclose(np.abs(outline_pts[:, :2]).max(axis=1), 50.0).all()
    assert len(t.faces) == 8 * 8
    assert t.stats.trimmed_edges == 4 * 9 and t.stats.open_edges == 0


def test_edge_arcs_on_a_sphere_have_central_angle_chord_over_r():
    R = 120.0
    s = samples.spherical_cap(R, 0.5, n=30)
    q = ch.MeshQuery(s.vertices, s.faces)
    c, d1, d2 = ch.net_frame(s, q)
    net = ch.chebyshev_net(s, 9.0, c, (d1, d2), query=q)
    arcs = ch.edge_arcs(net, s)
    assert (arcs.bend_angle_rad > 0).all()  # convex: centre below
    np.testing.assert_allclose(arcs.bend_angle_rad, arcs.chord_mm / R, rtol=0.005)
    np.testing.assert_allclose(arcs.length_mm, R * arcs.bend_angle_rad, rtol=0.005)


def test_arc_of_a_straight_edge_is_its_chord():
    s, q = _plane_query()
    arcs = ch.arcs_between(q, np.array([[0.0, 0, 0]]), np.array([[7.0, 3, 0]]))
    assert arcs.bend_angle_rad[0] == 0.0
    assert arcs.length_mm[0] == pytest.approx(np.hypot(7, 3), rel=1e-12)


# ---------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def flats():
    return {
        "plane": (samples.plane(100.0, 20), ch.flatten_bending(samples.plane(100.0, 20), spacing_mm=12.0)),
        "cylinder": (s := samples.cylinder_patch(80.0, 1.4, 110.0, n=36), ch.flatten_bending(s, spacing_mm=9.0)),
        "cap": (c := samples.spherical_cap(100.0, 0.6, n=30), ch.flatten_bending(c, spacing_mm=10.0)),
        "saddle": (d := samples.saddle(200.0, 30.0, n=40), ch.flatten_bending(d, spacing_mm=12.0)),
    }


def test_plane_gives_a_square_grid_with_no_bending(flats):
    s, f = flats["plane"]
    assert f.method == "bending" and f.faces.shape[1] == 4
    assert (f.bend_angle_rad == 0).all()
    np.testing.assert_allclose(f.vertices, f.vertices_3d[:, :2], atol=1e-9)  # flat == the plane itself
    inner = f.target_length_mm > 11.0
    np.testing.assert_allclose(f.target_length_mm[inner], 12.0, rtol=1e-9)
    grid = f.vertices[np.abs(f.vertices).max(axis=1) < 49.0]
    np.testing.assert_allclose(grid / 12.0, np.round(grid / 12.0), atol=1e-9)
    assert len(f.faces) == 64 and f.info.flat.unplaced_nodes == 0


def test_cylinder_bends_one_way_along_its_curve_only(flats):
    s, f = flats["cylinder"]
    d = f.vertices_3d[f.edges[:, 1]] - f.vertices_3d[f.edges[:, 0]]
    along_axis = np.abs(d[:, 1]) > np.hypot(d[:, 0], d[:, 2])
    curved = f.bend_angle_rad[~along_axis]
    assert (curved > 0).all()  # around the cylinder, centre below: convex
    assert np.abs(f.bend_angle_rad[along_axis]).max() < 0.01 * curved.max()
    curved = ~along_axis
    stub = f.target_length_mm < 0.25 * 9.0  # a stub cut at the outline's corner sees the facets most
    np.testing.assert_allclose(f.bend_angle_rad[curved & ~stub], f.target_length_mm[curved & ~stub] / 80.0, rtol=0.01)
    np.testing.assert_allclose(f.bend_angle_rad[curved], f.target_length_mm[curved] / 80.0, rtol=0.08)


def test_sphere_cap_bends_all_one_way(flats):
    _, f = flats["cap"]
    assert (f.bend_angle_rad > 0).all()
    assert f.info.arcs.concave_edges == 0 and f.info.arcs.convex_edges == len(f.edges)
    k = f.bend_angle_rad / f.target_length_mm
    np.testing.assert_allclose(k, 1 / 100.0, rtol=0.01)  # short edges at the outline too
    assert not f.info.exceeds_curvature_limit


def test_saddle_has_convex_and_concave_edges_by_direction(flats):
    _, f = flats["saddle"]
    d = f.vertices_3d[f.edges[:, 1]] - f.vertices_3d[f.edges[:, 0]]
    along_x = np.abs(d[:, 0]) > np.abs(d[:, 1])
    # z = h (x^2 - y^2): along x it curves up (concave, -), along y down (convex, +).
    assert (f.bend_angle_rad[along_x] < 0).all()
    assert (f.bend_angle_rad[~along_x] > 0).all()
    assert f.info.arcs.convex_edges > 0 and f.info.arcs.concave_edges > 0


@pytest.mark.parametrize("name", ["plane", "cylinder", "cap", "saddle"])
def test_flat_edge_lengths_equal_arc_lengths(flats, name):
    _, f = flats[name]
    assert f.info.flat.unplaced_nodes == 0
    rel = np.abs(f.flat_length_mm - f.target_length_mm) / f.target_length_mm
    assert rel.max() < 1e-6
    assert (f.target_length_mm >= np.linalg.norm(
        f.vertices_3d[f.edges[:, 1]] - f.vertices_3d[f.edges[:, 0]], axis=1) - 1e-9).all()  # arc >= chord


@pytest.mark.parametrize("name", ["plane", "cylinder", "cap", "saddle"])
def test_every_node_lies_on_the_surface_and_trimmed_nodes_on_the_outline(flats, name):
    s, f = flats[name]
    size = np.linalg.norm(np.ptp(s.vertices, axis=0))
    assert _surface_distance(s, f.vertices_3d).max() < 1e-6 * size
    ext = ch.extend_surface(s, 1.0)  # only for its outline polyline
    moved_ends = f.valence == 1
    assert moved_ends.sum() > 0
    d_outline = ch.outline_distance(ext, f.vertices_3d[moved_ends])[0]
    assert d_outline.max() < 1e-6 * size
    assert f.info.flat.outline_nodes >= moved_ends.sum()


def test_tight_sphere_is_flagged_beyond_the_curvature_limit():
    f = ch.flatten_bending(samples.spherical_cap(35.0, 0.8, n=20), spacing_mm=5.0)
    assert f.info.exceeds_curvature_limit
    assert f.info.arcs.max_arc_curvature_per_mm > 0.022
    assert any("0.022/mm" in note for note in f.info.notes)


@pytest.mark.parametrize("spacing", [0.0, -3.0, float("nan"), float("inf"), "10", True])
def test_bad_spacing_is_refused_in_one_line(spacing):
    with pytest.raises(UserError) as e:
        ch.flatten_bending(samples.plane(100.0, 4), spacing_mm=spacing)
    assert "\n" not in str(e.value) and "spacing" in str(e.value)


def test_spacing_larger_than_the_surface_is_refused():
    with pytest.raises(UserError, match="too large"):
        ch.flatten_bending(samples.plane(100.0, 4), spacing_mm=60.0)


def test_closed_surface_is_refused():
    tet = Surface(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]]),
                  np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]), "tet.stl")
    with pytest.raises(SurfaceError, match="tet.stl"):
        ch.flatten_bending(tet, spacing_mm=2.0)


def test_bad_extension_cells_is_refused():
    with pytest.raises(UserError, match="extension_cells"):
        ch.flatten_bending(samples.plane(100.0, 4), spacing_mm=10.0, extension_cells=0)


def _rigid_residual_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between point sets a and b after the best rotation + translation (Kabsch)."""
    a0, b0 = a - a.mean(axis=0), b - b.mean(axis=0)
    u, _, vt = np.linalg.svd(a0.T @ b0)
    rot = u @ vt
    if np.linalg.det(rot) < 0:  # a mirror image is not the same pattern
        return float("inf")
    return float(np.linalg.norm(a0 @ rot - b0, axis=1).max())


def _l_shape(size_mm=100.0, n=20) -> Surface:
    """A plane with one quadrant cut away: an outline with a concave corner."""
    s = samples.plane(size_mm, n)
    cen = s.vertices[s.faces].mean(axis=1)
    faces = s.faces[~((cen[:, 0] > 0) & (cen[:, 1] > 0))]
    used, inverse = np.unique(faces, return_inverse=True)
    return Surface(s.vertices[used], inverse.reshape(-1, 3), "l_shape")


def test_concave_outline_is_trimmed_to_the_notch():
    s = _l_shape()
    f = ch.flatten_bending(s, spacing_mm=7.0)
    P = f.vertices_3d
    assert not ((P[:, 0] > 1e-9) & (P[:, 1] > 1e-9)).any()  # nothing left in the cut-away quadrant
    assert _rigid_residual_mm(f.vertices, P[:, :2]) < 1e-8  # the flat net is the plane's net, moved
    assert (f.bend_angle_rad == 0).all() and f.info.flat.unplaced_nodes == 0
    ends = P[f.valence == 1]
    # The notch's own corner (0, 0) lies on the outline too: an end may be trimmed to exactly there
    # (it is, with libigl 2.6's closest-point query).
    on_notch = ((np.isclose(ends[:, 0], 0) & (ends[:, 1] > -1e-9))
                | (np.isclose(ends[:, 1], 0) & (ends[:, 0] > -1e-9)))
    on_square = np.isclose(np.abs(ends).max(axis=1), 50.0)
    assert (on_notch | on_square).all() and on_notch.sum() > 0
    assert (f.flat_length_mm <= 7.0 + 1e-9).all()


def test_flat_quads_run_counter_clockwise(flats):
    for name in ("plane", "saddle", "cap"):
        _, f = flats[name]
        q = f.vertices[f.faces]
        x, y = q[..., 0], q[..., 1]
        area = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
        assert (area > 0).all(), name


def test_leaf_lampshade_bends_as_its_analytic_surface():
    # The demo sample is an irregular, coarse (about 9 mm) Delaunay mesh of a known quadric:
    # the arcs must measure the surface, not the facets.
    s = samples.leaf_lampshade()
    f = ch.flatten_bending(s, spacing_mm=10.0)
    P, e = f.vertices_3d, f.edges
    mid = 0.5 * (P[e[:, 0]] + P[e[:, 1]])
    t = (P[e[:, 1]] - P[e[:, 0]]) / np.linalg.norm(P[e[:, 1]] - P[e[:, 0]], axis=1)[:, None]
    fxx, fyy, fxy = -2 / 840.0, -2 / 460.0, 2e-4  # z = -x^2/840 - y^2/460 + 2e-4 x y (samples.py)
    fx = fxx * mid[:, 0] + fxy * mid[:, 1]
    fy = fyy * mid[:, 1] + fxy * mid[:, 0]
    k_true = -(fxx * t[:, 0] ** 2 + 2 * fxy * t[:, 0] * t[:, 1] + fyy * t[:, 1] ** 2) / np.sqrt(1 + fx**2 + fy**2)
    k = f.bend_angle_rad / f.target_length_mm
    full = f.target_length_mm > 5.0
    np.testing.assert_allclose(k[full], k_true[full], rtol=0.05)
    assert np.abs(k - k_true).max() < 0.25 * k_true.max()
    assert f.info.arcs.concave_edges == 0


def test_extension_of_a_coarse_irregular_mesh_does_not_fold():
    s = samples.leaf_lampshade()
    ext = ch.extend_surface(s, 30.0)
    q = ch.MeshQuery(ext.surface.vertices, ext.surface.faces)
    band = q.face_normals[ext.n_original_faces:]
    assert (band[:, 2] > 0.5).all()  # a gentle dome continued: every band face still faces up


def test_surface_with_a_hole_is_refused():
    s = samples.plane(100.0, 10)
    cen = s.vertices[s.faces].mean(axis=1)
    holed = Surface(s.vertices, s.faces[np.abs(cen).max(axis=1) > 12.0], "holed.stl")
    with pytest.raises(SurfaceError, match="holed.stl: it has 2 boundary loops"):
        ch.flatten_bending(holed, spacing_mm=10.0)


def test_flat_targets_are_the_per_edge_arcs_of_the_trimmed_net(flats):
    s, f = flats["saddle"]

    class Net:  # the FlatMesh's own 3D net, edge by edge
        nodes, edges = f.vertices_3d, f.edges

    ext = ch.extend_surface(s, 36.0, query=ch.MeshQuery(s.vertices, s.faces, fit_normals=False))  # as flatten_bending
    arcs = ch.edge_arcs(Net, ext)
    np.testing.assert_allclose(f.target_length_mm, arcs.length_mm, rtol=1e-9)
    np.testing.assert_allclose(f.bend_angle_rad, arcs.bend_angle_rad, rtol=1e-6, atol=1e-9)
    assert 60.0 < f.info.net.min_net_angle_deg <= 90.0  # a gentle saddle barely shears the net


def test_chebyshev_net_starts_on_the_surface_in_its_tangent_plane():
    s = samples.cylinder_patch(60.0, 1.2, 80.0, n=30)
    q = ch.MeshQuery(s.vertices, s.faces)
    # A centre above the surface and a direction tilted out of the tangent plane.
    net = ch.chebyshev_net(s, 6.0, np.array([0.0, 0, 5.0]), (np.array([1.0, 0, 0.5]), np.array([0, 1.0, 0])), query=q)
    ci, cj = net.centre_index
    np.testing.assert_allclose(net.points[ci, cj], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(net.directions[0], [1, 0, 0], atol=1e-5)  # the fitted normal: ~1e-7 off
    assert net.seed_angle_rad == pytest.approx(np.pi / 2, abs=1e-6)
    with pytest.raises(UserError, match="seed directions"):
        ch.chebyshev_net(s, 6.0, np.zeros(3), (np.array([1.0, 0, 0]), np.array([2.0, 0, 0])), query=q)


def test_u_outline_reports_where_the_net_cannot_reach():
    # Each node needs the whole rectangle of nodes between it and the centre: a net grown from
    # the bottom of a U cannot cross the gap to the far ends of its arms. It must say so.
    s = samples.plane(200.0, 40)
    cen = s.vertices[s.faces].mean(axis=1)
    faces = s.faces[~((np.abs(cen[:, 0]) < 50) & (cen[:, 1] > -40))]
    used, inverse = np.unique(faces, return_inverse=True)
    f = ch.flatten_bending(Surface(s.vertices[used], inverse.reshape(-1, 3), "u_shape"), spacing_mm=10.0)
    assert f.info.trim.open_edges > 0
    assert any("cannot cross a gap" in note for note in f.info.notes)
    assert f.info.flat.unplaced_nodes == 0 and f.info.flat.flat_length_max_rel_error < 1e-6


@pytest.mark.parametrize("make", [lambda: samples.spherical_cap(40.0, 0.5, n=10),
                                  lambda: samples.spherical_cap(25.0, 0.7, n=10),
                                  lambda: samples.saddle(size_mm=45.0, height_mm=6.0, n=8),
                                  lambda: samples.dome(radius_mm=30.0, height_mm=5.0, n=10)])
def test_the_automatic_spacing_range_never_exceeds_what_the_net_accepts(make):
    # The search's coarsest spacing is what flatten_bending's own check accepts (issue 15: a
    # small part was refused "net spacing 31.25 mm is too large" by the tool's own default).
    from fourdmesh.flatten import chebyshev
    from fourdmesh.profile import load_profile

    surface = make()
    finest, widest = chebyshev.spacing_range_mm(surface, theta_max=0.022, beam_width_mm=7.3,
                                                profile=load_profile("stacker_s4"))
    assert 0 < finest <= widest
    centre, d1, d2 = chebyshev.net_frame(surface, chebyshev.MeshQuery(surface.vertices, surface.faces,
                                                                      fit_normals=False))
    chebyshev._check_spacing_fits(surface, centre, d1, d2, widest)  # does not raise
    with pytest.raises(UserError, match="too large"):
        chebyshev._check_spacing_fits(surface, centre, d1, d2, widest * 1.01)
