"""Method one: flatten a disk conformally, then scale it so that every beam only has to shrink.

The flat map is the Spectral Conformal Parameterization (Mullen, Tong, Alliez, Desbrun 2008):
free-boundary LSCM written as the generalized eigenproblem

    L_C u = lambda B u,   L_C = L_D - A,

on the 2n real unknowns u = (x_1..x_n, y_1..y_n). L_D = diag(L, L) with L the cotangent
Laplacian (so 1/2 u^T L_D u is the Dirichlet energy), A the signed-area form of the boundary
(1/2 u^T A u is the area enclosed by the flat boundary), so 1/2 u^T L_C u = E_D - Area >= 0 is
the conformal energy, zero exactly for conformal maps. B = diag(Bb, Bb), Bb the lumped
boundary mass (half the adjacent boundary edge lengths on boundary vertices, zero inside).

Three things make the eigenproblem awkward, each handled here (see the tests):

* B is singular (zero on every interior vertex), so the pencil has infinite eigenvalues and
  B cannot be inverted: solve with M = L_C + eps B (a small negative shift sigma = -eps),
  which is positive definite because the only null vectors of L_C, the constants, are not
  B-null. Under M^-1 B the infinite eigenvalues become 0 and cannot win the iteration.
* The constant maps (translations) have eigenvalue 0, and on a developable mesh the wanted
  map has eigenvalue 0 too; the wanted eigenvalue also shrinks with mesh size. So a
  threshold on lambda cannot tell them apart: the constants are removed by B-orthogonal
  projection (subtracting the B-weighted mean), and a vector is trivial when nothing of its
  B-norm survives that projection.
* The wanted eigenvalue is a degenerate pair: (x, y) and (-y, x) are the same map rotated
  by 90 degrees, so any vector of that 2D eigenspace will do; the map is rotated afterwards.

The solver works on the equivalent complex Hermitian problem (n unknowns instead of 2n, see
conformal_energy_hermitian), factors M once and runs block inverse iteration with
Rayleigh-Ritz on it, starting from the projection on the best-fit plane.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fourdmesh.errors import SurfaceError
from fourdmesh.overlap import blas_controller, single_blas_thread
from fourdmesh.pattern.model import FlatMesh
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology, check_open_disk


def cotangent_laplacian(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Positive semi-definite cotangent Laplacian: L_ij = -(cot a + cot b) / 2, rows sum to 0."""
    n = len(V)
    p0, p1, p2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e0, e1, e2 = p2 - p1, p0 - p2, p1 - p0  # edge k is opposite corner k
    c = np.column_stack([e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1],
                         e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2],
                         e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]])
    half_over_area2 = -0.5 / np.maximum(np.sqrt((c * c).sum(axis=1)), 1e-300)
    # w_k = cot(corner k) / 2, cot(corner k) = -(e_{k+1} . e_{k+2}) / |e_{k+1} x e_{k+2}| (twice the area).
    dots = np.concatenate([(e1 * e2).sum(axis=1), (e2 * e0).sum(axis=1), (e0 * e1).sum(axis=1)])
    w = dots * np.tile(half_over_area2, 3)
    i = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])  # edge k joins corners k+1 and k+2
    j = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    off = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n)).tocsr()
    diag = np.bincount(i, w, n) + np.bincount(j, w, n)
    return (off + sp.diags(diag)).tocsr()


def boundary_half_edges(F: np.ndarray, n: int) -> np.ndarray:
    """Boundary edges (i, j) in the direction the faces run them: the boundary is CCW for CCW faces."""
    topo = Topology(F, n)
    he = topo.half_edges
    on_boundary = topo.edge_face_count[topo.half_edge_to_edge] == 1
    return he[on_boundary]


def conformal_energy_matrix(V: np.ndarray, F: np.ndarray, bedges: np.ndarray) -> sp.csr_matrix:
    """L_C = diag(L, L) - A on (x, y) stacked unknowns; 1/2 u^T L_C u is the conformal energy."""
    n = len(V)
    L = cotangent_laplacian(V, F)
    i, j = bedges[:, 0], bedges[:, 1]
    # u^T A u = sum over boundary edges i->j of (x_i y_j - x_j y_i) = twice the enclosed area.
    half = np.full(len(i), 0.5)
    rows = np.concatenate([i, n + j, j, n + i])
    cols = np.concatenate([n + j, i, n + i, j])
    vals = np.concatenate([half, half, -half, -half])
    A = sp.coo_matrix((vals, (rows, cols)), shape=(2 * n, 2 * n))
    return (sp.block_diag([L, L]) - A).tocsr()


def boundary_mass(V: np.ndarray, bedges: np.ndarray) -> np.ndarray:
    """Lumped boundary mass per vertex: half of each adjacent boundary edge's length (0 inside)."""
    length = np.linalg.norm(V[bedges[:, 1]] - V[bedges[:, 0]], axis=1)
    return 0.5 * (np.bincount(bedges[:, 0], length, len(V)) + np.bincount(bedges[:, 1], length, len(V)))


def conformal_energy_hermitian(V: np.ndarray, F: np.ndarray, bedges: np.ndarray) -> sp.csr_matrix:
    """The same energy on complex unknowns z = x + i y: H = L + i K, z^H H z = u^T L_C u.

    K is real antisymmetric with K_ij = 1/2 on each boundary edge i->j, so x^T K y is half
    the enclosed area. H is n x n Hermitian with the sparsity of L: half the unknowns of L_C,
    and the degenerate real pair (x, y), (-y, x) becomes one complex eigenvector (z, i z).
    """
    n = len(V)
    i, j = bedges[:, 0], bedges[:, 1]
    half = np.full(len(i), 0.5)
    K = sp.coo_matrix((np.concatenate([half, -half]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n, n))
    return (cotangent_laplacian(V, F) + 1j * K).tocsr()


def remove_b_mean(Z: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Project the constant maps (translations) out of each column of Z (n, k), B-orthogonally."""
    return Z - np.outer(np.ones(len(b)), (b @ Z) / b.sum())


def surviving_b_norm(Z: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fraction of each column's B-norm left after removing the constants: ~0 for a translation.

    This, not the eigenvalue, tells the trivial eigenvectors apart: the wanted eigenvalue
    shrinks with mesh size (and is 0 on a developable mesh, like the constants').
    """
    def bnorm(X):
        return np.sqrt(np.einsum("ik,i,ik->k", X.conj(), b, X).real)

    return bnorm(remove_b_mean(Z, b)) / np.maximum(bnorm(Z), 1e-300)


def spectral_conformal_map(V, F, *, tol: float = 1e-10, max_iter: int = 100, info: dict | None = None) -> np.ndarray:
    """Free-boundary conformal flat map (n, 2) of a disk mesh, up to a similarity.

    ``info`` (optional dict) receives the eigenvalue, iteration count and residual.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    n = len(V)
    topo = Topology(F, n)
    bedges = topo.half_edges[topo.edge_face_count[topo.half_edge_to_edge] == 1]
    if len(bedges) == 0:
        raise SurfaceError("the surface has no boundary; a conformal flat map needs an open disk")
    H = conformal_energy_hermitian(V, F, bedges)
    b = boundary_mass(V, bedges)
    eps = shift_for(H, b)
    solve = _factor((H + sp.diags(eps * b)).tocsc(), V, topo.edges)
    z, lam, its, res, converged = _inverse_iteration(H, solve, b, _start_block(V, F, b), tol, max_iter)
    if info is not None:
        info.update(eigenvalue=float(lam[0]), next_eigenvalue=float(lam[1]) if len(lam) > 1 else float("nan"),
                    iterations=its, converged=converged, residual=res, shift=float(eps))
    return np.column_stack([z.real, z.imag])


def shift_for(H, b: np.ndarray) -> float:
    """eps of the shift sigma = -eps: tiny next to H's entries per unit of boundary mass.

    It only has to make H + eps B definite (it is, for any eps > 0, since the constants carry
    B-norm); small keeps the wanted eigenvalue well separated from the rest under inversion.
    """
    return 1e-12 * float(H.diagonal().real.mean()) / float(b[b > 0].mean())


ORDERING = "nd"  # "nd": geometric nested dissection; "mmd": SuperLU's minimum degree on A^T + A


def _factor(M: sp.csc_matrix, V: np.ndarray, edges: np.ndarray):
    """One factorization, reused by every inverse iteration.

    M is Hermitian positive definite: no pivoting is needed and a symmetric fill-reducing
    ordering can be chosen up front. Minimum degree (MMD_AT_PLUS_A) already fills in far
    less than SuperLU's default COLAMD; nested dissection fills about as much but in large
    dense separator blocks that SuperLU's supernodal kernels run faster (measured on the
    100k-face leaf: 0.5 s against 0.8 s, ordering included).
    """
    if ORDERING == "nd":
        p = nested_dissection_order(V, edges)
        Mp, spec = M[p][:, p].tocsc(), "NATURAL"
    else:
        p, Mp, spec = None, M, "MMD_AT_PLUS_A"
    blas = blas_controller()  # once for the factorization and every solve with it
    with single_blas_thread(blas):
        lu = spla.splu(Mp, permc_spec=spec, diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve(rhs):
        with single_blas_thread(blas):
            if p is None:
                return lu.solve(rhs)
            x = np.empty_like(rhs)
            x[p] = lu.solve(np.ascontiguousarray(rhs[p]))
            return x

    return solve


def nested_dissection_order(X: np.ndarray, edges: np.ndarray, leaf: int = 32) -> np.ndarray:
    """Fill-reducing elimination order by recursive coordinate bisection (George 1973).

    Every part larger than ``leaf`` vertices is split at the median of its longest extent;
    the vertices of one side that touch the other form the separator, numbered after both
    halves. All parts of a level are split at once (vectorised); the order is the postorder
    of the resulting tree, separators last.
    """
    n = len(X)
    node = np.ones(n, dtype=np.int64)  # heap index of each vertex's tree node (children 2k, 2k+1)
    side_of = np.zeros(n, dtype=np.int64)
    a, b = edges[:, 0], edges[:, 1]
    idx = np.arange(n)
    while len(idx):
        idx = idx[np.argsort(node[idx], kind="stable")]
        part = node[idx]
        starts = np.flatnonzero(np.r_[True, part[1:] != part[:-1]])
        sizes = np.diff(np.r_[starts, len(idx)])
        idx = idx[np.repeat(sizes > leaf, sizes)]  # small parts are leaves: done
        if not len(idx):
            break
        part = node[idx]
        starts = np.flatnonzero(np.r_[True, part[1:] != part[:-1]])
        sizes = np.diff(np.r_[starts, len(idx)])
        P = X[idx]
        extent = np.maximum.reduceat(P, starts, axis=0) - np.minimum.reduceat(P, starts, axis=0)
        group = np.repeat(np.arange(len(starts)), sizes)
        c = P[np.arange(len(idx)), np.argmax(extent, axis=1)[group]]
        within = np.lexsort((c, group))
        rank = np.empty(len(idx), dtype=np.int64)
        rank[within] = np.arange(len(idx)) - np.repeat(starts, sizes)
        side_of[idx] = rank >= np.repeat(sizes // 2, sizes)
        live = np.zeros(n, dtype=bool)
        live[idx] = True
        cut = live[a] & live[b] & (node[a] == node[b]) & (side_of[a] != side_of[b])
        separator = np.where(side_of[a[cut]] == 0, a[cut], b[cut])
        stays = np.zeros(n, dtype=bool)
        stays[separator] = True
        idx = idx[~stays[idx]]
        node[idx] = 2 * node[idx] + side_of[idx]
    return np.lexsort((np.arange(n), _postorder(node)[node]))


def _postorder(node: np.ndarray) -> np.ndarray:
    """Postorder rank of every heap-indexed tree node on a path to a vertex's node."""
    size = int(node.max()) + 1
    present = np.zeros(size, dtype=bool)
    u = np.unique(node)
    while len(u):
        present[u] = True
        u = np.unique(u[u > 1] // 2)
        u = u[~present[u]]
    post = np.zeros(size, dtype=np.int64)
    counter = 0
    stack = [(1, False)]
    while stack:
        v, children_done = stack.pop()
        if children_done:
            post[v] = counter
            counter += 1
            continue
        stack.append((v, True))
        for child in (2 * v + 1, 2 * v):
            if child < size and present[child]:
                stack.append((child, False))
    return post


def _start_block(V: np.ndarray, F: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The projection on the best-fit plane (close to the answer for gentle surfaces) and its
    square (the next conformal mode of a disk), constants removed.

    A block of two converges at the rate lambda_1 / lambda_3 (complex eigenvalues, the real
    pair folded into one), and each extra column costs a full triangular solve.
    """
    c = V - V.mean(axis=0)
    _, _, vt = np.linalg.svd(c[b > 0] if (b > 0).sum() >= 3 else c, full_matrices=False)
    # Seen from the side the faces face: otherwise the start is the mirror image, an
    # anti-conformal map with almost no component along the answer.
    normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]).sum(axis=0)
    flip = -1.0 if np.dot(np.cross(vt[0], vt[1]), normal) < 0 else 1.0
    z = c @ vt[0] + 1j * flip * (c @ vt[1])
    z /= np.abs(z).max()
    # A fixed small perturbation keeps the block off any special subspace of a symmetric mesh.
    wobble = 1e-3 * np.random.default_rng(0).standard_normal(len(V))
    return remove_b_mean(np.column_stack([z, z * z + wobble]), b)


def _inverse_iteration(H, solve, b: np.ndarray, Z: np.ndarray, tol: float, max_iter: int):
    """Block inverse iteration on the B-mean-free space, Rayleigh-Ritz each step."""
    # Start from B-orthogonal Ritz vectors: a start column with a large component along the
    # (near-null) wanted vector would be swamped by it after one solve and lose its digits.
    Z, _ = _rayleigh_ritz(H, Z, b)
    prev = Z[:, 0]
    for it in range(1, max_iter + 1):
        Z = remove_b_mean(solve(b[:, None] * Z), b)
        Z, lam = _rayleigh_ritz(H, Z, b)
        z = Z[:, 0]
        # Converged when the lowest Ritz vector stops turning (B-angle, phase-free).
        converged = 1.0 - abs(np.vdot(prev, b * z)) <= tol
        if converged:
            break
        prev = z
    r = H @ z - lam[0] * b * z
    # Relative to the operator's scale: H z itself is ~0 on developable meshes.
    res = float(np.linalg.norm(r) / (abs(H.diagonal()).max() * np.linalg.norm(z)))
    return z, lam, it, res, converged


def _rayleigh_ritz(H, Z: np.ndarray, b: np.ndarray):
    """B-orthonormalise the block and turn it into Ritz vectors, lowest eigenvalue first."""
    G = Z.conj().T @ (b[:, None] * Z)
    w, Q = np.linalg.eigh(G)
    keep = w > 1e-12 * w.max()  # directions without B-norm: constants, or a collapsed block
    T = Q[:, keep] / np.sqrt(w[keep])
    lam, Y = np.linalg.eigh(T.conj().T @ (Z.conj().T @ (H @ Z)) @ T)
    return Z @ (T @ Y), lam


def flatten_shrinkage(surface: Surface) -> FlatMesh:
    """Conformal flat map of the disk, scaled so that the smallest l0 / l1 over edges is 1.

    The material only shrinks (paper, "all edges in M_f should be longer than their
    counterparts in M"), so the flat pattern is scaled up until its relatively shortest edge
    matches its 3D length: that edge needs no shrink, every other one shrinks by l0 - l1 >= 0.
    (Scaling by the global max ratio instead would make every edge shorter than its target.)
    The map is oriented so that the flat faces are counter-clockwise (no reflection),
    centred on the origin, and rotated so that its longest extent runs along x.
    """
    check_open_disk(surface)
    V, F = surface.vertices, surface.faces
    solver: dict = {}
    uv = spectral_conformal_map(V, F, info=solver)
    uv = _orient_ccw(uv, F)
    uv = _principal_frame(uv)
    edges = Topology(F, len(V)).edges
    l1 = np.linalg.norm(V[edges[:, 1]] - V[edges[:, 0]], axis=1)
    # Area-matched first, so that `scale` says how much the pattern grows over the surface.
    uv *= np.sqrt(_area(V, F) / _flat_area(uv, F).sum())
    scale = min_ratio_scale(uv, edges, l1)
    uv *= scale
    flat = FlatMesh(method="shrinkage", vertices=uv, edges=edges, target_length_mm=l1,
                    bend_angle_rad=np.zeros(len(edges)), vertices_3d=V.copy(), faces=F.copy(), scale=scale)
    flat.info = _figures(flat, V, F, solver)
    return flat


def _orient_ccw(uv: np.ndarray, F: np.ndarray) -> np.ndarray:
    if _flat_area(uv, F).sum() < 0:
        uv = uv * np.array([-1.0, 1.0])
    return uv


def _principal_frame(uv: np.ndarray) -> np.ndarray:
    c = uv - uv.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    R = vecs[:, ::-1]  # columns: major then minor axis
    if np.linalg.det(R) < 0:  # a rotation, never a reflection
        R[:, 1] *= -1
    return c @ R


def min_ratio_scale(uv: np.ndarray, edges: np.ndarray, l1: np.ndarray) -> float:
    """Factor that makes min(l0 / l1) == 1, nudged so that rounding never leaves it below 1."""

    def min_ratio(scale: float) -> float:
        d = uv[edges[:, 1]] * scale - uv[edges[:, 0]] * scale  # as FlatMesh.flat_length_mm sees it
        return float((np.hypot(d[:, 0], d[:, 1]) / l1).min())

    scale = 1.0 / min_ratio(1.0)
    while min_ratio(scale) < 1.0:
        scale = float(np.nextafter(scale, np.inf))
    return scale


def _flat_area(uv: np.ndarray, F: np.ndarray) -> np.ndarray:
    a, b, c = uv[F[:, 0]], uv[F[:, 1]], uv[F[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _area(V: np.ndarray, F: np.ndarray) -> float:
    return float(_face_areas(V, F).sum())


def _face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


@dataclass(frozen=True)
class ShrinkageStats:
    """What the flattening measured (``FlatMesh.info`` of the shrinkage method). Ratios are flat over
    3D (edge lengths l0 / l1, triangle areas); after the scale-up the smallest length ratio is 1."""

    edges: int
    min_length_ratio: float
    max_length_ratio: float
    max_shrink_fraction: float  # the largest shrink an edge needs, as a fraction of its flat length: 1 - l1/l0
    scale: float  # the scale-up after the area-matched conformal map
    min_area_ratio: float
    max_area_ratio: float
    flat_area_over_3d: float  # area-weighted mean of the triangles' ratios
    flat_size_mm: tuple[float, float]  # the flat map's extent along x and y, mm
    flipped_faces: int  # flat triangles turned over (area <= 0)
    eigenvalue: float | None  # SCP's generalised eigenvalue and how its solve went
    solver_iterations: int | None
    solver_residual: float | None
    # The conformal map's own max_length_ratio, once the shrink-budget layout (flatten.layout) moved it.
    conformal_max_length_ratio: float | None = None

    def as_report(self) -> dict:
        """The report's ``flatten`` section (conformal_max_length_ratio only once a layout set it)."""
        out = asdict(self)
        if self.conformal_max_length_ratio is None:
            del out["conformal_max_length_ratio"]
        return out


def _figures(flat: FlatMesh, V: np.ndarray, F: np.ndarray, solver: dict) -> ShrinkageStats:
    ratio = flat.flat_length_mm / flat.target_length_mm
    area_ratio = _flat_area(flat.vertices, F) / _face_areas(V, F)
    lo, hi = flat.vertices.min(axis=0), flat.vertices.max(axis=0)
    return ShrinkageStats(
        edges=int(len(flat.edges)), min_length_ratio=float(ratio.min()), max_length_ratio=float(ratio.max()),
        max_shrink_fraction=float(1.0 - 1.0 / ratio.max()), scale=float(flat.scale),
        min_area_ratio=float(area_ratio.min()), max_area_ratio=float(area_ratio.max()),
        flat_area_over_3d=float(area_ratio @ _face_areas(V, F) / _face_areas(V, F).sum()),
        flat_size_mm=(float(hi[0] - lo[0]), float(hi[1] - lo[1])), flipped_faces=int((area_ratio <= 0).sum()),
        eigenvalue=solver.get("eigenvalue"), solver_iterations=solver.get("iterations"),
        solver_residual=solver.get("residual"))
