"""fidelity.max_point_mesh_distance: the largest point-to-mesh distance, pruned, against libigl's
distance of every point to the whole mesh (the same number, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.pattern.fidelity import _point_mesh_distance, max_point_mesh_distance, surface_samples


@pytest.mark.parametrize("seed", range(8))
def test_the_pruned_maximum_is_the_whole_query_maximum(seed):
    rng = np.random.default_rng(seed)
    make = [lambda: samples.saddle(120.0, 20.0, 60), lambda: samples.spherical_cap(100.0, 1.0, 40),
            lambda: samples.lampshade(n=30), lambda: samples.leaf_lampshade()][seed % 4]
    s = make()
    V = s.vertices + rng.normal(0.0, 0.05, s.vertices.shape)  # an uneven surface
    # Points about it: some on it, a cloud a few mm off, a few far away (or none far away).
    P = np.vstack([surface_samples(V, s.faces, 3000, seed=seed) + rng.normal(0.0, rng.uniform(0.1, 4.0), (3000 + len(V) + len(s.faces), 3)),
                   rng.uniform(-200.0, 200.0, (int(rng.integers(0, 3)), 3))])
    assert max_point_mesh_distance(P, V, s.faces) == _point_mesh_distance(P, V, s.faces).max()


def test_a_single_point_and_no_point():
    s = samples.plane(100.0, 20)
    p = np.array([[10.0, 10.0, 7.5]])
    assert max_point_mesh_distance(p, s.vertices, s.faces) == pytest.approx(7.5)
    assert max_point_mesh_distance(np.zeros((0, 3)), s.vertices, s.faces) == -np.inf


def test_on_a_dense_surface_only_the_faces_near_the_farthest_points_are_searched(monkeypatch):
    from fourdmesh.pattern import fidelity

    s = samples.saddle(120.0, 20.0, 120)  # 28,800 faces
    coarse = samples.saddle(120.0, 20.0, 5)
    P = surface_samples(coarse.vertices, coarse.faces, 5000, seed=3)  # a coarse mesh's samples, off the surface
    seen = []
    real = fidelity._point_mesh_distance
    monkeypatch.setattr(fidelity, "_point_mesh_distance", lambda p, v, f: seen.append(len(f)) or real(p, v, f))
    got = max_point_mesh_distance(P, s.vertices, s.faces)
    assert seen and max(seen) < len(s.faces) // 4
    assert got == real(P, s.vertices, s.faces).max()


def test_beams_within_a_vertex_spacing_of_a_dense_surface_search_only_near_faces(monkeypatch):
    """The leaf's case: its beam mesh strays less from it than its vertices lie apart, so the
    distance to the nearest vertex leaves most points as candidates; the centroids rule them out."""
    from fourdmesh.mesh.decimation import decimate
    from fourdmesh.pattern import fidelity

    s = samples.leaf_lampshade(spacing_mm=0.9)  # 58k faces
    mesh, _ = decimate(s)
    P = surface_samples(mesh.vertices, mesh.faces, 20000, seed=1)
    seen = []
    real = fidelity._point_mesh_distance
    monkeypatch.setattr(fidelity, "_point_mesh_distance", lambda p, v, f: seen.append(len(f)) or real(p, v, f))
    got = max_point_mesh_distance(P, s.vertices, s.faces)
    assert seen and max(seen) < len(s.faces) // 4, seen  # the whole surface was never searched
    assert got == real(P, s.vertices, s.faces).max()


def test_a_filled_hole_s_long_triangles_are_searched_for_every_point(monkeypatch):
    """A scan's closed hole: a fan of triangles far longer than the rest. The farthest points lie
    over it; the ball around them reaches only short triangles' corners, the fan is searched always."""
    from fourdmesh.pattern import fidelity

    s = samples.plane(120.0, 100)  # 20,000 faces, 1.2 mm apart
    v, f = s.vertices.copy(), s.faces
    c = v[f].mean(axis=1)
    hole = np.hypot(c[:, 0], c[:, 1]) < 30.0  # a fan of 30 mm triangles among 1.7 mm ones
    keep = f[~hole]
    from fourdmesh.mesh.topology import Topology

    loops = Topology(keep, len(v)).boundary_loops()
    inner = min(loops, key=len)  # the hole's rim
    centre = len(v)
    v = np.vstack([v, [[0.0, 0.0, 0.0]]])
    fan = np.column_stack([inner, np.roll(inner, -1), np.full(len(inner), centre)])
    faces = np.vstack([keep, fan])
    rng = np.random.default_rng(4)
    # Points over the hole (up to 9 mm off the fan) and near the rest of the plate. With the
    # longest edge's reach for every triangle (17 mm), the search took the whole surface.
    P = np.vstack([np.column_stack([rng.uniform(-25, 25, (400, 2)), rng.uniform(-9, 9, 400)]),
                   np.column_stack([rng.uniform(-55, 55, (4000, 2)), rng.uniform(-1, 1, 4000)])])
    seen = []
    real = fidelity._point_mesh_distance
    monkeypatch.setattr(fidelity, "_point_mesh_distance", lambda p, vv, ff: seen.append(len(ff)) or real(p, vv, ff))
    got = max_point_mesh_distance(P, v, faces)
    assert seen and max(seen) < len(faces) // 4, seen
    assert got == real(P, v, faces).max()
