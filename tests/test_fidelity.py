"""Fidelity measures against independent computations, and the --max-deviation bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.pattern import fidelity
from fourdmesh.mesh import samples
from fourdmesh.errors import UserError
from fourdmesh.pattern.model import FlatMesh
from fourdmesh.mesh.decimation import decimate
from fourdmesh.mesh.surface import Surface


@pytest.mark.parametrize("text, expected", [("2%", (2.0, "%")), (" 2.5 % ", (2.5, "%")), ("3.5", (3.5, "mm")),
                                            ("3.5mm", (3.5, "mm")), (4, (4.0, "mm"))])
def test_max_deviation_is_a_percentage_or_millimetres(text, expected):
    assert fidelity.parse_max_deviation(text) == expected


@pytest.mark.parametrize("bad", ["", "abc", "-1", "0%", "nan", "2%%", True])
def test_a_bad_max_deviation_is_refused_in_one_line(bad):
    with pytest.raises(UserError, match="--max-deviation") as exc:
        fidelity.parse_max_deviation(bad)
    assert "\n" not in str(exc.value)


def test_the_default_bound_is_the_methods_percentage_of_the_diagonal():
    cap = samples.spherical_cap(100.0, math.radians(60), n=8)
    diag = fidelity.diagonal_mm(cap.vertices)
    assert fidelity.max_deviation_mm(None, "shrinkage", cap.vertices) == pytest.approx(0.02 * diag)
    assert fidelity.max_deviation_mm(None, "bending", cap.vertices) == pytest.approx(0.15 * diag)
    assert fidelity.max_deviation_mm("3", "bending", cap.vertices) == 3.0


def test_hausdorff_of_a_shifted_plane_is_the_shift():
    plane = samples.plane(size_mm=100.0, n=6)
    up = Surface(plane.vertices + [0.0, 0.0, 1.5], plane.faces, "up")
    f = fidelity.shrinkage_fidelity(plane, up, samples=2000)
    assert f.max_mm == pytest.approx(1.5, rel=1e-9) and f.mean_mm == pytest.approx(1.5, rel=1e-9)
    assert fidelity.shrinkage_fidelity(plane, plane, samples=2000).max_mm == pytest.approx(0.0, abs=1e-9)


def _brute_distance(P, V, F, chunk=256):
    """Exact point-to-mesh distance by brute force: inside the face's prism, the plane
    distance; else the nearest of its three edges (independent of libigl)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    out = np.empty(len(P))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk, None, :]
        d_plane = np.abs(((p - a) * n).sum(axis=2))
        q = p - ((p - a) * n).sum(axis=2)[..., None] * n
        inside = np.ones(d_plane.shape, dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, q - u) * n).sum(axis=2) >= 0
        best = np.where(inside, d_plane, np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            t = np.clip(((p - u) * (v - u)).sum(axis=2) / ((v - u) ** 2).sum(axis=1), 0, 1)
            best = np.minimum(best, np.linalg.norm(p - (u + t[..., None] * (v - u)), axis=2))
        out[s:s + chunk] = best.min(axis=1)
    return out


def test_hausdorff_of_a_decimated_cap_matches_brute_force_and_the_sagitta():
    cap = samples.spherical_cap(100.0, math.radians(50), n=12)
    mesh, _ = decimate(cap, edge_length_mm=35.0)
    f = fidelity.shrinkage_fidelity(cap, mesh, samples=1500)
    a = fidelity.surface_samples(cap.vertices, cap.faces, 1500)
    b = fidelity.surface_samples(mesh.vertices, mesh.faces, 1500, seed=1)
    d_ab, d_ba = _brute_distance(a, mesh.vertices, mesh.faces), _brute_distance(b, cap.vertices, cap.faces)
    assert f.max_mm == pytest.approx(max(d_ab.max(), d_ba.max()), rel=1e-6)
    assert f.mean_mm == pytest.approx(d_ab.mean(), rel=1e-6)
    # A triangle of circumradius rho on a sphere of R lies up to about rho^2 / (2R) under it.
    tri = mesh.vertices[mesh.faces]
    la, lb, lc = (np.linalg.norm(tri[:, i] - tri[:, (i + 1) % 3], axis=1) for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rho = la * lb * lc / (4 * area)
    assert 0.5 * (rho.max() ** 2 / 200.0) < f.max_mm < 2.0 * rho.max() ** 2 / 200.0 + 1.0


def _square_net(cells: int, spacing: float) -> FlatMesh:
    ij = np.array([(i, j) for i in range(cells + 1) for j in range(cells + 1)], dtype=float)
    idx = lambda i, j: i * (cells + 1) + j  # noqa: E731
    edges = [(idx(i, j), idx(i + 1, j)) for i in range(cells) for j in range(cells + 1)]
    edges += [(idx(i, j), idx(i, j + 1)) for i in range(cells + 1) for j in range(cells)]
    v = ij * spacing
    e = np.array(edges)
    return FlatMesh("bending", v, e, np.full(len(e), spacing), np.zeros(len(e)), vertices_3d=np.c_[v, np.zeros(len(v))])


def test_a_square_net_leaves_its_cell_centres_half_a_spacing_from_any_beam():
    net = _square_net(4, 20.0)
    plane = Surface(*_plane_mesh(80.0), "plane")
    f = fidelity.bending_fidelity(plane, net, samples=20000)
    assert f.max_mm == pytest.approx(10.0, rel=0.02)
    # The mean distance to the nearest side of a square of side s is s/6.
    assert f.mean_mm == pytest.approx(20.0 / 6, rel=0.05)


def _plane_mesh(size):
    p = samples.plane(size_mm=size, n=16)
    return p.vertices + size / 2 * np.array([1.0, 1.0, 0.0]), p.faces


def test_arc_points_lie_on_the_circle_through_the_three_points():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(20, 3)) * 50
    r = rng.uniform(10, 100, 20)
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    ang = rng.uniform(0.1, 2.5, 20)
    pt = lambda t: c + r[:, None] * (np.cos(t)[:, None] * basis[0] + np.sin(t)[:, None] * basis[1])  # noqa: E731
    pts = fidelity.arc_points(pt(0 * ang), pt(ang / 2), pt(ang), step_mm=1.0)
    owner = np.repeat(np.arange(20), [max(2, math.ceil(r[i] * ang[i]) + 1) for i in range(20)])
    np.testing.assert_allclose(np.linalg.norm(pts - c[owner], axis=1), r[owner], rtol=1e-9)
    # Collinear points: the straight segment.
    seg = fidelity.arc_points(np.zeros((1, 3)), np.array([[1.0, 0, 0]]), np.array([[2.0, 0, 0]]), step_mm=0.5)
    np.testing.assert_allclose(seg[:, 1:], 0.0)
    assert seg[0, 0] == 0.0 and seg[-1, 0] == 2.0


def test_a_net_that_keeps_no_beam_is_infinitely_far_and_never_chosen():
    """QA: a curved CAD patch (fandisk) at the widest spacing kept no beam; measuring it was an internal
    error (np.concatenate of nothing) instead of a refusal."""
    from types import SimpleNamespace

    from fourdmesh.pattern.density import search_density

    surface = samples.plane(100.0, n=4)
    empty = SimpleNamespace(vertices_3d=np.zeros((0, 3)), edges=np.zeros((0, 2), dtype=int), info={},
                            method="bending")
    fid = fidelity.bending_fidelity(surface, empty)
    assert math.isinf(fid.max_mm) and fid.measure == "surface to beam"
    pattern = SimpleNamespace(flat=empty, feasible=np.zeros(0, bool), required_mm=np.zeros(0),
                              available_mm=np.zeros(0), params={"theta_rad_per_mm": 0.0175})
    out, got, verdict = search_density([90.0], lambda s: (pattern,), lambda out: fid, 30.0, method="bending",
                                       diagonal_mm=141.0)
    assert not verdict.ok and verdict.tries[0].infeasible == 1 and verdict.tries[0].edges == 0
    assert "keeps no beam" in verdict.message and "\n" not in verdict.message
