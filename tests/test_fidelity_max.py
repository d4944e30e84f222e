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
