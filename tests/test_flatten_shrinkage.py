"""Stages 3-4: the spectral conformal map and the shrink-only scaling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fourdmesh.mesh import samples
from fourdmesh.errors import SurfaceError
from fourdmesh.flatten.shrinkage import (
    boundary_half_edges,
    boundary_mass,
    conformal_energy_hermitian,
    conformal_energy_matrix,
    flatten_shrinkage,
    remove_b_mean,
    shift_for,
    spectral_conformal_map,
    surviving_b_norm,
)
from fourdmesh.mesh.decimation import decimate
from fourdmesh.mesh.io import load_surface
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology

DATA = Path(__file__).parent / "data"


def _edge_ratio(s: Surface, uv: np.ndarray) -> np.ndarray:
    e = Topology(s.faces, len(s.vertices)).edges
    l3 = np.linalg.norm(s.vertices[e[:, 1]] - s.vertices[e[:, 0]], axis=1)
    l2 = np.linalg.norm(uv[e[:, 1]] - uv[e[:, 0]], axis=1)
    return l2 / l3


def _signed_areas(uv: np.ndarray, F: np.ndarray) -> np.ndarray:
    a, b, c = uv[F[:, 0]], uv[F[:, 1]], uv[F[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _pencil(s: Surface):
    be = boundary_half_edges(s.faces, len(s.vertices))
    LC = conformal_energy_matrix(s.vertices, s.faces, be)
    b = boundary_mass(s.vertices, be)
    return LC, b


def test_cotangent_laplacian_matches_libigl():
    import igl

    from fourdmesh.flatten.shrinkage import cotangent_laplacian

    s = samples.leaf_lampshade()
    diff = cotangent_laplacian(s.vertices, s.faces) + igl.cotmatrix(s.vertices, s.faces)  # igl's is -L
    assert abs(diff).max() < 1e-12


# -- the energy ------------------------------------------------------------------------------


def test_conformal_energy_vanishes_on_the_identity_of_a_plane():
    s = samples.plane(100.0, 6)
    LC, _ = _pencil(s)
    u = np.concatenate([s.vertices[:, 0], s.vertices[:, 1]])
    assert 0.5 * u @ LC @ u == pytest.approx(0.0, abs=1e-9)
    # ... because the Dirichlet energy equals the area the map covers.
    L = LC[: len(s.vertices), : len(s.vertices)]
    x, y = s.vertices[:, 0], s.vertices[:, 1]
    assert 0.5 * (x @ L @ x + y @ L @ y) == pytest.approx(1e4)
    # A reflected copy has the same Dirichlet energy but the opposite area: energy 2 * area.
    ur = np.concatenate([-s.vertices[:, 0], s.vertices[:, 1]])
    assert 0.5 * ur @ LC @ ur == pytest.approx(2e4)


def test_complex_form_is_the_same_energy():
    s = samples.saddle(100.0, 15.0, 5)
    be = boundary_half_edges(s.faces, len(s.vertices))
    LC = conformal_energy_matrix(s.vertices, s.faces, be)
    H = conformal_energy_hermitian(s.vertices, s.faces, be)
    assert abs(H - H.conj().T).max() < 1e-14  # Hermitian
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((2, len(s.vertices)))
    z = x + 1j * y
    assert (z.conj() @ H @ z).real == pytest.approx(np.concatenate([x, y]) @ LC @ np.concatenate([x, y]))
    assert abs((z.conj() @ H @ z).imag) < 1e-9


# -- the three pitfalls ----------------------------------------------------------------------


def test_pitfall_B_is_singular_so_a_small_negative_shift_is_needed():
    s = samples.spherical_cap(100.0, 0.8, 5)
    LC, b = _pencil(s)
    interior = np.setdiff1d(np.arange(len(b)), np.unique(boundary_half_edges(s.faces, len(b))))
    assert len(interior) > 0 and (b[interior] == 0).all() and (b[b > 0] > 0).all()
    B = np.diag(np.concatenate([b, b]))
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(B)  # no B^-1, no standard reduction
    w = np.linalg.eigvalsh(LC.toarray())
    assert (np.abs(w) < 1e-10 * w.max()).sum() == 2  # sigma = 0: L_C is singular (the constants)
    eps = shift_for(conformal_energy_hermitian(s.vertices, s.faces, boundary_half_edges(s.faces, len(b))), b)
    assert eps > 0
    assert np.linalg.eigvalsh((LC + eps * sp.diags(np.diag(B))).toarray()).min() > 0  # sigma = -eps: definite


def _lowest_pairs(s, sigma: float, k: int = 6):
    """The boundary masses and the k eigenpairs of the pencil nearest ``sigma``, ascending."""
    LC, b = _pencil(s)
    Bm = sp.diags(np.concatenate([b, b])).tocsc()
    lam, U = spla.eigsh(LC.tocsc(), k=k, M=Bm, sigma=sigma, which="LM")
    order = np.argsort(lam)
    return b, lam[order], U[:, order]


def test_pitfall_trivial_vectors_are_rejected_by_b_norm_not_by_eigenvalue():
    s = samples.plane(100.0, 6)  # developable: the wanted eigenvalue is 0, like the constants'
    b, lam, U = _lowest_pairs(s, sigma=-1e-6)
    n = len(b)
    assert np.abs(lam[:4]).max() < 1e-9  # four zero eigenvalues: no threshold tells them apart
    # eigsh returns any basis of that 4D null space, mixing translations into the maps. After
    # removing the B-weighted mean, exactly two directions keep B-norm: the similarity maps.
    Z = remove_b_mean(U[:n, :4] + 1j * U[n:, :4], b)
    G = (Z.conj().T @ (b[:, None] * Z)).real  # the real B-Gram matrix of the four vectors
    w, Q = np.linalg.eigh(G)
    assert (w < 1e-9 * w.max()).sum() == 2
    for k in (2, 3):
        z = Z @ Q[:, k]
        r = _edge_ratio(s, np.column_stack([z.real, z.imag]))
        assert np.ptp(r) / r.mean() < 1e-6
    assert surviving_b_norm(np.ones((n, 1)) * (2 - 3j), b)[0] < 1e-12
    ident = (s.vertices[:, 0] + 1j * s.vertices[:, 1])[:, None]
    assert surviving_b_norm(ident, b)[0] > 0.99
    # And the wanted eigenvalue shrinks with resolution, so no fixed threshold would do.
    lam_coarse, lam_fine = {}, {}
    spectral_conformal_map(*_vf(samples.spherical_cap(100.0, 1.0, 8)), info=lam_coarse)
    spectral_conformal_map(*_vf(samples.spherical_cap(100.0, 1.0, 32)), info=lam_fine)
    assert lam_fine["eigenvalue"] < lam_coarse["eigenvalue"] / 8


def _vf(s):
    return s.vertices, s.faces


def test_pitfall_the_useful_eigenvalue_is_a_degenerate_pair():
    s = samples.spherical_cap(100.0, 1.0, 8)
    b, lam, U = _lowest_pairs(s, sigma=-1e-7)
    n = len(b)
    Z = U[:n] + 1j * U[n:]
    keep = surviving_b_norm(Z, b) > 1e-6
    lam, U = lam[keep], U[:, keep]
    assert lam[1] == pytest.approx(lam[0], rel=1e-6)
    assert lam[2] > 2 * lam[1]
    # Any vector of the pair, e.g. a mix, is the same map up to a rotation and a scale.
    ours = _edge_ratio(s, spectral_conformal_map(s.vertices, s.faces))
    for w in (U[:, 0], U[:, 1], 0.6 * U[:, 0] - 0.8 * U[:, 1]):
        z = remove_b_mean((w[:n] + 1j * w[n:])[:, None], b)[:, 0]
        r = _edge_ratio(s, np.column_stack([z.real, z.imag]))
        np.testing.assert_allclose(r / r.mean(), ours / ours.mean(), rtol=1e-5)


# -- the map ---------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [lambda: samples.plane(100.0, 8), lambda: samples.cylinder_patch(80.0, 1.5, 120.0, 8)])
def test_developable_surfaces_flatten_isometrically_up_to_similarity(make):
    s = make()
    r = _edge_ratio(s, spectral_conformal_map(s.vertices, s.faces))
    assert np.ptp(r) / r.mean() < 1e-8


def test_plane_maps_to_itself_up_to_similarity():
    s = samples.plane(100.0, 6)
    flat = flatten_shrinkage(s)
    np.testing.assert_allclose(flat.flat_length_mm, flat.target_length_mm, rtol=1e-9)
    # Procrustes: the flat positions are a rotation + translation of the input's (x, y).
    a = s.vertices[:, :2] - s.vertices[:, :2].mean(axis=0)
    bb = flat.vertices - flat.vertices.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ bb)
    R = u @ vt
    assert np.linalg.det(R) > 0  # a rotation: no reflection
    np.testing.assert_allclose(a @ R, bb, atol=1e-8)


@pytest.mark.parametrize("phi", [0.6, 1.0, 1.6])
def test_spherical_cap_worst_edge_ratio_is_sec2_half_angle(phi):
    # Stereographic-type map: the scale factor grows from the pole to the rim by sec^2(phi/2).
    # The discrete map on 24 rings matches to about a percent (edges sample the factor
    # at their ends and the triangles shear slightly).
    s = samples.spherical_cap(100.0, phi, 24)
    r = _edge_ratio(s, spectral_conformal_map(s.vertices, s.faces))
    expected = 1.0 / np.cos(phi / 2) ** 2
    assert r.max() / r.min() == pytest.approx(expected, rel=0.012)


def test_cap_ratio_converges_with_resolution():
    phi = 1.0
    expected = 1.0 / np.cos(phi / 2) ** 2
    errs = []
    for n in (6, 24):
        s = samples.spherical_cap(100.0, phi, n)
        r = _edge_ratio(s, spectral_conformal_map(s.vertices, s.faces))
        errs.append(abs(r.max() / r.min() - expected))
    # Rim ratio is exact in the limit; the centre edges approach the pole as h -> 0.
    assert errs[1] < 0.02 * expected and errs[0] < 0.05 * expected


def test_map_is_deterministic_and_reports_the_solver():
    s = samples.saddle(100.0, 15.0, 10)
    info = {}
    a = spectral_conformal_map(s.vertices, s.faces, info=info)
    b = spectral_conformal_map(s.vertices, s.faces)
    np.testing.assert_array_equal(a, b)
    assert info["converged"] and info["iterations"] <= 5 and info["residual"] < 1e-10
    assert info["eigenvalue"] > 0 and info["next_eigenvalue"] > info["eigenvalue"]


def test_no_boundary_is_refused():
    import trimesh

    m = trimesh.creation.icosphere(1)
    with pytest.raises(SurfaceError, match="no boundary"):
        spectral_conformal_map(m.vertices, m.faces)


# -- flatten_shrinkage: orientation and scaling ----------------------------------------------

SURFACES = {
    "cap": lambda: samples.spherical_cap(100.0, 1.0, 10),
    "dome": lambda: samples.dome(80.0, 25.0, 10),
    "saddle": lambda: samples.saddle(120.0, 20.0, 10),
    "leaf": samples.leaf_lampshade,
    "bunny": lambda: load_surface(DATA / "bunny_patch.stl"),
    "bunny back": lambda: load_surface(DATA / "bunny_back.stl"),
    "cow": lambda: load_surface(DATA / "cow_flank.obj"),
}


@pytest.mark.parametrize("name", sorted(SURFACES))
def test_flat_mesh_only_shrinks_and_is_counter_clockwise(name):
    s = SURFACES[name]()
    flat = flatten_shrinkage(s)
    ratio = flat.flat_length_mm / flat.target_length_mm
    assert ratio.min() >= 1.0  # never stretched
    assert ratio.min() == pytest.approx(1.0, abs=1e-12)  # and the tightest edge needs no shrink
    assert flat.info.min_length_ratio == ratio.min()
    assert flat.info.max_length_ratio == pytest.approx(ratio.max())
    assert (_signed_areas(flat.vertices, flat.faces) > 0).all()
    assert flat.info.flipped_faces == 0


def test_flat_mesh_fields():
    s = samples.spherical_cap(100.0, 1.0, 10)
    flat = flatten_shrinkage(s)
    assert flat.method == "shrinkage"
    assert len(flat.edges) == len(s.vertices) + len(s.faces) - 1  # Euler: a disk
    l3 = np.linalg.norm(s.vertices[flat.edges[:, 1]] - s.vertices[flat.edges[:, 0]], axis=1)
    np.testing.assert_array_equal(flat.target_length_mm, l3)
    np.testing.assert_array_equal(flat.bend_angle_rad, 0.0)
    np.testing.assert_array_equal(flat.vertices_3d, s.vertices)
    np.testing.assert_array_equal(flat.faces, s.faces)
    np.testing.assert_allclose(flat.vertices.mean(axis=0), 0.0, atol=1e-9)
    # Longest extent along x, and the cap's flat pattern bigger than its 3D area by the
    # scale-up: a pattern that only shrinks.
    w, h = flat.info.flat_size_mm
    assert w >= h
    assert flat.scale > 1.0 and flat.info.flat_area_over_3d > 1.0
    assert flat.info.max_length_ratio == pytest.approx(1.0 / np.cos(0.5) ** 2, rel=0.02)
    assert flat.info.max_shrink_fraction == pytest.approx(1 - 1 / flat.info.max_length_ratio)


def test_clockwise_input_still_gives_a_counter_clockwise_pattern():
    s = samples.dome(80.0, 25.0, 8)
    info = {}
    spectral_conformal_map(s.vertices, s.faces[:, ::-1], info=info)
    assert info["converged"] and info["iterations"] <= 3  # the start is not the mirror image
    flipped = Surface(s.vertices, s.faces[:, ::-1], "flipped")
    flat = flatten_shrinkage(flipped)
    assert (_signed_areas(flat.vertices, flat.faces) > 0).all()
    np.testing.assert_allclose(np.sort(flat.flat_length_mm), np.sort(flatten_shrinkage(s).flat_length_mm), rtol=1e-6)


def test_scale_makes_the_minimum_ratio_exactly_one_for_any_input_size():
    s = samples.saddle(120.0, 20.0, 8)
    a = flatten_shrinkage(s)
    big = flatten_shrinkage(Surface(s.vertices * 1000.0, s.faces, "big"))
    for flat in (a, big):
        ratio = flat.flat_length_mm / flat.target_length_mm
        assert ratio.min() >= 1.0 and ratio.min() - 1.0 < 1e-12
    # (The square saddle has no preferred in-plane direction, so compare lengths, not positions.)
    np.testing.assert_allclose(big.flat_length_mm, a.flat_length_mm * 1000.0, rtol=1e-6)


def test_decimated_demo_flattens_gently():
    coarse, _ = decimate(samples.leaf_lampshade())
    flat = flatten_shrinkage(coarse)
    assert 1.005 < flat.info.max_length_ratio < 1.1  # gently non-developable
    w, h = flat.info.flat_size_mm
    assert w == pytest.approx(300.0, rel=0.06) and h == pytest.approx(150.0, rel=0.08)


def test_flatten_refuses_a_non_disk():
    with pytest.raises(SurfaceError, match="periodic frame"):
        flatten_shrinkage(load_surface(DATA / "bad" / "band.stl"))


def test_single_blas_thread_restores_the_thread_count():
    from threadpoolctl import threadpool_info

    from fourdmesh.overlap import single_blas_thread

    import scipy.sparse.linalg  # noqa: F401  (scipy's own OpenBLAS copy is loaded with it)

    def blas():
        return [(p["filepath"], p["num_threads"]) for p in threadpool_info() if p["user_api"] == "blas"]

    before = blas()
    assert before, "numpy/scipy ship OpenBLAS here; the guard must find it"
    with single_blas_thread():
        assert all(n == 1 for _, n in blas())
    assert blas() == before


def test_nested_dissection_is_a_permutation_and_both_orderings_give_the_same_map(monkeypatch):
    from fourdmesh.flatten import shrinkage as sh

    s = samples.leaf_lampshade(spacing_mm=4.0)
    edges = Topology(s.faces, len(s.vertices)).edges
    p = sh.nested_dissection_order(s.vertices, edges, leaf=16)
    np.testing.assert_array_equal(np.sort(p), np.arange(len(s.vertices)))
    maps = {}
    for ordering in ("nd", "mmd"):
        monkeypatch.setattr(sh, "ORDERING", ordering)
        maps[ordering] = _edge_ratio(s, spectral_conformal_map(s.vertices, s.faces))
    np.testing.assert_allclose(maps["nd"] / maps["nd"].mean(), maps["mmd"] / maps["mmd"].mean(), rtol=1e-7)
    # Separators really separate: far less fill than eliminating in the natural order.
    be = boundary_half_edges(s.faces, len(s.vertices))
    H = conformal_energy_hermitian(s.vertices, s.faces, be)
    M = (H + sp.diags(1e-9 * boundary_mass(s.vertices, be))).tocsc()
    nd = spla.splu(M[p][:, p].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    natural = spla.splu(M, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    assert nd.L.nnz < 0.5 * natural.L.nnz


def test_real_meshes_stretch_as_recorded_in_the_data_readme():
    # make_test_meshes.py documents these figures; the design tests rely on the gentle one.
    ratio = {name: flatten_shrinkage(load_surface(DATA / name)).info.max_length_ratio
             for name in ("bunny_back.stl", "bunny_patch.stl", "cow_flank.obj")}
    assert ratio["bunny_back.stl"] == pytest.approx(1.12, abs=0.02)
    assert ratio["bunny_patch.stl"] == pytest.approx(1.82, abs=0.05)
    assert ratio["cow_flank.obj"] == pytest.approx(1.48, abs=0.05)
